# A shared MLflow tracking server (several machines, or many parallel writers).
defaults:
  - /schema_tracking_server   # types and ranges: depthbench/config/schema.py
  - _self_
uri: ${oc.env:MLFLOW_TRACKING_URI,http://127.0.0.1:5000}
experiment: ${oc.env:MLFLOW_EXPERIMENT_NAME,depthbench}  # MLflow's variable, as its fluent API reads it
log_models: snapshots     # logged MLflow models: snapshots (final + each snapshot epoch, at its step) | final | none
# MLflow's system/* metrics per run (CPU, memory, disk, network; NVIDIA GPU with nvidia-ml-py); MLflow's own variables
# are the defaults (its monitor also reads MLFLOW_SYSTEM_METRICS_SAMPLES_BEFORE_LOGGING and _NODE_ID itself)
system_metrics: ${depthbench.env:MLFLOW_ENABLE_SYSTEM_METRICS_LOGGING,true}
system_metrics_interval: ${depthbench.env:MLFLOW_SYSTEM_METRICS_SAMPLING_INTERVAL,10}  # seconds between two samples
tags: {}                  # set on every run and sweep parent: +tracking.tags.team=vision, or in a study or conf/local
heartbeat_interval: 60    # seconds between two heartbeats of a run (tag process.heartbeat): how other hosts tell it lives
stale_after: 900          # a RUNNING run of another host with no heartbeat this long is gone: the next job ends it KILLED

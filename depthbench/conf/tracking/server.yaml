# A shared MLflow tracking server (several machines, or many parallel writers).
defaults:
  - /schema_tracking_server   # types and ranges: depthbench/schema.py
  - _self_
uri: ${oc.env:MLFLOW_TRACKING_URI,http://127.0.0.1:5000}
experiment: depthbench
log_models: snapshots     # logged MLflow models: snapshots (final + each snapshot epoch, at its step) | final | none
system_metrics: true      # MLflow's system/* metrics per run (CPU, memory, disk, network; NVIDIA GPU with nvidia-ml-py)
system_metrics_interval: 10  # seconds between two samples

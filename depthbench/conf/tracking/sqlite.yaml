# A SQLite file; the default sits in the directory you launch from, so `mlflow ui` there finds it.
defaults:
  - /schema_tracking_sqlite   # types and ranges: depthbench/schema.py
  - _self_
uri: null                  # null = $MLFLOW_TRACKING_URI when set, else sqlite:///<absolute launch dir>/${tracking.db_file}
db_file: mlflow.db
experiment: depthbench
log_models: snapshots     # logged MLflow models: snapshots (final + each snapshot epoch, at its step) | final | none
system_metrics: true      # MLflow's system/* metrics per run (CPU, memory, disk, network; NVIDIA GPU with nvidia-ml-py)
system_metrics_interval: 10  # seconds between two samples

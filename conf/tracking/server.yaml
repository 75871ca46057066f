# A shared MLflow tracking server (several machines, or many parallel writers).
uri: ${oc.env:MLFLOW_TRACKING_URI,http://127.0.0.1:5000}
experiment: depthbench
log_models: snapshots     # logged MLflow models: snapshots (final + each snapshot epoch, at its step) | final | none

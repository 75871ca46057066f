# A SQLite file; the default sits in the directory you launch from, so `mlflow ui` there finds it.
defaults:
  - /schema_tracking_sqlite   # types and ranges: depthbench/schema.py
  - _self_
uri: null                  # null = sqlite:///<absolute launch dir>/${tracking.db_file}
db_file: mlflow.db
experiment: depthbench

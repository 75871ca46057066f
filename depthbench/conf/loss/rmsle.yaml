# The paper's log loss: log of the ratio pred/target (not log1p).
defaults:
  - /schema_loss_rmsle   # types and ranges: depthbench/schema.py
  - _self_
name: rmsle
fn:
  _target_: depthbench.losses.RMSLELoss
  eps: 1.0e-6              # floor on the prediction before the log, in training units

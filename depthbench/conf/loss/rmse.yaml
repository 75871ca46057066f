defaults:
  - /schema_loss_rmse   # types and ranges: depthbench/schema.py
  - _self_
name: rmse
fn:
  _target_: depthbench.losses.RMSELoss

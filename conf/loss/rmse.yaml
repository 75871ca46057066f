name: rmse
fn:
  _target_: depthbench.losses.RMSELoss

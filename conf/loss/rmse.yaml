name: rmse
fn:                       # the keyword arguments of _target_: types and ranges in its signature
  _target_: depthbench.losses.RMSELoss
  eps: 1.0e-12             # inside the square root: a finite gradient at zero error

# The paper's log loss: log of the ratio pred/target (not log1p).
name: rmsle
fn:                       # the keyword arguments of _target_: types and ranges in its signature
  _target_: depthbench.losses.RMSLELoss
  eps: 1.0e-6              # floor on the prediction before the log, in training units

# Eigen et al. 2014 scale-invariant loss: mean(d^2) - lam * mean(d)^2, d = ln p - ln g.
name: silog
fn:                       # the keyword arguments of _target_: types and ranges in its signature
  _target_: depthbench.losses.SILogLoss
  lam: 0.5                 # 0 = log-MSE, 1 = fully scale invariant; Eigen et al. train with 0.5
  eps: 1.0e-6              # floor on the prediction before the log, in training units

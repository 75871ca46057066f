# Eigen et al. 2014 scale-invariant loss: mean(d^2) - lam * mean(d)^2, d = ln p - ln g.
defaults:
  - /schema_loss_silog   # types and ranges: depthbench/schema.py
  - _self_
name: silog
fn:
  _target_: depthbench.losses.SILogLoss
  lam: 0.5                 # 0 = log-MSE, 1 = fully scale invariant; Eigen et al. train with 0.5

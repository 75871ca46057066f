# @package _global_
# §7.2, Figs 8–17: RMSE vs RMSLE on Model 2, 1000 epochs, snapshots at 250 / 750 / 1000, seed 0
#   python -m depthbench -m experiment=paper_losses
defaults:
  - override /model: transfer
  - override /schedule: constant

schedule:
  phases:
    - {start: 0, end: 1000, lr: 1.0e-3, batch_size: 4}
  snapshot_epochs: [250, 750, 1000]
  eval_every: 50

hydra:
  sweeper:
    params:
      loss: rmse,rmsle

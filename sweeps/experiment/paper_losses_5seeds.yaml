# @package _global_
# paper_losses (§7.2, Figs 8-17: RMSE vs RMSLE on Model 2) with 5 seeds instead of one.
#   python -m depthbench -m experiment=paper_losses_5seeds
defaults:
  - paper_losses           # the study itself (sweeps/experiment/paper_losses.yaml); only the seeds are added here
  - _self_

hydra:
  sweeper:
    params:
      trainer.seed: 0,1,2,3,4

# @package _global_
# `paper_table2` with SILog (Eigen et al., λ = 0.5) next to RMSE and RMSLE
#   python -m depthbench -m experiment=losses_silog
# Table 2 with Eigen et al.'s scale-invariant loss next to the paper's two: RMSE vs RMSLE vs SILog on
# Model 2, Table 1's schedule, seeds 0-2 (the paper has no SILog run: its row in Table 2 stays empty).
defaults:
  - paper_table2           # its model, schedule and seeds (sweeps/experiment/paper_table2.yaml); one more loss here
  - _self_

hydra:
  sweeper:
    params:
      loss: rmse,rmsle,silog

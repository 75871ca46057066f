# @package _global_
# Paper Table 2: Model 2 trained with Table 1's schedule, RMSE vs RMSLE loss, 3 seeds for a spread.
#   python -m depthbench -m experiment=paper_table2
defaults:
  - override /model: transfer
  - override /schedule: table1

hydra:
  sweeper:
    params:
      loss: rmse,rmsle
      trainer.seed: 0,1,2

# @package _global_
# Tables 1–2: Model 2, Table 1's schedule (1750 epochs), RMSE vs RMSLE, seeds 0–2
#   python -m depthbench -m experiment=paper_table2
defaults:
  - override /model: transfer
  - override /schedule: table1

hydra:
  sweeper:
    params:
      loss: rmse,rmsle
      trainer.seed: 0,1,2

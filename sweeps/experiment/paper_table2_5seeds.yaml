# @package _global_
# paper_table2 (Table 2: Model 2, Table 1's schedule, RMSE vs RMSLE) with 5 seeds instead of 3.
#   python -m depthbench -m experiment=paper_table2_5seeds
defaults:
  - paper_table2           # the study itself (sweeps/experiment/paper_table2.yaml); its seeds 0,1,2 become 0..4
  - _self_

hydra:
  sweeper:
    params:
      trainer.seed: 0,1,2,3,4

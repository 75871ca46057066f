# @package _global_
# `paper_table2` with seeds 0–4
#   python -m depthbench -m experiment=paper_table2_5seeds
defaults:
  - paper_table2           # the study itself (sweeps/experiment/paper_table2.yaml); its seeds 0,1,2 become 0..4
  - _self_

hydra:
  sweeper:
    params:
      trainer.seed: 0,1,2,3,4

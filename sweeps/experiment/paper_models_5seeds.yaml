# @package _global_
# `paper_models` with seeds 0–4
#   python -m depthbench -m experiment=paper_models_5seeds
defaults:
  - paper_models           # the study itself (sweeps/experiment/paper_models.yaml); only the seeds are added here
  - _self_

hydra:
  sweeper:
    params:
      trainer.seed: 0,1,2,3,4

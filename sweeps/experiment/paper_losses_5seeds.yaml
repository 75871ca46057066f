# @package _global_
# `paper_losses` with seeds 0–4
#   python -m depthbench -m experiment=paper_losses_5seeds
defaults:
  - paper_losses           # the study itself (sweeps/experiment/paper_losses.yaml); only the seeds are added here
  - _self_

hydra:
  sweeper:
    params:
      trainer.seed: 0,1,2,3,4

# @package _global_
# paper_models (§7.1, Figs 3-7: Model 1 vs Model 2) with 5 seeds instead of one: a spread for every curve.
#   python -m depthbench -m experiment=paper_models_5seeds
defaults:
  - paper_models           # the study itself (sweeps/experiment/paper_models.yaml); only the seeds are added here
  - _self_

hydra:
  sweeper:
    params:
      trainer.seed: 0,1,2,3,4

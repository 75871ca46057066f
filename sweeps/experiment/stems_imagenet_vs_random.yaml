# @package _global_
# Model 2's frozen stems ImageNet vs random (`pretrained: none`), §7.1's schedule, seeds 0–2
#   python -m depthbench -m experiment=stems_imagenet_vs_random
# Model 2's frozen stems with ImageNet weights vs random ones (pretrained: none, by choice: tag
# backbone_weights=random, and the report's banner says so), section 7.1's schedule, seeds 0-2. What
# ImageNet brings: with random stems the frozen head learns on random features.
defaults:
  - override /model: transfer
  - override /loss: rmse
  - override /schedule: constant

hydra:
  sweeper:
    params:
      model.net.pretrained: imagenet,none
      trainer.seed: 0,1,2

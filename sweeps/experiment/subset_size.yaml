# @package _global_
# 8 / 32 / 128 / 795 training images × both models, §7.1's schedule (batch 4 fits 8 images), seeds 0–2
#   python -m depthbench -m experiment=subset_size
# Training-set size: 8 / 32 (the paper's) / 128 / 795 (all of NYU's train split) images, both models,
# seeds 0-2. Section 7.1's schedule (250 epochs, batch 4): its batch fits the 8-image subset, which
# Table 1's batches of 16 and 32 do not (depthbench/config/rules.py refuses them). Epochs are fixed, so a
# larger subset also trains more steps (795 images: ~25x the steps of 32).
defaults:
  - override /loss: rmse
  - override /schedule: constant

hydra:
  sweeper:
    params:
      subset: 8,32,128,795
      model: pure,transfer
      trainer.seed: 0,1,2

# @package _global_
# Model 2's ImageNet stems frozen vs fine-tuned, §7.1's schedule, seeds 0–2
#   python -m depthbench -m experiment=stems_frozen_vs_finetuned
# Model 2 with its ImageNet stems frozen (the default: conf/model/transfer.yaml) vs fine-tuned with the
# head, section 7.1's schedule, seeds 0-2. ImageNet weights are required (pretrained: imagenet): a job
# without them fails naming the files instead of fine-tuning random stems. Fine-tuned stems are computed
# every step (no feature cache) and trained: ~3-4x the cost of a frozen-stem step.
defaults:
  - override /model: transfer
  - override /loss: rmse
  - override /schedule: constant

model:
  net:
    pretrained: imagenet

hydra:
  sweeper:
    params:
      model.net.freeze_backbone: true,false
      trainer.seed: 0,1,2

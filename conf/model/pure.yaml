# Model 1: 8 conv+BN+ReLU layers (3 with dilation 4/8/16 for scene-wide context) + 1x1 output.
defaults:
  - /schema_model_pure   # types and ranges: depthbench/schema.py
  - _self_
name: pure
net:
  _target_: depthbench.models.PureCNN
  stem_channels: 48
  width: 120               # with these widths: 711,697 parameters (paper: 711,682)
  mix_channels: 48
  dilations: [4, 8, 16]
channels_last: true        # NHWC weights and inputs: 1.15x faster training on CPU (reports/bench/README.md)

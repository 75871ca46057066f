# Model 1: 8 conv+BN+ReLU layers (3 with dilation 4/8/16 for scene-wide context) + 1x1 output.
name: pure
net:                       # the keyword arguments of _target_: types and ranges in its signature
  _target_: depthbench.models.PureCNN
  stem_channels: 48
  width: 120               # with these widths: 711,697 parameters (paper: 711,682)
  mix_channels: 48
  dilations: [4, 8, 16]
channels_last: null        # null: measured on this machine by the precision probe (trainer.precision) | true | false
bf16_checked: true         # bf16 and fp32 final metrics agree within seed spread, 3 paired seeds (reports/bench/precision.md): auto may pick bf16

# Model 0: Eigen, Puhrsch & Fergus (NIPS 2014), coarse (5 conv + 2 fc -> the 55x74 map) and fine (3 conv)
# networks predicting log depth; train it with loss=silog (lambda 0.5, as they did). docs/models.md: its layers.
name: eigen2014
net:                       # the keyword arguments of _target_: types and ranges in its signature
  _target_: depthbench.models.EigenCoarseFine
  # joint: both networks through the fine output (default) | coarse: the coarse network alone, on its
  # own output | fine: coarse loaded from coarse_from and frozen, fine trained. The published way is
  # two jobs: stage=coarse, then stage=fine coarse_from=<that run's checkpoints/final.pt>.
  stage: joint
  coarse_from: null        # a file with coarse.* weights (a run's checkpoints/final.pt); required by stage=fine
  dropout: 0.5             # after fc6 (coarse6), as in the paper
  coarse5_padding: [1, 0]  # (H, W): reproduces the paper's 8x6 coarse5 map; [1, 1] gives 9x6 (+6.3M fc6 weights)
channels_last: null        # null: measured on this machine by the precision probe (trainer.precision) | true | false
bf16_checked: false        # bf16 and fp32 final metrics agree within seed spread (reports/bench/precision.md): auto may pick bf16

# Table 1's shape at 1/50 of its epochs: a CPU demo in minutes.
defaults:
  - /schema_schedule   # types and ranges: depthbench/config/schema.py
  - _self_
name: quick
phases:
  - {start: 0, end: 5, lr: 1.0e-3, batch_size: 4}
  - {start: 5, end: 15, lr: 1.0e-3, batch_size: 16}
  - {start: 15, end: 35, lr: 1.0e-4, batch_size: 32}
snapshot_epochs: [5, 15, 20]        # 250, 750, 1000 scaled by 1/50
eval_every: 5

# One phase: fixed LR and batch, e.g. the paper's section 7 comparisons (250/750/1000 iterations).
defaults:
  - /schema_schedule   # types and ranges: depthbench/config/schema.py
  - _self_
name: constant
phases:
  - {start: 0, end: 250, lr: 1.0e-3, batch_size: 4}
snapshot_epochs: [250]
eval_every: 25

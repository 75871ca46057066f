# The paper's Table 1 exactly. An epoch is one pass over the training subset.
defaults:
  - /schema_schedule   # types and ranges: depthbench/config/schema.py
  - _self_
name: table1
phases:
  - {start: 0, end: 250, lr: 1.0e-3, batch_size: 4}
  - {start: 250, end: 750, lr: 1.0e-3, batch_size: 16}
  - {start: 750, end: 1750, lr: 1.0e-4, batch_size: 32}
snapshot_epochs: [250, 750, 1000]   # the iterations the paper's figures show; the end is always added
eval_every: 50                      # epochs between test evaluations

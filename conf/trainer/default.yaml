defaults:
  - /schema_trainer   # types and ranges: depthbench/config/schema.py
  - _self_
device: auto               # auto (cuda if available) | cpu | cuda
precision: auto            # auto: bf16 autocast where a probe on this machine finds it clearly faster and the model's bf16 check passed, else fp32 | fp32 | bf16
cache_dir: ${oc.env:DEPTHBENCH_CACHE,'~/.cache/depthbench'}  # probes/: the precision probe's answers; features/: a spilled stem cache
seed: 0                    # model init and batch order
eval_every: ${schedule.eval_every}   # epochs between test evaluations; the schedule scales it
eval_batch_size: 16
snapshot_images: 4         # test images in each logged prediction grid
cache_features: true       # frozen stems (model.net.freeze_backbone): compute their features once per image
feature_cache_gb: null     # RAM for those features (null: half of what is available at the start); beyond it they spill to a file
checkpoint_every: ${trainer.eval_every}  # epochs between checkpoints, one after the last step (0: only on Ctrl-C/SIGTERM); resume=true continues one
checkpoint_dir: null       # null = checkpoints/ beside the SQLite store (the launch dir with a server); deleted once a run is FINISHED
keep_freed_memory: true   # glibc keeps freed buffers for the next step instead of unmapping them (depthbench/allocator.py): 1.3x on a 2-core EPYC
threads: null              # torch intra-op threads; null = torch's default
time_inference: true       # at the end: ms/image at batch 1 and images/s at the best batch of the whole model on the test frames, in the run's precision and layout (speed/*, speed.* tags; at most ~3 s)
compile: false             # torch.compile the trained forward: faster steps after a ~30-60 s compile (needs gcc on CPU)
optimizer:
  # The paper does not name its optimizer. Adam: Keras' Adam defaults to lr 0.001, exactly Table 1's
  # first LR, and it was the common choice for Keras depth models in 2019.
  _target_: torch.optim.Adam
  _partial_: true
  betas: [0.9, 0.999]
  weight_decay: 0.0

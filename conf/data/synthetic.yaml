# Rendered rooms with furniture: exact metric depth, Kinect-like holes in the raw depth.
name: synthetic
source:                    # the keyword arguments of _target_: types and ranges in its signature
  _target_: depthbench.data.synthetic.SyntheticSource
  train_size: 795          # as many frames as NYU's official train split; only the drawn subset is rendered
  test_size: 64            # NYU's test split has 654; 64 keeps CPU evaluation short
  seed: 0                  # scene generator seed: frame i is the same on every machine
  cache_dir: ${oc.env:DEPTHBENCH_CACHE,'~/.cache/depthbench'}  # per-frame cache; DEPTHBENCH_CACHE moves it
  frame_size: [480, 640]   # rendered like a Kinect frame, then preprocessed as NYU

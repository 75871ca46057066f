# Rendered rooms with furniture: exact metric depth, Kinect-like holes in the raw depth.
name: synthetic
source:
  _target_: depthbench.data.synthetic.SyntheticSource
  train_size: 795          # as many frames as NYU's official train split; only the drawn subset is rendered
  test_size: 64            # NYU's test split has 654; 64 keeps CPU evaluation short
  seed: 0                  # scene generator seed: frame i is the same on every machine
  cache_dir: ${oc.env:DEPTHBENCH_CACHE,'~/.cache/depthbench'}  # per-frame cache; DEPTHBENCH_CACHE moves it
  frame_size: [480, 640]   # rendered like a Kinect frame, then preprocessed as NYU
input_size: [228, 304]     # RGB fed to the models (H, W)
output_size: [55, 74]      # depth the models predict (H, W)
depth_norm: per_image_max  # none | per_image_max (the paper's public re-implementation) | max_depth
train_depth: raw           # the paper trains on raw Kinect depth (holes masked out of the loss)
min_depth: 1.0e-3          # metres: valid ground truth is (min_depth, max_depth), predictions clipped to it
max_depth: 10.0
eval:                      # the evaluation protocol, written to every run's tags (eval.*)
  gt: filled               # ground truth: filled (dense; FCRN, DenseDepth) or raw (Kinect; BTS, AdaBins)
  crop: none               # none | eigen (rows 20-459, cols 24-615) | bts ([45:471, 41:601]) on the 480x640 frame
  resolution: output       # output: at the model's 55x74 grid | full: prediction upsampled to 480x640 (the field's)
  median_scaling: false    # scale each prediction by median(gt)/median(pred): relative-depth error (monodepth2)
test_limit: null           # evaluate on the first N test images only

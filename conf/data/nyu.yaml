# NYU Depth v2, labeled file (1449 frames), official 795 / 654 split (shipped in depthbench/data/splits).
name: nyu
source:
  _target_: depthbench.data.nyu.NYULabeledSource
  path: ${oc.env:NYU_LABELED_MAT,'data/nyu_depth_v2_labeled.mat'}   # relative to the launch dir
  cache_dir: ${oc.env:DEPTHBENCH_CACHE,'~/.cache/depthbench'}      # preprocessed frames, one file each
  chunk: 32                # frames read from the file at a time
input_size: [228, 304]     # RGB fed to the models (H, W)
output_size: [55, 74]      # depth the models predict (H, W)
depth_norm: per_image_max  # none | per_image_max (the paper's public re-implementation) | max_depth
train_depth: raw           # the paper trains on "raw Kinect data" (rawDepths; holes masked out of the loss)
min_depth: 1.0e-3          # metres: valid ground truth is (min_depth, max_depth), predictions clipped to it
max_depth: 10.0
eval:                      # the evaluation protocol, written to every run's tags (eval.*)
  gt: filled               # ground truth: filled (dense; FCRN, DenseDepth) or raw (Kinect; BTS, AdaBins)
  crop: none               # none | eigen (rows 20-459, cols 24-615) | bts ([45:471, 41:601]) on the 480x640 frame
  resolution: output       # output: at the model's 55x74 grid | full: prediction upsampled to 480x640 (the field's)
  median_scaling: false    # scale each prediction by median(gt)/median(pred): relative-depth error (monodepth2)
test_limit: null           # evaluate on the first N of the 654 official test images only

# NYU Depth v2 as DenseDepth ships it: nyu_data.zip (~50K train frames, 8-bit depth; 654 test, 16-bit mm).
name: nyu_csv
source:                    # the keyword arguments of _target_: types and ranges in its signature
  _target_: depthbench.data.nyu_csv.DenseDepthSource
  path: ${oc.env:NYU_DENSEDEPTH,'data/nyu_data.zip'}   # the zip, or the folder holding data/nyu2_train.csv
  cache_dir: ${oc.env:DEPTHBENCH_CACHE,'~/.cache/depthbench'}
train_depth: filled        # DenseDepth ships filled depth only (raw = filled here)

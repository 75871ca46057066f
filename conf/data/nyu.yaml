# NYU Depth v2, labeled file (1449 frames), official 795 / 654 split (shipped in depthbench/data/splits).
name: nyu
source:                    # the keyword arguments of _target_: types and ranges in its signature
  _target_: depthbench.data.nyu.NYULabeledSource
  path: ${oc.env:NYU_LABELED_MAT,'data/nyu_depth_v2_labeled.mat'}   # relative to the launch dir
  cache_dir: ${oc.env:DEPTHBENCH_CACHE,'~/.cache/depthbench'}      # preprocessed frames, one file each
  chunk: 32                # frames read from the file at a time

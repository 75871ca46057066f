# depthbench: one job = one configuration of the study = one MLflow run.
# Defaults follow the paper (Table 1 schedule, 32 training images, RMSE loss) except the data,
# which is synthetic so it runs anywhere: data=nyu reads the real labeled file.
# A group's options are the files of its folder (conf/<group>/; sweeps/<group>/ for experiment and
# launcher), each saying in its first lines what it is; `python -m depthbench --help` lists them all.
defaults:
  - schema                 # every key's type and range (depthbench/config/schema.py), checked before a run opens
  - _self_
  - model: pure            # the paper's Model 1 (Model 2: transfer)
  - loss: rmse             # the paper's first loss
  - schedule: table1       # the paper's Table 1, 1750 epochs (quick: 1/50 of it, a CPU demo)
  - data: synthetic        # rendered rooms with exact depth, so it runs anywhere (nyu: the labeled file)
  - trainer: default       # device, precision, seed, evaluation interval, optimizer
  - tracking: sqlite       # MLflow store: a file in the launch dir (server: a shared one)
  - experiment: null       # a study of sweeps/experiment/: experiment=paper_table2 sets only its deltas
  - launcher: null         # how -m jobs run (sweeps/launcher/): null = one after another
  - optional local: default  # your machine's settings, git-ignored: conf/local/default.yaml or, for an
                           # installed depthbench, ./conf/local/default.yaml where you run (docs/install.md)

# Training-subset size: a value, not a group, so `subset=8` and `-m subset=8,32,128,795` work
# (Hydra reads `subset=8` as an int, which a group option name cannot be).
subset: 32                 # images drawn without replacement from the train split (the paper: 32; 795 = all of NYU's)
subset_seed: 0             # which images; fixed apart from trainer.seed, so seeds vary the model, not the data
# Continue this configuration's checkpoint (trainer.checkpoint_dir) in the same MLflow run. With no
# checkpoint left, a FINISHED run of the same config is reported and not redone; else a new run starts.
resume: false

data:                      # shared by every data source; each data/*.yaml adds its source and deltas
  input_size: [228, 304]   # RGB fed to the models (H, W)
  output_size: [55, 74]    # depth the models predict (H, W)
  depth_norm: per_image_max  # none | per_image_max (the paper's public re-implementation) | max_depth
  train_depth: raw         # the paper trains on "raw Kinect data": holes masked out of the loss
  min_depth: 1.0e-3        # metres: valid ground truth is (min_depth, max_depth), predictions clipped to it
  max_depth: 10.0
  eval:                    # the evaluation protocol, written to every run's tags (eval.*)
    gt: filled             # ground truth: filled (dense; FCRN, DenseDepth) or raw (Kinect; BTS, AdaBins)
    crop: none             # none | eigen (rows 20-459, cols 24-615) | bts ([45:471, 41:601]) of the 480x640 frame
    resolution: output     # output: the model's 55x74 grid | full: prediction upsampled to 480x640 (the field's)
    median_scaling: false  # scale each prediction by median(gt)/median(pred): relative-depth error (monodepth2)
  test_limit: null         # evaluate on the first N test images only

report:                    # after every -m sweep: <dir>/<experiment choice or sweep name>/README.md (python -m depthbench.report)
  auto: true
  dir: reports
  register: null           # a model name: register the sweep's best finished run as its new version, alias best
  register_metric: test_norm/abs_rel  # the final metric that picks it (delta*: higher is better, else lower)

search:                    # hydra/sweeper=search (sweeps/experiment/search_schedule.yaml, docs/search-optuna.md): Optuna's ask/tell
  metric: test_norm/abs_rel  # what each job returns; delta* is maximised, the rest minimised (${depthbench.direction:...})
  pruner: null             # an optuna.pruners class ({_target_: optuna.pruners.MedianPruner, ...}) fed search.metric at
                           # every evaluation (trainer.eval_every, Optuna's step = the epoch); null: no pruning
  trial: {storage: null, study: null, number: null}  # set by the sweeper for each trial job; null outside a search

hydra:
  job:
    name: depthbench       # the job's log is depthbench.log (Hydra names it after the calling module: __main__)
    chdir: false           # keep the launch dir as cwd: relative paths and mlflow.db stay where you ran
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}
  callbacks:
    sweep:                 # one MLflow parent run per -m sweep, its jobs nested under it
      _target_: depthbench.sweep.callback.SweepCallback
  help:
    app_name: depthbench
    header: |
      depthbench: reproduce "Depth estimation using CNN with transfer learning" and go beyond it.
      Every job trains one model and logs params, curves, metrics and artifacts to MLflow.

        python -m depthbench schedule=quick                               one quick run
        python -m depthbench -m model=pure,transfer loss=rmse,rmsle schedule=quick   the 2x2 study
        mlflow ui --backend-store-uri sqlite:///mlflow.db                 browse the runs
    footer: |
      Override any key (trainer.seed=1, data.depth_norm=max_depth); --cfg job prints the config, --cfg job --resolve
      with its interpolations resolved.

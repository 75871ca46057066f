# @package _global_
# beyond the paper: `search_schedule` once per model (Model 1, Model 2: two studies under one parent), for whether
# Model 1 vs Model 2 changes under each model's best schedule
#   python -m depthbench -m experiment=search_models
# Beyond the paper (issue 14 item 4): does Model 1 vs Model 2 change when each model trains on its own best schedule?
# search_schedule once per model, as two Optuna studies (search_models-model=pure, search_models-model=transfer) under
# one parent run; each study's trial 0 is the hand-picked schedule, so the report sets the best searched values beside
# the hand-picked comparison and prints the command that trains each best schedule over seeds (a verdict needs them).
defaults:
  - search_schedule
  - _self_

hydra:
  sweeper:
    study_name: search_models
    per: {model: [pure, transfer]}   # one study of n_trials per model (per wins over a model= on the command line)

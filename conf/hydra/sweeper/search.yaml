# hydra/sweeper=search: Optuna's ask/tell from a sweeper of ours (depthbench/search/sweeper.py; docs/search-optuna.md).
# A study sets the space in params and, for pruning, search.pruner; what each job returns is its final search.metric.
_target_: hydra_plugins.depthbench_search.search_sweeper.SearchSweeper
_recursive_: false         # the sweeper builds one sampler per study (an Optuna sampler serves one study)
study_name: search
direction: ${depthbench.direction:${search.metric}}   # delta*: maximize, else minimize
n_trials: 20               # per study
n_jobs: 1                  # trials asked per batch and launched at once (launcher=joblib trains them in parallel)
max_batch_size: null       # a cap on n_jobs (Hydra's basic-sweeper key, which launcher profiles set); null: none
sampler:                   # an optuna.samplers class with its arguments; null: Optuna's default (TPE, unseeded);
                           # TPE with n_jobs > 1 gets constant_liar: true unless set here
  _target_: optuna.samplers.TPESampler
  seed: 0
params: {}                 # key: interval(a, b) | tag(log, interval(a, b)) | choice(x, y) | range(a, b) | a fixed value
per: null                  # {key: [values]}: one study per value (e.g. {model: [pure, transfer]}), trials under one parent
enqueue_defaults: false    # true: each study's trial 0 trains the config's own values of the searched keys

# @package _global_
# beyond the paper: Optuna (TPE, seed 0; median pruner) searches Model 1's schedule (phase lengths in a fixed 35-epoch
# budget, learning rates, batch sizes), 32 images, minimising final Abs Rel, trial 0 the hand-picked schedule;
# `hydra.sweeper.n_trials=N` for more or fewer trials
#   python -m depthbench -m experiment=search_schedule
# Beyond the paper (issue 14): search Table 1's schedule instead of hand-picking it. Optuna's TPE (seeded) picks each
# trial's phase lengths inside a fixed 35-epoch budget, learning rates and batch sizes; each trial is one job, nested
# under the sweep's parent run, returning its final search.metric (lower Abs Rel here; search.metric=test_norm/delta1
# maximises). Model 1 by default; model=transfer searches Model 2's schedule (sweeps/experiment/search_models.yaml: both).
# The sweeper is ours (hydra/sweeper=search: Optuna's ask/tell, the study in <sweep dir>/optuna.journal). Trial 0 is
# the hand-picked schedule, for comparison. The median pruner stops a trial whose Abs Rel at an evaluation (every
# trainer.eval_every epochs) is worse than the median of the earlier trials at that epoch, from the 6th trial on and
# after epoch 10 (docs/search-optuna.md).
defaults:
  - override /schedule: searched      # three contiguous phases from two shares of schedule.epochs
  - override /hydra/sweeper: search   # conf/hydra/sweeper/search.yaml: pip install -e ".[search]"

search:
  metric: test_norm/abs_rel
  pruner:
    _target_: optuna.pruners.MedianPruner
    n_startup_trials: 5    # trials that run to the end before any is pruned
    n_warmup_steps: 10     # epochs before a trial can be pruned (Optuna's step is the epoch)

hydra:
  sweeper:
    study_name: search_schedule
    n_trials: 20
    n_jobs: 1                # trials asked per batch: 1 lets every trial learn from all before it
    enqueue_defaults: true   # trial 0 trains schedule=searched's own values (quick's hand-picked 5/10/20 phases)
    sampler:
      _target_: optuna.samplers.TPESampler
      seed: 0
      n_startup_trials: 5    # random trials before TPE models the results
    params:
      schedule.first: interval(0.05, 0.6)           # phase 1's share of the 35 epochs
      schedule.second: interval(0.05, 0.95)         # phase 2's share of the rest
      schedule.phases.0.lr: tag(log, interval(1e-4, 1e-2))
      schedule.phases.1.lr: tag(log, interval(1e-4, 1e-2))
      schedule.phases.2.lr: tag(log, interval(1e-5, 1e-3))
      schedule.phases.0.batch_size: choice(4, 8, 16)
      schedule.phases.1.batch_size: choice(4, 8, 16, 32)
      schedule.phases.2.batch_size: choice(8, 16, 32)

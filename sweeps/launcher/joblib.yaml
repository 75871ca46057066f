# @package _global_
# Parallel jobs on this machine (hydra-joblib-launcher: pip install -e ".[launchers]"), into one store:
#   python -m depthbench -m experiment=paper_table2 launcher=joblib hydra.launcher.n_jobs=2
# Each job is a loky worker process; n_jobs of them train at once, each with its share of the cores as
# torch threads (trainer.threads=K on the command line sets it instead). Jobs use no DataLoader workers, so
# joblib's known clash with DataLoader(num_workers>0) (it needs multiprocessing_context="fork") does not arise.
defaults:
  - override /hydra/launcher: joblib

hydra:
  launcher:
    # the plugin's launcher, each job slot in a worker of its own: a worker killed (OOM, kill -9) ends its job
    # KILLED, not the whole sweep (depthbench/sweep/joblib_slots.py)
    _target_: hydra_plugins.depthbench_joblib.joblib_launcher.JoblibLauncher
    n_jobs: 2              # jobs at once (-1: one per core); each costs a process start (reports/bench/launchers.md)

trainer:
  threads: ${depthbench.threads_per_job:${hydra:launcher.n_jobs}}  # cores // n_jobs, at least 1

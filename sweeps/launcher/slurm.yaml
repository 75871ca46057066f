# @package _global_
# A SLURM cluster through submitit (hydra-submitit-launcher: pip install -e ".[launchers]"); one job = one array task.
#   python -m depthbench -m experiment=paper_table2 launcher=slurm tracking=server tracking.uri=http://<host>:5000
#   ... hydra.launcher.partition=gpu hydra.launcher.gpus_per_node=1 trainer.device=cuda    (a GPU partition)
# The launching process waits for every job (keep it alive: tmux, or a small job of its own), then writes
# the report. Preemption and time limits are survived: on SLURM's warning signal (USR2, signal_delay_s
# before the limit) or a requeue's SIGTERM a job checkpoints at the next step and is requeued, and the
# requeued job continues the same MLflow run from that checkpoint (no resume=true needed).
# Jobs on other hosts need a store they can all reach: tracking=server (SQLite only on one shared disk).
defaults:
  - override /hydra/launcher: submitit_slurm

hydra:
  launcher:
    submitit_folder: ${hydra.sweep.dir}/.submitit/%j  # sbatch scripts, pickles and each job's stdout/stderr
    timeout_min: 240         # per run of a job; a longer schedule goes on after a requeue (max_num_timeout)
    cpus_per_task: ${trainer.threads}  # a job's CPUs = its torch threads: set trainer.threads (below)
    mem_gb: 16
    nodes: 1
    tasks_per_node: 1
    signal_delay_s: 120      # USR2 this long before the limit: time to finish a step and write a checkpoint
    max_num_timeout: 20      # requeues after a time limit (preemptions do not count): 20 x 4 h covers Table 1
    array_parallelism: 64    # jobs of the array running at once
    partition: null          # the cluster's default partition
  sweeper:
    max_batch_size: null     # one array for the whole sweep: SLURM queues it, array_parallelism caps it (a search,
                             # hydra/sweeper=search: one array per batch of hydra.sweeper.n_jobs trials)

trainer:
  threads: 4                 # torch threads per job, and the CPUs it asks SLURM for: jobs never oversubscribe

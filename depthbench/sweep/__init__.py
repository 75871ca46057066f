"""A ``-m`` sweep around the jobs: the Hydra callback that opens and ends its parent run (``callback``), its job
list checked before any job starts (``jobs``), its time estimate (``cost``, from ``flops``), its progress
(``progress``) and SLURM's signals and reachability (``slurm``). Nothing here is imported by a package face: a single
job reads only ``slurm``."""

"""python -m scripts.slurm_startup [bench args] (from the repo root, which holds tests/slurm_cluster.py):
``python -m benchmarks launchers --launchers basic,joblib,slurm`` on a one-node SLURM started here on 127.0.0.1
(tests/slurm_cluster.py's), for a machine without a cluster of its own."""
import subprocess
import sys
import tempfile
from pathlib import Path

from tests.slurm_cluster import SlurmCluster

cluster = SlurmCluster(Path(tempfile.mkdtemp(prefix="depthbench-slurm-")) / "cluster").start()
try:
    args = sys.argv[1:] or ["--launchers", "basic,joblib,slurm"]
    sys.exit(subprocess.run([sys.executable, "-m", "benchmarks", "launchers", *args], env=cluster.env).returncode)
finally:
    cluster.stop()

"""Final test metrics of a fixed short run of every model × loss, as JSON: two commits that print the same JSON on
one machine train and evaluate the same way (a refactor of the config must not change a single bit).

    python scripts/metrics_fingerprint.py > after.json     # on this checkout
    cd ../main && PYTHONPATH=$PWD python <this checkout>/scripts/metrics_fingerprint.py > before.json

Each run: synthetic data (fixed seed), 4 training images, 2 epochs of batch 2, 3 test images, fp32 on the CPU
with one thread (so the sums are reduced in the same order), the precision probe and model export off. Every
store, cache and report is written under a fresh temporary folder. Values are printed with ``repr`` precision.
"""
from __future__ import annotations

import itertools
import json
import os
import sys
import tempfile
from pathlib import Path

MODELS = ("pure", "transfer", "eigen2014")
LOSSES = ("rmse", "rmsle", "silog")
SHORT = [
    "schedule=constant", "schedule.phases=[{start:0,end:2,lr:1e-3,batch_size:2}]", "schedule.snapshot_epochs=[1]",
    "subset=4", "data.source.test_size=3", "trainer.eval_every=1", "trainer.snapshot_images=2",
    "trainer.precision=fp32", "trainer.device=cpu", "trainer.threads=1", "trainer.seed=0",
    "trainer.cache_features=false",
    "model.channels_last=false", "tracking.log_models=none", "tracking.system_metrics=false", "report.auto=false",
]


def main() -> None:
    root = Path(tempfile.mkdtemp(prefix="depthbench-fingerprint-"))
    os.environ.update(DEPTHBENCH_CACHE=str(root / "cache"), DEPTHBENCH_OFFLINE="1", TQDM_DISABLE="1")
    os.environ.pop("MLFLOW_TRACKING_URI", None)
    from depthbench.config import compose_config  # after the environment: the YAMLs read DEPTHBENCH_CACHE
    from depthbench.runner import run

    out = {}
    for model, loss in itertools.product(MODELS, LOSSES):
        cfg = compose_config([f"model={model}", f"loss={loss}", *SHORT,
                              f"tracking.uri=sqlite:///{root / 'mlflow.db'}", f"report.dir={root / 'reports'}"])
        metrics = run(cfg)
        out[f"{model}×{loss}"] = {k: repr(v) for k, v in sorted(metrics.items()) if isinstance(v, float)}  # not run_id
        print(f"{model} × {loss}: done", file=sys.stderr)
    print(json.dumps(out, indent=1, ensure_ascii=False))


if __name__ == "__main__":
    main()

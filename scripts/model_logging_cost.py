"""Cost of logging the models of one quick-schedule run (final + snapshots at epochs 5, 15, 20), per model type,
in one process as a sweep's jobs are: python scripts/model_logging_cost.py"""
import os
import tempfile
import time

import torch
os.environ["MLFLOW_DISABLE_TELEMETRY"] = "true"
from depthbench import tracking
from depthbench.config import compose_config
from depthbench.runner import build
uri = f"sqlite:///{tempfile.mkdtemp()}/mlflow.db"  # a fresh store, as a new sweep has
example = (torch.rand(2, 3, 228, 304) * 255).round() / 255
for which in ("pure", "transfer", "pure", "transfer"):
    model = build(compose_config([f"model={which}", "model.net.pretrained=none"] if which == "transfer"
                                 else ["model=pure"]).model.net)
    with tracking.RunTracker(uri, "cost", which) as t:
        t.log_params({"a": "1"})
        for step in range(1, 400):
            t.log_metrics({"train/loss": 1.0 / step}, step)
        snapshots = [(f"model-epoch-{epoch:05d}", step, model.state_dict()) for epoch,
                     step in ((5, 40), (15, 60), (20, 80))]
        t.log_models(model, example, 400, snapshots)
    print(f"{which}: 4 models {t.model_seconds:.1f} s", flush=True)

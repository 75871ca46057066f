"""Runs with known numbers, written through the real ``RunTracker`` but without training.

The report's tests check its tables against these numbers, and ``python -m benchmarks report``
times a report over hundreds of them. Every value a run logs derives from its ``abs_rel`` and ``rmse``
(normalised units): per-image rows are centred on them, so the logged means equal them exactly.
"""
from __future__ import annotations

import time
import zlib

import numpy as np
import pandas as pd
import torch

from depthbench import tracking
from depthbench.metrics import METRICS

__all__ = ["fake_sweep", "fake_run"]

PROTOCOL = {"eval.gt": "filled", "eval.crop": "none", "eval.resolution": "output", "eval.median_scaling": "false"}
METRES_PER_UNIT = 4.0  # a fake per-image depth scale


def fake_sweep(uri: str, experiment: str = "depthbench", command: str = "python -m depthbench -m fake") -> str:
    """A sweep's parent run, made and ended FINISHED as the sweep callback makes and ends one; returns its id."""
    exp_id = tracking.ensure_experiment(uri, experiment)
    name = f"sweep-{time.strftime('%Y%m%d-%H%M%S')}-{np.random.default_rng().integers(1 << 30)}"
    run_id = tracking.start_parent_run(uri, exp_id, name, {"sweep": "true", "command": command}, experiment)
    tracking.end_parent_run(uri, run_id, "FINISHED", {})
    return run_id


def _metrics(abs_rel: float, rmse: float, unit: str = "norm") -> dict[str, float]:
    """All nine metrics from the two the tests set; in metres only the scale-bearing ones change."""
    k = METRES_PER_UNIT if unit == "m" else 1.0
    return {"abs_rel": abs_rel, "sq_rel": abs_rel * rmse * k, "rmse": rmse * k, "rmse_log": 1.5 * abs_rel,
            "log10": 0.4 * abs_rel, "delta1": 1 - 2 * abs_rel, "delta2": 1 - abs_rel, "delta3": 1 - abs_rel / 2,
            "silog": 100 * abs_rel}


def _scene(size: tuple[int, int], channels: int, seed: int) -> torch.Tensor:
    """Two smooth images in [0, 1] (depth ramps, shaded RGB): what real frames look like to a PNG encoder."""
    y, x = torch.meshgrid(torch.linspace(0, 1, size[0]), torch.linspace(0, 1, size[1]), indexing="ij")
    ramps = [(0.6 * y + 0.4 * x + 0.02 * seed) % 1, (0.5 + 0.5 * torch.sin(6 * x) * y)]
    return torch.stack([torch.stack([r] * channels) for r in ramps])


def fake_run(uri: str, experiment: str = "depthbench", *, model: str = "pure", loss: str = "rmse", seed: int = 0,
             subset: int = 32, abs_rel: float = 0.2, rmse: float = 0.15, n_test: int = 16, parent: str | None = None,
             outcome: str = "FINISHED", data_source: str = "synthetic", backbone_weights: str | None = None,
             snapshots: bool = True, epochs: int = 10, eval_every: int = 5, snapshot_epochs: tuple = (),
             image_size: tuple[int, int] = (12, 16), output_size: tuple[int, int] = (6, 8),
             loss_decay: float = 3.0, image_noise: float = 0.02, shared_images: float = 0.0) -> str:
    """One run as ``runner.run`` logs it; ``outcome`` FINISHED, FAILED (an error mid-training) or RUNNING
    (never closed, like a run whose process was killed). Snapshots at ``snapshot_epochs`` (default: every
    evaluation). Two phases, each half of ``epochs``. Returns its id.

    The epoch loss is ``rmse + 0.5 exp(-epoch / loss_decay)``. Per-image metrics are the run's value plus
    its own noise (sd ``image_noise``) plus a per-image difficulty (sd ``shared_images``) that every run
    shares, as real test images are hard or easy for every model: what a paired comparison cancels."""
    half = epochs // 2
    phases = [{"start": 0, "end": half, "lr": 1e-3, "batch_size": 4},
              {"start": half, "end": epochs, "lr": 1e-4, "batch_size": 8}]
    name = f"{model}-{loss}-fake-n{subset}-seed{seed}"
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    tags = {"data_source": data_source, "n_test": str(n_test), **PROTOCOL,
            "backbone_weights": backbone_weights or ("none" if model == "pure" else "random")}
    if parent:
        tags[tracking.PARENT_TAG] = parent
    tracker = tracking.RunTracker(uri, experiment, name, tags, heartbeat=None)
    tracker.__enter__()
    try:
        tracker.log_params({"model": model, "loss": loss, "schedule": "fake", "subset": subset, "data": data_source,
                            "trainer.seed": seed, "trainer.precision": "fp32", "schedule.phases": phases,
                            "data.depth_norm": "per_image_max",
                            "n_parameters": 711_697 if model == "pure" else 3_717_425})
        step = 0
        for epoch in range(1, epochs + 1):
            step += 8
            tracker.log_metrics({"train/epoch_loss": rmse + 0.5 * np.exp(-epoch / loss_decay), "train/loss": rmse},
                                step)
            tracker.flush(force=False)
            if outcome == "FAILED" and epoch == half:
                raise RuntimeError("fake failure half way")
            if epoch % eval_every == 0 or epoch == epochs:
                final = {"test/epoch": epoch}
                scale = 1 + (epochs - epoch) / epochs  # worse earlier in training
                for unit in ("norm", "m"):
                    final.update({f"test_{unit}/{m}": v * scale for m, v in _metrics(abs_rel, rmse, unit).items()})
                tracker.log_metrics(final, step)
                if snapshots and (epoch in snapshot_epochs or not snapshot_epochs):
                    pred = _scene(output_size, 1, seed) + 0.05 * torch.rand(2, 1, *output_size) * scale
                    tracker.log_state({"pred": pred.half(), "epoch": epoch},
                                      f"predictions/epoch_{epoch:05d}.pt")
        if outcome == "RUNNING":
            tracker.flush()
            return tracker.run_id
        difficulty = np.random.default_rng(12345).normal(0, shared_images, n_test)  # the same for every run
        noise = {m: rng.normal(0, image_noise, n_test) + difficulty for m in METRICS}
        table = {"index": np.arange(n_test)}
        for unit in ("norm", "m"):
            for m, v in _metrics(abs_rel, rmse, unit).items():
                table[f"{m}_{unit}"] = v + noise[m] - noise[m].mean()
        tracker.log_text(pd.DataFrame(table).to_csv(index=False), f"metrics/per_image_epoch_{epochs:05d}.csv")
        if snapshots:
            rgb = (255 * _scene(image_size, 3, 0)).to(torch.uint8)
            tracker.log_state({"rgb": rgb, "gt": _scene(output_size, 1, 0) + 0.1, "index": torch.arange(2)},
                              "predictions/inputs.pt")
    except Exception as e:
        tracker.__exit__(type(e), e, e.__traceback__)
        return tracker.run_id
    tracker.__exit__(None, None, None)
    return tracker.run_id

"""Inference speed of an evaluated model, beside its accuracy: milliseconds per image at batch 1 and images per
second at the best batch, fp32 on this process's CPU, with the machine and its load said (a timing on a busy
machine is flagged by its load, not hidden)."""
from __future__ import annotations

import os
import time

import torch

from depthbench.precision import cpu_name

__all__ = ["measure", "BATCHES"]

BATCHES = (1, 2, 4, 8, 16, 32)
REPEATS = 3  # timed calls per batch size after one warm-up; the fastest is kept (the least disturbed)


@torch.no_grad()
def measure(model, rgb: torch.Tensor) -> tuple[dict[str, float], dict[str, str]]:
    """(metrics ``speed/*``, tags ``speed.*``) of ``model`` on test frames ``rgb`` (N,3,H,W uint8), batches up to N."""
    x = rgb.float() / 255
    per_batch = {}
    for b in (b for b in BATCHES if b <= len(x)):
        batch = x[:b]
        model(batch)  # warm-up: first-call allocations and kernel choices are not inference
        best = float("inf")
        for _ in range(REPEATS):
            tic = time.perf_counter()
            model(batch)
            best = min(best, time.perf_counter() - tic)
        per_batch[b] = b / best
    fastest = max(per_batch, key=per_batch.get)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    metrics = {"speed/ms_per_image_batch1": 1000 / per_batch[1], "speed/images_per_s": per_batch[fastest],
               "speed/best_batch": float(fastest)}
    tags = {"speed.device": f"cpu: {cpu_name()}", "speed.precision": "fp32", "speed.threads": str(torch.get_num_threads()),
            "speed.cores": str(os.cpu_count()), "speed.load_average": f"{load:.2f}",
            "speed.batches": ", ".join(f"{b}: {v:.1f} img/s" for b, v in per_batch.items())}
    return metrics, tags

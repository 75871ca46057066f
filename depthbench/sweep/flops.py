"""What the machine can do and what a model costs: the measured matmul and 3×3 conv peaks (GFLOP/s) and a model's
FLOPs per image.

FLOPs are counted by ``torch.utils.flop_counter.FlopCounterMode`` (2·MACs of every convolution and matmul torch
runs, per image): the forward, and a train step's forward and backward as autograd runs it — a weight gradient
for every trained layer, an input gradient only where something below needs one (not for the first layer, nor
for frozen stems, which cost their forward only), and nothing for stems whose features are cached. The benchmarks,
the sweep's time estimate (``depthbench.sweep.cost``) and ``scripts/study_cost.py`` read them from here.
"""
from __future__ import annotations

import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from depthbench.precision import best_seconds

__all__ = ["machine_peaks", "train_flops"]


@torch.no_grad()
def machine_peaks(reps: int = 3, n: int = 1024, device: torch.device = torch.device("cpu")) -> dict[str, float]:
    """GFLOP/s of an n×n×n matmul and of a 3×3 conv (n/8 → n/8 channels, one image on the models' 57×76 grid)."""
    out = {}
    for name, dtype in (("fp32", torch.float32), ("bf16", torch.bfloat16)):
        a, b = torch.randn(n, n, dtype=dtype, device=device), torch.randn(n, n, dtype=dtype, device=device)
        out[f"matmul_{name}"] = 2 * n**3 / best_seconds(lambda: a @ b, device, reps) / 1e9
        c = max(n // 8, 1)
        conv = nn.Conv2d(c, c, 3, padding=1, bias=False).to(device, dtype)
        x = torch.randn(1, c, 57, 76, dtype=dtype, device=device)
        flops = 2 * c * c * 9 * 57 * 76
        out[f"conv_{name}"] = flops / best_seconds(lambda: conv(x), device, reps) / 1e9
    return out


def train_flops(forward, model: nn.Module, x: torch.Tensor) -> tuple[float, float]:
    """(forward, train-step) FLOPs per image of ``forward`` on a one-image ``x``, as
    ``torch.utils.flop_counter.FlopCounterMode`` counts the operators torch runs (convolutions and matmuls): see the
    module docstring. Eval mode (BatchNorm's statistics stay as they are); the step's gradients are taken with
    ``torch.autograd.grad``, so the model's ``.grad`` are left as they were."""
    trainable = [p for p in model.parameters() if p.requires_grad]
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad(), FlopCounterMode(display=False) as counted:
            forward(x[:1])
        fwd = counted.get_total_flops()
        with FlopCounterMode(display=False) as counted:
            out = forward(x[:1])
            if trainable:  # a model with nothing to train has a forward-only step
                torch.autograd.grad(out.float().sum(), trainable)
        step = counted.get_total_flops()
    finally:
        model.train(was_training)
    return float(fwd), float(step)

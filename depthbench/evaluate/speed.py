"""Inference speed beside accuracy: milliseconds per image at batch 1 and images per second at the best batch, in the
precision and memory layout given (a training run: the ones its ``engine.Machine`` trained in), on the device named,
with the machine's load said (a timing on a busy machine is flagged by its load, not hidden).

What is timed is the whole model a user deploys (a transfer model's stems included, never the cached-feature head),
eager, in eval mode under ``no_grad``: each call takes a float batch already on the device, converts it to
channels_last where that layout is used, and runs the forward under bf16 autocast where that precision is. Each batch
size gets one warm-up call (kernel choice, allocation) and up to ``repeats`` timed calls, within a time ``budget``:
a batch whose warm-up and one call would not fit is not timed, and the tags say which batches were.
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass, field

import torch

from depthbench.engine import Machine, as_input, autocast
from depthbench.errors import DepthbenchError
from depthbench.precision import cpu_name

__all__ = ["measure", "Speed", "device_name", "BATCHES", "REPEATS", "RUN_BUDGET", "EVALUATION_BUDGET"]

BATCHES = (1, 2, 4, 8, 16, 32)
REPEATS = 3  # timed calls per batch size after one warm-up; the fastest is kept (the least disturbed)
RUN_BUDGET = 3.0  # seconds of timed and warm-up calls at the end of a training run (trainer.time_inference)
EVALUATION_BUDGET = 30.0  # an evaluation exists to be measured: more batch sizes fit


def device_name(device: torch.device) -> str:
    """``cpu: <model>`` or ``cuda: <GPU>``: what ``speed.device`` says, and what the report groups speeds by."""
    device = torch.device(device)
    return f"cuda: {torch.cuda.get_device_name(device)}" if device.type == "cuda" else f"cpu: {cpu_name()}"


@dataclass
class Speed:
    """Seconds of every timed call per batch size, and what they were measured in."""
    calls: dict[int, list[float]]  # batch size -> seconds of each timed call (warm-up excluded)
    device: str  # device_name
    precision: str  # fp32 | bf16 (autocast)
    channels_last: bool
    why: str  # where the precision and layout came from
    skipped: list[int] = field(default_factory=list)  # batch sizes the budget left out
    budget: float = EVALUATION_BUDGET
    load: float = float("nan")  # 1-minute load average at the end

    def per_second(self) -> dict[int, float]:
        """Images per second of each batch size's fastest call."""
        return {b: b / min(c) for b, c in self.calls.items()}

    def metrics(self) -> dict[str, float]:
        ips = self.per_second()
        best = max(ips, key=ips.get)
        return {"speed/ms_per_image_batch1": 1000 * min(self.calls[1]), "speed/images_per_s": ips[best],
                "speed/best_batch": float(best)}

    def tags(self) -> dict[str, str]:
        timed = ", ".join(f"{b}: {v:.1f} img/s ({len(self.calls[b])} calls)" for b, v in self.per_second().items())
        if self.skipped:
            timed += f"; not timed (over the {self.budget:g} s budget): batch {', '.join(map(str, self.skipped))}"
        return {"speed.device": self.device, "speed.precision": self.precision,
                "speed.channels_last": str(self.channels_last).lower(), "speed.precision_why": self.why,
                "speed.threads": str(torch.get_num_threads()), "speed.cores": str(os.cpu_count()),
                "speed.load_average": f"{self.load:.2f}", "speed.batches": timed,
                "speed.what": "the whole model (stems included), eager, eval mode, no_grad; fastest call per batch"}


def _mode(model, training: bool) -> None:
    try:
        model.train(training)
    except (NotImplementedError, AttributeError):  # a torch.export module was exported in eval mode and refuses it
        pass


@torch.no_grad()
def measure(model, rgb: torch.Tensor, device: torch.device | str = "cpu", precision: str = "fp32",
            channels_last: bool = False, why: str = "fp32 (the default)", batches=BATCHES, repeats: int = REPEATS,
            budget: float = EVALUATION_BUDGET) -> Speed:
    """The ``Speed`` of ``model`` on frames ``rgb`` ((N,3,H,W) uint8, or float in [0, 1]), batches up to N.

    The model is put in eval mode (and back) and is not moved to another device (a training run's model is on its
    device already; an evaluated one is on the CPU); its weights are put in the layout timed (a no-op for a training
    run's model, which trained in it; an exported model is exported contiguous), so that what is timed is the layout
    the tags say."""
    device = torch.device(device)
    sizes = [b for b in batches if b <= len(rgb)]
    if 1 not in sizes:
        raise DepthbenchError(f"no inference speed to measure: {len(rgb)} test frames, and batch sizes "
                              f"{tuple(batches)} do not include 1; give at least one frame and batch size 1.")
    m = Machine(device, precision, channels_last, feature_budget=0)  # the engine's own input and autocast: as trained
    x = as_input(rgb[: max(sizes)], device).float()
    layout = torch.channels_last if channels_last else torch.contiguous_format
    was_training = getattr(model, "training", False)
    model.to(memory_format=layout)
    _mode(model, False)
    try:
        calls, skipped = _timed_calls(x, batches, repeats, budget, m, layout, model)
    finally:
        _mode(model, was_training)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return Speed(calls, device_name(device), precision, channels_last, why, skipped, budget, load)


def _timed_calls(x, batches, repeats, budget, m: Machine, layout, model) -> tuple[dict[int, list[float]], list[int]]:
    """Each batch size's timed calls (after its warm-up) within ``budget`` seconds, and the sizes left out."""

    def call(batch: torch.Tensor) -> float:
        tic = time.perf_counter()
        with autocast(m):
            model(batch.contiguous(memory_format=layout))
        if m.device.type == "cuda":
            torch.cuda.synchronize(m.device)
        return time.perf_counter() - tic

    calls: dict[int, list[float]] = {}
    skipped: list[int] = []
    spent = 0.0
    for b in (b for b in batches if b <= len(x)):
        if calls:  # the next batch's warm-up and one call, at the best per-image time so far: within the budget?
            per_image = min(min(c) / n for n, c in calls.items())
            if spent + 2 * b * per_image > budget:
                skipped.append(b)
                continue
        batch = x[:b]
        spent += call(batch)  # warm-up: first-call allocations and kernel choices are not inference
        calls[b] = []
        while len(calls[b]) < repeats and (not calls[b] or spent + min(calls[b]) <= budget):
            calls[b].append(call(batch))
            spent += calls[b][-1]
    return calls, skipped

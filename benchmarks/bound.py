"""``python -m benchmarks bound``: where one training step's time goes, operator class by operator class, and
the bound that follows from it.

For each model it builds the run's own pieces (``runner.build``, the precision probe's choice of precision and layout
through ``runner.fast_path``, the engine's inputs and forward, the configured loss and optimizer) and profiles
``--steps`` training steps at the batch the schedule trains the most images at (``precision.probe_batch_size``), each
as the loop takes it (``engine.step_loss``, backward, optimizer step), with ``torch.profiler`` on the CPU. Every traced
operator's own (self) time goes to one class (``op_group``): the first name in its chain of callers, itself first,
that names a class, so an allocation inside a convolution is the convolution's, a cast autocast makes inside a conv2d
is a cast, and anything under ``Optimizer.*`` is the optimizer's; the step's wall time not covered by any operator is
the time between operators. FLOPs per class come from ``torch.utils.flop_counter.FlopCounterMode`` over the same step.

The bound: the step with every convolution at the measured 3×3 conv peak and every matmul at the measured matmul
peak (``flops.machine_peaks``), every other class keeping its measured time. Set against what the 85 %
whole-run target asks of a step (its FLOPs at the matmul peak / 0.85), it says whether that target is within reach
of these kernels. The evaluation is taken apart the same way: its forward at the run's batch, precision and layout
and at others, the metrics, and ``engine.evaluate`` as a whole with a real ``RunTracker`` (logging, figures).
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import re
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch
from hydra.utils import instantiate
from torch import nn
from torch.profiler import ProfilerActivity, profile
from torch.utils.flop_counter import FlopCounterMode

from depthbench import allocator, engine, tracking
from benchmarks.header import REPORT, csv, header, write
from depthbench.sweep.flops import machine_peaks
from depthbench.config import checked, compose_config
from depthbench.data import load_splits
from depthbench.data.preprocess import normalize_depth
from depthbench.engine import Machine
from depthbench.evaluation import Evaluator
from depthbench.precision import best_seconds, probe_batch_size
from depthbench.runner import build, fast_path

__all__ = ["GROUPS", "op_group", "grouped_seconds", "group_flops", "profile_steps", "conv_backward_peaks", "step_bound",
           "main"]

GROUPS = {
    "conv_fwd": "convolution forward",
    "conv_bwd": "convolution backward (input and weight gradients)",
    "matmul": "matmul / linear",
    "batch_norm": "batch norm (forward and backward)",
    "elementwise": "elementwise, activations, loss",
    "pooling": "pooling",
    "upsample": "upsampling / interpolation",
    "optimizer": "optimizer (Adam step, zero_grad)",
    "casts": "casts and copies (autocast, batch gather, layout)",
    "other": "allocation, views, autograd bookkeeping",
    "gaps": "between operators (Python, untraced)",
}
FLOP_GROUPS = ("conv_fwd", "conv_bwd", "matmul")
# a name that says its class, wherever it is called from (checked in this order: backward before forward)
STRONG = [
    ("conv_bwd", re.compile(r"convolution_backward|conv\w*_backward|ConvolutionBackward")),
    ("conv_fwd",
     re.compile(r"aten::(conv\d?d|_?convolution|mkldnn_convolution|_slow_conv\w*|slow_conv\w*|thnn_conv\w*)$")),
    ("matmul", re.compile(r"aten::(mm|addmm|bmm|baddbmm|matmul|linear|addmv|mv)$|(Mm|Addmm|Bmm)Backward")),
    ("batch_norm", re.compile(r"batch_norm|BatchNorm")),
    ("pooling", re.compile(r"pool", re.IGNORECASE)),
    ("upsample", re.compile(r"upsample|interpolate|grid_sampler|Upsample")),
    ("casts",
     re.compile(r"aten::(to|_to_copy|copy_|clone|contiguous|index|index_select|_copy_from\w*)$"
                r"|ToCopyBackward|CloneBackward")),
]
# bookkeeping: its class only where no caller names one (an allocation inside a convolution is the convolution's)
WEAK = re.compile(r"aten::(empty\w*|resize_|as_strided_?|view\w*|_?reshape\w*|detach_?|expand\w*|t|transpose|permute|"
                  r"slice|select|unsqueeze|squeeze|alias|_local_scalar_dense|item|lift_fresh|result_type|set_)$|"
                  r"^detach$|AccumulateGrad|^autograd::|^Optimizer\.")


def op_group(chain: list[str]) -> str:
    """The class of an operator from its ``chain`` of names: itself, then its callers outward."""
    if any(name.startswith("Optimizer.") for name in chain):
        return "optimizer"
    for name in chain:
        for group, pattern in STRONG:
            if pattern.search(name):
                return group
    own = chain[0]
    return "other" if WEAK.search(own) or not own.startswith("aten::") else "elementwise"


def grouped_seconds(events, wall: float) -> dict[str, float]:
    """Seconds per class (``GROUPS``) of a profile's ``events`` (``prof.events()``): each operator's self time, and the
    rest of ``wall`` as ``gaps``."""
    out = dict.fromkeys(GROUPS, 0.0)
    for e in events:
        chain, parent = [e.name], e.cpu_parent
        while parent is not None:
            chain.append(parent.name)
            parent = parent.cpu_parent
        out[op_group(chain)] += e.self_cpu_time_total / 1e6
    out["gaps"] = wall - sum(out.values())
    return out


def group_flops(step) -> dict[str, float]:
    """FLOPs per FLOP-carrying class of one call of ``step``, as ``FlopCounterMode`` counts them."""
    with FlopCounterMode(display=False) as counted:
        step()
    out = dict.fromkeys(FLOP_GROUPS, 0.0)
    for op, flops in counted.get_flop_counts().get("Global", {}).items():
        name = str(op)
        out["conv_bwd" if "convolution_backward" in name else "conv_fwd" if "convolution" in name
            else "matmul"] += flops
    return out


def profile_steps(step, steps: int, warmup: int = 2) -> dict:
    """``step`` timed ``steps`` times alone (median, range) and ``steps`` times under the profiler: per class, seconds
    per step (``groups``), and the conv events in call order (``convs``: name, input shapes, seconds)."""
    for _ in range(warmup):
        step()
    alone = []
    for _ in range(steps):
        tic = time.perf_counter()
        step()
        alone.append(time.perf_counter() - tic)
    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        tic = time.perf_counter()
        for _ in range(steps):
            step()
        profiled = (time.perf_counter() - tic) / steps
    events = prof.events()
    groups = {k: v / steps for k, v in grouped_seconds(events, profiled * steps).items()}
    convs = [(e.name, e.input_shapes, e.cpu_time_total / 1e6) for e in sorted(events, key=lambda e: e.time_range.start)
             if e.name in ("aten::convolution", "aten::convolution_backward")]
    return {"alone": alone, "profiled": profiled, "groups": groups, "convs": convs, "steps": steps}


def conv_backward_peaks(reps: int = 3, c: int = 128) -> dict[str, float]:
    """GFLOP/s of the backward (input and weight gradients) of ``machine_peaks``' 3×3 conv (c → c channels, one image
    on the 57×76 grid): the backward kernels' own speed, measured alone (``conv_bwd_fp32``, ``conv_bwd_bf16``)."""
    out = {}
    for name, dtype in (("fp32", torch.float32), ("bf16", torch.bfloat16)):
        x = torch.randn(1, c, 57, 76, dtype=dtype)
        w = torch.randn(c, c, 3, 3, dtype=dtype)
        grad = torch.randn(1, c, 57, 76, dtype=dtype)

        def backward():
            torch.ops.aten.convolution_backward(grad, x, w, None, [1, 1], [1, 1], [1, 1], False, [0, 0], 1,
                                                [True, True, False])

        out[f"conv_bwd_{name}"] = 2 * (2 * c * c * 9 * 57 * 76) / best_seconds(backward, torch.device("cpu"),
                                                                               reps) / 1e9
    return out


def step_bound(groups: dict[str, float], flops: dict[str, float], peaks: dict[str, float], precision: str) -> dict:
    """Seconds of a step whose convolutions run at the 3×3 conv peak and matmuls at the matmul peak (GFLOP/s,
    ``machine_peaks``' keys), the other classes at their measured ``groups`` seconds."""
    at_peak = {"conv_fwd": flops["conv_fwd"] / (peaks[f"conv_{precision}"] * 1e9),
               "conv_bwd": flops["conv_bwd"] / (peaks[f"conv_{precision}"] * 1e9),
               "matmul": flops["matmul"] / (peaks[f"matmul_{precision}"] * 1e9)}
    kept = sum(v for k, v in groups.items() if k not in FLOP_GROUPS)
    out = {"at_peak": at_peak, "kept": kept, "seconds": kept + sum(at_peak.values())}
    if f"conv_bwd_{precision}" in peaks:  # the backward at its own kernels' measured speed instead
        out["bwd_alone"] = flops["conv_bwd"] / (peaks[f"conv_bwd_{precision}"] * 1e9)
        out["seconds_bwd_alone"] = out["seconds"] - at_peak["conv_bwd"] + out["bwd_alone"]
    return out


def conv_layers(model: nn.Module, forward, x: torch.Tensor, m: Machine) -> list[dict]:
    """The trained forward's Conv2d layers in call order: name, kernel, stride, dilation, input channels and output
    shape, forward FLOPs per batch of ``x``, and whether autograd takes their input's gradient."""
    names = {mod: name for name, mod in model.named_modules()}
    layers = []

    def hook(mod, inputs, out):
        k = mod.kernel_size[0] * mod.kernel_size[1] * mod.in_channels // mod.groups
        layers.append({"name": names[mod], "kernel": f"{mod.kernel_size[0]}×{mod.kernel_size[1]}",
                       "stride": mod.stride[0],
                       "dilation": mod.dilation[0], "cin": mod.in_channels, "out": tuple(out.shape[1:]),
                       "flops": 2.0 * out.numel() * k, "input_grad": inputs[0].requires_grad})

    handles = [mod.register_forward_hook(hook) for mod in model.modules() if isinstance(mod, nn.Conv2d)]
    try:
        with engine.autocast(m):
            forward(engine.as_input(x, m.device))
    finally:
        for h in handles:
            h.remove()
    return layers


def per_layer(layers: list[dict], convs: list[tuple], steps: int) -> list[dict] | None:
    """Each layer's forward and backward seconds per step from the profile's conv events (forward in call order,
    backward in reverse), or None where the events do not line up with the layers (then no table: not guessed)."""
    fwd = [c for c in convs if c[0] == "aten::convolution"]
    bwd = [c for c in convs if c[0] == "aten::convolution_backward"]
    n = len(layers)
    if len(fwd) != n * steps or len(bwd) != n * steps:
        return None
    rows = []
    for i, layer in enumerate(layers):
        f = [fwd[s * n + i] for s in range(steps)]
        b = [bwd[s * n + (n - 1 - i)] for s in range(steps)]
        if any(list(e[1][1]) != list(b[0][1][2]) for e in f):  # the weight's shape: same layer forward and backward
            return None
        rows.append({**layer, "fwd_s": sum(e[2] for e in f) / steps, "bwd_s": sum(e[2] for e in b) / steps,
                     "bwd_flops": layer["flops"] * (2 if layer["input_grad"] else 1)})
    return rows


def training_step(c, model, loss_fn, train_set, test_set, m: Machine, batch: int):
    """(the engine's forward, a function that takes one training step of ``batch`` images as the loop does, the
    test inputs)."""
    forward, train_x, test_x = engine.training_inputs(model, train_set, test_set, c.trainer, m)
    forward = engine.fast_forward(forward, model, m, False)
    target, _ = normalize_depth(train_set.depth(c.data.train_depth), c.data.depth_norm, c.data.max_depth)
    optimizer = instantiate(c.trainer.optimizer)([p for p in model.parameters() if p.requires_grad],
                                                 lr=c.schedule.phases[0].lr)
    gen = torch.Generator().manual_seed(0)
    model.train()

    def step() -> float:
        idx = torch.randperm(len(train_x), generator=gen)[:batch]
        loss = engine.step_loss(forward, loss_fn, train_x[idx], target[idx], m)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        return loss.item()

    return forward, step, train_x, test_x


def median_seconds(fn, reps: int = 3) -> float:
    fn()  # warm-up
    out = []
    for _ in range(reps):
        tic = time.perf_counter()
        fn()
        out.append(time.perf_counter() - tic)
    return statistics.median(out)


def evaluation_parts(c, model, forward, test_x, test_set, m: Machine) -> dict:
    """An evaluation taken apart: its forward at the run's batch, precision and layout and at others, the metrics, and
    ``engine.evaluate`` whole at a snapshot epoch and at another (a real ``RunTracker`` into a temp SQLite store)."""
    b = c.trainer.eval_batch_size
    n = len(test_x)
    out = {"n": n, "batch": b}
    forwards = {f"batch {b} (the run's), {m.precision}": (m, b)}
    for other in sorted({x for x in (4, 32, n) if x <= n} - {b}):  # n: the whole test split in one batch
        forwards[f"batch {other}, {m.precision}"] = (m, other)
    if m.precision == "bf16":
        forwards[f"batch {b}, fp32"] = (Machine(m.device, "fp32", m.channels_last, m.feature_budget), b)
    # fp32 reads cached stem features (kept in bf16 for a bf16 run) as fp32
    out["forward"] = {k: median_seconds(lambda mm=mm, bb=bb: engine.predict(
        forward, model, test_x if mm.precision == m.precision else test_x.float(), mm, bb)) for k,
                      (mm, bb) in forwards.items()}
    evaluator = Evaluator(test_set, c.data)
    pred = engine.predict(forward, model, test_x, m, b)
    out["metrics"] = median_seconds(lambda: evaluator.summary(pred, "test"))
    out["resolution"] = c.data.eval.resolution
    if c.data.eval.resolution != "full":  # what the field's 480x640 scoring would add: the upsampling and its pixels
        data = dataclasses.replace(c.data, eval=dataclasses.replace(c.data.eval, resolution="full"))
        full = Evaluator(load_splits(data, c.subset, c.subset_seed)[2], data)
        out["metrics full"] = median_seconds(lambda: full.summary(pred, "test"))
    # the other memory layout, forward only (a layout's backward can be broken where its forward is not)
    flipped = Machine(m.device, m.precision, not m.channels_last, m.feature_budget)
    plain = model.forward_from_stems if test_x.shape[1] != 3 else model
    layout = torch.channels_last if flipped.channels_last else torch.contiguous_format
    model.to(memory_format=layout)
    other = lambda x: plain(x.contiguous(memory_format=layout))  # noqa: E731
    out["forward"][f"batch {b}, {m.precision}, channels_last {str(flipped.channels_last).lower()}"] = median_seconds(
        lambda: engine.predict(other, model, test_x, flipped, b))
    model.to(memory_format=torch.channels_last if m.channels_last else torch.contiguous_format)
    snapshot = c.schedule.snapshot_epochs[0] if c.schedule.snapshot_epochs else None
    with tempfile.TemporaryDirectory(prefix="depthbench-bound-") as tmp:
        with tracking.RunTracker(f"sqlite:///{tmp}/mlflow.db", "bound", "bound", heartbeat=None) as tracker:
            for name, epoch in (("plain", 10**6 + 1), ("snapshot", snapshot)):
                if epoch is not None:
                    out[f"evaluate {name}"] = median_seconds(
                        lambda e=epoch: engine.evaluate(forward, model, test_x, test_set, evaluator, tracker, e, e, c,
                                                        m))
    model.train()
    return out


def one_model(name: str, overrides: list[str], batch: int | None, steps: int) -> dict:
    """``name``'s training step profiled and its evaluation taken apart, as the run with ``overrides`` takes them."""
    cfg = compose_config([f"model={name}", *overrides])
    if "pretrained" in cfg.model.net:
        cfg.model.net.pretrained = "none"  # random stems: times do not depend on the weights, and nothing is downloaded
    c = checked(cfg)
    torch.manual_seed(c.trainer.seed)
    _, train_set, test_set = load_splits(c.data, c.subset, c.subset_seed)
    model, loss_fn = build(c.model.net), build(c.loss.fn)
    m, _ = fast_path(c, model, train_set, probe_batch_size(c.schedule.phases))
    batch = min(batch or probe_batch_size(c.schedule.phases), len(train_set))
    forward, step, train_x, test_x = training_step(c, model, loss_fn, train_set, test_set, m, batch)
    flops = group_flops(step)
    prof = profile_steps(step, steps)
    layers = per_layer(conv_layers(model, forward, train_x[:batch], m), prof["convs"], steps)
    with torch.no_grad(), FlopCounterMode(display=False) as counted:
        model.eval()
        engine.predict(forward, model, test_x[:1], m, 1)
    fwd_flops = float(counted.get_total_flops())
    evaluation = {**evaluation_parts(c, model, forward, test_x, test_set, m), "flops": fwd_flops}
    return {"model": name, "precision": m.precision, "channels_last": m.channels_last, "batch": batch, "flops": flops,
            "profile": prof, "layers": layers, "evaluation": evaluation, "cached": train_x.shape[1] != 3}


def _gflops(flops: float, seconds: float) -> str:
    return f"{flops / seconds / 1e9:.0f}" if flops and seconds > 0 else ""


def model_section(r: dict) -> list[str]:
    p, f, prec, b, peaks = r["profile"], r["flops"], r["precision"], r["batch"], r["peaks"]
    measured, profiled = statistics.median(p["alone"]), p["profiled"]
    conv_peak, mm_peak = peaks[f"conv_{prec}"], peaks[f"matmul_{prec}"]
    total_flops = sum(f.values())
    lines = [f"## {r['model']}: a training step of {b} images" + (" on cached stem features" if r["cached"] else ""),
             "",
             f"{prec}, channels_last {str(r['channels_last']).lower()} (as the run with these overrides trains: the "
             f"precision probe's choice where they leave it open); {total_flops / 1e9:.1f} GFLOP per step "
             f"({total_flops / b / 1e9:.2f} per image). Step alone: {measured:.3f} s (median of {len(p['alone'])}, "
             f"{min(p['alone']):.3f}–{max(p['alone']):.3f}); under the profiler {profiled:.3f} s per step "
             f"({p['steps']} steps), which the shares below are of. Peaks (GFLOP/s, "
             "before / after this model): " + "; ".join(
                 f"{k.replace('_', ' ')} {r['peaks seen'][0][k]:.0f} / {r['peaks seen'][1][k]:.0f}"
                 for k in peaks) + ".", "",
             f"| operator class | s per step | share | GFLOP | GFLOP/s | % of {prec} matmul peak | % of {prec} 3×3 "
             "conv peak |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for key, label in GROUPS.items():
        seconds = p["groups"][key]
        if abs(seconds) < 5e-5 and key not in FLOP_GROUPS:
            continue
        fl = f.get(key, 0.0)
        rate = fl / seconds / 1e9 if fl and seconds > 0 else None
        lines.append(f"| {label} | {seconds:.3f} | {100 * seconds / profiled:.0f} % | "
                     f"{fl / 1e9:.1f} | " if fl
                     else f"| {label} | {seconds:.3f} | {100 * seconds / profiled:.0f} % | | ")
        lines[-1] += (f"{rate:.0f} | {100 * rate / mm_peak:.0f} % | {100 * rate / conv_peak:.0f} % |" if rate
                      else " | | |")
    lines.append(f"| **step** | **{profiled:.3f}** | 100 % | {total_flops / 1e9:.1f} | "
                 f"{total_flops / profiled / 1e9:.0f} | {100 * total_flops / profiled / 1e9 / mm_peak:.0f} % | |")
    if r["layers"]:
        lines += ["", "Each convolution (forward and backward per step, from the same profile):", "",
                  "| layer | kernel, stride, dilation | in → out | forward s | GFLOP/s | backward s | GFLOP/s |",
                  "|---|---|---|---:|---:|---:|---:|"]
        for layer in r["layers"]:
            c, h, w = layer["out"]
            only = "" if layer["input_grad"] else " (weight gradient only)"
            lines.append(f"| {layer['name']}{only} | {layer['kernel']}, {layer['stride']}, {layer['dilation']} | "
                         f"{layer['cin']} → {c}×{h}×{w} | {layer['fwd_s']:.3f} | "
                         f"{_gflops(layer['flops'], layer['fwd_s'])} | {layer['bwd_s']:.3f} | "
                         f"{_gflops(layer['bwd_flops'], layer['bwd_s'])} |")
    bound = r["bound"]
    limit = total_flops / (mm_peak * 1e9)
    target = limit / 0.85
    reach = verdict(measured, bound["seconds"], target)
    conv_at = bound["at_peak"]["conv_fwd"] + bound["at_peak"]["conv_bwd"]
    lines += ["",
              f"**Bound.** {r['model']}'s step: {profiled:.3f} s measured (under the profiler; {measured:.3f} s "
              f"alone); {bound['seconds']:.3f} s if every convolution ran at the {prec} 3×3 conv peak "
              f"({conv_peak:.0f} GFLOP/s: {conv_at:.3f} s for {(f['conv_fwd'] + f['conv_bwd']) / 1e9:.1f} GFLOP)"
              + (f" and every matmul at the {prec} matmul peak ({bound['at_peak']['matmul']:.3f} s)" if f["matmul"]
                 else "")
              + f" and the memory-bound rest kept its measured {bound['kept']:.3f} s. The 85 % target (the step's "
              f"FLOPs at the {prec} matmul peak, {mm_peak:.0f} GFLOP/s, in 85 % of its time) needs {target:.3f} s: "
              f"{reach}; at the bound the step would be at {100 * limit / bound['seconds']:.0f} % of its FLOP-limited "
              f"time (measured alone: {100 * limit / measured:.0f} %). The convolutions now run at "
              f"{100 * conv_at / (p['groups']['conv_fwd'] + p['groups']['conv_bwd']):.0f} % of that conv peak"]
    if "bwd_alone" in bound:
        bwd_peak = peaks[f"conv_bwd_{prec}"]
        lines[-1] += (f"; the same 3×3 conv's backward measured alone runs at {bwd_peak:.0f} GFLOP/s "
                      f"({100 * bwd_peak / mm_peak:.0f} % of the matmul peak), and with the step's backward at that "
                      f"speed the bound is {bound['seconds_bwd_alone']:.3f} s "
                      f"({100 * limit / bound['seconds_bwd_alone']:.0f} % of the FLOP-limited time)")
    lines[-1] += "."
    lines.append("")
    lines += evaluation_lines(r)
    return lines


def evaluation_lines(r: dict) -> list[str]:
    e = r["evaluation"]
    lines = [f"### {r['model']}: one evaluation ({e['n']} test images)", "", "| part | s | img/s |", "|---|---:|---:|"]
    for k, v in e["forward"].items():
        lines.append(f"| forward, {k} | {v:.3f} | {e['n'] / v:.0f} |")
    lines.append("| metrics (Evaluator.summary), at the "
                 f"{'480×640 frame' if e['resolution'] == 'full' else '55×74 output grid'} (the run's "
                 f"data.eval.resolution={e['resolution']}) | {e['metrics']:.3f} | |")
    if "metrics full" in e:
        lines.append(f"| metrics upsampled to the 480×640 frame (data.eval.resolution=full; not what the run does) | "
                     f"{e['metrics full']:.3f} | |")
    for k in ("evaluate plain", "evaluate snapshot"):
        if k in e:
            lines.append("| engine.evaluate whole, "
                         f"{'a snapshot epoch (grid figure + arrays)' if 'snap' in k else 'another epoch'} | "
                         f"{e[k]:.3f} | |")
    run = next(iter(e["forward"].values()))
    lines += ["",
              f"FLOP-limited forward: {e['limit']:.3f} s; the run's forward is at {100 * e['limit'] / run:.0f} % of "
              f"it, a whole evaluation at {100 * e['limit'] / e['evaluate plain']:.0f} % (another epoch)"
              + (f" and {100 * e['limit'] / e['evaluate snapshot']:.0f} % (a snapshot epoch)"
                 if "evaluate snapshot" in e else "")
              + ". " + evaluation_reading(e, r["precision"]), ""]
    return lines


def evaluation_reading(e: dict, precision: str) -> str:
    """What the measured parts of an evaluation say sets its time."""
    forwards = list(e["forward"].items())
    run = forwards[0][1]
    batches = {k: v for k, v in forwards[1:] if k.endswith(f", {precision}")}
    change = [100 * (v / run - 1) for v in batches.values()]
    out = [f"The forward is {100 * run / e['evaluate plain']:.0f} % of an evaluation"]
    if change:
        out.append(f"batch {', '.join(k.split(',')[0].split()[1] for k in batches)} instead of {e['batch']} change "
                   f"it by {min(change):+.0f} to {max(change):+.0f} %")
    for k, v in forwards[1:]:
        if k not in batches and "channels_last" not in k:
            out.append(f"{k.split(', ')[1]} takes {v / run:.1f}× as long")
        elif "channels_last" in k:
            out.append(f"the other layout ({k.split(', ')[-1]}) takes {100 * (v / run - 1):+.0f} % (forward only: it "
                       "rounds differently, so it would change the predictions; the run keeps the layout it trains in)")
    out.append(f"the metrics take {e['metrics']:.3f} s ({100 * e['metrics'] / e['evaluate plain']:.0f} %)")
    if "metrics full" in e:
        out.append(f"the run scores at the output grid, so no upsampling (at 480×640 the metrics would take "
                   f"{e['metrics full']:.3f} s)")
    if "evaluate snapshot" in e:
        out.append(f"a snapshot epoch adds {e['evaluate snapshot'] - e['evaluate plain']:+.3f} s (the prediction grid "
                   "figure and its arrays)")
    return "; ".join(out) + "."


def report(results: list[dict], argv: list[str]) -> str:
    lines = ["# A training step, operator by operator, and the bound it sets", "",
             *header(f"python -m benchmarks bound {' '.join(argv)}"),
             "- peaks: `flops.machine_peaks` (a 1024³ matmul, a 3×3 conv 128→128 channels on one 57×76 map), "
             "measured before and after each model; the best of the two is its peak",
             "- classes: each traced operator's self time, classed by the first name in its chain of callers that "
             "names "
             "a class (`bench.bound.op_group`); GFLOP by FlopCounterMode over the same step", ""]
    lines += ["## The bound, per model", ""] + [summary_line(r) for r in results] + [""]
    for r in results:
        lines += model_section(r)
    return "\n".join(lines)


def verdict(measured: float, bound: float, target: float) -> str:
    """Whether a step of ``measured`` seconds meets the ``target`` seconds, and if not whether the ``bound`` allows
    it."""
    if measured <= target:
        return (f"reached: the step already takes {measured:.3f} s (its convolutions beat the 3×3 conv peak "
                "measured on one image, so that peak is no ceiling for them)" if bound > target else
                f"reached: the step already takes {measured:.3f} s")
    if bound > target:
        return (f"out of reach: even with every convolution at the 3×3 conv peak the step is {bound / target:.2f}× "
                "what the target allows")
    return "within reach of these kernels at their peak, not reached by the step as it runs"


def summary_line(r: dict) -> str:
    """One line: the step measured, at the bound, and what the 85 % target needs, each against the FLOP limit."""
    f, prec, peaks, b = r["flops"], r["precision"], r["peaks"], r["bound"]
    limit = sum(f.values()) / (peaks[f"matmul_{prec}"] * 1e9)
    measured = statistics.median(r["profile"]["alone"])
    reached = verdict(measured, b["seconds"], limit / 0.85).split(":")[0]
    return (f"- **{r['model']}** ({prec}, batch {r['batch']}): step {measured:.3f} s measured "
            f"({100 * limit / measured:.0f} % of its FLOP-limited {limit:.3f} s); {b['seconds']:.3f} s at the bound "
            f"({100 * limit / b['seconds']:.0f} %: convolutions at the 3×3 conv peak, the rest as measured); the 85 % "
            f"target needs {limit / 0.85:.3f} s: {reached}. Evaluation: "
            f"{100 * r['evaluation']['limit'] / r['evaluation']['evaluate plain']:.0f} % of its FLOP-limited time.")


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[2:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog="python -m benchmarks bound", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("overrides", nargs="*", default=["schedule=quick", "loss=rmse"], help="Hydra overrides")
    parser.add_argument("--models", type=csv(), default=["pure", "transfer"], help="comma-separated model options")
    parser.add_argument("--batch", type=int, default=None,
                        help="images per step (default: the batch the schedule trains the most images at)")
    parser.add_argument("--steps", type=int, default=3, help="steps timed alone and steps profiled")
    parser.add_argument("--out", type=Path, default=REPORT / "bound.md", help="markdown ('-': print only)")
    args = parser.parse_args(argv)
    os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
    allocator.keep_freed_memory()  # as the runs train (trainer.keep_freed_memory's default)
    results = []
    for name in args.models:
        before = {**machine_peaks(), **conv_backward_peaks()}
        r = one_model(name, args.overrides, args.batch, args.steps)
        # a shared VM's speed drifts within minutes: the best is the peak
        after = {**machine_peaks(), **conv_backward_peaks()}
        r["peaks"] = {k: max(v, after[k]) for k, v in before.items()}
        r["peaks seen"] = (before, after)
        r["bound"] = step_bound(r["profile"]["groups"], r["flops"], r["peaks"], r["precision"])
        e = r["evaluation"]
        e["limit"] = e["n"] * e["flops"] / (r["peaks"][f"matmul_{r['precision']}"] * 1e9)
        results.append(r)
    text = report(results, argv)
    print(text)
    write(text, args.out)

"""``python -m benchmarks runs``: whole runs against the time their FLOPs need at this machine's peak.

For each model it runs one real job, ``python -m depthbench model=<model> <overrides>`` (the quick schedule by
default), in a fresh folder, store and probe cache, timed from outside, and reads the run's own timings:
``train/epoch_seconds`` per epoch (grouped by the batch size its phase trains at) and ``time/*_seconds`` (data,
precision probe, stem-feature inputs, evaluations, checkpoints, model logging); the rest of the wall time is
process start, imports, composing and opening/closing the run. Each part is set against the time its FLOPs
(``torch.utils.flop_counter.FlopCounterMode`` on one image: a train step of the trained part, a forward pass
for evaluation and for the stem cache) need at the matmul peak measured in the same sitting, in the precision
the run trained in. Where the run trains slower than that, the training step alone (same model, precision,
layout and batch, ``--steps`` steps, median and range) is the bound the loop itself can reach.
The synthetic frames are rendered into the cache before the first job: a cost paid once per machine.
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

from depthbench import allocator, tracking
from benchmarks.header import REPORT, header, write
from depthbench.sweep.flops import machine_peaks, train_flops
from depthbench.config import compose_config
from depthbench.data import load_splits
from depthbench.errors import DepthbenchError
from depthbench.models import has_frozen_stems
from depthbench.runner import build

__all__ = ["main", "flops_per_image", "step_alone", "breakdown"]

PARTS = ("data", "probe", "inputs", "eval", "speed", "checkpoint", "log_models")
NAMES = {"data": "data (cached frames)", "probe": "precision probe (first run; cached after)",
         "inputs": "stem-feature cache", "eval": "evaluations", "speed": "inference timing (speed/*)",
         "checkpoint": "checkpoints",
         "log_models": "model logging + final.pt", "other": "start-up, imports, run open/close"}


def flops_per_image(model: torch.nn.Module, cache_stems: bool) -> dict[str, float]:
    """FLOPs per image (``flops.train_flops``): ``train`` (a step of what is trained: on cached stem features
    where ``cache_stems``), ``forward`` (as an evaluation runs it, on features where cached) and ``stems`` (the frozen
    stems' forward, once per image where cached, else 0)."""
    x = torch.rand(1, 3, 228, 304)
    stems = 0.0
    if cache_stems:  # a forward only (train_flops would also take gradients of the head, which the stems do not reach)
        with torch.no_grad(), FlopCounterMode(display=False) as counted:
            x = model.eval().forward_stems(x)
        stems = float(counted.get_total_flops())
    forward = model.forward_from_stems if cache_stems else model
    fwd, step = train_flops(forward, model, x)
    return {"train": step, "forward": fwd, "stems": stems}


def step_alone(model: torch.nn.Module, x: torch.Tensor, bf16: bool, channels_last: bool, steps: int) -> list[float]:
    """Seconds per image of ``steps`` training steps (Adam, a mean square loss) on ``x`` after two warm-ups: what
    the loop's kernels take with nothing else around them."""
    forward = model.forward_from_stems if x.shape[1] != 3 else model
    if channels_last:
        model.to(memory_format=torch.channels_last)
        x = x.contiguous(memory_format=torch.channels_last)
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], 1e-3)
    out = []
    for i in range(steps + 2):
        tic = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            pred = forward(x)
        pred.float().square().mean().backward()
        opt.step()
        if i >= 2:
            out.append((time.perf_counter() - tic) / len(x))
    return out


def breakdown(n_train: int, histories: dict[str, list[tuple[int, float]]], wall: float) -> list[dict]:
    """A run's parts from its metric ``histories``: training per batch size (``images``: images trained, one epoch
    = ``n_train``), each ``time/*_seconds`` part (``count``: how often), and the rest of ``wall`` as ``other``;
    each with its ``seconds``."""
    batch_at = dict(histories["train/batch_size"])
    rows: dict[str, dict] = {}
    for step, seconds in histories["train/epoch_seconds"]:
        b = int(batch_at[step])
        row = rows.setdefault(f"train batch {b}", {"part": f"train batch {b}", "batch": b, "images": 0, "seconds": 0.0})
        row["images"] += n_train
        row["seconds"] += seconds
    out = sorted(rows.values(), key=lambda r: r["batch"])
    for part in PARTS:
        values = histories.get(f"time/{part}_seconds", [])
        out.append({"part": part, "seconds": sum(v for _, v in values), "count": len(values)})
    out.append({"part": "other", "seconds": wall - sum(r["seconds"] for r in out)})
    return out


def one_model(name: str, overrides: list[str], workdir: Path, cache: Path) -> dict:
    """Runs one job of ``name`` in ``workdir`` and returns its wall time, run and breakdown."""
    command = [sys.executable, "-m", "depthbench", f"model={name}", *overrides]
    env = {**os.environ, "TQDM_DISABLE": "1", "MLFLOW_DISABLE_TELEMETRY": "true", "DEPTHBENCH_CACHE": str(cache)}
    env.pop("MLFLOW_TRACKING_URI", None)
    env.pop(tracking.PARENT_ENV, None)
    tic = time.time()
    done = subprocess.run(command, cwd=workdir, env=env, capture_output=True, text=True)
    wall = time.time() - tic
    if done.returncode != 0:
        raise DepthbenchError(f"the {name} run failed (exit {done.returncode}), so it was not timed; its output "
                              f"ends:\n{(done.stdout + done.stderr)[-2000:]}")
    uri = f"sqlite:///{workdir / 'mlflow.db'}"
    run = tracking.only_run(uri)
    keys = ["train/epoch_seconds", "train/batch_size", *(f"time/{p}_seconds" for p in PARTS)]
    histories: dict[str, list[tuple[int, float]]] = {}
    for _, key, step, value, _ in tracking.history.histories(uri, [run.info.run_id], tuple(keys)):
        histories.setdefault(key, []).append((step, value))
    histories = {k: sorted(v) for k, v in histories.items()}
    return {"model": name, "command": " ".join(["python -m depthbench", *command[3:]]), "wall": wall, "run": run,
            "parts": breakdown(int(run.data.tags["n_train"]), histories, wall)}


def bound(r: dict) -> str:
    """What stops training short of the peak: the loop around the step, or the step's kernels themselves."""
    train = [p for p in r["parts"] if p.get("alone")]
    images, seconds = sum(p["images"] for p in train), sum(p["seconds"] for p in train)
    alone = sum(p["images"] * statistics.median(p["alone"]) for p in train)  # the same images at the step-alone speed
    return (f"Training: {100 * sum(p['limit'] for p in train) / seconds:.0f} % of the FLOP limit; the loop runs at "
            f"{100 * alone / seconds:.0f} % of the step alone ({images} images in {seconds:.1f} s against "
            f"{alone:.1f} s), and the step alone reaches {100 * sum(p['limit'] for p in train) / alone:.0f} % of the "
            f"{r['precision']} matmul peak: " + ("the bound is the kernels' own speed on this model's layers."
                                                 if alone / seconds > 0.9
                                                 else "the loop around the step costs the rest."))


def report(results: list[dict], peaks: dict[str, float], argv: list[str], steps: int) -> str:
    lines = ["# Whole runs against their FLOP-limited time", "",
             *header(f"python -m benchmarks runs {' '.join(argv)}"),
             f"- peaks in this sitting (GFLOP/s): matmul fp32 {peaks['matmul_fp32']:.0f}, bf16 "
             f"{peaks['matmul_bf16']:.0f}; 3×3 conv fp32 {peaks['conv_fp32']:.0f}, bf16 {peaks['conv_bf16']:.0f}; "
             f"after the runs: matmul fp32 {peaks['matmul_fp32 after']:.0f}, bf16 {peaks['matmul_bf16 after']:.0f} "
             "(the limits use the first)",
             "- FLOP-limited time = the part's FLOPs (FlopCounterMode) / the matmul peak of the precision the run "
             "trained in; efficiency = FLOP-limited / wall (the target: 85 %)", ""]
    for r in results:
        lines += [f"## {r['model']}: `{r['command']}`", "",
                  f"{r['precision']}, channels_last {str(r['channels_last']).lower()}; {r['flops']['train'] / 1e9:.2f} "
                  f"GFLOP per trained image, {r['flops']['forward'] / 1e9:.2f} per evaluated image"
                  + (f", {r['flops']['stems'] / 1e9:.2f} per image in the stem cache" if r['flops']['stems'] else "")
                  + f"; final test abs_rel {r['abs_rel']:.5f}", "",
                  "| part | images | wall (s) | FLOP-limited (s) | efficiency | step alone (img/s, median, range) "
                  "| in the run (img/s) |", "|---|---:|---:|---:|---:|---:|---:|"]
        for p in r["parts"]:
            limit, alone, seconds = p.get("limit"), p.get("alone"), p["seconds"]
            name = NAMES.get(p["part"], p["part"]) + (f" ×{p['count']}" if p.get("count", 0) > 1 else "")
            cells = [name, str(p.get("images", "")), f"{seconds:.1f}", "" if limit is None else f"{limit:.1f}",
                     f"{100 * limit / seconds:.0f} %" if limit and seconds else "",
                     f"{1 / statistics.median(alone):.1f} ({1 / max(alone):.1f}–{1 / min(alone):.1f})" if alone else "",
                     f"{p['images'] / seconds:.1f}" if p.get("images") else ""]
            lines.append("| " + " | ".join(cells) + " |")
        limit = sum(p.get("limit") or 0 for p in r["parts"])
        lines += [f"| **whole run** | | **{r['wall']:.1f}** | **{limit:.1f}** | **{100 * limit / r['wall']:.0f} %** "
                  "| | |", "",
                  bound(r), ""]
    lines += [f"Step alone: {steps} training steps of the same model, precision, layout and batch size in this process "
              "(Adam, a mean-square loss, two warm-ups first), nothing else around them.", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[2:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog="python -m benchmarks runs", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("overrides", nargs="*", default=["schedule=quick", "loss=rmse"],
                        help="Hydra overrides of every run")
    parser.add_argument("--models", default="pure,transfer", help="comma-separated model options")
    parser.add_argument("--steps", type=int, default=8, help="timed steps of each step-alone measurement")
    parser.add_argument("--out", type=Path, default=REPORT / "runs.md", help="markdown ('-': print only)")
    args = parser.parse_args(argv)
    os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
    allocator.keep_freed_memory()  # the step-alone bound as the runs train (trainer.keep_freed_memory's default)
    results = []
    with tempfile.TemporaryDirectory(prefix="depthbench-runs-") as tmp:
        cache = Path(tmp) / "cache"
        peaks = machine_peaks()
        for name in args.models.split(","):
            cfg = compose_config([f"model={name}", *args.overrides, f"trainer.cache_dir={cache}",
                                  f"data.source.cache_dir={cache}"])
            load_splits(cfg.data, int(cfg.subset), int(cfg.subset_seed))  # frames rendered: once per machine
            (Path(tmp) / name).mkdir()
            try:
                r = one_model(name, args.overrides, Path(tmp) / name, cache)
            except DepthbenchError as e:
                raise SystemExit(str(e)) from None
            tags = r["run"].data.tags
            r["precision"], r["channels_last"] = tags["precision.chosen"], tags["channels_last.chosen"] == "true"
            r["abs_rel"] = r["run"].data.metrics.get("test_m/abs_rel", float("nan"))
            if "pretrained" in cfg.model.net:
                cfg.model.net.pretrained = "none"  # random stems: FLOPs and step times do not depend on the weights
            model = build(cfg.model.net)
            cached = bool(cfg.trainer.cache_features) and has_frozen_stems(model)
            r["flops"] = f = flops_per_image(model, cached)
            peak = peaks[f"matmul_{r['precision']}"] * 1e9
            n_test, evals = int(tags["n_test"]), 0
            for p in r["parts"]:
                if p["part"].startswith("train batch"):
                    p["limit"] = p["images"] * f["train"] / peak
                    x = torch.rand(p["batch"], 3, 228, 304)
                    if cached:
                        with torch.no_grad():
                            x = model.eval().forward_stems(x)
                    p["alone"] = step_alone(build(cfg.model.net).train() if not cached else model.train(), x,
                                            r["precision"] == "bf16", r["channels_last"], args.steps)
                elif p["part"] == "eval":
                    evals = p["count"]
                    p["limit"] = evals * n_test * f["forward"] / peak
                elif p["part"] == "inputs" and cached:
                    p["limit"] = (int(tags["n_train"]) + n_test) * f["stems"] / peak
                else:
                    p["limit"] = None if p["part"] != "other" else 0.0
            print(f"{name}: {r['wall']:.1f} s", file=sys.stderr)
            results.append(r)
        # the same machine, minutes later: a shared VM's speed drifts, and this shows by how much
        after = machine_peaks()
        peaks = {**peaks, **{f"{k} after": v for k, v in after.items()}}
    text = report(results, peaks, argv, args.steps)
    print(text)
    write(text, args.out)

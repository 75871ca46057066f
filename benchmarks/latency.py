"""``python -m benchmarks latency``: inference latency of Models 0, 1 and 2 at the paper's input size.

Each model (Model 0: Eigen et al. 2014's coarse network alone and coarse + fine; Model 1; Model 2 with its stems, as a
user deploys it) is timed by ``evaluate.speed.measure``, the code every run and evaluation logs ``speed/*`` with: the
whole model, eager, eval mode, no_grad, one warm-up and ``--repeats`` timed calls per batch size within ``--budget``
seconds, in fp32, in bf16 autocast, and in the precision and layout ``trainer.precision=auto`` with
``model.channels_last=null`` picks for training on this machine (the probe, on a small batch, in a fresh cache). Model
2's stems are random (``model.net.pretrained=none``): ImageNet weights change its values, not its speed.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

from depthbench import precision
from benchmarks.header import REPORT, csv, header, load, write
from depthbench.config import checked, compose_config
from depthbench.errors import DepthbenchError
from depthbench.evaluate import speed
from depthbench.models import count_parameters
from depthbench.runner import build

__all__ = ["main", "MODELS", "time_model", "report"]

MODELS = {  # --models name: (what the report calls it, its overrides)
    "eigen2014-coarse": ("Model 0, coarse network (Eigen et al. 2014)", ["model=eigen2014", "model.net.stage=coarse"]),
    "eigen2014": ("Model 0, coarse + fine (Eigen et al. 2014)", ["model=eigen2014"]),
    "pure": ("Model 1 (pure)", ["model=pure"]),
    "transfer": ("Model 2 (transfer: stems + head, random stems)", ["model=transfer", "model.net.pretrained=none"]),
}
PROBE_IMAGES = 2  # the auto probe's batch: its gradient check and steps take seconds per model at full size


def _paths(wanted: list[str], c, model, rgb: torch.Tensor) -> list[tuple[str, str, bool, str]]:
    """(label, precision, channels_last, why) of each timed path; ``auto`` asks the probe (``precision.resolve``)."""
    out = []
    for p in wanted:
        if p == "auto":
            tic = time.perf_counter()
            choice = precision.resolve(c.trainer, c.model, torch.device("cpu"), model, rgb[:PROBE_IMAGES])
            why = (f"trainer.precision=auto picks it for training ({time.perf_counter() - tic:.0f} s probe): "
                   f"{choice.why}")
            out.append(("auto", choice.precision, choice.channels_last, why))
        else:
            out.append((p, p, False, f"{p}, plain layout (set by the benchmark)"))
    return out


def time_model(name: str, overrides: list[str], size: tuple[int, int], wanted: list[str], batches: tuple[int, ...],
               repeats: int, budget: float, cache: Path) -> dict:
    """One model's ``speed.Speed`` per path, with its parameter count; a path equal to one timed already is not timed
    again (``same_as``)."""
    cfg = compose_config([*MODELS.get(name, (name, [f"model={name}"]))[1], *overrides, f"trainer.cache_dir={cache}"])
    c = checked(cfg)
    torch.manual_seed(0)
    model = build(c.model.net).eval()
    rgb = torch.randint(0, 256, (max(batches), 3, *size), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    timed: list[dict] = []
    for label, prec, nhwc, why in _paths(wanted, c, model, rgb):
        same = next((t for t in timed if (t["precision"], t["channels_last"]) == (prec, nhwc)), None)
        if same is not None:
            timed.append({**same, "label": label, "why": why, "same_as": same["label"]})
            continue
        s = speed.measure(model, rgb, "cpu", prec, nhwc, why, batches=batches, repeats=repeats, budget=budget)
        timed.append({"label": label, "precision": prec, "channels_last": nhwc, "why": why, "speed": s})
        print(f"{name} {label}: {s.metrics()['speed/ms_per_image_batch1']:.1f} ms/image at batch 1, "
              f"{s.metrics()['speed/images_per_s']:.1f} images/s", file=sys.stderr)
    return {"name": name, "title": MODELS.get(name, (name,))[0], "parameters": count_parameters(model),
            "stems": getattr(model, "backbone_weights", "none"), "paths": timed}


def _spread(values: list[float], digits: int = 1) -> str:
    return f"{statistics.median(values):.{digits}f} ({min(values):.{digits}f}–{max(values):.{digits}f})"


def report(results: list[dict], argv: list[str], size: tuple[int, int], repeats: int, budget: float,
           load_start: str, seconds: float) -> str:
    lines = ["# Inference latency of Models 0, 1 and 2", "",
             *header(f"python -m benchmarks latency {' '.join(argv)}", f"at the start: {load_start}, at the end: "
                     f"{load()}", f", {seconds:.0f} s in all"),
             f"- input {size[0]}×{size[1]} RGB (H×W; the paper's is 228×304), random pixels; output 55×74 depth at the "
             f"paper's size",
             f"- timed by `depthbench.evaluate.speed.measure` (what every run logs as `speed/*`): the whole model "
             f"(Model 2's stems included), eager, eval mode, no_grad; per batch size one warm-up and {repeats} timed "
             f"calls, within {budget:g} s per path (a batch whose warm-up and one call would not fit is not timed)",
             "- ms/image at batch 1 and images/s at the best batch: the fastest call (what runs log), then the median "
             "and range of all timed calls; Model 2's stems are random (`model.net.pretrained=none`): ImageNet weights "
             "change its "
             "values, not its speed", "",
             "| model | parameters | timed in | ms/image, batch 1 | median (range) | images/s, best batch | "
             "median (range) | best batch | batches timed |",
             "|---|---:|---|---:|---:|---:|---:|---:|---|"]
    notes = []
    for r in results:
        for p in r["paths"]:
            s: speed.Speed = p["speed"]
            m = s.metrics()
            best = int(m["speed/best_batch"])
            per_image = [1000 * t for t in s.calls[1]]
            rate = [best / t for t in s.calls[best]]
            shown = "bf16 autocast" if p["precision"] == "bf16" else "fp32"
            shown += ", channels_last" if p["channels_last"] else ""
            label = shown if p["label"] != "auto" else f"auto → {shown}"
            if p.get("same_as"):
                label += f" (the {p['same_as']} row's timing)"
            lines.append(f"| {r['title']} | {r['parameters']:,} | {label} | **{min(per_image):.1f}** | "
                         f"{_spread(per_image)} | **{max(rate):.1f}** | {_spread(rate)} | {best} | "
                         f"{', '.join(map(str, s.calls))}"
                         + (f"; not {', '.join(map(str, s.skipped))} (budget)" if s.skipped else "") + " |")
            if p["label"] == "auto":
                notes.append(f"- {r['title']}, auto: {p['why']}")
    lines += [""]
    if notes:
        lines += ["What `auto` picked, and why (the training probe's answer; inference is timed in it):", "", *notes,
                  ""]
    return "\n".join(lines)


def _size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--resolution {text!r}: give H×W as two integers, e.g. 228x304") from None
    return h, w


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[2:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog="python -m benchmarks latency", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("overrides", nargs="*", default=[], help="Hydra overrides of every model (model.net.*)")
    parser.add_argument("--models", type=csv(), default=list(MODELS), help=f"comma-separated: {', '.join(MODELS)}, or "
                                                                                 f"any model option")
    parser.add_argument("--precisions", default="fp32,bf16,auto", help="comma-separated: fp32, bf16, auto")
    parser.add_argument("--resolution", type=_size, default=(228, 304), help="input H×W (the models' is 228x304)")
    parser.add_argument("--batches", default="1,2,4,8,16", help="batch sizes to time (1 is always timed)")
    parser.add_argument("--repeats", type=int, default=5, help="timed calls per batch size, after one warm-up")
    parser.add_argument("--budget", type=float, default=12.0, help="seconds of timed calls per model and path")
    parser.add_argument("--out", type=Path, default=REPORT / "latency.md", help="markdown ('-': print only)")
    args = parser.parse_args(argv)
    wanted = args.precisions.split(",")
    if bad := [p for p in wanted if p not in ("fp32", "bf16", "auto")]:
        raise SystemExit(f"--precisions {args.precisions}: {', '.join(bad)} is none of fp32, bf16, auto.")
    batches = tuple(sorted({1, *(int(b) for b in args.batches.split(","))}))
    os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
    load_start = load()
    tic = time.perf_counter()
    results = []
    with tempfile.TemporaryDirectory(prefix="depthbench-latency-") as tmp:  # a fresh probe cache: auto is measured
        for name in args.models:
            try:
                results.append(time_model(name, args.overrides, args.resolution, wanted, batches, args.repeats,
                                          args.budget, Path(tmp)))
            except DepthbenchError as e:
                raise SystemExit(str(e)) from None
    text = report(results, argv, args.resolution, args.repeats, args.budget, load_start, time.perf_counter() - tic)
    print(text)
    write(text, args.out)

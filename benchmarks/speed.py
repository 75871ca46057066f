"""Speed of the harness against a textbook PyTorch loop, read against this machine's measured peak.

    python -m benchmarks [speed] [--steps 6 --batch 4 --models pure,transfer --precisions fp32,bf16]

It measures, in one process:

1. the machine: fp32 and bf16 matmul and 3×3 conv throughput (GFLOP/s, best of a few repeats);
2. the harness: ``engine.train`` with the real ``RunTracker`` into a temp SQLite store, configured by
   composing ``conf/`` as a job would. Train images/s come from the run's own ``train/epoch_seconds``
   (one step per epoch; the first epoch is warm-up and dropped); eval images/s from timing
   ``engine.predict`` on the test inputs; the logging share is ``logging_seconds`` / wall;
3. a textbook loop on the same model and images: fp32, ``DataLoader`` over float tensors, the full
   forward (stems included) every step, a synchronous ``mlflow.log_metric`` per step.

FLOPs per image are counted by ``depthbench.sweep.flops.train_flops``.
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
from hydra.utils import instantiate
from torch.utils.data import DataLoader, TensorDataset

from depthbench import engine, tracking
from benchmarks.header import REPORT, csv, fmt, header, load, write
from depthbench.config import checked, compose_config
from depthbench.data import load_splits
from depthbench.data.preprocess import normalize_depth
from depthbench.sweep.flops import machine_peaks, train_flops
from depthbench.models import has_frozen_stems
from depthbench.runner import build, fast_path

__all__ = ["main", "speed", "peak_target"]

QUIET = ["trainer.snapshot_images=2"]


# -- one configuration, the harness's way and the textbook way ----------------------------------
def _bench_cfg(model: str, precision: str, cache: bool, layout: bool | None, compiled: bool, args):
    steps = args.bf16_steps if precision == "bf16" else args.steps  # auto picks bf16 only where it is fast
    overrides = [*args.overrides, f"model={model}", f"trainer.precision={precision}",
                 f"trainer.cache_features={str(cache).lower()}",
                 f"trainer.compile={str(compiled).lower()}", "schedule=constant",
                 f"schedule.phases=[{{start:0,end:{steps + 1},lr:1e-3,batch_size:{args.batch}}}]",
                 "schedule.snapshot_epochs=[]",
                 f"subset={args.batch}", f"data.test_limit={args.test_images}", "trainer.eval_every=1000000",
                 f"trainer.eval_batch_size={args.batch * 2}", *QUIET]
    if layout is not None:
        overrides.append(f"model.channels_last={str(layout).lower()}")
    cfg = compose_config(overrides)
    if "pretrained" in cfg.model.net:
        cfg.model.net.pretrained = "none"  # random stems: speed does not depend on the weights, and no download
    return cfg


def harness(cfg, store: str, data) -> dict:
    """One short ``engine.train`` run (one step per epoch) into ``store``, then a timed evaluation pass."""
    _, train_set, test_set = data
    c = checked(cfg)
    torch.manual_seed(0)
    model, loss_fn = build(c.model.net), build(c.loss.fn)
    s, _ = fast_path(c, model, train_set, c.subset)
    tic = time.perf_counter()
    with tracking.RunTracker(store, "bench", "bench") as tracker:
        engine.train(model, loss_fn, train_set, test_set, cfg=c, machine=s,
                     optimizer_factory=instantiate(c.trainer.optimizer), tracker=tracker)
    wall = time.perf_counter() - tic
    epochs = tracking.history.series(store, tracker.run_id, "train/epoch_seconds")
    tic = time.perf_counter()
    plain, _, test_x = engine.training_inputs(model, train_set, test_set, c.trainer, s)
    setup = time.perf_counter() - tic
    # counted on the eager fp32 forward (bf16 runs cache their stem features in bf16)
    fwd, step = train_flops(plain, model, engine.as_input(test_x[:1], s.device).float())
    forward = engine.fast_forward(plain, model, s, c.trainer.compile)
    # warm-up (and compilation, with trainer.compile)
    engine.predict(forward, model, test_x, s, c.trainer.eval_batch_size)
    tic = time.perf_counter()
    engine.predict(forward, model, test_x, s, c.trainer.eval_batch_size)
    eval_s = time.perf_counter() - tic
    cached = c.trainer.cache_features and has_frozen_stems(model)
    return {"precision": s.precision, "channels_last": s.channels_last,
            "train": len(train_set) * len(epochs[1:]) / sum(epochs[1:]), "eval": len(test_set) / eval_s,
            "logging": tracker.logging_seconds / wall, "wall": wall, "fwd_flops": fwd, "step_flops": step,
            "cache_s": setup / (len(train_set) + len(test_set)) if cached else None}


def textbook(cfg, store: str, data) -> dict:
    """The loop a tutorial writes: fp32, a DataLoader over float tensors, log_metric every step."""
    _, train_set, test_set = data
    device = engine.resolve_device(cfg.trainer.device)
    torch.manual_seed(0)
    model, loss_fn = build(cfg.model.net).to(device), build(cfg.loss.fn)
    target = normalize_depth(train_set.depth("raw"), cfg.data.depth_norm, cfg.data.max_depth)[0]
    train_loader = DataLoader(TensorDataset(train_set.rgb.float() / 255, target), batch_size=len(train_set),
                              shuffle=True)
    test_loader = DataLoader(TensorDataset(test_set.rgb.float() / 255), batch_size=len(train_set) * 2)
    optimizer = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-3)
    times, step = [], 0
    with tracking.fluent.fluent_run(store, "bench-textbook") as log_metric:  # the tutorial's mlflow.log_metric
        model.train()
        for _ in range(int(cfg.schedule.phases[0].end)):
            tic = time.perf_counter()
            for x, y in train_loader:
                x, y = x.to(device), y.to(device)
                loss = loss_fn(model(x), y)
                optimizer.zero_grad()
                loss.backward()
                optimizer.step()
                step += 1
                log_metric("loss", loss.item(), step=step)  # .item() waits for the device: the step is timed whole
            times.append(time.perf_counter() - tic)
    model.eval()
    with torch.no_grad():
        for (x,) in test_loader:  # warm-up
            model(x.to(device))
        tic = time.perf_counter()
        for (x,) in test_loader:
            model(x.to(device)).cpu()
        eval_s = time.perf_counter() - tic
    fwd, step_flops = train_flops(model, model, test_set.rgb[:1].float().to(device) / 255)
    return {"train": len(train_set) * len(times[1:]) / sum(times[1:]), "eval": len(test_set) / eval_s,
            "logging": None, "fwd_flops": fwd, "step_flops": step_flops, "cache_s": None}


def logging_cost(store: str, steps: int = 200, flush_every: int = 8) -> dict[str, float]:
    """Seconds of MLflow logging per train step: the harness's tracker (4 values a step, one ``log_batch`` per
    ``flush_every`` steps) vs the textbook's ``mlflow.log_metric``. The engine flushes at an epoch's end if 5 s
    have passed: at most once per 8 steps in the paper's first phase (32 images, batch 4)."""
    values = {"train/loss": 0.5, "train/lr": 1e-3, "train/batch_size": 4, "train/epoch": 0}
    with tracking.RunTracker(store, "bench", "logging") as tracker:
        tic = time.perf_counter()
        for step in range(steps):
            tracker.log_metrics(values, step=step)
            if (step + 1) % flush_every == 0:
                tracker.flush(force=True)
        tracker.flush(force=True)
        harness = (time.perf_counter() - tic) / steps
    with tracking.fluent.fluent_run(store, "bench-textbook") as log_metric:
        tic = time.perf_counter()
        for step in range(steps):
            log_metric("loss", 0.5, step=step)
        textbook = (time.perf_counter() - tic) / steps
    return {"harness": harness, "textbook": textbook}


# -- the report ----------------------------------------------------------------------------------




def speed(args) -> str:
    command = "python -m benchmarks speed " + " ".join(args.argv)
    lines = ["# Benchmark: harness vs textbook loop", "", *header(command, f"at the start: {load()}")]
    print("\n".join(lines), flush=True)
    peaks = machine_peaks(args.peak_reps, args.peak_size, engine.resolve_device(args.device or "auto"))
    rows, targets, fp32_rows, bf16_rows = [], [], {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        store = f"sqlite:///{tmp}/mlflow.db"
        logging = logging_cost(store, args.logging_steps)
        for model in args.models:
            base = _bench_cfg(model, "fp32", True, None, False, args)
            data = load_splits(base.data, int(base.subset), int(base.subset_seed))
            # the default (precision and layout chosen by the probe on this machine), then the paths it chooses among
            variants = [("auto", True, None, False), ("fp32", True, None, False)]
            config_layout = base.model.get("channels_last")
            if config_layout is None:  # the layout the precision probe picks for fp32 on this machine
                s, _ = fast_path(checked(base), build(base.model.net), data[1], int(base.subset))
                config_layout = s.channels_last
            if "fp32" in args.precisions:
                # the other layout: the YAML choice's evidence
                variants.append(("fp32", True, not config_layout, False))
                if has_frozen_stems(build(base.model.net)):
                    variants.append(("fp32", False, None, False))  # frozen stems recomputed every step
                if args.compile:
                    variants.append(("fp32", True, None, True))
            else:
                variants = variants[:1]
            if model in args.bf16_models:
                variants += [(p, True, None, False) for p in args.precisions if p != "fp32"]
            runs = {"textbook": [], **{v: [] for v in variants}}
            for r in range(args.repeats):  # interleaved: drifting load hits every variant alike
                runs["textbook"].append(textbook(base, store, data))
                print(f"{model} textbook fp32: {runs['textbook'][-1]['train']:.2f} train img/s", flush=True)
                for v in variants:
                    precision, cache, layout, compiled = v
                    out = harness(_bench_cfg(model, precision, cache, layout, compiled, args), store, data)
                    runs[v].append(out)
                    print(f"{model} harness {v}: {out['train']:.2f} train img/s", flush=True)
            tb = _median(runs["textbook"])
            rows.append(_row(model, "textbook loop", "fp32", "every step", False, False, tb, tb, peaks))
            for (precision, cache, layout, compiled) in variants:
                h = _median(runs[(precision, cache, layout, compiled)])
                uses_cache = h["cache_s"] is not None
                shown = f"auto → {h['precision']}" if precision == "auto" else precision
                rows.append(_row(model, "harness", shown, "cached" if uses_cache else "every step", h["channels_last"],
                                 compiled, h, tb, peaks))
                if (precision, cache, compiled, layout) == ("auto", True, False, None):  # what a user's run gets
                    targets.append((model, h, tb, uses_cache, logging))
                if (precision, cache, compiled, layout) == ("fp32", True, False, None):
                    fp32_rows[model] = h
                if (precision, cache, compiled, layout) == ("bf16", True, False, None):
                    bf16_rows[model] = h
    lines += ["", "## Machine peak (measured)", "",
              "| kernel | fp32 GFLOP/s | bf16 GFLOP/s |", "|---|---:|---:|",
              f"| matmul {args.peak_size}³ | {peaks['matmul_fp32']:.1f} | {peaks['matmul_bf16']:.1f} |",
              f"| conv 3×3 {max(args.peak_size // 8, 1)}→{max(args.peak_size // 8, 1)} ch, 57×76 | "
              f"{peaks['conv_fp32']:.1f} | {peaks['conv_bf16']:.1f} |",
              "", f"MLflow logging per train step (in the same store): harness tracker "
              f"{1e3 * logging['harness']:.2f} ms (4 values, one log_batch per 8 steps: the engine's most frequent "
              f"flush in the paper's first phase), textbook "
              f"`mlflow.log_metric` {1e3 * logging['textbook']:.2f} ms.",
              "", f"## Throughput ({args.steps} timed steps (bf16: {args.bf16_steps}) of batch {args.batch} after one "
              f"warm-up step; "
              f"eval over {args.test_images} test images; median of {args.repeats} interleaved repeat(s))", "",
              "| model | path | precision | stems | layout | compile | train img/s | eval img/s | fwd GFLOP/img "
              "| train GFLOP/img | train GFLOP/s | % fp32 matmul | % bf16 matmul | × textbook | MLflow share "
              "| stem cache s/img |", "|---|---|---|---|---|---|" + "---:|" * 10, *rows,
              "", "FLOPs: 2·MACs of every Conv2d/Linear from forward hooks; a train step counts 3× forward for "
              "layers with trainable weights, 1× for frozen layers run every step, 0 for cached stems. "
              "\"stems: cached\" trains on frozen-stem features computed once per image (trainer.cache_features); "
              "their one-off cost is the last column. MLflow share: the tracker's logging_seconds / wall of the "
              "whole short run (its fixed costs — run creation, final metrics, a prediction grid — weigh more "
              "here than in a real run of thousands of steps).", "", "## Targets", "",
              *_targets(targets, fp32_rows, bf16_rows, peaks, args), ""]
    lines.insert(4, f"- load average at the end: {load()}")
    text = "\n".join(lines)
    print(text)
    return text


def _median(outs: list[dict]) -> dict:
    return {k: statistics.median(o[k] for o in outs) if isinstance(outs[0][k], (int, float)) else outs[0][k]
            for k in outs[0]}


def _row(model, path, precision, stems, layout, compiled, r, tb, peaks) -> str:
    gflops = r["step_flops"] * r["train"] / 1e9
    return (f"| {model} | {path} | {precision} | {stems} | {'channels_last' if layout else 'contiguous'} "
            f"| {'yes' if compiled else 'no'} | {r['train']:.2f} | {r['eval']:.2f} | {r['fwd_flops'] / 1e9:.2f} "
            f"| {r['step_flops'] / 1e9:.2f} | {gflops:.1f} | {fmt(gflops / peaks['matmul_fp32'], '.0f', True)} "
            f"| {fmt(gflops / peaks['matmul_bf16'], '.0f', True)} | {r['train'] / tb['train']:.2f}× "
            f"| {fmt(r['logging'], '.2f', True)} | {fmt(r['cache_s'], '.3f')} |")


def peak_target(model: str, gflops: dict[str, float | None], peaks: dict[str, float], want: float = 0.5) -> str:
    """The "train step at ≥ 50 % of the bf16 peak" target: the harness's *bf16* train GFLOP/s over the bf16
    matmul peak. It means something only where bf16 is the machine's fast path (a bf16 peak above fp32's,
    as with AMX); elsewhere the line says so. fp32 is always read against the fp32 peak beside it."""
    fp32_peak, bf16_peak = peaks["matmul_fp32"], peaks["matmul_bf16"]
    fp32 = gflops.get("fp32")
    fp32_part = (f"fp32 trains at {fp32:.1f} GFLOP/s, {100 * fp32 / fp32_peak:.0f} % of the fp32 matmul peak "
                 f"({fp32_peak:.1f})" if fp32 is not None else "fp32 not measured")
    head = f"- {model}: train step ≥ {100 * want:.0f} % of the bf16 matmul peak"
    if bf16_peak <= fp32_peak:
        return (f"{head} — not applicable on this machine: its bf16 peak ({bf16_peak:.1f} GFLOP/s) is not above "
                f"fp32's ({fp32_peak:.1f}), so bf16 is not its fast path (no AMX or equivalent); {fp32_part}.")
    bf16 = gflops.get("bf16")
    if bf16 is None:
        return f"{head} — not measured: no bf16 row for {model} (add --bf16-models {model}); {fp32_part}."
    frac = bf16 / bf16_peak
    return (f"{head}: bf16 at {bf16:.1f} GFLOP/s, {100 * frac:.0f} % of {bf16_peak:.1f} — "
            f"{'reached' if frac >= want else 'missed'}; {fp32_part}.")


def _targets(targets, fp32_rows, bf16_rows, peaks, args) -> list[str]:
    """Each target against the measured numbers of the model's default configuration (its layout, cache on)."""
    def gflops(r):
        return r["step_flops"] * r["train"] / 1e9 if r is not None else None

    out = []
    for model, h, tb, cached, logging in targets:
        ratio, want = h["train"] / tb["train"], 6 if cached else 3
        # with both loops equally efficient, the speed-up cannot exceed the FLOP ratio of their steps
        bound = tb["step_flops"] / h["step_flops"]
        gain = peaks["matmul_bf16"] / peaks["matmul_fp32"]
        out.append(f"- {model}: harness (default `trainer.precision=auto`, which chose {h['precision']}) {ratio:.2f}× "
                   f"the textbook fp32 loop's train images/s (target ≥ {want}×: "
                   f"{'reached' if ratio >= want else 'missed'}); the textbook step costs {bound:.2f}× the harness "
                   f"step's FLOPs, the rest must come from FLOP/s: this machine's bf16 matmul peak is {gain:.1f}× its "
                   f"fp32 peak ({'≥' if gain >= 4 else 'under'} the 4× the target assumes of an AMX CPU).")
        out.append(peak_target(model, {"fp32": gflops(fp32_rows.get(model)), "bf16": gflops(bf16_rows.get(model))},
                               peaks))
        per_step = logging["harness"] * h["train"] / args.batch  # logging seconds / train seconds of one step
        out.append(f"- {model}: MLflow logging {100 * per_step:.2f} % of a train step's time (target ≤ 2 %: "
                   f"{'reached' if per_step <= 0.02 else 'missed'}); of this short run's whole wall time "
                   f"({h['wall']:.1f} s, fixed costs included) {100 * h['logging']:.2f} % "
                   f"({'reached' if h['logging'] <= 0.02 else 'missed'}).")
    return out


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    sp = argparse.ArgumentParser(prog="python -m benchmarks speed", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    sp.add_argument("overrides", nargs="*", help="Hydra overrides for every configuration (e.g. model.net.width=8)")
    sp.add_argument("--steps", type=int, default=6, help="timed fp32 train steps per configuration (after 1 warm-up)")
    sp.add_argument("--bf16-steps", type=int, default=1, help="timed bf16 steps (bf16 is ~10x slower without AMX)")
    sp.add_argument("--batch", type=int, default=4, help="train batch size (the paper's first phase: 4)")
    sp.add_argument("--test-images", type=int, default=8, help="images in each timed evaluation pass")
    sp.add_argument("--models", type=csv(), default=["pure", "transfer"])
    sp.add_argument("--precisions", type=csv(), default=["fp32", "bf16"])
    sp.add_argument("--bf16-models", type=csv(), default=["pure"],
                    help="models with bf16 rows: without AMX, bf16 runs the transfer stems at <1 GFLOP/s (tens of "
                         "minutes)")
    sp.add_argument("--compile", action="store_true", help="add a trainer.compile=true row per model (slow to compile)")
    sp.add_argument("--repeats", type=int, default=1, help="interleaved repeats; the table shows medians")
    sp.add_argument("--peak-reps", type=int, default=3)
    sp.add_argument("--logging-steps", type=int, default=200, help="steps of the MLflow logging-cost measurement")
    sp.add_argument("--peak-size", type=int, default=1024, help="matmul size n of the n×n×n peak measurement")
    sp.add_argument("--device", default=None,
                    help="trainer.device for every run: cpu, cuda (default: the config's auto)")
    sp.add_argument("--out", type=Path, default=REPORT / "README.md",
                    help="markdown report, relative to the current folder ('-': print only)")
    args = sp.parse_args(argv)
    args.argv = argv  # the header's command: what was asked, however main was called
    if args.device:
        args.overrides = [*args.overrides, f"trainer.device={args.device}"]
    os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
    os.environ.setdefault("TQDM_DISABLE", "1")
    write(speed(args), args.out)

"""bf16 against fp32: final test metrics over seeds, paired by seed (opt-in: minutes to hours).

    python -m benchmarks precision [hydra overrides] [--models pure,transfer --seeds 0,1,2 --store URI]

Each (model, seed) is trained in both precisions (or found FINISHED in ``--store``) and bf16 − fp32 is compared
paired by seed, with the smallest difference the seeds can detect.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

from omegaconf import OmegaConf

from depthbench import tracking
from benchmarks.header import REPORT, csv, header, load, write
from depthbench.config import compose_config

__all__ = ["main", "precision_check", "paired_summary"]

METRICS = ("test_norm/abs_rel", "test_norm/rmse", "test_norm/delta1")


def paired_summary(fp32: list[float], bf16: list[float], level: float = 0.95, power: float = 0.8) -> dict:
    """bf16 − fp32 paired by seed (same init and batch order: only the rounding differs), with its t interval
    and the minimum detectable difference: the true |Δ| a two-sided paired t-test at ``1 - level`` finds with
    probability ``power``, (t_{1-α/2, n-1} + t_{power, n-1}) · sd(Δ) / √n."""
    from scipy import stats

    diffs = [b - a for a, b in zip(fp32, bf16, strict=True)]
    n = len(diffs)
    if n < 2:
        raise ValueError("a paired comparison needs at least 2 seeds")
    sd = statistics.stdev(diffs)
    se, t = sd / n ** 0.5, stats.t.ppf((1 + level) / 2, n - 1)
    mean = statistics.mean(diffs)
    return {"n": n, "delta": mean, "sd": sd, "lo": mean - t * se, "hi": mean + t * se,
            "mdd": (t + stats.t.ppf(power, n - 1)) * se}


def _finished(store: str, model: str, precision: str, seed: int, overrides: list[str]):
    """The final test metrics of a FINISHED run of (model, precision, seed) and the overrides in ``store``, if any."""
    cfg = compose_config([*overrides, f"model={model}"])
    where = [f"params.model = '{model}'", f"params.`trainer.precision` = '{precision}'",
             f"params.`trainer.seed` = '{seed}'",
             f"params.schedule = '{cfg.schedule.name}'", f"params.subset = '{cfg.subset}'",
             "attributes.status = 'FINISHED'"]
    phases = tracking.flatten({"p": OmegaConf.to_container(cfg.schedule.phases)})["p"]  # as the runs logged them
    runs = [r for r in tracking.search_runs(store, "depthbench", " and ".join(where),
                                            order_by=["attributes.end_time DESC"])
            if r.data.params.get("schedule.phases") == phases]
    if not runs:
        return None
    r = runs[0]
    return {**{k: tracking.logged_value(v) for k, v in r.data.metrics.items()}, "run_id": r.info.run_id,
            "seconds": (r.info.end_time - r.info.start_time) / 1000,
            "commit": r.data.tags.get("mlflow.source.git.commit", "unknown")[:10]}


def precision_check(args) -> str:
    """For each model, every (seed, precision) trained with ``runner.run`` (or found FINISHED in ``--store``), and
    bf16 − fp32 compared paired by seed: same init and batch order, only the rounding differs."""
    from depthbench.runner import run

    lines = ["# bf16 vs fp32: final test metrics over seeds", "",
             *header("python -m benchmarks precision " + " ".join(args.argv), f"at the start: {load()}"),
             f"- runs: `python -m depthbench model=M {' '.join(args.overrides)} trainer.precision=P trainer.seed=S` "
             f"for M in {', '.join(args.models)}, P in fp32, bf16 and S in {', '.join(map(str, args.seeds))}; store "
             f"`{args.store or 'a temporary one'}` (FINISHED runs of the same configuration found there are reused)",
             ""]
    with tempfile.TemporaryDirectory() as tmp:
        store = args.store or f"sqlite:///{tmp}/mlflow.db"
        for model in args.models:
            results = {p: [] for p in ("fp32", "bf16")}
            for seed in args.seeds:
                for precision in results:  # interleaved, so load drift affects both alike
                    final = _finished(store, model, precision, seed, args.overrides)
                    if final is None:
                        cfg = compose_config([*args.overrides, f"model={model}", f"trainer.precision={precision}",
                                              f"trainer.seed={seed}"])
                        cfg.tracking.uri = store
                        tic = time.perf_counter()
                        final = {**run(cfg), "seconds": time.perf_counter() - tic,
                                 "commit": tracking.git_info()["mlflow.source.git.commit"][:10]}
                    results[precision].append(final)
                    print(f"{model} {precision} seed {seed}: " + ", ".join(f"{k} {final[k]:.4f}" for k in METRICS)
                          + f" ({final['seconds']:.0f} s, run {final['run_id']})", flush=True)
            lines += _precision_table(model, results, args)
    text = "\n".join(lines)
    print(text)
    return text


def _precision_table(model: str, results: dict[str, list[dict]], args) -> list[str]:
    """One model's comparison: "agrees within seed spread" when |mean Δ| ≤ the sd of fp32's metric over seeds."""
    lines = [f"## {model}", "",
             "| metric | fp32 mean ± sd over seeds | bf16 mean ± sd | Δ (bf16 − fp32, paired by seed) | sd of Δ "
             f"| 95 % interval | detectable Δ (80 % power) | within seed spread | sees a Δ of {args.matters:g} |",
             "|---|---:|---:|---:|---:|---|---:|---|---|"]
    for k in METRICS:
        a, b = [r[k] for r in results["fp32"]], [r[k] for r in results["bf16"]]
        p, spread = paired_summary(a, b), statistics.stdev(a)
        lines.append(f"| {k} | {statistics.mean(a):.4f} ± {spread:.4f} | {statistics.mean(b):.4f} ± "
                     f"{statistics.stdev(b):.4f} | {p['delta']:+.4f} | {p['sd']:.4f} | [{p['lo']:+.4f}, "
                     f"{p['hi']:+.4f}] | {p['mdd']:.4f} | {'yes' if abs(p['delta']) <= spread else 'no'} "
                     f"| {'yes' if p['mdd'] <= args.matters else 'no: add seeds'} |")
    secs = {p: statistics.mean(r["seconds"] for r in rs) for p, rs in results.items()}
    commits = sorted({r["commit"] for rs in results.values() for r in rs})
    return [*lines, "", f"Trained at commit {', '.join(f'`{c}`' for c in commits)}. "
            f"Mean run time: fp32 {secs['fp32']:.0f} s, bf16 {secs['bf16']:.0f} s (as the runs ran: a busy "
            "machine inflates both). Pairing by seed removes the seed-to-seed spread, which dwarfs a rounding effect; "
            "\"detectable Δ\" is the true difference a paired t-test at 5 % finds 80 % of the time with these seeds.",
            "",
            "| seed | " + " | ".join(f"{k} fp32 | bf16" for k in METRICS) + " | runs (fp32, bf16) |",
            "|---|" + "---:|" * (2 * len(METRICS)) + "---|",
            *(f"| {seed} | " + " | ".join(f"{results['fp32'][i][k]:.4f} | {results['bf16'][i][k]:.4f}" for k in METRICS)
              + f" | `{results['fp32'][i]['run_id'][:8]}`, `{results['bf16'][i]['run_id'][:8]}` |"
              for i, seed in enumerate(args.seeds)), ""]


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[2:] if argv is None else argv)
    pp = argparse.ArgumentParser(prog="python -m benchmarks precision", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    pp.add_argument("overrides", nargs="*", default=["schedule=quick"],
                    help="Hydra overrides of each run (default: schedule=quick, the README's quick sweep)")
    pp.add_argument("--models", type=csv(), default=["pure", "transfer"])
    pp.add_argument("--store", default=None, help="MLflow store to train into and reuse FINISHED runs from "
                    "(e.g. sqlite:////abs/path/mlflow.db of a -m sweep over trainer.precision and trainer.seed)")
    pp.add_argument("--seeds", type=csv(int), default=[0, 1, 2],
                    help="paired seeds (the table says the smallest true |Δ| they detect at 80 %% power)")
    pp.add_argument("--matters", type=float, default=0.01,
                    help="the smallest difference that would matter (Abs Rel, normalised RMSE, δ1): is it detectable?")
    pp.add_argument("--out", type=Path, default=REPORT / "precision.md",
                    help="markdown report, relative to the current folder ('-': print only)")
    args = pp.parse_args(argv)
    args.argv = argv  # the header's command
    os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
    os.environ.setdefault("TQDM_DISABLE", "1")
    write(precision_check(args), args.out)

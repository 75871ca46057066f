"""Expected CPU time of every study in sweeps/: each job's training and test images × measured seconds per image.

    python scripts/study_cost.py                     # sweeps/README.md's jobs, CPU times and PFLOP
    python scripts/study_cost.py --readme            # and write them into its table (depthbench.studies)
    python scripts/study_cost.py --train pure=0.03 --train transfer=0.09 --train finetuned=0.3
    python scripts/study_cost.py --count             # the GFLOP per image the table uses, counted again

Also each study's floating-point work (PFLOP, from the per-image counts TRAIN_GFLOP / EVAL_GFLOP; ``--count``), which
a GPU's measured throughput turns into time. Each job is composed as the sweep will launch it
(``depthbench.sweep.job_overrides``). Training images = Σ over phases of epochs × subset; test images =
evaluations (every eval_every epochs, each snapshot, the end) × the test split. A test image costs
``EVAL_RATIO`` of a training image (forward only: the ratio of eval to train images/s in
reports/bench/README.md). Fixed costs per run (start-up, probes, frozen-stem cache, logged models: seconds
to a minute) are left out of the Xeon's numbers; they are small next to hours. A model option measured
nowhere (a newcomer's) is estimated from its own FLOP count (a train step's, as the benchmark counts it), at pure's measured
seconds per GFLOP on each machine (marked * in the table).
"""
from __future__ import annotations

import argparse

import torch

from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.utils import instantiate

import depthbench.schema  # noqa: F401  registers the schemas before Hydra composes
from depthbench.bench.training import train_flops
from depthbench.config import CONF_DIR
from depthbench.runner import build
from depthbench.search.sweeper import studies
from depthbench.studies import README, names, row, with_table
from depthbench.sweep import is_basic, job_overrides

# Train seconds per image, where they come from: sweeps/README.md. EPYC: whole runs' wall time
# (reports/quick-2x2-synthetic/README.md), their evaluations taken out at EVAL_RATIO (fixed costs stay in);
# fine-tuned there was not measured: the frozen-stem time scaled by the FLOP ratio. Xeon: the harness's
# `auto` rows of reports/bench/README.md (pure 9.40, transfer with cached stems 7.65 train img/s; steps only, no
# fixed costs); fine-tuned: transfer's scaled by the FLOP ratio (not measured).
# Model 0 (eigen2014, fp32: not bf16-checked): an Adam step of batch 4 timed beside pure's on the Xeon (fp32,
# 2 threads, best of 5; `python scripts/step_time.py pure eigen2014`): 0.824 s vs 0.529 s; the EPYC's is
# pure's scaled by that ratio (not measured there).
FINETUNED_FLOPS = 128.55 / 43.31  # fine-tuned over frozen-stem train GFLOP per image (TRAIN_GFLOP)
MACHINES = {
    "2-core AMD EPYC, fp32": {"pure": 0.266, "transfer": 0.632, "finetuned": 0.632 * FINETUNED_FLOPS,
                              "eigen2014": 0.266 * 0.824 / 0.529},
    "2-core Intel Xeon (AMX), precision=auto": {"pure": 1 / 9.40, "transfer": 1 / 7.65,
                                                "finetuned": FINETUNED_FLOPS / 7.65, "eigen2014": 0.824 / 4},
}
EVAL_RATIO = {"pure": 0.27, "transfer": 0.34, "finetuned": 0.34, "eigen2014": 0.33}  # eval/train s per image, reports/bench/README.md (eigen2014: assumed, forward ≈ 1/3 of a step)
# GFLOP per image at 228×304, as the benchmark counts them (depthbench.bench.training.train_flops: torch's
# FlopCounterMode over the forward, and over a step's forward and autograd backward): frozen stems cost nothing in
# transfer's step and evaluation (cached features), fine-tuned stems are trained too. Eval: the forward.
TRAIN_GFLOP = {"pure": 17.77, "transfer": 43.31, "finetuned": 128.55, "eigen2014": 12.40}
EVAL_GFLOP = {"pure": 5.96, "transfer": 16.57, "finetuned": 43.04, "eigen2014": 4.39}
ESTIMATED: dict[str, tuple[float, float]] = {}  # (train, eval) GFLOP per image of the variants measured nowhere


def counted_gflop(cfg) -> tuple[float, float]:
    """(train step, forward) GFLOP of one image through ``cfg``'s model, counted as TRAIN_GFLOP's are."""
    model = build(cfg.model.net)
    fwd, step = train_flops(model, model, torch.rand(1, 3, *cfg.data.input_size))
    return step / 1e9, fwd / 1e9


VARIANTS = {"pure": ["model=pure"], "transfer": ["model=transfer"],
            "finetuned": ["model=transfer", "model.net.freeze_backbone=false"], "eigen2014": ["model=eigen2014"]}


def count_table() -> None:
    """TRAIN_GFLOP and EVAL_GFLOP counted again (``--count``): transfer's through its cached stems' features."""
    from depthbench.config import compose_config

    print("| variant | train GFLOP per image (table / counted) | eval GFLOP (table / counted) |\n|---|---:|---:|")
    for v, overrides in VARIANTS.items():
        cfg = compose_config(overrides)
        if "pretrained" in cfg.model.net:
            cfg.model.net.pretrained = "none"  # random stems: the count does not depend on the weights
        model, x = build(cfg.model.net), torch.rand(1, 3, *cfg.data.input_size)
        if v == "transfer":
            with torch.no_grad():
                stems = model.forward_stems(x)
            fwd, step = train_flops(model.forward_from_stems, model, stems)
        else:
            fwd, step = train_flops(model, model, x)
        print(f"| {v} | {TRAIN_GFLOP[v]:.2f} / {step / 1e9:.2f} | {EVAL_GFLOP[v]:.2f} / {fwd / 1e9:.2f} |")


def gflop(v: str) -> tuple[float, float]:
    """(train, eval) GFLOP per image: from the table, or counted for a newcomer's model."""
    return (TRAIN_GFLOP[v], EVAL_GFLOP[v]) if v in TRAIN_GFLOP else ESTIMATED[v]


def train_seconds(machine: dict[str, float], v: str) -> float:
    return machine[v] if v in machine else machine["pure"] / TRAIN_GFLOP["pure"] * gflop(v)[0]


def variant(cfg) -> str:
    if cfg.model.name != "transfer":
        return cfg.model.name
    return "transfer" if cfg.model.net.freeze_backbone else "finetuned"


def job_images(cfg) -> tuple[int, int]:
    """(training images, test images) one job processes."""
    phases, end = cfg.schedule.phases, cfg.schedule.phases[-1].end
    train = sum((p.end - p.start) * cfg.subset for p in phases)
    every = cfg.trainer.eval_every
    evals = {e for e in range(1, end + 1) if e % every == 0} | {e for e in cfg.schedule.snapshot_epochs if e <= end} | {end}
    n_test = instantiate(cfg.data.source).size("test")
    if cfg.data.get("test_limit"):
        n_test = min(n_test, cfg.data.test_limit)
    return train, len(evals) * n_test


def study_images(study: str) -> tuple[int, dict[str, tuple[int, int]]]:
    """(jobs, {model variant: (training images, test images)}) of the whole study."""
    sweep = compose("config", overrides=[f"experiment={study}"], return_hydra_config=True)
    loader, by = GlobalHydra.instance().config_loader(), {}
    # a search: each trial of each study trains subset × epochs images whatever values it draws (an upper bound: a
    # pruned trial stops early)
    jobs = job_overrides(sweep) if is_basic(sweep) else [
        [*sweep.hydra.overrides.task, *(f"{k}={v}" for k, v in apart.items())]
        for _, apart in studies(sweep.hydra.sweeper.study_name, sweep.hydra.sweeper.get("per"))
        for _ in range(sweep.hydra.sweeper.n_trials)]
    for job in jobs:
        cfg = loader.load_sweep_config(sweep, list(job))
        train, test = job_images(cfg)
        if variant(cfg) not in TRAIN_GFLOP and variant(cfg) not in ESTIMATED:
            ESTIMATED[variant(cfg)] = counted_gflop(cfg)
        a, b = by.get(variant(cfg), (0, 0))
        by[variant(cfg)] = (a + train, b + test)
    return len(jobs), by


def seconds(by: dict[str, tuple[int, int]], train_s: dict[str, float]) -> float:
    return sum(train_seconds(train_s, v) * (train + EVAL_RATIO.get(v, EVAL_RATIO["pure"]) * test)
               for v, (train, test) in by.items())


def human(seconds: float) -> str:
    hours = seconds / 3600
    return f"{seconds / 60:.0f} min" if hours < 1 else f"{hours:.1f} h" if hours < 48 else f"{hours / 24:.1f} days"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--train", action="append", default=[], metavar="VARIANT=S",
                    help="your machine's train seconds per image for pure / transfer (frozen stems) / finetuned: "
                         "one more column")
    ap.add_argument("--readme", action="store_true", help="write sweeps/README.md's table: each study's header, "
                                                          "command, jobs, EPYC and Xeon times and PFLOP")
    ap.add_argument("--count", action="store_true", help="count TRAIN_GFLOP and EVAL_GFLOP again and print them")
    args = ap.parse_args()
    if args.count:
        count_table()
        return
    machines = dict(MACHINES)
    if args.train:
        machines["given"] = {**MACHINES["2-core AMD EPYC, fp32"], **{k: float(v) for k, v in (a.split("=") for a in args.train)}}
    rows = {}
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        print(f"| study | jobs | train / test images | PFLOP | {' | '.join(machines)} |")
        print(f"|---|---:|---|---:|{'---:|' * len(machines)}")
        for study in names():
            n, by = study_images(study)
            images = ", ".join(f"{v}{'*' * (v in ESTIMATED)} {t:,} / {e:,}" for v, (t, e) in sorted(by.items()))
            pflop = sum(gflop(v)[0] * t + gflop(v)[1] * e for v, (t, e) in by.items()) / 1e6
            print(f"| `{study}` | {n} | {images} | {pflop:.1f} | "
                  f"{' | '.join(human(seconds(by, m)) for m in machines.values())} |")
            rows[study] = row(study, n, " · ".join(human(seconds(by, m)) for m in MACHINES.values()),
                              f"not measured; {pflop:.1f} PFLOP")
    if ESTIMATED:
        counted = ", ".join(f"{v} {e:.2f} GFLOP forward, {t:.2f} a train step" for v, (t, e) in sorted(ESTIMATED.items()))
        print(f"\n\\* measured nowhere: {counted}, "
              f"costed at pure's seconds per train GFLOP.")
    if args.readme:
        README.write_text(with_table(README.read_text(), rows))
        print(f"\nwrote the table of {README}")


if __name__ == "__main__":
    main()

"""Expected CPU time of every study in sweeps/: each job's training and test images × measured seconds per image.

    python scripts/study_cost.py                     # sweeps/README.md's jobs, CPU times and PFLOP
    python scripts/study_cost.py --readme            # and write them into its table (depthbench.config.studies)
    python scripts/study_cost.py --train pure=0.03 --train transfer=0.09 --train finetuned=0.3
    python scripts/study_cost.py --count             # the GFLOP per image the table uses, counted again

Also each study's floating-point work (PFLOP, from the per-image counts TRAIN_GFLOP / EVAL_GFLOP; ``--count``), which
a GPU's measured throughput turns into time. Each job is composed as the sweep will launch it
(``depthbench.sweep.cost.job_costs``: the cost model lives there, and a sweep prints it for its own jobs at its start).
Training images = Σ over phases of epochs × subset; test images = evaluations (every eval_every epochs, each
snapshot, the end) × the test split. A test image costs ``EVAL_RATIO`` of a training image (forward only: the ratio of
eval to train images/s in reports/bench/README.md). Fixed costs per run (start-up, probes, frozen-stem cache, logged
models: seconds to a minute) are left out of the Xeon's numbers; they are small next to hours. A model option measured
nowhere (a newcomer's) is estimated from its own FLOP count (a train step's, as the benchmark counts it), at pure's
measured seconds per GFLOP on each machine (marked * in the table).
"""
from __future__ import annotations

import argparse

import torch

from hydra import compose, initialize_config_dir

import depthbench.config.schema  # noqa: F401  registers the schemas before Hydra composes
from depthbench.sweep.flops import train_flops
from depthbench.config import CONF_DIR, compose_config
from depthbench.sweep.cost import (ESTIMATED, EVAL_GFLOP, MACHINES, TRAIN_GFLOP, counted_gflop, gflop, human, job_costs,
                                   seconds)
from depthbench.runner import build
from depthbench.config.studies import README, names, row, with_table

# the cost model and where its seconds per image come from: depthbench/sweep/cost.py (the sweep prints it at its start)
VARIANTS = {"pure": ["model=pure"], "transfer": ["model=transfer"],
            "finetuned": ["model=transfer", "model.net.freeze_backbone=false"], "eigen2014": ["model=eigen2014"]}


def count_table() -> None:
    """TRAIN_GFLOP and EVAL_GFLOP counted again (``--count``): transfer's through its cached stems' features."""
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


def study_images(study: str) -> tuple[int, dict[str, tuple[int, int]]]:
    """(jobs, {model variant: (training images, test images)}) of the whole study."""
    sweep = compose("config", overrides=[f"experiment={study}"], return_hydra_config=True)
    by: dict[str, tuple[int, int]] = {}
    jobs = job_costs(sweep)
    for job in jobs:
        if job.variant not in TRAIN_GFLOP and job.variant not in ESTIMATED:
            ESTIMATED[job.variant] = counted_gflop(job.cfg)
        a, b = by.get(job.variant, (0, 0))
        by[job.variant] = (a + job.train, b + job.test)
    return len(jobs), by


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
        machines["given"] = {**MACHINES["2-core AMD EPYC, fp32"],
                             **{k: float(v) for k, v in (a.split("=") for a in args.train)}}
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
        counted = ", ".join(f"{v} {e:.2f} GFLOP forward, {t:.2f} a train step" for v,
                            (t, e) in sorted(ESTIMATED.items()))
        print(f"\n\\* measured nowhere: {counted}, "
              f"costed at pure's seconds per train GFLOP.")
    if args.readme:
        README.write_text(with_table(README.read_text(), rows))
        print(f"\nwrote the table of {README}")


if __name__ == "__main__":
    main()

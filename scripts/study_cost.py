"""Expected CPU time of every study in sweeps/: each job's training and test images × measured seconds per image.

    python scripts/study_cost.py                     # sweeps/README.md's jobs, CPU times and PFLOP
    python scripts/study_cost.py --train pure=0.03 --train transfer=0.09 --train finetuned=0.3

Also each study's floating-point work (PFLOP, from the per-image counts of reports/bench/README.md), which
a GPU's measured throughput turns into time. Each job is composed as the sweep will launch it
(``depthbench.cost.job_costs``: the cost model lives there, and a sweep prints it for its own jobs at its start).
Training images = Σ over phases of epochs × subset; test images = evaluations (every eval_every epochs, each
snapshot, the end) × the test split. A test image costs ``EVAL_RATIO`` of a training image (forward only: the ratio of eval to train images/s in
reports/bench/README.md). Fixed costs per run (start-up, probes, frozen-stem cache, logged models: seconds
to a minute) are left out of the Xeon's numbers; they are small next to hours. A model option measured
nowhere (a newcomer's) is estimated from its own forward FLOP count, every layer trained, at pure's measured
seconds per GFLOP on each machine (marked * in the table).
"""
from __future__ import annotations

import argparse

from hydra import compose, initialize_config_dir

import depthbench.schema  # noqa: F401  registers the schemas before Hydra composes
from depthbench.config import CONF_DIR, SWEEPS_DIR
from depthbench.cost import ESTIMATED, MACHINES, TRAIN_GFLOP, forward_gflop, gflop, human, job_costs, seconds

# the cost model and where its seconds per image come from: depthbench/cost.py (the sweep prints it at its start)


def study_images(study: str) -> tuple[int, dict[str, tuple[int, int]]]:
    """(jobs, {model variant: (training images, test images)}) of the whole study."""
    sweep = compose("config", overrides=[f"experiment={study}"], return_hydra_config=True)
    by: dict[str, tuple[int, int]] = {}
    jobs = job_costs(sweep)
    for job in jobs:
        if job.variant not in TRAIN_GFLOP and job.variant not in ESTIMATED:
            ESTIMATED[job.variant] = forward_gflop(job.cfg)
        a, b = by.get(job.variant, (0, 0))
        by[job.variant] = (a + job.train, b + job.test)
    return len(jobs), by


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--train", action="append", default=[], metavar="VARIANT=S",
                    help="your machine's train seconds per image for pure / transfer (frozen stems) / finetuned: "
                         "one more column")
    args = ap.parse_args()
    machines = dict(MACHINES)
    if args.train:
        machines["given"] = {**MACHINES["2-core AMD EPYC, fp32"], **{k: float(v) for k, v in (a.split("=") for a in args.train)}}
    studies = sorted(p.stem for p in (SWEEPS_DIR / "experiment").glob("*.yaml"))
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        print(f"| study | jobs | train / test images | PFLOP | {' | '.join(machines)} |")
        print(f"|---|---:|---|---:|{'---:|' * len(machines)}")
        for study in studies:
            n, by = study_images(study)
            images = ", ".join(f"{v}{'*' * (v in ESTIMATED)} {t:,} / {e:,}" for v, (t, e) in sorted(by.items()))
            pflop = sum(gflop(v)[0] * t + gflop(v)[1] * e for v, (t, e) in by.items()) / 1e6
            print(f"| `{study}` | {n} | {images} | {pflop:.1f} | "
                  f"{' | '.join(human(seconds(by, m)) for m in machines.values())} |")
    if ESTIMATED:
        print(f"\n\\* measured nowhere: {', '.join(f'{v} {g:.2f} GFLOP forward' for v, g in sorted(ESTIMATED.items()))}, "
              f"costed at pure's seconds per GFLOP with every layer trained.")


if __name__ == "__main__":
    main()

"""``python -m benchmarks launchers``: what each Hydra launcher costs per job beyond the training itself.

For each launcher it runs one real sweep, ``python -m depthbench -m`` of ``--jobs`` tiny jobs (seeds 0..N-1) into
a fresh SQLite store, and times it from outside. The jobs' own MLflow start and end times say when at least one
run was open; the rest of the wall time (process and worker starts, imports, composing each job, opening and
closing the parent run) is the launcher's overhead, and divided by the number of jobs, its start-up per job:

    start-up per job = (wall − time with a run open) / jobs

With the basic launcher (one job after another, one process) that is (wall − Σ run times) / jobs. A launcher
whose workers start while another job trains hides part of its cost there: the table shows that overlap too.
``slurm`` needs a running SLURM and the ``sweeps/launcher/slurm.yaml`` profile; it is not in the default list.
"""
from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from depthbench.config_roots import SWEEPS_DIR
from depthbench.errors import DepthbenchError

__all__ = ["main", "LAUNCHERS"]

PROFILES = SWEEPS_DIR / "launcher"
# each launcher as command-line overrides of the sweep ({n}: --n-jobs)
LAUNCHERS = {
    "basic": [],
    "joblib": ["launcher=joblib", "hydra.launcher.n_jobs={n}"],
    "slurm": ["launcher=slurm", "hydra.launcher.mem_gb=2"],  # tiny jobs: a small request fits any node
}
# the tests' TINY size (tests/conftest.py): 2 epochs of 2 steps on 4 images, 3 test images; fp32 runs no probe
TINY = ["schedule=constant", "schedule.phases=[{start:0,end:2,lr:1e-3,batch_size:2}]", "schedule.snapshot_epochs=[1]",
        "subset=4", "data.source.test_size=3", "trainer.eval_every=1", "trainer.snapshot_images=2",
        "tracking.log_models=none", "trainer.precision=fp32", "trainer.threads=1", "report.auto=false"]


def unavailable(launcher: str) -> str | None:
    """Why ``launcher`` cannot run here (a sentence), or None."""
    if launcher not in LAUNCHERS:
        return f"unknown launcher {launcher!r}: choose from {', '.join(LAUNCHERS)}"
    if launcher != "basic" and not (PROFILES / f"{launcher}.yaml").exists():
        return f"no launcher profile {PROFILES / launcher}.yaml"
    if launcher == "slurm" and (shutil.which("sinfo") is None or subprocess.run(
            ["sinfo", "-h"], capture_output=True, timeout=30).returncode != 0):
        return "no SLURM answers here (sinfo): start slurmctld and slurmd first"
    return None


def sweep(launcher: str, jobs: int, n_jobs: int, overrides: list[str], workdir: Path) -> dict:
    """One sweep of ``jobs`` tiny jobs with ``launcher``, timed from outside; its numbers from the store."""
    from depthbench import tracking

    args = [a.format(n=n_jobs) for a in LAUNCHERS[launcher]]
    command = [sys.executable, "-m", "depthbench", "-m", *TINY, *overrides, *args,
               f"trainer.seed={','.join(map(str, range(jobs)))}"]
    env = {**os.environ, "TQDM_DISABLE": "1", "MLFLOW_DISABLE_TELEMETRY": "true"}
    env.pop("MLFLOW_TRACKING_URI", None)  # a fresh store of its own
    env.pop(tracking.PARENT_ENV, None)
    start = time.time()
    done = subprocess.run(command, cwd=workdir, env=env, capture_output=True, text=True)
    wall = time.time() - start
    found = re.search(r"sweep parent run \S+ \((\w+)\) in (\S+)", done.stdout + done.stderr)
    if done.returncode != 0 or not found:
        raise DepthbenchError(f"the {launcher} sweep failed (exit {done.returncode}), so it was not timed; its output "
                              f"ends:\n{(done.stdout + done.stderr)[-2000:]}")
    runs = tracking.child_runs(found.group(2), found.group(1))
    spans = sorted((r.info.start_time / 1000, r.info.end_time / 1000) for r in runs)
    busy, open_until = 0.0, -float("inf")  # the union of the runs' intervals
    for begin, end in spans:
        busy += max(0.0, end - max(begin, open_until))
        open_until = max(open_until, end)
    total = sum(end - begin for begin, end in spans)
    return {"launcher": launcher, "jobs": len(runs), "at_once": n_jobs if launcher == "joblib" else 1 if launcher ==
            "basic" else "–", "wall": wall, "runs": total, "busy": busy, "overlap": total - busy,
            "head": spans[0][0] - start, "tail": start + wall - open_until, "per_job": (wall - busy) / len(runs)}


def table(rows: list[dict], argv: list[str]) -> str:
    from benchmarks.header import header  # torch and MLflow: not before the timed start-ups

    lines = ["# Launcher start-up cost", "", *header(f"python -m benchmarks launchers {' '.join(argv)}"), "",
             "Each sweep: tiny jobs (2 epochs of 2 steps on 4 images, fp32, 1 torch thread, no report) into a fresh "
             "SQLite store. *Runs open*: time with at least one MLflow run open; *overlap*: run time hidden by "
             "another run open at once; *first run opens*: from the command's start; *after the last*: to its exit.",
             "",
             "| launcher | jobs | at once | wall (s) | Σ run times (s) | runs open (s) | overlap (s) | "
             "first run opens (s) "
             "| after the last (s) | **start-up per job (s)** |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['launcher']} | {r['jobs']} | {r['at_once']} | {r['wall']:.1f} | {r['runs']:.1f} | "
                     f"{r['busy']:.1f} | {r['overlap']:.1f} | {r['head']:.1f} | {r['tail']:.1f} | "
                     f"**{r['per_job']:.1f}** |")
    lines += ["", "start-up per job = (wall − runs open) / jobs: what the launcher costs beyond the training itself.",
              ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[2:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog="python -m benchmarks launchers", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("overrides", nargs="*", help="Hydra overrides of every job (e.g. model=transfer)")
    parser.add_argument("--launchers", default="basic,joblib", help=f"comma-separated, of: {', '.join(LAUNCHERS)}")
    parser.add_argument("--jobs", type=int, default=4, help="jobs in each sweep")
    parser.add_argument("--n-jobs", type=int, default=2, help="joblib's hydra.launcher.n_jobs")
    parser.add_argument("--out", type=Path, default=Path("reports/bench/launchers.md"),
                        help="markdown ('-': print only)")
    args = parser.parse_args(argv)
    launchers = [name for name in args.launchers.split(",") if name]
    why = {name: reason for name in launchers if (reason := unavailable(name))}
    for name, reason in why.items():
        print(f"skipping {name}: {reason}", file=sys.stderr)
    if len(why) == len(launchers):
        raise SystemExit(f"no launcher to time ({'; '.join(why.values()) or 'none given'}): pass --launchers "
                         "basic,joblib")
    rows = []
    with tempfile.TemporaryDirectory(prefix="depthbench-launchers-") as tmp:
        for name in launchers:
            if name in why:
                continue
            (Path(tmp) / name).mkdir()
            try:
                rows.append(sweep(name, args.jobs, args.n_jobs, args.overrides, Path(tmp) / name))
            except DepthbenchError as e:
                raise SystemExit(str(e)) from None
            print(f"{name}: {rows[-1]['per_job']:.1f} s start-up per job", file=sys.stderr)
    text = table(rows, argv)
    print(text)
    from benchmarks.header import write

    write(text, args.out)

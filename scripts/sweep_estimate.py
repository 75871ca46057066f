"""Each sweep's time estimate at its start beside its measured wall time, from the parents' records in the store.

    python scripts/sweep_estimate.py                                   # sqlite:///mlflow.db, experiment depthbench
    python scripts/sweep_estimate.py --tracking-uri sqlite:////tmp/qs/mlflow.db --last 1

A sweep records ``estimate.seconds`` (and ``estimate.source``: where its seconds per image came from) when it starts,
``estimate.measured_seconds`` and ``estimate.ratio`` (measured / estimated) when it ends, its report included.
"""
from __future__ import annotations

import argparse

from depthbench.console import clock
from depthbench.tracking import sweep_parents


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tracking-uri", default="sqlite:///mlflow.db")
    ap.add_argument("--experiment", default="depthbench")
    ap.add_argument("--last", type=int, default=None, help="only the newest N sweeps")
    ap.add_argument("--within", type=float, default=0.30, help="the tolerance the last column checks")
    args = ap.parse_args()
    parents = [p for p in sweep_parents(args.tracking_uri, args.experiment) if "estimate.seconds" in p.data.tags]
    print("| sweep | status | jobs | estimated | measured | measured / estimated | within | estimated from |")
    print("|---|---|---:|---:|---:|---:|---|---|")
    for p in parents[:args.last]:
        t = p.data.tags
        estimated, measured = float(t["estimate.seconds"]), t.get("estimate.measured_seconds")
        ratio = None if measured is None else float(t.get("estimate.ratio") or float(measured) / estimated)
        within = "–" if ratio is None else "yes" if abs(ratio - 1) <= args.within else "no"
        print(f"| {p.info.run_name} | {p.info.status} | {t['estimate.jobs']} | {clock(estimated)} | "
              f"{'–' if measured is None else clock(float(measured))} | {'–' if ratio is None else f'{ratio:.2f}'} | "
              f"{within} ({args.within:.0%}) | {t.get('estimate.source', '')} |")


if __name__ == "__main__":
    main()

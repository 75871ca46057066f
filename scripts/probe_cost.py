"""What `trainer.precision=auto`'s probe costs and picks, on this CPU and on it with AMX and AVX-512 hidden.

    python scripts/probe_cost.py [--models pure,transfer] [--isas ALL,AVX2]

Each (model, ISA) is one `python -m depthbench` process (one epoch, subset 8) with an empty probe cache, so it
probes; `ONEDNN_MAX_CPU_ISA=AVX2` makes oneDNN run as on a CPU without AMX or AVX-512 (bf16 matmuls fall to
~1.5 GFLOP/s here, like the AMD EPYC's 0.9), an emulation of such a machine, not one. The probe's own seconds
come from its log line; its choice and timings from the run's tags.
"""
from __future__ import annotations

import argparse
import os
import re
import tempfile

from cache_rss import one_epoch

from depthbench.precision import cpu_name


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", default="pure,transfer")
    ap.add_argument("--isas", default="ALL,AVX2", help="ONEDNN_MAX_CPU_ISA values (ALL: the CPU as it is)")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        store = f"sqlite:///{tmp}/mlflow.db"
        for isa in args.isas.split(","):
            for model in args.models.split(","):
                cache = f"{tmp}/cache-{isa}-{model}"  # empty: this run probes
                r = one_epoch(model, 8, None, store, tmp, (f"trainer.cache_dir={cache}", f"hydra.run.dir={cache}/run"),
                              {"ONEDNN_MAX_CPU_ISA": isa})
                probe = re.search(r"precision probe \(([\d.]+) s", r["log"])
                timings = {k: float(v) for k, v in re.findall(r"(\S+) ([\d.]+) ms",
                                                              r["tags"].get("precision.probe", ""))}
                rows.append((isa, model, probe.group(1) if probe else "?", r["tags"].get("precision.chosen"),
                             r["tags"].get("channels_last.chosen"), r["tags"].get("precision.why", ""), timings))
                print(rows[-1][:5], flush=True)
    print(f"\nCPU: {cpu_name()}, {os.cpu_count()} cores; load average at end: "
          f"{', '.join(f'{v:.2f}' for v in os.getloadavg())}\n")
    print("| ONEDNN_MAX_CPU_ISA | model | probe s | chosen | channels_last | bf16 ÷ fp32 matmul s | why |\n"
          "|---|---|---:|---|---|---:|---|")
    for isa, model, secs, chosen, layout, why, t in rows:
        ratio = t["matmul_bf16"] / t["matmul_fp32"] if "matmul_fp32" in t and "matmul_bf16" in t else float("nan")
        print(f"| {isa} | {model} | {secs} | {chosen} | {layout} | {ratio:.2f} | {why} |")


if __name__ == "__main__":
    main()

"""How sure each comparison is: paired bootstrap over test images, from the runs' per-image metrics."""
from __future__ import annotations

from functools import lru_cache
from itertools import combinations

import numpy as np
import pandas as pd

from depthbench.report import paper
from depthbench.report.tables import complete, factors, labelled

__all__ = ["paired_bootstrap", "comparisons"]

METRIC_NAMES = {"abs_rel": "Abs Rel", "rmse": "RMSE"}
LOWER_IS_BETTER = {"abs_rel": True, "rmse": True}


@lru_cache(maxsize=4)
def _resample_counts(n: int, n_boot: int, seed: int) -> np.ndarray:
    """How often each of ``n`` images is drawn in each of ``n_boot`` resamples (rows sum to ``n``).

    Cached: every comparison over the same test images reuses the same resamples, which makes the
    comparisons' intervals consistent with each other and costs one matrix-vector product each.
    """
    draws = np.random.default_rng(seed).integers(0, n, size=(n_boot, n))
    rows = np.repeat(np.arange(n_boot) * n, n)
    return np.bincount(rows + draws.ravel(), minlength=n_boot * n).reshape(n_boot, n).astype(np.float64)


def paired_bootstrap(diff: np.ndarray, n_boot: int = 10_000, seed: int = 0, level: float = 0.95):
    """Mean of per-image differences and its percentile interval, resampling images with replacement."""
    diff = np.asarray(diff, dtype=float)
    means = _resample_counts(len(diff), n_boot, seed) @ diff / len(diff)
    lo, hi = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return float(diff.mean()), float(lo), float(hi)


def _name(factor: str, value) -> str:
    if factor == "model":
        return paper.MODEL_NAMES.get(value, value)
    if factor == "loss":
        return paper.LOSS_NAMES.get(value, value)
    return f"{factor}={value}"


def comparisons(runs: pd.DataFrame, per_image: pd.DataFrame, metrics=("abs_rel", "rmse"), unit: str = "norm",
                n_boot: int = 10_000) -> pd.DataFrame:
    """Every pair of configurations that differ in exactly one factor, per metric: B − A with a 95 % interval.

    A configuration's per-image value is the mean over its seeds; pairs are matched by test-image index.
    The interval covers test-image sampling, not seed-to-seed spread (Table 2's std shows that).
    """
    done = labelled(runs[complete(runs)])
    keys = factors(done)
    configs = done.groupby(keys, dropna=False).groups  # values tuple -> run ids
    images = per_image[per_image["run_id"].isin(done.index)].merge(done[["group"]], left_on="run_id", right_index=True)
    means = {m: images.pivot_table(index="index", columns="group", values=f"{m}_{unit}", aggfunc="mean")
             for m in metrics if f"{m}_{unit}" in images}  # per configuration and test image, over seeds
    group_of = {values: done.at[ids[0], "group"] for values, ids in configs.items()}
    rows = []
    for (va, ia), (vb, ib) in combinations(sorted(configs.items()), 2):
        differ = [k for k, a, b in zip(keys, va, vb) if a != b]
        if len(differ) != 1:
            continue
        factor = differ[0]
        same = ", ".join(_name(k, v) for k, v in zip(keys, va) if k != factor)
        for m in means:
            ga, gb = group_of[va], group_of[vb]
            if ga not in means[m] or gb not in means[m]:
                continue
            paired = means[m][[ga, gb]].set_axis(["a", "b"], axis=1).dropna()
            if len(paired) < 2:
                continue
            d, lo, hi = paired_bootstrap((paired["b"] - paired["a"]).to_numpy(), n_boot=n_boot)
            a_name, b_name = _name(factor, va[keys.index(factor)]), _name(factor, vb[keys.index(factor)])
            if lo > 0 or hi < 0:
                better = (d < 0) == LOWER_IS_BETTER[m]
                verdict = f"significant: {b_name if better else a_name} is better"
            else:
                verdict = "not significant"
            sentence = (f"{b_name} vs {a_name} on {same}: {METRIC_NAMES[m]} {d:+.4f} [{lo:+.4f}, {hi:+.4f}] — "
                        f"{verdict} ({len(paired)} test images, {len(ia)} vs {len(ib)} runs).")
            rows.append({"factor": factor, "a": a_name, "b": b_name, "context": same, "metric": m, "unit": unit,
                         "diff": d, "lo": lo, "hi": hi, "n_images": len(paired), "runs_a": len(ia),
                         "runs_b": len(ib), "significant": lo > 0 or hi < 0, "sentence": sentence})
    return pd.DataFrame(rows)

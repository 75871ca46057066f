"""How sure each comparison is: paired bootstrap over test images, from the runs' per-image metrics."""
from __future__ import annotations

from functools import lru_cache
from itertools import combinations

import numpy as np
import pandas as pd

from depthbench.metrics import METRIC_NAMES
from depthbench.report import paper
from depthbench.report.tables import complete, factors, labelled

__all__ = ["paired_bootstrap", "comparisons", "resample_counts", "factor_name"]

LOWER_IS_BETTER = {"abs_rel": True, "rmse": True}


@lru_cache(maxsize=4)
def resample_counts(n: int, n_boot: int, seed: int) -> np.ndarray:
    """How often each of ``n`` images is drawn in each of ``n_boot`` resamples (rows sum to ``n``).

    Cached: every comparison over the same test images reuses the same resamples, which keeps their
    intervals consistent with each other, and a batch of comparisons is one matrix product.
    """
    draws = np.random.default_rng(seed).integers(0, n, size=(n_boot, n))
    rows = np.repeat(np.arange(n_boot) * n, n)
    return np.bincount(rows + draws.ravel(), minlength=n_boot * n).reshape(n_boot, n).astype(np.float32)


def paired_bootstrap(diffs: np.ndarray, n_boot: int = 10_000, seed: int = 0, level: float = 0.95):
    """Mean per-image difference and its percentile interval, resampling images with replacement.

    ``diffs`` is one comparison (n,) or a batch of them (n, k) over the same n images; the result is
    ``(mean, lo, hi)`` as floats, or as arrays of k.
    """
    diffs = np.asarray(diffs, dtype=np.float64)
    means = resample_counts(len(diffs), n_boot, seed) @ diffs.astype(np.float32) / len(diffs)
    lo, hi = np.quantile(means, [(1 - level) / 2, (1 + level) / 2], axis=0)
    if diffs.ndim == 1:
        return float(diffs.mean()), float(lo), float(hi)
    return diffs.mean(axis=0), lo, hi


def factor_name(factor: str, value) -> str:
    if factor == "model":
        return paper.model_name(value)
    if factor == "loss":
        return paper.loss_name(value)
    return f"{factor}={value}"


def comparisons(runs: pd.DataFrame, per_image: pd.DataFrame, metrics=("abs_rel", "rmse"), unit: str = "norm",
                n_boot: int = 10_000) -> pd.DataFrame:
    """Every pair of configurations that differ in exactly one factor (not the protocol), per metric: B − A with a
    95 % interval.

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
    pairs = []  # (row without numbers, per-image differences)
    # in groupby's order: sorted by factor values, a missing one (NaN) last; sorted() would compare NaN with str
    for (va, ia), (vb, ib) in combinations(configs.items(), 2):
        differ = [k for k, a, b in zip(keys, va, vb) if a != b]
        if len(differ) != 1 or differ[0] == "protocol":  # one model under two protocols is not a comparison
            continue
        factor = differ[0]
        same = ", ".join(factor_name(k, v) for k, v in zip(keys, va) if k != factor)
        for m in means:
            ga, gb = group_of[va], group_of[vb]
            if ga not in means[m] or gb not in means[m]:
                continue
            paired = means[m][[ga, gb]].set_axis(["a", "b"], axis=1).dropna()
            if len(paired) < 2:
                continue
            pairs.append(({"factor": factor, "a": factor_name(factor, va[keys.index(factor)]),
                           "b": factor_name(factor, vb[keys.index(factor)]), "context": same, "metric": m, "unit": unit,
                           "n_images": len(paired), "runs_a": len(ia), "runs_b": len(ib)},
                          (paired["b"] - paired["a"]).to_numpy()))
    rows = []
    for n in sorted({len(d) for _, d in pairs}):  # one matrix product per test-set size
        batch = [(row, d) for row, d in pairs if len(d) == n]
        diff, lo, hi = paired_bootstrap(np.stack([d for _, d in batch], axis=1), n_boot=n_boot)
        for (row, _), d, low, high in zip(batch, diff, lo, hi):
            rows.append({**row, "diff": float(d), "lo": float(low), "hi": float(high),
                         "significant": bool(low > 0 or high < 0), "sentence": _sentence(row, d, low, high)})
    return pd.DataFrame(rows)


def _sentence(row: dict, d: float, lo: float, hi: float) -> str:
    if lo > 0 or hi < 0:
        better = (d < 0) == LOWER_IS_BETTER[row["metric"]]
        verdict = f"significant: {row['b'] if better else row['a']} is better"
    else:
        verdict = "not significant"
    return (f"{row['b']} vs {row['a']} on {row['context']}: {METRIC_NAMES[row['metric']]} {d:+.4f} "
            f"[{lo:+.4f}, {hi:+.4f}] — {verdict} ({row['n_images']} test images, {row['runs_a']} vs "
            f"{row['runs_b']} runs).")

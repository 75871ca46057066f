"""The report's tables, as pure functions of the ``Selection`` DataFrames (numbers only; markdown formats them)."""
from __future__ import annotations

import numpy as np
import pandas as pd

from depthbench.metrics import METRICS
from depthbench.report import paper

__all__ = ["FACTORS", "STEM_FACTORS", "ORDER", "complete", "factors", "labelled", "representatives", "epoch_curve",
           "table1", "table2", "model_comparison", "speed", "speed_label", "incomplete"]

# what a study varies; "protocol" (query.protocol_label: the eval.* tags) so that no mean mixes two protocols
FACTORS = ("model", "loss", "schedule", "subset", "data", "precision", "depth_norm", "protocol")
# Model 2's stems (ImageNet or random, frozen or fine-tuned): factors when they vary within one model, so a
# stems study's configurations are told apart while pure vs transfer (none vs random stems) stays one factor;
# a run that logged no value (older runs) does not make one
STEM_FACTORS = ("backbone_weights", "freeze_backbone")
LABELS = {"subset": "n{}", "backbone_weights": "{} stems", "freeze_backbone": "frozen={}"}
ORDER = ("abs_rel", "rmse", *(m for m in METRICS if m not in ("abs_rel", "rmse")))  # Table 2's column order


def complete(runs: pd.DataFrame) -> pd.Series:
    """A run counts when it FINISHED and logged its final test metrics."""
    has = runs["metric.test_norm/abs_rel"].notna() if "metric.test_norm/abs_rel" in runs else False
    return (runs["status"] == "FINISHED") & has


def factors(runs: pd.DataFrame) -> list[str]:
    """Model and loss, plus every other factor that takes more than one value in the selection (the stems' when
    they take more than one within a model)."""
    out = [f for f in FACTORS if f in ("model", "loss") or (f in runs and runs[f].nunique(dropna=False) > 1)]
    return out + [f for f in STEM_FACTORS if f in runs and runs.groupby("model")[f].nunique().max() > 1]


def labelled(runs: pd.DataFrame) -> pd.DataFrame:
    """``runs`` with a ``group`` column naming its configuration without the seed, e.g. ``transfer · rmsle``,
    sorted by configuration (subset sizes as numbers), so every table and figure lists them in one order."""
    keys = factors(runs)
    out = runs.sort_values(keys, kind="stable")
    out["group"] = [" · ".join(LABELS.get(k, "{}").format(v) for k, v in zip(keys, row))
                    for row in out[keys].itertuples(index=False)]
    return out


def representatives(runs: pd.DataFrame) -> list[str]:
    """Each configuration's lowest-seed complete run, in configuration order: the runs the grids show."""
    done = labelled(runs[complete(runs)])
    first = set(done.sort_values("seed", kind="stable").groupby("group", sort=False).head(1).index)
    return [r for r in done.index if r in first]


def epoch_curve(curves: pd.DataFrame, key: str) -> pd.DataFrame:
    """One metric's history per run against the epoch it was logged at: run_id, epoch, value.

    ``train/epoch_loss`` comes once per epoch, in order; test metrics share their step with ``test/epoch``.
    """
    c = curves[curves["key"] == key].sort_values(["run_id", "step"])
    if key.startswith("train/epoch"):
        return c.assign(epoch=c.groupby("run_id").cumcount() + 1)[["run_id", "epoch", "value"]]
    epochs = curves[curves["key"] == "test/epoch"][["run_id", "step", "value"]].rename(columns={"value": "epoch"})
    return c.merge(epochs, on=["run_id", "step"])[["run_id", "epoch", "value"]].astype({"epoch": int})


def table1(runs: pd.DataFrame) -> pd.DataFrame:
    """The schedule phases the runs trained with: schedule, start, end, lr, batch_size, runs, paper's row."""
    rows = []
    for (name, _), group in runs.groupby(["schedule", runs["phases"].map(repr)], dropna=False):
        phases = group["phases"].iloc[0] or []
        for i in range(max(len(phases), len(paper.TABLE1))):  # the paper's rows beside ours, even unmatched
            ph = phases[i] if i < len(phases) else {}
            ref = paper.TABLE1[i] if i < len(paper.TABLE1) else {}
            rows.append({"schedule": name, "phase": i + 1, "start": ph.get("start"), "end": ph.get("end"),
                         "lr": ph.get("lr"), "batch_size": ph.get("batch_size"), "runs": len(group),
                         "paper_epochs": f"{ref['start']}–{ref['end']}" if ref else "",
                         "paper_lr": ref.get("lr"), "paper_batch_size": ref.get("batch_size")})
    return pd.DataFrame(rows)


def table2(runs: pd.DataFrame, unit: str = "norm") -> pd.DataFrame:
    """Final test metrics per configuration: ``<metric>_mean``, ``<metric>_std`` (over seeds), ``n``; with
    ``unit="norm"`` also the paper's Abs Rel and RMSE and our mean minus the paper's; with ``unit="m"``, for a
    model another paper reports (``paper.PUBLISHED``: Model 0), its published Abs Rel, RMSE and δ1."""
    done = labelled(runs[complete(runs)])
    keys = factors(done)
    rows = []
    for values, g in done.groupby(keys, sort=True, dropna=False):
        row = dict(zip(keys, values), group=g["group"].iloc[0], n=len(g), seeds=" ".join(map(str, sorted(g["seed"]))),
                   stems=", ".join(sorted(g["backbone_weights"].fillna("?").unique())))
        for m in ORDER:
            v = g[f"metric.test_{unit}/{m}"].astype(float)
            # a seed that logged NaN makes the mean NaN: averaging the others would hide it
            row[f"{m}_mean"], row[f"{m}_std"] = v.mean(skipna=False), v.std(ddof=1,
                                                                            skipna=False) if len(v) > 1 else np.nan
        if unit == "norm":
            ref = paper.TABLE2.get((row["model"], row["loss"]), {})
            for m in ("abs_rel", "rmse"):
                row[f"paper_{m}"] = ref.get(m, np.nan)
                row[f"diff_{m}"] = row[f"{m}_mean"] - row[f"paper_{m}"]
        else:
            published = paper.PUBLISHED.get(row["model"], {})
            for m in ("abs_rel", "rmse", "delta1"):
                row[f"published_{m}"] = published.get(m, np.nan)
        rows.append(row)
    return pd.DataFrame(rows)


def model_comparison(runs: pd.DataFrame, curves: pd.DataFrame, margin: float = 1.1) -> pd.DataFrame:
    """Model 1 vs Model 2 per loss: parameters, final metrics, epochs to a training-loss threshold, wall time.

    The threshold is per loss (their scales differ): ``margin`` × the highest final epoch loss among the
    configurations trained with it, so every model reaches it and the fastest one shows.
    """
    done = labelled(runs[complete(runs)])
    loss_curve = epoch_curve(curves, "train/epoch_loss")
    # the last logged value, NaN included (groupby().last() would skip a diverged final epoch)
    finals = loss_curve.sort_values("epoch").drop_duplicates("run_id", keep="last").set_index("run_id")["value"]
    done = done.assign(final_loss=finals.reindex(done.index).values)
    thresholds = margin * done.groupby(["loss", "group"])["final_loss"].mean().groupby("loss").max()
    curve = loss_curve.assign(threshold=loss_curve["run_id"].map(done["loss"]).map(thresholds))
    below = np.isfinite(curve["value"]) & (curve["value"] <= curve["threshold"])  # a NaN or -inf loss reaches nothing
    reached = curve[below].groupby("run_id")["epoch"].min()  # NaN: never
    done = done.assign(epochs_to_threshold=reached.reindex(done.index).values)
    rows = []
    for loss, by_loss in done.groupby("loss"):
        threshold = thresholds[loss]
        for group, g in by_loss.groupby("group", sort=False):
            rows.append({"group": group, "model": g["model"].iloc[0], "loss": loss, "n": len(g),
                         "parameters": g["n_parameters"].iloc[0],
                         "paper_parameters": paper.PARAMETERS.get(g["model"].iloc[0], np.nan),
                         "name": paper.model_name(g["model"].iloc[0]),
                         "abs_rel": g["metric.test_norm/abs_rel"].mean(skipna=False),
                         "rmse": g["metric.test_norm/rmse"].mean(skipna=False),
                         "final_loss": g["final_loss"].mean(skipna=False), "loss_threshold": threshold,
                         "epochs_to_threshold": g["epochs_to_threshold"].mean(),  # over the seeds that reached it
                         "wall_s": g["wall_s"].mean()})
    return pd.DataFrame(rows)


def speed_label(r) -> str:
    """How a run's speed was measured: precision and layout (``speed.*`` tags), e.g. ``bf16 autocast,
    channels_last``."""
    precision = "bf16 autocast" if r.get("speed.precision") == "bf16" else str(r.get("speed.precision") or "?")
    return precision + (", channels_last" if r.get("speed.channels_last") == "true" else "")


def speed(runs: pd.DataFrame) -> pd.DataFrame:
    """Inference speed beside accuracy, per machine (``speed.device``) and configuration (and the precision and layout
    it was timed in): n runs, Abs Rel and RMSE (normalised, mean), ms/image at batch 1 and images/s at the best batch
    (mean and std over the runs), the best batches, the machines' load. Runs without ``speed/*`` are left out."""
    key = "metric.speed/ms_per_image_batch1"
    if key not in runs or "speed.device" not in runs:
        return pd.DataFrame()
    done = labelled(runs[complete(runs) & runs[key].notna()])
    if done.empty:
        return pd.DataFrame()
    done = done.assign(timed_as=[speed_label(r) for _, r in done.iterrows()])
    rows = []
    for (device, group, timed_as), g in done.groupby(["speed.device", "group", "timed_as"], sort=False):
        ms, ips = g[key].astype(float), g["metric.speed/images_per_s"].astype(float)
        load = pd.to_numeric(g["speed.load_average"], errors="coerce") if "speed.load_average" in g else g[key] * np.nan
        rows.append({"device": device, "group": group, "timed_as": timed_as, "n": len(g),
                     "abs_rel": g["metric.test_norm/abs_rel"].mean(), "rmse": g["metric.test_norm/rmse"].mean(),
                     "ms_batch1": ms.mean(), "ms_batch1_std": ms.std(ddof=1) if len(g) > 1 else np.nan,
                     "images_per_s": ips.mean(), "images_per_s_std": ips.std(ddof=1) if len(g) > 1 else np.nan,
                     "best_batch": ", ".join(sorted({f"{int(b)}" for b in g["metric.speed/best_batch"].dropna()},
                                                    key=int)),
                     "threads": ", ".join(sorted({str(t) for t in g["speed.threads"].dropna()})) if "speed.threads" in g
                     else "",
                     "load": f"{load.min():.2f}–{load.max():.2f}" if len(g) > 1 else f"{load.iloc[0]:.2f}"})
    return pd.DataFrame(rows).sort_values("device", kind="stable")


def incomplete(runs: pd.DataFrame, curves: pd.DataFrame) -> pd.DataFrame:
    """Runs left out of the tables, and why: status, error, last epoch trained."""
    bad = runs[~complete(runs)]
    last = epoch_curve(curves[curves["run_id"].isin(bad.index)], "train/epoch_loss").groupby("run_id")["epoch"].max()
    reason = []
    for run_id, r in bad.iterrows():
        if r["status"] == "RUNNING":
            reason.append("still RUNNING: in progress, or its process was killed (kill -9) before it could close")
        elif r.get("pruned") == "true":
            reason.append(f"pruned by the search after epoch {r['pruned_epoch']} (not a failure: a worse trial stopped "
                          "early)")
        elif r["status"] == "FINISHED":
            reason.append("finished without final test metrics")
        else:
            reason.append(str(r["error"]) if isinstance(r["error"], str) else "no error recorded")
    return pd.DataFrame({"run_id": bad.index, "name": bad["name"].values, "status": bad["status"].values,
                         "last_epoch": last.reindex(bad.index).values, "reason": reason})

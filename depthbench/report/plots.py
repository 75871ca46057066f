"""The report's figures, as pure functions of the ``Selection`` DataFrames. Each returns the files it wrote.

One seaborn style, one colour per configuration across every figure, and one depth colour map whose
range per test image is that image's ground truth, the same in every qualitative figure.
"""
from __future__ import annotations

import multiprocessing as mp
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import matplotlib
import matplotlib.ticker

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import seaborn as sns

from depthbench.figures import prediction_grid
from depthbench.report import paper
from depthbench.report.tables import complete, epoch_curve, labelled, representatives

__all__ = ["draw_all", "palette_for", "draw_lines", "with_runs", "save"]

DPI = 110
MAX_POINTS = 400  # per curve in a figure


def palette_for(groups) -> dict[str, tuple]:
    groups = list(dict.fromkeys(groups))  # in the order labelled() sorted them
    return dict(zip(groups, sns.color_palette("tab10" if len(groups) <= 10 else "husl", len(groups))))


def save(fig, path: Path, dpi: int = DPI) -> Path:
    """Every report figure: written at the report's DPI, then closed."""
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def draw_lines(data: pd.DataFrame, palette, ax, ylabel: str, logy: bool = False, legend: bool = True) -> None:
    """Per configuration: the mean over its seeds, with a ±1 std band (aggregated here: seaborn's own
    aggregation takes seconds per figure on 1750-epoch curves). An epoch where any seed logged NaN or
    ±inf (a diverged run) is a gap in the line with a cross on the x-axis, never a value."""
    bad = ~np.isfinite(data["value"].astype(float))
    data = data.assign(value=data["value"].where(~bad), bad=bad)
    agg = data.groupby(["group", "epoch"]).agg(mean=("value", "mean"), std=("value", "std"),
                                               bad=("bad", "any")).reset_index()
    agg.loc[agg["bad"], ["mean", "std"]] = np.nan
    epochs = np.sort(agg["epoch"].unique())
    if len(epochs) > MAX_POINTS:  # a 1750-epoch curve drawn at ~400 points looks the same, draws 4x faster
        keep = set(epochs[:: int(np.ceil(len(epochs) / MAX_POINTS))]) | {epochs[-1]} | set(agg["epoch"][agg["bad"]])
        agg = agg[agg["epoch"].isin(keep)]
    marked = False
    for group in (g for g in palette if g in set(agg["group"])):
        part = agg[agg["group"] == group]
        ax.plot(part["epoch"], part["mean"], color=palette[group], label=group, lw=1.5)
        spread = part["std"].fillna(0)
        if spread.any():
            ax.fill_between(part["epoch"], part["mean"] - spread, part["mean"] + spread, color=palette[group],
                            alpha=0.2, lw=0)
        if part["bad"].any():  # on the axis, in axes height: a diverged value has no place on the y scale
            ax.plot(part["epoch"][part["bad"]], np.full(int(part["bad"].sum()), 0.02), ls="none", marker="x",
                    ms=7, mew=2, color=palette[group], transform=ax.get_xaxis_transform(), clip_on=False,
                    label=None if marked else "NaN or inf logged")
            marked = True
    ax.set(xlabel="epoch", ylabel=ylabel)
    if logy:
        ax.set_yscale("log")
        for axis in (ax.yaxis.set_major_formatter, ax.yaxis.set_minor_formatter):  # 0.2, not 2×10⁻¹
            axis(matplotlib.ticker.FormatStrFormatter("%.3g"))
    if legend:
        ax.legend(title="configuration", fontsize="small")


def with_runs(curve: pd.DataFrame, runs: pd.DataFrame) -> pd.DataFrame:
    return curve.merge(runs[["group", "model", "loss"]], left_on="run_id", right_index=True)


def training_curves(runs: pd.DataFrame, curves: pd.DataFrame, palette, out: Path) -> list[Path]:
    """Fig 7 (training error, Model 1 vs Model 2) and Figs 15–17 (Model 2's loss curves per loss, then together)."""
    loss = with_runs(epoch_curve(curves, "train/epoch_loss"), runs)
    written = []
    if loss.empty:
        return written
    models, losses = sorted(loss["model"].unique()), sorted(loss["loss"].unique())
    if len(models) > 1:
        first = "rmse" if "rmse" in losses else losses[0]  # §7.1 compares the models with RMSE loss
        fig, ax = plt.subplots(figsize=(7, 4.2), constrained_layout=True)
        draw_lines(loss[loss["loss"] == first], palette, ax, f"training {paper.loss_name(first)} loss",
               logy=True)
        ax.set_title("Fig 7 — training error, Model 1 vs Model 2")
        written.append(save(fig, out / "fig7_training_error.png"))
    model = "transfer" if "transfer" in models else models[0]  # §7.2 compares the losses on Model 2
    mine = loss[loss["model"] == model]
    for number, name in ((15, "rmse"), (16, "rmsle")):
        part = mine[mine["loss"] == name]
        if not part.empty:
            fig, ax = plt.subplots(figsize=(7, 4.2), constrained_layout=True)
            draw_lines(part, palette, ax, f"training {paper.loss_name(name)} loss", logy=True)
            ax.set_title(f"Fig {number} — {paper.model_name(model)}, {paper.loss_name(name)} loss")
            written.append(save(fig, out / f"fig{number}_{name}_loss.png"))
    if mine["loss"].nunique() > 1:
        fig, ax = plt.subplots(figsize=(7, 4.2), constrained_layout=True)
        draw_lines(mine, palette, ax, "training loss (each in its own units)", logy=True)
        ax.set_title(f"Fig 17 — {paper.model_name(model)}, the losses together")
        written.append(save(fig, out / "fig17_losses.png"))
    return written


def eval_curves(runs: pd.DataFrame, curves: pd.DataFrame, palette, out: Path) -> list[Path]:
    """Test Abs Rel and RMSE (normalised units and metres) over training."""
    panels = [("test_norm/abs_rel", "Abs Rel (normalised)"), ("test_norm/rmse", "RMSE (normalised)"),
              ("test_m/abs_rel", "Abs Rel (metres)"), ("test_m/rmse", "RMSE (m)")]
    data = [(with_runs(epoch_curve(curves, key), runs), label) for key, label in panels]
    if all(d.empty for d, _ in data):
        return []
    fig, axes = plt.subplots(2, 2, figsize=(11, 7), constrained_layout=True)
    for i, (ax, (d, label)) in enumerate(zip(axes.flat, data)):
        if not d.empty:
            draw_lines(d, palette, ax, label, legend=i == 0)
        ax.set_title(f"test {label}")
    return [save(fig, out / "eval_curves.png")]


def subset_size(runs: pd.DataFrame, palette, out: Path) -> list[Path]:
    """Final test metrics against the training-subset size, when the selection spans several."""
    done = runs[complete(runs)]
    if done["subset"].nunique() < 2:
        return []
    done = done.assign(config=done["model"] + " · " + done["loss"])
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), constrained_layout=True)
    for ax, (m, label) in zip(axes, (("abs_rel", "Abs Rel"), ("rmse", "RMSE"))):
        sns.lineplot(data=done, x="subset", y=f"metric.test_norm/{m}", hue="config", marker="o", errorbar="sd", ax=ax)
        ax.set(xscale="log", xlabel="training images", ylabel=f"test {label} (normalised)")
    return [save(fig, out / "subset_size.png")]


def qualitative(runs: pd.DataFrame, snapshots: dict, out: Path) -> list[Path]:
    """One figure per snapshot epoch (Figs 3–6, 8–14): RGB, ground truth, then each configuration's
    prediction (its lowest-seed run) for the same test images, on the ground truth's depth range."""
    first = runs.loc[[r for r in representatives(runs) if r in snapshots]]
    with_inputs = [r for r in first.index if "inputs" in snapshots[r]]
    if not with_inputs:
        return []
    inputs = snapshots[with_inputs[0]]["inputs"]
    same = [r for r in with_inputs  # another test set is not comparable image by image
            if np.array_equal(np.asarray(snapshots[r]["inputs"]["index"]), np.asarray(inputs["index"]))]
    epochs = sorted({e for r in same for e in snapshots[r] if e != "inputs"})
    last = {r: max(e for e in snapshots[r] if e != "inputs") for r in same}
    written = []
    for epoch in [*epochs, "last"]:
        columns = [(f"{first.at[r, 'group']}" + (f"\nepoch {last[r]}" if epoch == "last" else ""),
                    snapshots[r][last[r] if epoch == "last" else epoch].numpy())
                   for r in same if epoch == "last" or epoch in snapshots[r]]
        if epoch == "last" and epochs and all(last[r] == epochs[-1] for r in same):
            break  # every run's last snapshot is already the last epoch's figure
        name = "qualitative_last.png" if epoch == "last" else f"qualitative_epoch_{epoch:05d}.png"
        title = "last snapshot of each configuration" if epoch == "last" else f"epoch {epoch}"
        fig = prediction_grid(inputs["rgb"].numpy(), inputs["gt"].numpy(), columns, title)
        written.append(save(fig, out / name, dpi=100))  # the grid's own pixel size
    return written


def _draw(job) -> list[Path]:
    sns.set_theme(style="whitegrid", context="notebook")
    fn, *args = job
    return fn(*args)


def draw_all(runs: pd.DataFrame, curves: pd.DataFrame, snapshots: dict, out: Path, workers: int = 2) -> list[Path]:
    """Every figure, drawn in ``workers`` forked processes (matplotlib is single-threaded; most time is
    spent rendering and encoding PNGs). The order of the returned paths does not depend on ``workers``."""
    out.mkdir(parents=True, exist_ok=True)
    runs = labelled(runs)
    palette = palette_for(runs["group"])
    jobs = [(qualitative, runs, snapshots, out), (training_curves, runs, curves, palette, out),
            (eval_curves, runs, curves, palette, out), (subset_size, runs, palette, out)]
    if workers > 1 and "fork" in mp.get_all_start_methods():
        with ProcessPoolExecutor(workers, mp_context=mp.get_context("fork")) as pool:
            done = list(pool.map(_draw, jobs))
    else:
        done = [_draw(job) for job in jobs]
    return [*done[1], *done[2], *done[3], *done[0]]

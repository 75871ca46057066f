"""The report's README.md, assembled from the tables, comparisons and figures (formatting only)."""
from __future__ import annotations

import datetime as dt
import math
from pathlib import Path

import pandas as pd

from depthbench.metrics import METRIC_NAMES
from depthbench.report import paper, tables
from depthbench.report.query import Selection
from depthbench.report.tables import ORDER

__all__ = ["render"]



def _num(v, digits: int = 4) -> str:
    return "–" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


def _table(header: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def _values(series: pd.Series) -> str:
    vals = sorted({str(v) for v in series.dropna()})
    return ", ".join(f"`{v}`" for v in vals) if vals else "–"


def _provenance(sel: Selection, command: str) -> tuple[str, list[str]]:
    r = sel.runs
    eval_cols = sorted(c for c in r.columns if c.startswith("eval."))
    protocol = "; ".join(f"{c[5:]}: {_values(r[c])}" for c in eval_cols) or "not logged"
    commits = sorted({f"{c[:10]}{' (dirty)' if d == 'true' else ''}" for c, d in zip(r["commit"].fillna("unknown"),
                                                                                    r["git_dirty"])})
    commands = ["sweep command", f"`{sel.sweep['command']}`"] if "command" in sel.sweep else [
        "run commands", _values(r["command"])]
    rows = [["generated", dt.datetime.now().strftime("%Y-%m-%d %H:%M")], ["git commit", ", ".join(commits)],
            ["tracking URI", f"`{sel.uri}`"], ["selection", sel.description], commands,
            ["data source", _values(r["data_source"])], ["evaluation protocol", protocol],
            ["stems (backbone_weights)", _values(r["backbone_weights"])], ["rebuild this report", f"`{command}`"]]
    banners = []
    transfer = r[r["model"] == "transfer"]
    random_stems = transfer[transfer["backbone_weights"] != "imagenet"]
    if len(random_stems):
        banners.append(f"**{len(random_stems)} of {len(transfer)} Model 2 runs used random stems, not ImageNet** "
                       f"(`backbone_weights` = {_values(random_stems['backbone_weights'])}): they test the "
                       f"architecture, not transfer learning. See `model.net.pretrained`.")
    synthetic = r[~r["data_source"].fillna("").str.startswith("nyu")]  # nyu: the labeled file; nyu_csv: DenseDepth's
    if len(synthetic):
        banners.append(f"**{len(synthetic)} of {len(r)} runs used {_values(synthetic['data_source'])} data, not NYU "
                       f"Depth v2**: their numbers say nothing about the paper's. Use `data=nyu`.")
    return _table(["", ""], rows), banners


def _table1(t1: pd.DataFrame) -> str:
    def known(v) -> bool:
        return v is not None and v == v  # neither None nor NaN

    rows = [[f"`{r.schedule}`", r.phase, f"{int(r.start)}–{int(r.end)}" if known(r.start) else "–",
             f"{r.lr:g}" if known(r.lr) else "–", int(r.batch_size) if known(r.batch_size) else "–", r.runs,
             r.paper_epochs or "–", f"{r.paper_lr:g}" if known(r.paper_lr) else "–",
             int(r.paper_batch_size) if known(r.paper_batch_size) else "–"] for r in t1.itertuples()]
    return _table(["schedule", "phase", "epochs", "LR", "batch", "runs", "paper epochs", "paper LR", "paper batch"],
                  rows)


def _table2(t2: pd.DataFrame, paper_columns: bool) -> str:
    """Table 2's rows; beside the paper's normalised numbers (``paper_columns``), or, in metres, beside another
    paper's own results for a model it published (Model 0), when a row has them."""
    def cell(row, m):
        mean, std = row[f"{m}_mean"], row[f"{m}_std"]
        return _num(mean) + ("" if math.isnan(std) else f" ± {_num(std)}")

    header = ["configuration", "stems", "n", *(METRIC_NAMES[m] for m in ORDER)]
    if paper_columns:
        header += ["paper Abs Rel", "Δ Abs Rel", "paper RMSE", "Δ RMSE"]
    published = "published_abs_rel" in t2 and t2["published_abs_rel"].notna().any()
    if published:
        header += ["published Abs Rel", "published RMSE", "published δ1"]
    rows = []
    for _, row in t2.iterrows():
        cells = [row["group"], row["stems"], row["n"], *(cell(row, m) for m in ORDER)]
        if paper_columns:
            cells += [_num(row["paper_abs_rel"]), _num(row["diff_abs_rel"]), _num(row["paper_rmse"]),
                      _num(row["diff_rmse"])]
        if published:
            cells += [_num(row["published_abs_rel"], 3), _num(row["published_rmse"], 3),
                      _num(row["published_delta1"], 3)]
        rows.append(cells)
    return _table(header, rows)


def _models(mc: pd.DataFrame) -> str:
    rows = [[f"{r.group} ({r.name.split(' (')[0]})", r.n,  # "pure · rmse (Model 1)"
             f"{int(r.parameters):,}" if r.parameters == r.parameters else "–",
             f"{int(r.paper_parameters):,}" if r.paper_parameters == r.paper_parameters else "–",
             _num(r.abs_rel), _num(r.rmse), _num(r.final_loss, 5), _num(r.loss_threshold, 5),
             _num(r.epochs_to_threshold, 1), f"{r.wall_s / 60:.1f}"] for r in mc.itertuples()]
    return _table(["configuration", "n", "parameters", "paper parameters", "Abs Rel", "RMSE", "final train loss",
                   "loss threshold", "epochs to threshold", "wall min"], rows)


def _speed(sp: pd.DataFrame) -> list[str]:
    """Inference speed beside accuracy: one table per machine, so that no column holds speeds of two machines."""
    if sp is None or sp.empty:
        return []
    parts = ["## Inference speed beside accuracy", "",
             "Each run times its trained model at the end (`trainer.time_inference`): the whole model (stems included) "
             "on the test frames, eager, in the precision and layout it trained in, ms per image at batch 1 and images "
             "per second at the fastest batch it timed (mean ± std over runs; `speed.batches` in `runs.csv` lists each "
             "batch). One table per machine (`speed.device`): speeds of different machines are never in one column. "
             "The load average says how busy the machine was.", ""]
    for device, g in sp.groupby("device", sort=False):
        def cell(mean, std, digits):
            return _num(mean, digits) + ("" if math.isnan(std) else f" ± {_num(std, digits)}")

        parts += [f"**{device}**", "",
                  _table(["configuration", "timed in", "n", "Abs Rel (norm)", "RMSE (norm)", "ms/image (batch 1)",
                          "images/s (best batch)", "best batch", "threads", "load"],
                         [[r.group, r.timed_as, r.n, _num(r.abs_rel), _num(r.rmse),
                           cell(r.ms_batch1, r.ms_batch1_std, 1),
                           cell(r.images_per_s, r.images_per_s_std, 1), r.best_batch, r.threads or "–", r.load]
                          for r in g.itertuples()]), ""]
    return parts


def _study(s, study, runs: pd.DataFrame, heading: str) -> list[str]:
    """One study's best trial beside Table 1, its trials (pruned ones marked) and its importances."""
    t = study.trials
    parts = [f"### {heading}", ""] if heading else []
    if study.best is None:
        parts += ["No trial completed, so there is no best trial.", ""]
    else:
        b = t.loc[study.best]
        parts += [f"**Best trial: #{b.trial}, run {b['name']} (`{study.best}`), {s.metric} = {_num(b.objective)}.** "
                  f"Its schedule beside the paper's Table 1:", "", _table1(tables.table1(runs.loc[[study.best]])), ""]
    keys = list(s.space)
    shown = lambda v: f"{v:.4g}" if isinstance(v, float) else "–" if v is None else str(v)  # noqa: E731
    status = lambda r: f"PRUNED after epoch {int(r.pruned_epoch)}" if r.status == "PRUNED" else r.status  # noqa: E731
    parts += [_table(["trial", "run", "status", s.metric, "best so far", *keys],
                     [[f"**{r.trial}**" if i == study.best else r.trial, f"`{i}`", status(r), _num(r.objective),
                       _num(r.best_so_far), *(shown(r[k]) for k in keys)] for i, r in t.iterrows()]), ""]
    parts += ["Parameter importances (Optuna's default evaluator, fANOVA, seed 0, over the complete trials; few "
              "trials make it rough): " + (", ".join(f"`{k}` {v:.3f}" for k, v in study.importances.items())
                                            if study.importances else "not estimated (fewer than two complete trials, "
                                                                      "or no spread in the objective)") + ".", ""]
    return parts


def _verdict(s) -> list[str]:
    """Model 1 vs Model 2 under each model's best searched schedule, beside the hand-picked schedule (each study's
    trial 0 when the sweeper enqueued the defaults), with what the evidence is and the command for more."""
    from depthbench.report.search import seeds_command

    by_model = {st.trials["model"].iloc[0]: st for st in s.studies if st.trials["model"].nunique() == 1}
    if not {"pure", "transfer"} <= set(by_model):
        return []
    better = (lambda a, b: a > b) if s.direction == "maximize" else (lambda a, b: a < b)
    rows, values = [], {}
    for model in ("pure", "transfer"):
        st = by_model[model]
        t = st.trials
        first = t[(t["trial"] == 0) & (t["status"] == "COMPLETE")]
        hand = float(first["objective"].iloc[0]) if s.enqueued and len(first) else math.nan
        best = float(t.loc[st.best, "objective"]) if st.best is not None else math.nan
        values[model] = (hand, best)
        rows.append([paper.model_name(model), f"`{st.name}`", _num(hand),
                     f"#{t.loc[st.best, 'trial']} (`{st.best}`)" if st.best is not None else "–", _num(best),
                     f"{(t['status'] == 'COMPLETE').sum()} / {(t['status'] == 'PRUNED').sum()} / "
                     f"{(t['status'] == 'FAIL').sum()}"])
    parts = ["### Model 1 vs Model 2 under each model's best schedule", "",
             _table(["model", "study", f"{s.metric}, hand-picked schedule (trial 0)", "best trial",
                     f"{s.metric}, best searched schedule", "complete / pruned / failed"], rows), ""]

    def order(i: int) -> str | None:
        a, b = values["pure"][i], values["transfer"][i]
        if math.isnan(a) or math.isnan(b):
            return None
        return "Model 1" if better(a, b) else "Model 2" if better(b, a) else "neither"

    hand, best = order(0), order(1)
    if best is None:
        parts += ["A model's search has no complete trial: no comparison.", ""]
    else:
        line = f"Under each model's best searched schedule **{best}** is better ({s.metric})"
        if hand is not None:
            line += (f"; under the hand-picked schedule {hand} is: the order "
                     f"**{'holds' if hand == best else 'changes'}**")
        parts += [line + ".", ""]
    parts += ["**This is not yet a verdict.** Each value is one training run (one seed), and each best value is "
              "the best of its search's trials, which favours the model whose search was luckier or noisier; no "
              "bootstrap or seed spread backs it. To decide, train each best schedule over seeds (then "
              "`python -m depthbench.report` on those runs compares them with the paired bootstrap):", "", "```bash",
              *(seeds_command(s, by_model[m]) for m in ("pure", "transfer") if by_model[m].best is not None),
              "```", ""]
    return parts


def _search(s, runs: pd.DataFrame) -> list[str]:
    """A search's section: per study its best trial beside Table 1, its trials and importances; the figures; the
    Model 1 vs Model 2 comparison under each model's best schedule when the search ran one study per model."""
    t = s.trials
    counts = {k: int((t["status"] == k).sum()) for k in ("COMPLETE", "PRUNED", "FAIL")}
    parts = ["## Search — the schedules Optuna found", "",
             f"{len(t)} trials in {len(s.studies)} stud{'y' if len(s.studies) == 1 else 'ies'} ({counts['COMPLETE']} "
             f"complete, {counts['PRUNED']} pruned, {counts['FAIL']} failed), each one run of this sweep, "
             f"{s.direction} final `{s.metric}` (what each job returned). Pruner: {s.pruner}. A pruned trial was "
             f"stopped at an evaluation because its `{s.metric}` there was worse than the pruner allows: its run is "
             f"KILLED and tagged `search.pruned=true` (with the epoch), its value is the one when stopped, not a final "
             f"one, and it is never the best trial.", ""]
    if s.asked and s.asked > len(t):
        parts += [f"**{s.asked - len(t)} of the {s.asked} trials asked left no run**: the rules refused their "
                  f"values before a run opened (the sweep's log gives each reason); they are not counted above.", ""]
    for study in s.studies:
        parts += _study(s, study, runs, f"Study `{study.name}`" if len(s.studies) > 1 else "")
    parts += [f"![{p.stem}](figures/{p.name})\n" for p in s.figures]
    return parts + _verdict(s)


def render(sel: Selection, t1, t2_norm, t2_m, mc, comparisons, incomplete, figures: list[Path], out: Path,
           command: str, title: str, search=None, speed: pd.DataFrame | None = None) -> str:
    provenance, banners = _provenance(sel, command)
    n_done = len(sel.runs) - len(incomplete)
    parts = [f"# {title}", "", provenance, ""]
    parts += [f"> ⚠ {b}" + "\n" for b in banners]
    parts += ["## Runs", "", f"{len(sel.runs)} runs selected: {n_done} complete, {len(incomplete)} failed or "
              f"unfinished (listed at the end). Every number below is a logged metric or param of these runs; "
              f"`runs.csv` holds them, one row per run.", ""]
    parts += ["## Table 1 — the schedules trained", "", _table1(t1) if len(t1) else "No schedule logged.", ""]
    parts += _search(search, sel.runs) if search is not None else []
    parts += ["## Table 2 — final test metrics (normalised depth units, as the paper reports)", "",
              "Mean ± std over seeds (n runs). The paper's Table 2 gives Model 2 only; Δ = ours − paper.", ""]
    parts += [_table2(t2_norm, True) if len(t2_norm) else "No complete run.", ""]
    parts += ["### The same in metres", "", _table2(t2_m, False) if len(t2_m) else "No complete run.", ""]
    shown = [m for m in paper.PUBLISHED if len(t2_m) and (t2_m["model"] == m).any()]  # models another paper reports
    parts += [f"Published {paper.model_name(m)} values: {paper.PUBLISHED[m]['protocol']}. Not the same protocol as "
              f"these runs' (see the header): a reference point, not a difference." for m in shown]
    parts += [""] if shown else []
    model0 = " (and Model 0, Eigen et al. 2014)" if "eigen2014" in set(mc.get("model", ())) else ""
    parts += ["## Model 1 vs Model 2" + model0, "",
              "Epochs to threshold: the first epoch whose mean training loss is at or below the threshold, "
              "1.1 × the highest final training loss among the configurations with that loss (averaged over seeds).",
              "", _models(mc) if len(mc) else "No complete run.", ""]
    parts += _speed(speed)
    parts += ["## How sure each comparison is", "",
              "Paired bootstrap over test images (10,000 resamples) of the per-image metric from each run's last "
              "evaluation, averaged over seeds; 95 % interval. It covers which test images were drawn, not seed "
              "spread (see the std in Table 2).", ""]
    parts += [f"- {s}" for s in comparisons["sentence"]] if len(comparisons) else [
        "No pair of configurations differing in one factor with per-image metrics."]
    parts += ["", "## Figures", ""]
    parts += [f"![{p.stem}](figures/{p.name})\n" for p in figures] or ["No figure: no curve or snapshot was logged."]
    parts += ["", "## Failed or unfinished runs", ""]
    parts += [_table(["run", "id", "status", "last epoch", "reason"],
                     [[r.name, f"`{r.run_id}`", r.status, _num(r.last_epoch, 0), str(r.reason).replace("\n", " ")[:300]]
                      for r in incomplete.itertuples()]) if len(incomplete) else "None."]
    text = "\n".join(parts) + "\n"
    (out / "README.md").write_text(text)
    return text


"""A search's part of the report (a sweep whose parent is tagged ``search``: hydra/sweeper=search).

From the child runs alone: each trial's study and number (its ``search.trial.*`` params), its searched values (its
``overrides`` tag, parsed with the space's own parser, ``depthbench.search.space``), its status (COMPLETE; PRUNED: the
run is KILLED and tagged ``search.pruned``, its objective the value at the epoch it was stopped; FAIL) and its
objective (its final ``search_metric``), rebuilt into one Optuna study per search (``create_study`` + ``add_trial``)
for Optuna's own parameter importances with its default evaluator (fANOVA; optuna ≥ 3 no longer breaks on new
scikit-learn). With one study per model (``hydra.sweeper.per``) it adds each model's best schedule and the Model 1
vs Model 2 comparison under it.
"""
from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib.pyplot as plt
import pandas as pd

from depthbench.report.plots import save  # also selects the Agg backend

__all__ = ["SearchRecord", "Study", "analyse", "space", "by_trial", "seeds_command"]

log = logging.getLogger(__name__)


@dataclass
class Study:
    name: str
    # index run_id: trial, name, model, status, objective, best_so_far, pruned_epoch, searched keys
    trials: pd.DataFrame
    best: str | None  # the best COMPLETE trial's run id
    importances: dict[str, float] = field(default_factory=dict)  # empty: too few complete trials to estimate them


@dataclass
class SearchRecord:
    metric: str
    direction: str  # minimize | maximize
    asked: int | None  # trials asked over all studies: more than the runs when the rules refused some
    space: dict  # Optuna distributions of the searched keys
    fixed: dict[str, str]
    studies: list[Study]
    pruner: str  # how the report names it: "none", or the pruner's class and arguments
    enqueued: bool  # each study's trial 0 trained the config's own values of the searched keys (hand-picked)
    figures: list[Path] = field(default_factory=list)

    @property
    def trials(self) -> pd.DataFrame:
        return pd.concat([s.trials for s in self.studies])


def space(tags: dict) -> tuple[dict, dict]:
    """A search's (Optuna distributions of the searched keys, fixed overrides) from its parent's tags
    (``depthbench.search.sweeper.parent_tags``): keys the command line fixed are not searched, as the sweeper reads
    them."""
    from depthbench.search.space import read

    return read(json.loads(tags["search_space"]))


def _value(text: str, distribution):
    """An override's text as the distribution's value (a choice's own object, an int, a float)."""
    choices = getattr(distribution, "choices", None)
    if choices is not None:
        return next(c for c in choices if str(c) == text)
    return int(text) if type(distribution).__name__ == "IntDistribution" else float(text)


def _trials(runs: pd.DataFrame, space: dict, metric: str, higher: bool) -> pd.DataFrame:
    rows = []
    for run_id, r in runs.iterrows():
        given = dict(o.split("=", 1) for o in str(r.get("overrides") or "").split() if "=" in o)
        value = r.get(f"metric.{metric}", math.nan)
        finite = isinstance(value, float) and math.isfinite(value)
        status = ("PRUNED" if r.get("pruned") == "true" else
                  "COMPLETE" if r["status"] == "FINISHED" and finite else "FAIL")
        rows.append({"run_id": run_id, "trial": int(r["trial"]) if pd.notna(r.get("trial")) else None,
                     "name": r["name"], "model": r["model"], "status": status,
                     "objective": value if status != "FAIL" else math.nan,
                     "pruned_epoch": int(r["pruned_epoch"]) if status == "PRUNED" else None,
                     **{k: _value(given[k], d) if k in given else None for k, d in space.items()}})
    trials = pd.DataFrame(rows).set_index("run_id")
    if trials["trial"].isna().any():  # runs of another sweeper: start order
        trials["trial"] = range(len(trials))
    trials = trials.sort_values("trial").astype({"trial": int})
    done = trials["objective"].where(trials["status"] == "COMPLETE")
    best = done.cummax() if higher else done.cummin()
    trials.insert(trials.columns.get_loc("objective") + 1, "best_so_far", best.ffill())
    return trials


def _importances(trials: pd.DataFrame, space: dict, direction: str) -> dict[str, float]:
    import warnings

    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)
    study = optuna.create_study(direction=direction)
    for _, t in trials.iterrows():  # the complete trials: what Optuna's importances are computed from
        if t["status"] == "COMPLETE" and all(t[k] is not None for k in space):
            study.add_trial(optuna.trial.create_trial(params={k: t[k] for k in space}, distributions=space,
                                                      value=float(t["objective"])))
    if len(study.trials) < 2:
        return {}
    try:
        evaluator = optuna.importance.FanovaImportanceEvaluator(seed=0)  # Optuna's default, seeded
        return {k: float(v) for k, v in optuna.importance.get_param_importances(
            study, evaluator=evaluator, params=list(space)).items()}
    except (RuntimeError, ValueError, ImportError) as e:  # e.g. every trial with the same objective
        log.warning("no parameter importances for this search (%s: %s)", type(e).__name__, e)
        return {}


def _history(studies: list[Study], metric: str, path: Path) -> Path:
    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    for i, s in enumerate(studies):
        color, t, label = f"C{i}", s.trials, "" if len(studies) == 1 else f"{s.name}: "
        done, pruned = t[t["status"] == "COMPLETE"], t[t["status"] == "PRUNED"]
        ax.plot(done["trial"], done["objective"], "o", color=color, label=f"{label}complete trial")
        if len(pruned):
            ax.plot(pruned["trial"], pruned["objective"], "x", color=color, ms=8,
                    label=f"{label}pruned (value when stopped)")
        ax.step(t["trial"], t["best_so_far"], where="post", color=color, label=f"{label}best so far")
        for j, x in enumerate(t[t["status"] == "FAIL"]["trial"]):
            ax.axvline(x, color=color, alpha=0.4, ls=":", label=f"{label}failed trial" if j == 0 else None)
        if s.best is not None:
            ax.plot(t.loc[s.best, "trial"], t.loc[s.best, "objective"], "*", color=color, ms=14, mec="k")
    ax.set(xlabel="trial", ylabel=metric, title="Optimisation history (★ best)")
    ax.xaxis.get_major_locator().set_params(integer=True)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return save(fig, path)


def _importance_figure(studies: list[Study], path: Path) -> Path:
    shown = [s for s in studies if s.importances]
    keys = list(shown[0].importances)[::-1]
    fig, ax = plt.subplots(figsize=(6.5, 0.6 + 0.4 * len(keys) * len(shown)))
    height = 0.8 / len(shown)
    for i, s in enumerate(shown):
        ax.barh([k + i * height for k in range(len(keys))], [s.importances.get(k, 0.0) for k in keys], height,
                label=s.name if len(shown) > 1 else None)
    ax.set_yticks([k + height * (len(shown) - 1) / 2 for k in range(len(keys))], keys)
    ax.set(xlabel="importance (Optuna's fANOVA; sums to 1 per study)", title="Parameter importances")
    if len(shown) > 1:
        ax.legend(fontsize=7)
    fig.tight_layout()
    return save(fig, path)


def analyse(runs: pd.DataFrame, sweep_tags: dict, figures: Path) -> SearchRecord | None:
    """The search's studies, each with its trials, best trial and importances, and the figures; None when the sweep
    was not a search."""
    if "search_space" not in sweep_tags:
        return None
    metric, direction = sweep_tags["search_metric"], sweep_tags["search_direction"]  # the direction Optuna was given
    searched, fixed = space(sweep_tags)
    studies = []
    names = runs["study"] if "study" in runs else pd.Series(None, index=runs.index)
    for name, group in runs.groupby(names.fillna(sweep_tags.get("name", "search")), sort=True):
        trials = _trials(group, searched, metric, direction == "maximize")
        done = trials[trials["status"] == "COMPLETE"]["objective"]
        best = (done.idxmax() if direction == "maximize" else done.idxmin()) if len(done) else None
        studies.append(Study(str(name), trials, best, _importances(trials, searched, direction)))
    drawn = [_history(studies, metric, figures / "search_history.png")]
    if any(s.importances for s in studies):
        drawn.append(_importance_figure(studies, figures / "search_importances.png"))
    asked = int(sweep_tags["search_trials"]) if sweep_tags.get("search_trials", "").isdigit() else None
    pruner = json.loads(sweep_tags.get("search_pruner") or "null")
    named = "none" if not pruner else f"`{pruner.pop('_target_')}` " + ", ".join(f"{k}={v}" for k, v in pruner.items())
    enqueued = sweep_tags.get("search_enqueue_defaults") == "true"
    return SearchRecord(metric, direction, asked, searched, fixed, studies, named, enqueued, drawn)


def by_trial(runs: pd.DataFrame, s: SearchRecord) -> pd.DataFrame:
    """``runs`` with each trial's schedule named ``<schedule> #<trial>`` (``#<trial> [<study>]`` with several
    studies): the paper's tables then show each trial as its own configuration, not as seeds of one pooled into a
    mean ± std. The enqueued trial 0 of each study is the same schedule in all: ``<schedule> (defaults)``, so the
    bootstrap compares the studies' models under it."""
    label = {}
    for st in s.studies:
        for run_id, t in st.trials.iterrows():
            label[run_id] = ("(defaults)" if s.enqueued and t["trial"] == 0 else
                             f"#{t['trial']}" + (f" [{st.name}]" if len(s.studies) > 1 else ""))
    return runs.assign(schedule=[f"{v} {label[i]}" if i in label else v for i, v in runs["schedule"].items()])


def seeds_command(s: SearchRecord, study: Study, seeds: str = "0,1,2") -> str:
    """The command that trains ``study``'s best trial over seeds (what a verdict needs; a search trains each once)."""
    b = study.trials.loc[study.best]
    study_keys = lambda k: k.startswith(("search.", "hydra.")) or k in ("experiment", "model",
                                                                        "trainer.seed")  # noqa: E731
    fixed = [f"{k}={v}" for k, v in s.fixed.items() if not study_keys(k)]  # the study's own keys: not what runs train
    shown = lambda v: repr(float(v)) if isinstance(v, float) else str(v)  # noqa: E731  full precision
    return " ".join(["python -m depthbench -m", f"model={b['model']}", "schedule=searched", *fixed,
                     *(f"{k}={shown(b[k])}" for k in s.space), f"trainer.seed={seeds}"])

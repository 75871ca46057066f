"""The report: the paper's tables and figures rebuilt from the MLflow store, beside the paper's numbers.

``build(uri, ...)`` selects runs (``query``), computes tables (``tables``), paired-bootstrap comparisons
(``stats``) and figures (``plots``) from DataFrames alone, and writes ``<out>/README.md``,
``<out>/figures/*.png`` and ``<out>/runs.csv`` (``markdown``).
"""
from __future__ import annotations

import logging
import shlex
import time
from pathlib import Path

from depthbench.report import markdown, plots, published, search, stats, tables
from depthbench.report.query import select

__all__ = ["build"]

log = logging.getLogger(__name__)


def build(uri: str, out: Path | str | None = None, experiment: str = "depthbench", sweep: str | None = None,
          filter_string: str = "", title: str | None = None, n_boot: int = 10_000,
          published_csv: Path | str | None = None) -> Path:
    """Writes the report for the selected runs into ``out`` (default ``reports/<sweep or experiment>``);
    returns the README's path. ``published_csv``: the published rows set beside matching measurements (default
    ``published.PUBLISHED_CSV``)."""
    tic = time.perf_counter()
    published.load_published(published_csv or published.PUBLISHED_CSV)  # a bad table is refused before any work
    sel = select(uri, experiment, sweep, filter_string)
    out = Path(out) if out else Path("reports") / (sel.sweep.get("name") or experiment)
    (out / "figures").mkdir(parents=True, exist_ok=True)
    sel.runs.drop(columns=["phases"]).assign(phases=sel.runs["phases"].map(repr)).to_csv(out / "runs.csv")
    every = sel.runs  # trained and evaluated: the by-protocol section shows both
    trained = published.training_runs(every)
    runs = every[trained]  # the paper's tables, curves and comparisons are of training runs only
    sel.runs = runs = runs.drop(columns=[c for c in runs.columns if c.startswith("eval.") and runs[c].isna().all()])
    sel.curves = sel.curves[sel.curves["run_id"].isin(runs.index)]
    sel.per_image = sel.per_image[sel.per_image["run_id"].isin(runs.index)]
    command = " ".join(["python -m depthbench.report", f"--tracking-uri {uri}", f"--experiment {experiment}",
                        *([f"--sweep {sel.sweep['run_id']}"] if sweep else []),
                        *([f"--filter {shlex.quote(filter_string)}"] if filter_string else []),
                        *([f"--published {published_csv}"] if published_csv else []), f"--out {out}"])
    by_protocol = published.section(every, published_csv)
    if runs.empty:  # evaluations alone: their section is the report
        heading = title or f"Report: {sel.sweep.get('name') or experiment}"
        (out / "README.md").write_text(f"# {heading}\n\n{len(every)} evaluation runs selected ({sel.description}); "
                                       f"rebuild: `{command}`.\n\n{by_protocol}")
        return out / "README.md"
    selected = time.perf_counter()
    searched = search.analyse(runs, sel.sweep, out / "figures")  # None unless the sweep was a search (its parent's tag)
    if searched is not None:
        sel.runs = runs = search.by_trial(runs, searched)
    figures = plots.draw_all(runs, sel.curves, sel.snapshots, out / "figures")
    drawn = time.perf_counter()
    markdown.render(sel, tables.table1(runs), tables.table2(runs, "norm"), tables.table2(runs, "m"),
                    tables.model_comparison(runs, sel.curves),
                    stats.comparisons(runs, sel.per_image, n_boot=n_boot), tables.incomplete(runs, sel.curves),
                    figures, out, command, title or f"Report: {sel.sweep.get('name') or experiment}", searched,
                    tables.speed(runs))
    with open(out / "README.md", "a") as f:  # after the paper's sections: the evaluated runs and published rows
        f.write("\n" + by_protocol)
    done = time.perf_counter()
    log.info("report of %d runs in %.1f s (query %.1f, figures %.1f, tables and statistics %.1f): %s", len(runs),
             done - tic, selected - tic, drawn - selected, done - drawn, out / "README.md")
    return out / "README.md"

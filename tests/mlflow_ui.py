"""The MLflow UI (3.18's React app) in headless Chromium, for tests/test_ui.py and scripts/ui_screenshots.py
(``python -m scripts.ui_screenshots``).

Debian's ``chromium`` driven by Playwright from PyPI (``executable_path``: Playwright's own browser download is never
used). Pages come from a server the caller started on 127.0.0.1; any request elsewhere is aborted. Every step waits
for what it needs on the page (a row, a cell, a heading), never a fixed time.
"""
from __future__ import annotations

import re
import shutil
from contextlib import contextmanager

__all__ = ["sweep_runs", "chromium_path", "playwright_missing", "browser", "open_training_view", "expand_run",
           "show_metric_columns",
           "run_row", "table_cell"]

# the assistant panel opens itself on a first visit and would cover a third of every screenshot
_QUIET = ("localStorage.setItem('mlflow.assistant.panelOpen_v1', 'false');"
          "localStorage.setItem('mlflow.assistant.fab.autoOpenedOnFirstLoad_v1', 'true');")
_LOOPBACK = re.compile(r"^https?://127\.0\.0\.1[:/]")


def sweep_runs(uri: str):
    """(client, experiment, parent run, child runs) of the one sweep in the store ``uri``."""
    from mlflow.tracking import MlflowClient

    client = MlflowClient(uri)
    exp = client.get_experiment_by_name("depthbench")
    runs = client.search_runs([exp.experiment_id])
    (parent,) = [r for r in runs if r.data.tags.get("sweep") == "true"]
    return client, exp, parent, [r for r in runs if r is not parent]


def chromium_path() -> str | None:
    """Debian's chromium (``apt-get install chromium``), else whatever ``chromium`` is on PATH."""
    return shutil.which("chromium") or shutil.which("chromium-browser")


def playwright_missing() -> str | None:
    """Why the browser cannot be driven here, or None."""
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "playwright is not installed (pip install -e '.[test]')"
    if chromium_path() is None:
        return "chromium is not installed (Debian: apt-get install chromium)"
    return None


@contextmanager
def browser(width: int = 1280, height: int = 800, timeout_s: float = 60):
    """``with browser() as page:`` a fresh profile (no stored UI state) in a ``width``×``height`` window."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        chromium = p.chromium.launch(executable_path=chromium_path())
        try:
            context = chromium.new_context(viewport={"width": width, "height": height})
            context.set_default_timeout(timeout_s * 1000)  # a cold UI on a busy CI core takes ~10 s to its first table
            context.route(lambda url: not _LOOPBACK.match(url), lambda route: route.abort())
            context.add_init_script(_QUIET)
            yield context.new_page()
        finally:
            chromium.close()


def open_training_view(page, url: str, experiment_id: str) -> None:
    """The experiment's runs table as a user reaches it: 3.18 opens every experiment in its GenAI view (the
    ``mlflow.experimentKind`` tag does not change that), so pick "Model training" in the sidebar as they would."""
    page.goto(f"{url}/#/experiments/{experiment_id}")
    page.get_by_text("Model training", exact=True).click()
    page.wait_for_url(re.compile(rf"#/experiments/{experiment_id}/runs\?.*workflowType=machine_learning"))
    page.locator(".ag-row").first.wait_for()


def run_row(page, run_id: str):
    """The table's row of a run (ag-grid keys its rows by run id; pinned and scrolled parts are separate elements)."""
    return page.locator(f'.ag-row[row-id="{run_id}"]')


def table_cell(page, run_id: str, column: str):
    """A run's cell in a column: ``attributes.`Run Name```, ``attributes.`Models```, ``metrics.`test_norm/abs_rel```."""
    return run_row(page, run_id).locator(f'[col-id="{column}"]')


def expand_run(page, parent_id: str, child_ids) -> None:
    """Unfold a sweep's parent (its children are nested under it) and wait until every child's row is there."""
    table_cell(page, parent_id, "attributes.`Run Name`").locator("button").click()
    for child in child_ids:
        run_row(page, child).first.wait_for()


def show_metric_columns(page, *keys: str, hide=()) -> None:
    """Tick metric columns in the "Columns" menu (3.18 shows none by default), untick the attribute columns in
    ``hide`` (``Source``, ``Dataset``…), and close the menu."""
    page.get_by_role("button", name="Columns").click()
    search = page.get_by_placeholder("Search columns")
    for name in (*keys, *hide):
        search.fill(name)
        title = page.locator(".du-bois-light-tree-title", has_text=re.compile(rf"^{re.escape(name)}$"))
        page.locator(".du-bois-light-tree-treenode", has=title).locator(".du-bois-light-tree-checkbox").click()
    page.keyboard.press("Escape")
    for key in keys:
        page.locator(f'.ag-header-cell[col-id="metrics.`{key}`"]').first.wait_for(state="attached")

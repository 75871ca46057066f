"""python -m scripts.ui_screenshots [--out docs] [--work DIR] (from the repo root, which holds the tests' server and
browser helpers, tests/servers.py and tests/mlflow_ui.py): the README's two MLflow UI screenshots,
``ui-runs-table.png`` (the experiment's training view, the sweep unfolded, three test metrics as columns; its top
480 px, the rest is empty) and
``ui-metric-charts.png`` (the best run's "Model metrics" tab).

It trains a small 2×2 sweep (model × loss, 8 epochs on 8 synthetic frames, final models logged; a few minutes on
2 cores) in DIR (default: a temp dir; a DIR that already holds it is reused), serves it with ``mlflow server`` on
127.0.0.1 and reads it in headless Chromium with the steps tests/test_ui.py checks (tests/mlflow_ui.py).
"""
import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path


from tests.mlflow_ui import (browser, expand_run, open_training_view, playwright_missing, show_metric_columns,
                             sweep_runs, table_cell)
from tests.servers import mlflow_server

ROOT = Path(__file__).resolve().parents[1]

SWEEP = ["-m", "model=pure,transfer", "loss=rmse,rmsle", "schedule=constant",
         "schedule.phases=[{start:0,end:8,lr:1e-3,batch_size:2}]", "schedule.snapshot_epochs=[]", "subset=8",
         "data.source.test_size=4", "trainer.eval_every=1", "trainer.snapshot_images=2", "tracking.log_models=final"]
COLUMNS = ["test_norm/abs_rel", "test_norm/rmse", "test_norm/delta1"]


def train(work: Path) -> None:
    if (work / "mlflow.db").exists():
        return
    env = {**os.environ, "TQDM_DISABLE": "1", "MLFLOW_DISABLE_TELEMETRY": "true",
           "DEPTHBENCH_CACHE": str(work / "cache")}
    env.pop("MLFLOW_TRACKING_URI", None)
    env.pop("DEPTHBENCH_PARENT_RUN_ID", None)
    subprocess.run([sys.executable, "-m", "depthbench", *SWEEP], cwd=work, env=env, check=True)


def shoot(url: str, experiment_id: str, parent, children, out: Path) -> None:
    """Both screenshots from the server at ``url``; the charts are the best run's by the first column's metric."""
    best = min(children, key=lambda r: r.data.metrics[COLUMNS[0]])
    with browser(1280, 800) as page:
        open_training_view(page, url, experiment_id)
        expand_run(page, parent.info.run_id, [r.info.run_id for r in children])
        show_metric_columns(page, *COLUMNS, hide=("Dataset", "Source"))  # room for the metrics in 1280 px
        # the table greys out while it refetches for the new columns; a reload draws it at once from the choices
        # the UI keeps in the browser (columns, the unfolded sweep)
        page.reload()
        for r in children:
            table_cell(page, r.info.run_id, f"metrics.`{COLUMNS[0]}`").wait_for()
        page.screenshot(path=out / "ui-runs-table.png", clip={"x": 0, "y": 0, "width": 1280, "height": 480})
        page.goto(f"{url}/#/experiments/{experiment_id}/runs/{best.info.run_id}/model-metrics")
        page.get_by_placeholder("Search metric charts").fill("test_norm")
        page.locator(".js-plotly-plot").first.wait_for()
        page.screenshot(path=out / "ui-metric-charts.png")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=ROOT / "docs")
    parser.add_argument("--work", type=Path, default=None, help="where the sweep is trained (default: a temp dir)")
    args = parser.parse_args(argv)
    if why := playwright_missing():
        sys.exit(f"cannot take the screenshots: {why}")
    work = args.work or Path(tempfile.mkdtemp(prefix="depthbench-ui-"))
    work.mkdir(parents=True, exist_ok=True)
    train(work)
    uri = f"sqlite:///{work.resolve() / 'mlflow.db'}"
    _, exp, parent, children = sweep_runs(uri)
    args.out.mkdir(parents=True, exist_ok=True)
    with mlflow_server(uri, work / "served-artifacts") as server:
        shoot(server.url, exp.experiment_id, parent, children, args.out)
    for name in ("ui-runs-table.png", "ui-metric-charts.png"):
        print(f"{args.out / name} ({(args.out / name).stat().st_size // 1024} kB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

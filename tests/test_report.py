"""The report from a store filled with known runs (no training): tables, statistics, figures, markdown, errors."""
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from depthbench.errors import DepthbenchError
from depthbench.report import build, tables
from tests.fake_store import fake_run, fake_sweep
from depthbench.report.query import select
from depthbench.report.stats import comparisons, paired_bootstrap
from tests.conftest import premade_store

ABS_REL = {("pure", 0): 0.24, ("pure", 1): 0.26, ("transfer", 0): 0.20, ("transfer", 1): 0.21}


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """A sweep of 2 models x 2 losses x 2 seeds, one FAILED and one RUNNING child, and one run outside it."""
    root = tmp_path_factory.mktemp("report")
    uri = premade_store(root)
    parent = fake_sweep(uri, command="python -m depthbench -m model=pure,transfer loss=rmse,rmsle")
    for (model, seed), abs_rel in ABS_REL.items():
        for loss in ("rmse", "rmsle"):
            fake_run(uri, model=model, loss=loss, seed=seed, abs_rel=abs_rel, rmse=0.1 + seed / 100, parent=parent)
    fake_run(uri, model="pure", loss="rmse", seed=7, parent=parent, outcome="FAILED")
    fake_run(uri, model="pure", loss="rmse", seed=8, parent=parent, outcome="RUNNING")
    fake_run(uri, model="transfer", loss="silog", seed=0)  # not in the sweep
    return uri, parent, root


@pytest.fixture(scope="module")
def sel(store):
    return select(store[0], sweep=store[1])


def test_selection_by_sweep_and_filter(store):
    uri, parent, _ = store
    sel = select(uri, sweep=parent)
    assert len(sel.runs) == 10 and set(sel.runs["loss"]) == {"rmse", "rmsle"}
    assert sel.sweep["run_id"] == parent and select(uri, sweep="latest").sweep["run_id"] == parent
    assert len(select(uri).runs) == 11  # the whole experiment, sweep parent left out
    assert set(select(uri, filter_string="params.loss = 'silog'").runs["loss"]) == {"silog"}
    # per-image rows of each finished run's last evaluation; curves with their epochs
    assert sel.per_image.groupby("run_id").size().eq(16).all() and sel.per_image["epoch"].eq(10).all()
    loss = tables.epoch_curve(sel.curves, "train/epoch_loss")
    assert loss.groupby("run_id")["epoch"].max().max() == 10
    assert set(tables.epoch_curve(sel.curves, "test_norm/abs_rel")["epoch"]) == {5, 10}


def test_table2_is_the_mean_and_std_over_seeds_beside_the_paper(sel):
    t2 = tables.table2(sel.runs).set_index("group")
    assert list(t2.index) == ["pure · rmse", "pure · rmsle", "transfer · rmse", "transfer · rmsle"]
    row = t2.loc["transfer · rmsle"]
    assert row["n"] == 2 and row["seeds"] == "0 1" and row["stems"] == "random"  # backbone_weights, in every row
    assert row["abs_rel_mean"] == pytest.approx(0.205) and row["abs_rel_std"] == pytest.approx(np.std([0.2, 0.21],
                                                                                                      ddof=1))
    assert row["rmse_mean"] == pytest.approx(0.105)
    assert row["paper_abs_rel"] == 0.1598 and row["diff_abs_rel"] == pytest.approx(0.205 - 0.1598)
    assert np.isnan(t2.loc["pure · rmse", "paper_abs_rel"])  # the paper's Table 2 is Model 2 only
    metres = tables.table2(sel.runs, "m").set_index("group")
    assert metres.loc["pure · rmse", "rmse_mean"] == pytest.approx(4 * 0.105)  # the fake store's scale


def test_table1_and_model_comparison(sel):
    t1 = tables.table1(sel.runs)
    assert list(t1["end"].iloc[:2]) == [5, 10] and list(t1["lr"].iloc[:2]) == [1e-3, 1e-4]
    assert t1["paper_epochs"].tolist() == ["0–250", "250–750", "750–1750"]  # the paper's third phase unmatched
    mc = tables.model_comparison(sel.runs, sel.curves).set_index("group")
    assert mc.loc["pure · rmse", "parameters"] == 711_697 and mc.loc["pure · rmse", "paper_parameters"] == 711_682
    # fake loss: rmse + 0.5 exp(-epoch/3) with rmse 0.10/0.11 by seed; threshold 1.1 x the worst final mean
    final = np.mean([0.10 + 0.5 * np.exp(-10 / 3), 0.11 + 0.5 * np.exp(-10 / 3)])
    assert mc.loc["pure · rmse", "loss_threshold"] == pytest.approx(1.1 * final)
    assert 1 <= mc.loc["pure · rmse", "epochs_to_threshold"] <= 10


def test_failed_and_running_runs_are_listed_not_dropped(sel):
    bad = tables.incomplete(sel.runs, sel.curves).set_index("status")
    assert set(bad.index) == {"FAILED", "RUNNING"}
    assert "fake failure half way" in bad.loc["FAILED", "reason"] and bad.loc["FAILED", "last_epoch"] == 5
    assert "kill -9" in bad.loc["RUNNING", "reason"]


def test_paired_bootstrap():
    d, lo, hi = paired_bootstrap(np.full(20, 0.01))
    assert (d, lo, hi) == pytest.approx((0.01, 0.01, 0.01))  # no spread, no doubt
    diff = np.random.default_rng(0).normal(0, 1, 400)
    d, lo, hi = paired_bootstrap(diff - diff.mean())
    assert lo < 0 < hi and abs(d) < 1e-12
    assert hi - lo == pytest.approx(2 * 1.96 / np.sqrt(400), rel=0.15)  # the normal interval for the mean


def test_comparisons_name_the_pair_and_say_whether_it_matters(sel):
    c = comparisons(sel.runs, sel.per_image, n_boot=2000)
    model = c[(c["factor"] == "model") & (c["context"] == "RMSE") & (c["metric"] == "abs_rel")].iloc[0]
    assert model["diff"] == pytest.approx(0.205 - 0.25) and model["significant"]
    assert model["sentence"].startswith("Model 2 (transfer) vs Model 1 (pure CNN) on RMSE: Abs Rel -0.0450 [")
    assert "significant: Model 2 (transfer) is better" in model["sentence"]
    loss = c[(c["factor"] == "loss") & (c["metric"] == "abs_rel")]
    assert len(loss) == 2 and loss["diff"].abs().max() < 1e-9 and not loss["significant"].any()
    assert "— not significant (16 test images, 2 vs 2 runs)." in loss["sentence"].iloc[0]


def test_build_writes_the_markdown_figures_and_csv(store, tmp_path):
    uri, parent, _ = store
    readme = build(uri, tmp_path / "study", sweep=parent, n_boot=500)
    text = readme.read_text()
    for section in ("## Table 1", "## Table 2", "### The same in metres", "## Model 1 vs Model 2",
                    "## How sure each comparison is", "## Figures", "## Failed or unfinished runs"):
        assert section in text
    assert "0.2050 ± 0.0071" in text and "0.1598" in text  # transfer · rmsle, beside the paper's Abs Rel
    assert "random stems, not ImageNet" in text and "not NYU Depth v2" in text  # the banners
    assert "python -m depthbench -m model=pure,transfer loss=rmse,rmsle" in text and uri in text
    assert "fake failure half way" in text
    figures = {p.name: p.stat().st_size for p in (tmp_path / "study" / "figures").iterdir()}
    for name in ("fig7_training_error.png", "fig15_rmse_loss.png", "fig16_rmsle_loss.png", "fig17_losses.png",
                 "eval_curves.png", "qualitative_epoch_00005.png", "qualitative_epoch_00010.png"):
        assert figures[name] > 10_000, name
        assert f"figures/{name}" in text
    runs = pd.read_csv(tmp_path / "study" / "runs.csv")
    assert len(runs) == 10 and {"FAILED", "RUNNING", "FINISHED"} == set(runs["status"])


def test_subset_sweep_draws_metric_against_size(tmp_path):
    uri = premade_store(tmp_path)
    for subset, abs_rel in ((8, 0.3), (32, 0.2)):
        fake_run(uri, subset=subset, abs_rel=abs_rel, snapshots=False)
    build(uri, tmp_path / "out", n_boot=200)
    assert (tmp_path / "out" / "figures" / "subset_size.png").stat().st_size > 10_000


def test_bad_selections_fail_with_a_clear_message(store, tmp_path):
    uri, _, root = store
    with pytest.raises(DepthbenchError, match="no MLflow store at"):
        select(f"sqlite:///{tmp_path / 'none.db'}")
    assert not (tmp_path / "none.db").exists()  # and none was created
    with pytest.raises(DepthbenchError, match="no runs match"):
        select(uri, filter_string="params.model = 'nothing'")
    with pytest.raises(DepthbenchError, match="no experiment 'other'"):
        select(uri, experiment="other")
    with pytest.raises(DepthbenchError, match="no sweep 'sweep-nope'"):
        select(uri, sweep="sweep-nope")


@pytest.mark.parametrize("args,message", [
    (["--tracking-uri", "http://127.0.0.1:9"], "cannot reach the MLflow store at http://127.0.0.1:9"),
    (["--filter", "params.model = 'nothing'"], "no runs match"),
])
def test_cli_exits_nonzero_with_one_paragraph(store, args, message):
    uri, _, root = store
    full = args if args[0] == "--tracking-uri" else ["--tracking-uri", uri, *args]
    env = {**os.environ, "MLFLOW_HTTP_REQUEST_MAX_RETRIES": "0", "MLFLOW_HTTP_REQUEST_TIMEOUT": "5"}
    out = subprocess.run([sys.executable, "-m", "depthbench.report", *full], cwd=root, capture_output=True, text=True,
                         timeout=120, env=env)
    assert out.returncode == 2 and message in out.stderr and "Traceback" not in out.stderr


def test_damaged_artifacts_and_rewritten_steps_do_not_break_the_report(tmp_path):
    from mlflow.tracking import MlflowClient

    uri = premade_store(tmp_path)
    good, bad = fake_run(uri, seed=0), fake_run(uri, seed=1)
    client = MlflowClient(uri)
    csv = Path(client.get_run(bad).info.artifact_uri.removeprefix("file://")) / "metrics/per_image_epoch_00010.csv"
    csv.write_bytes(b"\x00garbage")  # pandas cannot parse this as the table the run logged
    client.log_metric(good, "train/epoch_loss", 9.0, step=8, timestamp=2**41)  # step 8 written again, later
    sel = select(uri)
    assert set(sel.per_image["run_id"]) == {good}  # the damaged run leaves the bootstrap, not the report
    loss = tables.epoch_curve(sel.curves, "train/epoch_loss")
    first = loss[loss["run_id"] == good].sort_values("epoch")
    assert len(first) == 10 and first["value"].iloc[0] == 9.0  # one value per step: the latest


def test_the_sqlite_fast_path_reads_the_same_curves_as_the_client(store):
    from depthbench.report.query import read_curves
    from depthbench.tracking import StoreReader

    uri, parent, _ = store
    ids = list(select(uri, sweep=parent).runs.index)
    fast = read_curves(StoreReader(uri), ids, workers=2)
    slow = read_curves(StoreReader(uri), ids, workers=2, sql=False)  # the client, as for a server
    key = ["run_id", "key", "step"]
    assert len(fast) > 0 and fast.sort_values(key).reset_index(drop=True).equals(
        slow.sort_values(key).reset_index(drop=True))

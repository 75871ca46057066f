"""The report's numbers on stores built to make a wrong number visible: NaN and inf curves, test images
whose difficulty every run shares, Model 1 and Model 2 with different training curves, a real server."""
import math
import time

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pytest
from mlflow.tracking import MlflowClient

from depthbench.report import build, plots, tables
from tests.fake_store import fake_run, fake_sweep
from depthbench.report.query import CURVE_KEYS, read_curves, select
from depthbench.tracking import StoreReader
from depthbench.report.stats import comparisons
from tests.conftest import premade_store

# fake_run logs epoch e at step 8 e; its evaluations at epochs 5 and 10
BROKEN = [("train/epoch_loss", 24, float("nan")),  # epoch 3
          ("train/epoch_loss", 32, float("inf")),  # epoch 4
          ("test_norm/abs_rel", 40, float("nan")),  # the epoch-5 evaluation
          ("test_m/rmse", 40, float("-inf")),
          ("test_m/rmse", 80, float("inf"))]  # the final value


@pytest.fixture(scope="module")
def nan_store(tmp_path_factory):
    """Two finished runs; the first's curves rewritten (later timestamps) with NaN and ±inf values."""
    root = tmp_path_factory.mktemp("nan")
    uri = premade_store(root)
    broken, fine = fake_run(uri, seed=0, rmse=0.15, snapshots=False), fake_run(uri, seed=1, rmse=0.15, snapshots=False)
    client, later = MlflowClient(uri), int(time.time() * 1000) + 60_000
    for key, step, value in BROKEN:
        client.log_metric(broken, key, value, step=step, timestamp=later)
    return uri, broken, fine


def _value(curves, run_id, key, step):
    (v,) = curves[(curves["run_id"] == run_id) & (curves["key"] == key) & (curves["step"] == step)]["value"]
    return v


def _same(a, b) -> bool:
    return (math.isnan(a) and math.isnan(b)) or a == b


def test_nan_and_inf_read_back_as_logged_on_the_sqlite_and_the_client_path(nan_store):
    uri, broken, fine = nan_store
    fast = read_curves(StoreReader(uri), [broken, fine], workers=2)
    slow = read_curves(StoreReader(uri), [broken, fine], workers=2, sql=False)  # the client
    for curves in (fast, slow):
        for key, step, value in BROKEN:
            assert _same(_value(curves, broken, key, step), value), (key, step)
        assert _value(curves, fine, "train/epoch_loss", 24) == pytest.approx(0.15 + 0.5 * np.exp(-1))
    key = ["run_id", "key", "step"]
    assert fast.sort_values(key).reset_index(drop=True).equals(slow.sort_values(key).reset_index(drop=True))
    runs = select(uri).runs
    assert runs.at[broken, "metric.test_m/rmse"] == float("inf")  # a final value, from the run itself
    assert runs.at[fine, "metric.test_m/rmse"] == pytest.approx(4 * 0.15)



def test_a_sqlite_store_whose_metrics_table_differs_is_read_through_the_client(nan_store, monkeypatch, caplog):
    """The SQL reads MLflow's metrics table by its column names: a store of a later MLflow without one of them (here
    a column this MLflow does not have) is read through get_metric_history instead, with a warning, to the same
    curves; a store whose schema fits makes no client call."""
    from depthbench.tracking import history

    uri, broken, fine = nan_store
    calls = []
    real = MlflowClient.get_metric_history
    monkeypatch.setattr(MlflowClient, "get_metric_history", lambda self, *a: (calls.append(a), real(self, *a))[1])
    fast = read_curves(StoreReader(uri), [broken, fine], workers=2)
    assert calls == [] and "read through MLflow's client" not in caplog.text
    monkeypatch.setattr(history, "METRICS_COLUMNS", (*history.METRICS_COLUMNS, "dataset_uuid"))
    slow = read_curves(StoreReader(uri), [broken, fine], workers=2)
    assert len(calls) == 2 * len(CURVE_KEYS)
    assert "read through MLflow's client" in caplog.text and "no column dataset_uuid" in caplog.text
    key = ["run_id", "key", "step"]
    assert fast.sort_values(key).reset_index(drop=True).equals(slow.sort_values(key).reset_index(drop=True))

def test_a_nan_curve_is_drawn_as_a_gap_with_a_mark_never_as_zero(nan_store):
    uri, broken, _ = nan_store
    sel = select(uri, filter_string=f"attributes.run_id = '{broken}'")
    runs = tables.labelled(sel.runs)
    data = plots.with_runs(tables.epoch_curve(sel.curves, "train/epoch_loss"), runs)
    fig, ax = plt.subplots()
    plots.draw_lines(data, plots.palette_for(runs["group"]), ax, "loss", logy=True)
    (line, marks) = ax.lines
    epochs, values = np.asarray(line.get_xdata()), np.asarray(line.get_ydata(), dtype=float)
    assert list(epochs) == list(range(1, 11))
    assert np.isnan(values[[2, 3]]).all()  # epochs 3 (NaN) and 4 (inf): gaps
    drawn = values[[0, 1, *range(4, 10)]]
    assert np.isfinite(drawn).all() and (drawn > 0.15).all()  # and nothing drawn at 0
    assert list(marks.get_xdata()) == [3, 4] and marks.get_marker() == "x"
    assert marks.get_label() in [t.get_text() for t in ax.get_legend().get_texts()]
    plt.close(fig)


def test_a_nan_loss_does_not_reach_the_loss_threshold(nan_store):
    """Read as 0, the NaN at epoch 3 would reach any threshold: 'epochs to threshold' would say 3."""
    uri, broken, fine = nan_store
    sel = select(uri)
    reached = tables.model_comparison(sel.runs, sel.curves)["epochs_to_threshold"]
    # both runs: 0.15 + 0.5 exp(-e/3) <= 1.1 (0.15 + 0.5 exp(-10/3)) first at e = 9
    first = min(e for e in range(1, 11) if 0.15 + 0.5 * np.exp(-e / 3) <= 1.1 * (0.15 + 0.5 * np.exp(-10 / 3)))
    assert first == 9 and reached.tolist() == [first]


def test_the_report_over_a_nan_store_builds_and_says_inf_not_a_number(nan_store, tmp_path):
    uri, broken, _ = nan_store
    text = build(uri, tmp_path / "r", n_boot=200).read_text()
    # Table 2 in metres: RMSE of the two runs is (inf + 0.6) / 2: shown as inf, never as a finite mean
    (row,) = [line for line in text.splitlines() if line.startswith("| pure · rmse | none | 2 |")][1:2]
    assert "inf" in row.split("|")[5]
    assert (tmp_path / "r" / "figures" / "eval_curves.png").stat().st_size > 10_000


@pytest.fixture(scope="module")
def shared_store(tmp_path_factory):
    """Two losses whose test images share their difficulty (sd 0.1) with small own noise (sd 0.005)."""
    uri = f"sqlite:///{tmp_path_factory.mktemp('shared') / 'mlflow.db'}"
    for loss, abs_rel in (("rmse", 0.20), ("rmsle", 0.21)):
        fake_run(uri, loss=loss, abs_rel=abs_rel, n_test=32, image_noise=0.005, shared_images=0.1, snapshots=False)
    return uri


def test_pairing_by_test_image_cancels_the_difficulty_every_run_shares(shared_store):
    sel = select(shared_store)
    images = sel.per_image.set_index(["run_id", "index"])["abs_rel_norm"].unstack(0)
    assert images.std().min() > 0.05  # the shared difficulty dominates each run's spread
    (c,) = comparisons(sel.runs, sel.per_image, metrics=("abs_rel",), n_boot=4000).itertuples()
    assert c.diff == pytest.approx(0.01)
    # paired: the sd of the differences is ~0.005 sqrt(2), so the 95 % interval is ~±0.0025 (unpaired: ~±0.05)
    assert c.hi - c.lo < 0.008 and c.significant and c.lo > 0


@pytest.fixture(scope="module")
def two_models(tmp_path_factory):
    """Model 1 slower to train and worse: loss 0.15 + 0.5 exp(-e/2) vs Model 2's 0.10 + 0.5 exp(-e/4), 2 seeds."""
    uri = f"sqlite:///{tmp_path_factory.mktemp('models') / 'mlflow.db'}"
    for seed in (0, 1):
        fake_run(uri, model="pure", seed=seed, abs_rel=0.25 + seed / 100, rmse=0.15, loss_decay=2, snapshots=False)
        fake_run(uri, model="transfer", seed=seed, abs_rel=0.20, rmse=0.10, loss_decay=4, snapshots=False)
    return uri


def test_model_1_vs_model_2_table_values(two_models):
    sel = select(two_models)
    mc = tables.model_comparison(sel.runs, sel.curves).set_index("group")
    assert list(mc.index) == ["pure · rmse", "transfer · rmse"]
    curve = {"pure": lambda e: 0.15 + 0.5 * np.exp(-e / 2), "transfer": lambda e: 0.10 + 0.5 * np.exp(-e / 4)}
    threshold = 1.1 * max(curve["pure"](10), curve["transfer"](10))
    for model, group in (("pure", "pure · rmse"), ("transfer", "transfer · rmse")):
        row = mc.loc[group]
        assert row["model"] == model and row["n"] == 2
        assert row["final_loss"] == pytest.approx(curve[model](10))
        assert row["loss_threshold"] == pytest.approx(threshold)
        assert row["epochs_to_threshold"] == min(e for e in range(1, 11) if curve[model](e) <= threshold)
        assert row["parameters"] == (711_697 if model == "pure" else 3_717_425)
    assert mc.loc["pure · rmse", "epochs_to_threshold"] == 7 and mc.loc["transfer · rmse", "epochs_to_threshold"] == 8
    assert mc.loc["pure · rmse", "abs_rel"] == pytest.approx(0.255) and mc.loc["transfer · rmse", "abs_rel"] == 0.20
    assert mc.loc["pure · rmse", "rmse"] == pytest.approx(0.15) and mc.loc["transfer · rmse", "rmse"] == 0.10


@pytest.mark.slow
def test_the_report_from_a_real_mlflow_server_matches_the_sqlite_file_behind_it(tmp_path):
    """Runs logged over HTTP, NaN and inf included; the report read over HTTP equals the one read from the file."""
    from tests.servers import mlflow_server

    with mlflow_server(f"sqlite:///{tmp_path / 'server.db'}", tmp_path / "server-artifacts") as server:
        uri = server.url
        parent = fake_sweep(uri)
        for model, abs_rel in (("pure", 0.25), ("transfer", 0.20)):
            fake_run(uri, model=model, abs_rel=abs_rel, parent=parent)
        broken = fake_run(uri, model="transfer", loss="rmsle", parent=parent)
        client, later = MlflowClient(uri), int(time.time() * 1000) + 60_000
        for key, step, value in BROKEN:
            client.log_metric(broken, key, value, step=step, timestamp=later)
        over_http = select(uri, sweep="latest")
        text = build(uri, tmp_path / "http", sweep="latest", n_boot=200).read_text()
    # the same store read as a file: curves and run rows (its artifacts are mlflow-artifacts: URIs, server only)
    from_file = select(f"sqlite:///{tmp_path / 'server.db'}", sweep="latest")
    key = ["run_id", "key", "step"]
    assert over_http.curves.sort_values(key).reset_index(drop=True).equals(
        from_file.curves.sort_values(key).reset_index(drop=True))
    for k, step, value in BROKEN:
        assert _same(_value(over_http.curves, broken, k, step), value), (k, step)
    assert over_http.runs.at[broken, "metric.test_m/rmse"] == float("inf")
    metrics = [c for c in over_http.runs if c.startswith("metric.")]
    assert over_http.runs[metrics].equals(from_file.runs.loc[over_http.runs.index, metrics])
    assert len(over_http.per_image) == 3 * 16 and len(over_http.snapshots) == 3  # read through the server
    assert "| pure · rmse | none | 1 | 0.2500 |" in text and "| transfer · rmse | random | 1 | 0.2000 |" in text
    assert "Model 2 (transfer) vs Model 1 (pure CNN) on RMSE: Abs Rel -0.0500 [" in text
    assert (tmp_path / "http" / "figures" / "qualitative_epoch_00010.png").stat().st_size > 10_000


def test_a_diverged_value_is_never_averaged_away(nan_store):
    """In memory: the broken run's last epoch loss NaN, its epoch 2 -inf, its final test_m/abs_rel NaN."""
    uri, broken, fine = nan_store
    sel = select(uri)
    curves, runs = sel.curves.copy(), sel.runs.copy()
    mine = (curves["run_id"] == broken) & (curves["key"] == "train/epoch_loss")
    curves.loc[mine & (curves["step"] == 80), "value"] = float("nan")
    curves.loc[mine & (curves["step"] == 16), "value"] = float("-inf")
    runs.loc[broken, "metric.test_m/abs_rel"] = float("nan")
    (row,) = tables.model_comparison(runs, curves).itertuples()
    assert math.isnan(row.final_loss)  # not the other seed's value, nor the broken run's epoch 9
    assert row.epochs_to_threshold == 9  # -inf at epoch 2 reaches no threshold: both runs first reach it at 9
    (t2,) = tables.table2(runs, "m").itertuples()
    assert math.isnan(t2.abs_rel_mean) and t2.rmse_mean == float("inf")

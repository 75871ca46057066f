"""python -m depthbench.evaluate on models (slow: one tiny training run): a logged model reproduces its run's test
metrics, its predictions round-trip through a folder exactly, its final weights file scores the same, and the report
shows the evaluations beside the training run, by protocol, with the published rows only where protocols match."""
import math

import pytest
from mlflow.tracking import MlflowClient

from depthbench import tracking
from depthbench.evaluate import evaluate
from depthbench.report import build, published
from depthbench.report.query import select
from depthbench.runner import run
from tests.helpers import same_metrics, small_cfg

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny fp32 pure run with its final and epoch-1 models logged, then evaluated with its predictions written, and
    the folder of those predictions evaluated (its metres its own: the measurement the BTS/AdaBins rows stand
    beside)."""
    tmp = tmp_path_factory.mktemp("evaluate-models")
    result = run(small_cfg(tmp, "model=pure", "trainer.precision=fp32", "tracking.log_models=snapshots"))
    uri = f"sqlite:///{tmp / 'mlflow.db'}"
    evaluated = evaluate(small_cfg(tmp), f"runs:/{result['run_id']}/model", write_predictions=tmp / "preds")
    folder = evaluate(small_cfg(tmp), str(tmp / "preds"))
    return {"tmp": tmp, "uri": uri, "run": MlflowClient(uri).get_run(result["run_id"]), "evaluated": evaluated,
            "folder": folder}


def test_a_logged_model_reproduces_its_runs_test_metrics(trained):
    r, ev = trained["run"], trained["evaluated"]
    finals = [k for k in r.data.metrics if k.split("/")[0] in ("test_m", "test_norm")]
    assert len(finals) == 18
    same_metrics(r.data.metrics, ev, finals, rel=1e-5, abs_=1e-7)
    client = MlflowClient(trained["uri"])
    e = client.get_run(ev["run_id"])
    assert e.info.status == "FINISHED" and e.info.experiment_id == r.info.experiment_id
    assert e.data.tags[tracking.KIND_TAG] == "evaluation" and e.data.tags["eval.source_run"] == r.info.run_id
    (model,) = client.search_logged_models([r.info.experiment_id],
                                           filter_string=f"source_run_id = '{r.info.run_id}' AND name = 'model'")
    assert e.data.tags["eval.source_model"] == model.model_id
    assert [m.model_id for m in e.inputs.model_inputs] == [model.model_id]  # the UI links the evaluation to it
    for tag in ("eval.gt", "eval.crop", "eval.resolution", "eval.depth_range", "eval.metres_scale"):
        assert e.data.tags[tag] == r.data.tags[tag], tag  # the same protocol, said the same way
    # inference speed beside accuracy: measured at batch 1 and at every batch up to the 3 test frames
    assert ev["speed/ms_per_image_batch1"] > 0 and ev["speed/images_per_s"] >= 1000 / ev["speed/ms_per_image_batch1"]
    assert ev["speed/best_batch"] in (1.0, 2.0) and e.data.tags["speed.device"].startswith("cpu: ")
    assert e.data.tags["speed.batches"].startswith("1: ") and float(e.data.tags["speed.load_average"]) >= 0
    # timed in the precision and layout its training run chose (its tags), while its metrics are scored in fp32
    assert (e.data.tags["speed.precision"], e.data.tags["speed.channels_last"]) == (
        r.data.tags["precision.chosen"], r.data.tags["channels_last.chosen"])


def test_round_trip_through_a_folder_is_exact(trained):
    ev, folder = trained["evaluated"], trained["tmp"] / "preds"
    assert sorted(p.name for p in folder.iterdir()) == ["test_00000.npy", "test_00001.npy", "test_00002.npy"]
    again = trained["folder"]
    keys = [k for k in ev if k.startswith(("test_", "eval_"))]
    assert len(keys) == 18 + 60 * 18 and "speed/images_per_s" not in again  # a folder has no model to time
    same_metrics(ev, again, keys)  # bit for bit: the folder holds the very metres the model path scored


def test_a_final_weights_file_scores_as_its_logged_model(trained, tmp_path):
    r = trained["run"]
    path = MlflowClient(trained["uri"]).download_artifacts(r.info.run_id, "checkpoints/final.pt", str(tmp_path))
    got = evaluate(small_cfg(trained["tmp"]), path, variants=["default"])  # the default variant alone
    assert sum(k.startswith("eval_m/") for k in got) == 9
    same_metrics(trained["evaluated"], got, [k for k in got if k.startswith(("test_", "eval_"))], rel=1e-5, abs_=1e-7)
    tags = MlflowClient(trained["uri"]).get_run(got["run_id"]).data.tags
    assert tags["eval.source_kind"] == "checkpoint" and len(tags["eval.source_digest"]) == 16
    assert (tags["speed.precision"], tags["speed.channels_last"]) == ("fp32", "false")  # no run says otherwise


def test_the_report_shows_evaluations_beside_the_run_by_protocol(trained, tmp_path):
    """A training run, its model's evaluation and its folder's: one table per protocol, the paper's tables of the
    training run alone, and no published row (synthetic frames are not NYU's 654), each left-out row said why."""
    evaluate(small_cfg(trained["tmp"]), str(trained["tmp"] / "preds"))
    text = build(trained["uri"], tmp_path / "report").read_text()
    head, section = text.split("## Trained and evaluated models, by protocol")
    assert "1 runs selected" in head  # the paper's tables: the training run only
    default = ("**Protocol**: data_source `synthetic`, n_test `3`, gt `filled`, crop `none`, resolution `output`, "
               "cap `10`")
    assert section.count(default) == 2  # the model's metres are oracle-scaled like its run's; the folder's are its own
    assert section.count("| trained |") == 1 and section.count("| evaluated |") >= 2
    left_out = section.split("Published rows left out:")[1]
    for method in ("BTS", "AdaBins", "DenseDepth", "FCRN", "Eigen et al. 2014"):
        assert method in left_out
    assert "| published |" not in section
    assert "ms/image (batch 1)" in section
    assert "654 official test frames" in left_out and "pools pixels" in left_out and "not stated" in left_out


def test_a_published_row_is_shown_only_beside_its_own_protocol(trained):
    """The same runs relabelled as measured on NYU's 654 test frames (no test can hold that file): BTS's and AdaBins's
    rows appear beside exactly the variant that shares their protocol, and no other."""
    runs = select(trained["uri"]).runs
    runs["data_source"], runs["n_test"] = "nyu", 654
    section = published.section(runs)
    shown = section.split("## Published NYU")[1].split("Published rows left out:")
    for method in ("BTS (DenseNet-161)", "AdaBins"):
        block = shown[0].split(f"**{method}**")[1].split("\n\n**")[0]
        keys = {line.split("`")[1] for line in block.splitlines() if "| evaluated |" in line}
        assert keys == {"eval_m/gt_raw-res_full-crop_bts-cap_10-align_none/*"}, method
    assert "| trained |" not in shown[0]  # the training run scored filled, uncropped, on the grid
    for method in ("DenseDepth", "FCRN", "Eigen"):
        assert method in shown[1] and f"**{method}" not in shown[0]
    measured = published.measurements(runs)
    assert not math.isnan(measured[measured["key"] == "test_m/*"]["abs_rel"].iloc[0])


def test_a_registered_alias_is_traced_to_its_run(trained):
    r = trained["run"]
    tracking.register_model(trained["uri"], r.info.run_id, "depth", "the tiny run")
    got = evaluate(small_cfg(trained["tmp"]), "models:/depth@best", variants=["default"])
    same_metrics(trained["evaluated"], got, [k for k in got if k.startswith("test_")])
    e = MlflowClient(trained["uri"]).get_run(got["run_id"])
    assert e.data.tags["eval.source_run"] == r.info.run_id and len(e.inputs.model_inputs) == 1


def test_a_snapshot_model_reproduces_its_epochs_metrics(trained):
    r = trained["run"]
    client = MlflowClient(trained["uri"])
    (snap,) = client.search_logged_models([r.info.experiment_id], filter_string=f"source_run_id = '{r.info.run_id}' "
                                                                              f"AND name = 'model-epoch-00001'")
    got = evaluate(small_cfg(trained["tmp"]), f"models:/{snap.model_id}", variants=["default"], timing=False)
    for key in ("test_m/abs_rel", "test_m/rmse", "test_norm/abs_rel", "test_norm/delta1"):
        at_epoch_1 = {m.step: m.value for m in client.get_metric_history(r.info.run_id, key)}[2]
        assert got[key] == pytest.approx(at_epoch_1, rel=1e-5, abs=1e-7), key
    tags = client.get_run(got["run_id"]).data.tags
    assert tags["eval.source_model"] == snap.model_id and tags["eval.source_run"] == r.info.run_id
    assert "speed/images_per_s" not in got

"""A short end-to-end run into a temp SQLite store, read back through MLflow."""
import math
import subprocess
from pathlib import Path

import mlflow
import pandas as pd
import pytest
import torch
from mlflow.tracking import MlflowClient
from omegaconf import open_dict

from depthbench.errors import DepthbenchError
from depthbench.runner import run
from depthbench.tracking import PROJECT_ROOT, resolve_uri
from depthbench.config import compose_config
from tests.conftest import TINY, diverge_at_call, premade_store


def _artifacts(client, run_id, path=""):
    out = []
    for f in client.list_artifacts(run_id, path):
        out += _artifacts(client, run_id, f.path) if f.is_dir else [f.path]
    return out


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """One tiny pure/rmsle run, shared by the tests below."""
    tmp = tmp_path_factory.mktemp("run")
    cfg = compose_config([*TINY, "model=pure", "loss=rmsle"])
    with open_dict(cfg):
        cfg.tracking.uri = premade_store(tmp)
        cfg.data.source.cache_dir = str(tmp / "frames")
    result = run(cfg, overrides=["model=pure", "loss=rmsle"])
    client = MlflowClient(resolve_uri(cfg.tracking))
    return cfg, result, client, client.get_run(result["run_id"])


def test_run_finishes_with_group_params_and_flat_config(finished):
    cfg, result, client, r = finished
    assert r.info.status == "FINISHED"
    p = r.data.params
    assert (p["model"], p["loss"], p["schedule"], p["subset"], p["data"]) == ("pure", "rmsle", "constant", "4",
                                                                              "synthetic")
    assert p["trainer.seed"] == "0" and p["data.depth_norm"] == "per_image_max"
    assert p["schedule.phases"].startswith("[{'start': 0, 'end': 2")
    assert p["n_parameters"] == "711697"


def test_provenance_tags(finished):
    _, _, _, r = finished
    t = r.data.tags
    # MLflow's context providers (user, source type); the commit is this checkout's (MLflow's own git provider finds
    # none here: pytest's sys.argv[0] lies outside the repository)
    assert t["mlflow.source.type"] == "LOCAL" and t["mlflow.user"] and t["mlflow.source.name"] == "python -m depthbench"
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=PROJECT_ROOT, capture_output=True, text=True).stdout.strip()
    assert t["mlflow.source.git.commit"] == (head or "unknown") and t["git_dirty"] in ("true", "false")
    assert t["overrides"] == "model=pure loss=rmsle"
    assert t["device"] == "cpu" and t["torch_version"] == torch.__version__
    assert t["backbone_weights"] == "none" and t["data_source"] == "synthetic"
    assert t["mlflow.runName"] == "pure-rmsle-constant-n4-seed0"
    assert t["n_test"] == "3" and t["data.test_limit"] == "None"
    assert 0 < float(t["data.train_raw_missing"]) < 0.5 and float(t["data.test_filled_missing"]) == 0.0


def test_time_inference_false_logs_no_speed(finished):
    _, _, _, r = finished  # TINY sets trainer.time_inference=false
    assert not [k for k in r.data.metrics if "speed" in k] and not [k for k in r.data.tags if k.startswith("speed.")]


def test_metric_histories_have_steps(finished):
    _, result, client, r = finished
    loss = client.get_metric_history(r.info.run_id, "train/loss")
    assert [m.step for m in loss] == [1, 2, 3, 4]  # 4 images, batch 2, 2 epochs
    assert all(math.isfinite(m.value) for m in loss)
    assert [m.value for m in client.get_metric_history(r.info.run_id, "train/batch_size")] == [2] * 4
    assert [m.value for m in client.get_metric_history(r.info.run_id, "train/epoch")] == [0, 0, 1, 1]
    assert [m.value for m in client.get_metric_history(r.info.run_id, "train/lr")] == pytest.approx([1e-3] * 4)
    for unit in ("m", "norm"):
        hist = client.get_metric_history(r.info.run_id, f"test_{unit}/abs_rel")
        assert [m.step for m in hist] == [2, 4]  # eval_every=1 → after each epoch
        assert hist[-1].value == pytest.approx(result[f"test_{unit}/abs_rel"])
        base = client.get_metric_history(r.info.run_id, f"baseline_{unit}/rmse")
        assert [m.step for m in base] == [0] and base[0].value > 0
    keys = set(r.data.metrics)
    assert {f"test_m/{k}" for k in ("abs_rel", "sq_rel", "rmse", "rmse_log", "log10", "delta1", "delta2",
                                     "delta3", "silog")} <= keys


def test_dataset_inputs_record_the_subset(finished):
    _, _, _, r = finished
    by_context = {d.tags[0].value: d.dataset for d in r.inputs.dataset_inputs}
    assert set(by_context) == {"train", "test"}
    assert by_context["train"].name.endswith("/train-n4") and by_context["test"].name.endswith("/test-n3")
    assert by_context["train"].digest


def test_artifacts(finished, tmp_path):
    _, _, client, r = finished
    files = set(_artifacts(client, r.info.run_id))
    assert {"config.yaml", "checkpoints/final.pt", "data/train_indices.txt", "metrics/per_image_epoch_00001.csv",
            "metrics/per_image_epoch_00002.csv", "predictions/epoch_00001.png", "predictions/epoch_00002.png"} <= files
    csv = mlflow.artifacts.download_artifacts(run_id=r.info.run_id, artifact_path="metrics/per_image_epoch_00002.csv",
                                              dst_path=str(tmp_path), tracking_uri=client.tracking_uri)
    table = pd.read_csv(csv)
    assert table["index"].tolist() == [0, 1, 2] and len(table.columns) == 1 + 2 * 9
    assert table["abs_rel_norm"].mean() == pytest.approx(r.data.metrics["test_norm/abs_rel"], rel=1e-6)
    ckpt = torch.load(mlflow.artifacts.download_artifacts(run_id=r.info.run_id, artifact_path="checkpoints/final.pt",
                                                          dst_path=str(tmp_path), tracking_uri=client.tracking_uri),
                      weights_only=True)
    assert "context.0.0.weight" in ckpt["model"] and ckpt["epochs"] == 2
    png = mlflow.artifacts.download_artifacts(run_id=r.info.run_id, artifact_path="predictions/epoch_00002.png",
                                              dst_path=str(tmp_path), tracking_uri=client.tracking_uri)
    assert Path(png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bad_config_is_refused_before_any_store_or_run(make_cfg, tmp_path):
    cfg = make_cfg("schedule.phases=[{start:0,end:2,lr:1e-3,batch_size:8}]", store=False)
    with pytest.raises(DepthbenchError, match="batch_size=8 but the training subset has 4"):
        run(cfg)
    assert not (tmp_path / "mlflow.db").exists()  # rules.check runs before tracking.check_store creates it
    assert mlflow.active_run() is None


def test_keyboard_interrupt_marks_the_run_killed(make_cfg, monkeypatch):
    import depthbench.runner as runner

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(runner, "train", interrupted)
    cfg = make_cfg()
    with pytest.raises(KeyboardInterrupt):
        run(cfg)
    client = MlflowClient(resolve_uri(cfg.tracking))
    (r,) = client.search_runs([client.get_experiment_by_name("depthbench").experiment_id])
    assert r.info.status == "KILLED"


@pytest.mark.parametrize("override,message", [
    ("trainer.precision=fp16", "trainer.precision='fp16': choose one of auto, fp32, bf16"),
    ("data.depth_norm=log", "data.depth_norm='log': choose one of none, per_image_max, max_depth."),
    ("data.eval.gt=dense", "data.eval.gt='dense': choose one of filled, raw"),
    ("data.eval.crop=kitti", "data.eval.crop='kitti': choose one of none, eigen, bts."),
    ("data.eval.resolution=half", "data.eval.resolution='half': choose one of output, full"),
    ("trainer.eval_every=0", "trainer.eval_every=0"),
    ("data.test_limit=0", "data.test_limit=0"),
    ("schedule.phases=[]", "schedule=constant has no phases"),
    ("data.output_size=[110,148]", "the model predicts (55, 74) depth maps"),
])
def test_bad_values_are_named(make_cfg, override, message):
    with pytest.raises(DepthbenchError, match=message.replace("(", r"\(").replace(")", r"\)")):
        run(make_cfg(override))


def test_diverging_loss_stops_the_run_and_keeps_the_metrics_so_far(make_cfg, monkeypatch):
    diverge_at_call(monkeypatch, 3)
    cfg = make_cfg()
    with pytest.raises(DepthbenchError, match="training diverged"):
        run(cfg)
    client = MlflowClient(resolve_uri(cfg.tracking))
    (r,) = client.search_runs([client.get_experiment_by_name("depthbench").experiment_id])
    assert r.info.status == "FAILED" and "at step 3 " in r.data.tags["error"]
    assert [m.step for m in client.get_metric_history(r.info.run_id, "train/loss")] == [1, 2]  # buffer flushed
    assert [m.step for m in client.get_metric_history(r.info.run_id, "test_norm/rmse")] == [2]


def test_required_imagenet_weights_missing_fail_the_run_with_our_message(make_cfg, tmp_path):
    cfg = make_cfg("model=transfer", "model.net.pretrained=imagenet", f"model.net.checkpoint_dir={tmp_path}")
    with pytest.raises(DepthbenchError, match="ImageNet checkpoints vgg19-dcbb9e9d.pth"):
        run(cfg)
    client = MlflowClient(resolve_uri(cfg.tracking))
    (r,) = client.search_runs([client.get_experiment_by_name("depthbench").experiment_id])
    assert r.info.status == "FAILED" and "not found in" in r.data.tags["error"]


def test_same_seed_same_run(make_cfg, tmp_path):
    """trainer.seed fixes the initial weights and the batch order: two runs give the same curve."""
    cfg = make_cfg()
    a, b = run(cfg), run(cfg)
    client = MlflowClient(resolve_uri(cfg.tracking))
    curves = [[m.value for m in client.get_metric_history(r["run_id"], "train/loss")] for r in (a, b)]
    assert curves[0] == curves[1] and a["test_norm/abs_rel"] == b["test_norm/abs_rel"]


def test_cached_stem_features_give_the_same_losses(make_cfg):
    """Frozen stems computed once per image train exactly like stems run at every step."""
    curves = []
    for cached in ("true", "false"):
        cfg = make_cfg("model=transfer", "model.net.pretrained=none", f"trainer.cache_features={cached}",
                       "model.channels_last=false",  # one layout for both: the probe may pick per path
                       "trainer.precision=fp32")  # and one precision (bf16's cached features: test_feature_cache)
        result = run(cfg)
        history = MlflowClient(resolve_uri(cfg.tracking)).get_metric_history(result["run_id"], "train/loss")
        curves.append([m.value for m in history])
    assert len(curves[0]) == 4
    assert curves[0] == pytest.approx(curves[1], rel=1e-4)


def test_deleted_experiment_is_explained(make_cfg):
    cfg = make_cfg()
    client = MlflowClient(resolve_uri(cfg.tracking))
    client.delete_experiment(client.create_experiment("depthbench"))
    with pytest.raises(DepthbenchError, match="is deleted: restore it"):
        run(cfg)


def test_a_failed_final_write_fails_the_run(make_cfg, monkeypatch):
    from depthbench.tracking import RunTracker

    cfg = make_cfg()
    with pytest.raises(OSError, match="disk full"):
        with RunTracker(resolve_uri(cfg.tracking), "depthbench", "x") as tracker:
            tracker.log_metrics({"a": 1.0}, step=1)
            monkeypatch.setattr(tracker.client, "log_batch", lambda *a,
                                **k: (_ for _ in ()).throw(OSError("disk full")))
    r = MlflowClient(resolve_uri(cfg.tracking)).get_run(tracker.run_id)
    assert r.info.status == "FAILED" and "disk full" in r.data.tags["error"]


def test_a_job_checks_once_and_the_engine_gets_the_typed_config_itself(make_cfg, monkeypatch):
    """``config.checked`` is the job's one check and one conversion (``hydra_job.run_job`` passes its result on):
    ``run`` does not check again, and the engine, the evaluator, tracking and the search's hook read that very
    ``schema.Config``'s groups, not a copy nor the DictConfig."""
    import depthbench.config as config
    import depthbench.engine as engine
    import depthbench.runner as runner
    from depthbench.config.schema import Config, Data

    checks, seen = [], {}
    real_check, real_train, real_evaluator = config.check, runner.train, engine.Evaluator
    monkeypatch.setattr(config, "check", lambda cfg: checks.append(cfg) or real_check(cfg))
    monkeypatch.setattr(runner, "train", lambda *a, **k: seen.update(k) or real_train(*a, **k))
    monkeypatch.setattr(engine, "Evaluator", lambda test, data: seen.update(data=data) or real_evaluator(test, data))
    real_uri, real_tags, real_hook = runner.tracking.resolve_uri, runner.tracking.user_tags, runner.pruning_hook
    monkeypatch.setattr(runner.tracking, "resolve_uri", lambda t: seen.update(uri_from=t) or real_uri(t))
    monkeypatch.setattr(runner.tracking, "user_tags", lambda t: seen.update(tags_from=t) or real_tags(t))
    monkeypatch.setattr(runner, "pruning_hook", lambda search: seen.update(search=search) or real_hook(search))
    cfg = make_cfg("trainer.precision=fp32", "model.channels_last=false")
    typed = config.checked(cfg)
    run(cfg, typed=typed)
    assert len(checks) == 1 and isinstance(typed, Config) and isinstance(typed.data, Data)
    assert seen["cfg"] is typed and seen["data"] is typed.data
    assert seen["uri_from"] is typed.tracking and seen["tags_from"] is typed.tracking and seen["search"] is typed.search
    assert (seen["machine"].precision, seen["machine"].channels_last) == ("fp32", False)

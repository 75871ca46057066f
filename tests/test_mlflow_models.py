"""A run as an MLflow user meets it: logged models that load without depthbench, the registry, predict on a
photo, and MLflow's conventions (MLFLOW_TRACKING_URI, the training view, descriptions, tracebacks)."""
import importlib.util
import logging
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from mlflow.models import Model
from mlflow.tracking import MlflowClient
from omegaconf import open_dict
from PIL import Image

from depthbench import predict, tracking
from depthbench.config import compose_config
from depthbench.data import load_splits
from depthbench.errors import DepthbenchError
from depthbench.evaluate.sources import open_source
from depthbench.evaluation import Evaluator
from depthbench.report.__main__ import main as report_main
from depthbench.report.register import register_best
from depthbench.config import checked
from depthbench.runner import run
from depthbench.runner import build
from tests.conftest import CONF, TINY, premade_store

# a fresh interpreter that can import mlflow and torch but not depthbench (nor Hydra's config stack)
LOADER = textwrap.dedent("""
    import importlib.abc, sys
    class Blocked(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in ("depthbench", "hydra", "omegaconf"):
                raise ImportError(f"{name} is blocked: a logged model must load without it")
    sys.meta_path.insert(0, Blocked())
    import mlflow, torch
    uri, run_id, out = sys.argv[1:4]
    mlflow.set_tracking_uri(uri)
    model = mlflow.pytorch.load_model(f"runs:/{run_id}/model")
    inputs = torch.load(mlflow.artifacts.download_artifacts(run_id=run_id, artifact_path="predictions/inputs.pt"))
    with torch.no_grad():
        pred = model(inputs["rgb"].float() / 255)
    torch.save({"pred": pred, "index": inputs["index"], "modules": sorted(sys.modules)}, out)
""")


@pytest.mark.parametrize("name", sorted(p.stem for p in (CONF / "model").glob("*.yaml")))
def test_every_model_exports_with_a_dynamic_batch(name):
    """What log_model's pt2 format needs of a model: torch.export with the batch size left free."""
    torch.manual_seed(0)
    model = build(compose_config([f"model={name}"]).model.net).eval()
    example = torch.rand(2, 3, 228, 304)
    exported = torch.export.export(model, (example,), dynamic_shapes=({0: torch.export.Dim.AUTO},)).module()
    with torch.no_grad():
        assert torch.allclose(exported(example[:1]), model(example[:1]), atol=1e-5)
        assert exported(torch.rand(3, 3, 228, 304)).shape == (3, 1, 55, 74)


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """One tiny pure run whose snapshot inputs (predictions/inputs.pt) hold all of its 3 test frames."""
    tmp = tmp_path_factory.mktemp("models")
    # fp32: the logged model is an fp32 export, so it reproduces an fp32 run's metrics to rounding (a bf16 run's
    # evaluation rounds inside autocast, which the export does not)
    cfg = compose_config([*TINY, "model=pure", "trainer.snapshot_images=3", "trainer.precision=fp32",
                          "tracking.log_models=snapshots", "tracking.system_metrics_interval=0.5"])
    with open_dict(cfg):
        cfg.tracking.uri = premade_store(tmp)
        cfg.data.source.cache_dir = str(tmp / "frames")
        cfg.trainer.cache_dir = str(tmp / "frames")
    result = run(cfg)
    uri = tracking.resolve_uri(cfg.tracking)
    return cfg, uri, MlflowClient(uri).get_run(result["run_id"]), tmp


def test_logged_model_loads_without_depthbench_and_reproduces_the_final_metrics(finished, tmp_path):
    cfg, uri, r, _ = finished
    out = tmp_path / "pred.pt"
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    subprocess.run([sys.executable, "-c", LOADER, uri, r.info.run_id, str(out)], cwd=tmp_path, env=env, check=True,
                   timeout=300)
    loaded = torch.load(out)
    assert not any(m.split(".")[0] in ("depthbench", "hydra") for m in loaded["modules"])
    assert loaded["pred"].shape == (3, 1, 55, 74)
    # the run's own evaluation of those predictions, on the test split rebuilt from the config
    _, _, test_set = load_splits(cfg.data, int(cfg.subset), int(cfg.subset_seed))
    assert loaded["index"].tolist() == list(test_set.indices)
    scores, _ = Evaluator(test_set, checked(cfg).data).summary(loaded["pred"], "test")
    logged = r.data.metrics
    for key in ("test_norm/abs_rel", "test_norm/rmse", "test_norm/delta1", "test_m/abs_rel", "test_m/rmse"):
        assert scores[key] == pytest.approx(logged[key], rel=1e-4, abs=1e-6), key


def test_snapshot_models_carry_their_step_and_metrics(finished):
    _, uri, r, _ = finished
    client = MlflowClient(uri)
    models = client.search_logged_models([r.info.experiment_id], filter_string=f"source_run_id = '{r.info.run_id}'",
                                         order_by=[{"field_name": "metrics.test_norm/abs_rel", "ascending": True}])
    assert sorted(m.name for m in models) == ["model", "model-epoch-00001"]
    history = {m.step: m.value for m in client.get_metric_history(r.info.run_id, "test_norm/abs_rel")}
    assert sorted(history) == [2, 4]  # linking metrics to the models wrote no second point
    for m in models:
        (linked,) = [x for x in m.metrics if x.key == "test_norm/abs_rel"]
        assert linked.step == (4 if m.name == "model" else 2) and linked.value == history[linked.step]
    values = [next(x.value for x in m.metrics if x.key == "test_norm/abs_rel") for m in models]
    assert values == sorted(values)  # search_logged_models ranks them
    assert float(r.data.tags["model_logging_seconds"]) > 0


def test_a_snapshot_model_reproduces_its_epochs_metrics(finished, tmp_path):
    """A snapshot model is the final model's exported graph with the snapshot's weights: loaded on its own, it scores
    what the run logged at its step; it has the final's signature and flavors but no input example of its own."""
    cfg, uri, r, _ = finished
    client = MlflowClient(uri)
    (snap,) = client.search_logged_models([r.info.experiment_id], filter_string=f"source_run_id = '{r.info.run_id}' "
                                                                              f"AND name = 'model-epoch-00001'")
    inputs = torch.load(client.download_artifacts(r.info.run_id, "predictions/inputs.pt", str(tmp_path)))
    with torch.no_grad():
        pred = tracking.load_model(f"models:/{snap.model_id}", uri)(inputs["rgb"].float() / 255)
    _, _, test_set = load_splits(cfg.data, int(cfg.subset), int(cfg.subset_seed))
    scores, _ = Evaluator(test_set, checked(cfg).data).summary(pred, "test")
    logged = {m.step: m.value for m in client.get_metric_history(r.info.run_id, "test_norm/abs_rel")}
    assert scores["test_norm/abs_rel"] == pytest.approx(logged[2], rel=1e-4) and logged[2] != logged[4]
    (final,) = client.search_logged_models([r.info.experiment_id],
                                           filter_string=f"source_run_id = '{r.info.run_id}' AND name = 'model'")
    with tracking.global_uri(uri):
        final, info = Model.load(f"models:/{final.model_id}"), Model.load(f"models:/{snap.model_id}")
    assert (info.signature == final.signature
            and set(info.flavors) == set(final.flavors) == {"pytorch", "python_function"})
    assert final.saved_input_example_info is not None and info.saved_input_example_info is None


def test_a_run_logs_mlflows_system_metrics(finished):
    """MLflow's own monitor (tracking.system_metrics, on by default) sampled the run every 0.5 s: CPU and memory."""
    if importlib.util.find_spec("psutil") is None:  # a dependency: pip install -e . brings it
        (pytest.fail if os.environ.get("CI") else pytest.skip)("psutil is not installed: pip install psutil")
    _, uri, r, _ = finished
    client = MlflowClient(uri)
    for key in ("system/cpu_utilization_percentage", "system/system_memory_usage_megabytes"):
        steps = [m.step for m in client.get_metric_history(r.info.run_id, key)]
        assert steps and sorted(steps) == list(range(len(steps))), key  # one sample a step, none doubled
    assert 0 < r.data.metrics["system/system_memory_usage_megabytes"]


def test_register_twice_adds_a_version_and_moves_the_alias(finished, tmp_path, capsys):
    _, uri, r, _ = finished
    args = ["--tracking-uri", uri, "--out", str(tmp_path / "report"), "--register", "depth"]
    assert report_main(args) == 0 and report_main(args) == 0
    client = MlflowClient(uri)
    versions = client.search_model_versions("name = 'depth'")
    assert sorted(int(v.version) for v in versions) == [1, 2]
    best = client.get_model_version_by_alias("depth", "best")
    assert int(best.version) == 2 and best.run_id == r.info.run_id
    assert client.get_model_version("depth", "1").aliases == []  # the alias moved
    for words in ("pure-rmse-constant-n4-seed0", "test_norm/abs_rel", "synthetic", "Stems: none",
                  str((tmp_path / "report" / "README.md").resolve())):
        assert words in best.description
    assert "models:/depth@best" in capsys.readouterr().out
    x = torch.rand(2, 3, 228, 304)
    by_alias, by_run = (tracking.load_model(u, uri) for u in ("models:/depth@best", f"runs:/{r.info.run_id}/model"))
    assert torch.equal(by_alias(x), by_run(x))
    assert report_main([*args[:-1], "depth", "--register-metric", "test_norm/nope"]) == 2
    assert "precision fp32." in best.description
    # a run trained with trainer.precision=auto: the description names what auto chose (the run's precision.chosen)
    csv = tmp_path / "report" / "runs.csv"
    runs = pd.read_csv(csv, index_col="run_id")
    assert runs.loc[r.info.run_id, "precision_chosen"] == "fp32"
    runs.loc[r.info.run_id, ["precision", "precision_chosen"]] = ["auto", "bf16"]
    runs.to_csv(csv)
    _, version = register_best(uri, tmp_path / "report" / "README.md", "depth")
    assert ("precision bf16 (trainer.precision=auto chose it)."
            in client.get_model_version("depth", str(version)).description)


def test_predict_writes_a_depth_map_of_the_image_size(finished, tmp_path, capsys):
    _, uri, r, _ = finished
    photo = tmp_path / "my room.jpg"
    Image.fromarray(np.random.default_rng(0).integers(0, 256, (301, 517, 3), dtype=np.uint8)).save(photo)
    out = tmp_path / "out"
    assert predict.main([f"runs:/{r.info.run_id}/model", str(photo), "--out", str(out), "--tracking-uri", uri]) == 0
    with Image.open(out / "my room_depth.png") as png:
        assert png.size == (517, 301)
        assert len(np.unique(np.asarray(png)[..., 0])) > 10  # a colour-mapped map, not a constant image
    depth = np.load(out / "my room_depth.npy")
    assert depth.shape == (301, 517) and np.isfinite(depth).all() and (depth > 0).all()
    assert str(out / "my room_depth.png") in capsys.readouterr().out


def test_predict_never_overwrites_one_images_outputs_with_anothers(finished, tmp_path, capsys):
    _, uri, r, _ = finished
    rng = np.random.default_rng(1)
    photos = [tmp_path / "a" / "room.jpg", tmp_path / "b" / "room.jpg", tmp_path / "b" / "room.png"]
    for photo in photos:
        photo.parent.mkdir(exist_ok=True)
        Image.fromarray(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)).save(photo)
    out = tmp_path / "out"
    twice = tmp_path / "a" / ".." / "a" / "room.jpg"  # the same file again: predicted once
    assert predict.main([f"runs:/{r.info.run_id}/model", *map(str, photos), str(twice), "--out", str(out),
                         "--tracking-uri", uri]) == 0
    names = ["a/room_depth", "b/room_jpg_depth", "b/room_png_depth"]
    assert sorted(str(p.relative_to(out)) for p in out.rglob("*.npy")) == [f"{n}.npy" for n in names]
    printed = capsys.readouterr().out.splitlines()
    assert len(printed) == 3 and all(str(out / f"{n}.png") in line for n, line in zip(names, printed))
    depths = [np.load(out / f"{n}.npy") for n in names]
    assert not np.array_equal(depths[0], depths[1])  # each from its own image
    assert predict.output_names([Path("x/room.jpg")]) == {Path("x/room.jpg"): Path("room")}  # one image: its stem


def test_predict_names_an_unreadable_image_and_a_bad_uri(finished, tmp_path, caplog):
    _, uri, r, _ = finished
    bad = tmp_path / "notes.png"
    bad.write_text("not an image")
    assert predict.main([f"runs:/{r.info.run_id}/model", str(bad), "--tracking-uri", uri]) == 2
    assert f"cannot read {bad} as an image" in caplog.text  # the one-paragraph refusal (depthbench.command)
    photo = tmp_path / "ok.png"
    Image.fromarray(np.zeros((40, 60, 3), dtype=np.uint8)).save(photo)
    assert predict.main(["runs:/0123456789abcdef/model", str(photo), "--tracking-uri", uri]) == 2
    assert "cannot load the model runs:/0123456789abcdef/model" in caplog.text
    assert predict.main(["models:/x@best", str(photo), "--tracking-uri", f"sqlite:///{tmp_path / 'none.db'}"]) == 2
    assert "no MLflow store at" in caplog.text and not (tmp_path / "none.db").exists()


def test_a_model_cut_off_while_logged_is_never_registered_traced_or_loaded(finished, tmp_path):
    """A PENDING ``model`` newer than the run's READY one, as a process killed while MLflow uploads a model leaves it
    (until the run's resume marks it FAILED). MLflow resolves ``runs:/<id>/model`` to a run's newest model of any
    status; register, trace, evaluate and predict take the READY one, and a cut-off one named by id is refused."""
    _, uri, r, _ = finished
    client, run_id = MlflowClient(uri), r.info.run_id
    (ready,) = client.search_logged_models([r.info.experiment_id],
                                           filter_string=f"source_run_id = '{run_id}' AND name = 'model'")
    cut = client.create_logged_model(r.info.experiment_id, "model", source_run_id=run_id)
    try:
        assert str(cut.status) == "PENDING" and cut.creation_timestamp >= ready.creation_timestamp
        assert tracking.ready_model_uri(f"runs:/{run_id}/model", uri) == f"models:/{ready.model_id}"
        assert tracking.model_origin(f"runs:/{run_id}/model", uri)["model_id"] == ready.model_id
        version = tracking.register_model(uri, run_id, "depth-ready", "the run's READY model")
        assert client.get_model_version("depth-ready", str(version)).source == f"models:/{ready.model_id}"
        source = open_source(f"runs:/{run_id}/model", uri, None)  # python -m depthbench.evaluate runs:/<id>/model
        assert source.model_id == ready.model_id and source.model(torch.rand(2, 3, 228, 304)).shape == (2, 1, 55, 74)
        with pytest.raises(DepthbenchError, match=f"{cut.model_id}, which is PENDING rather than READY"):
            tracking.ready_model_uri(f"models:/{cut.model_id}", uri)
        photo = tmp_path / "room.png"
        Image.fromarray(np.zeros((40, 60, 3), dtype=np.uint8)).save(photo)
        assert predict.main([f"runs:/{run_id}/model", str(photo), "--out", str(tmp_path), "--tracking-uri", uri]) == 0
    finally:
        client.delete_logged_model(cut.model_id)


def test_run_shows_in_the_training_view_with_a_description(finished):
    _, uri, r, _ = finished
    client = MlflowClient(uri)
    assert client.get_experiment(r.info.experiment_id).tags["mlflow.experimentKind"] == "custom_model_development"
    note = r.data.tags["mlflow.note.content"]
    assert "pure-rmse-constant-n4-seed0" in note and "synthetic data" in note and "per_image_max" in note


def test_mlflow_tracking_uri_wins_and_the_log_names_the_store(tmp_path, monkeypatch, caplog):
    launch, elsewhere = tmp_path / "launch", tmp_path / "elsewhere"
    launch.mkdir(), elsewhere.mkdir()
    monkeypatch.chdir(launch)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{elsewhere / 'mlflow.db'}")
    cfg = compose_config(["tracking=sqlite"])
    uri = tracking.resolve_uri(cfg.tracking)
    assert uri == f"sqlite:///{elsewhere / 'mlflow.db'}"
    with caplog.at_level(logging.INFO, logger="depthbench.tracking"):
        with tracking.RunTracker(uri, "depthbench", "probe"):
            pass
    assert f"in store {uri}" in caplog.text
    assert (elsewhere / "mlflow.db").exists() and not (launch / "mlflow.db").exists()
    monkeypatch.delenv("MLFLOW_TRACKING_URI")
    assert tracking.resolve_uri(cfg.tracking) == f"sqlite:///{launch / 'mlflow.db'}"


def test_a_failed_runs_error_txt_holds_the_traceback(tmp_path):
    uri = premade_store(tmp_path)

    def fails():
        raise ValueError("bad value")

    with pytest.raises(ValueError):
        with tracking.RunTracker(uri, "depthbench", "fails") as t:
            fails()
    client = MlflowClient(uri)
    r = client.get_run(t.run_id)
    assert r.info.status == "FAILED" and r.data.tags["error"] == "ValueError: bad value"
    with open(client.download_artifacts(t.run_id, "error.txt", str(tmp_path))) as f:
        text = f.read()
    assert text.startswith("ValueError: bad value") and "Traceback (most recent call last)" in text
    assert "in fails" in text


@pytest.mark.slow
def test_a_sweep_attaches_its_report_and_job_logs_and_registers_its_best(tmp_path, frame_cache):
    env = {**os.environ, "TQDM_DISABLE": "1", "MLFLOW_DISABLE_TELEMETRY": "true"}
    env.pop(tracking.PARENT_ENV, None)
    env.pop("MLFLOW_TRACKING_URI", None)
    out = subprocess.run([sys.executable, "-m", "depthbench", "-m", *TINY, "trainer.seed=0,1",
                          "report.register=best-depth", "tracking.log_models=final",
                          f"data.source.cache_dir={frame_cache}", f"trainer.cache_dir={frame_cache}"],
                         cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    uri = premade_store(tmp_path)
    client = MlflowClient(uri)
    runs = client.search_runs([client.get_experiment_by_name("depthbench").experiment_id])
    (parent,) = [r for r in runs if r.data.tags.get("sweep") == "true"]
    children = [r for r in runs if r is not parent]
    listed = {f.path for f in client.list_artifacts(parent.info.run_id, "report")}
    assert {"report/README.md", "report/runs.csv", "report/figures"} <= listed
    assert "its report is in this run's artifacts" in parent.data.tags["mlflow.note.content"]
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=tracking.PROJECT_ROOT, capture_output=True,
                          text=True).stdout.strip() or "unknown"
    # MLflow's context providers: a Hydra job's sys.argv[0] is depthbench/__main__.py, in this checkout
    for run_ in runs:
        assert run_.data.tags["mlflow.source.type"] == "LOCAL" and run_.data.tags["mlflow.source.git.commit"] == head
    for child in children:
        hydra = {f.path for f in client.list_artifacts(child.info.run_id, "hydra")}
        assert "hydra/.hydra" in hydra and any(p.endswith(".log") for p in hydra)
        assert "hydra/.hydra/overrides.yaml" in {f.path for f in client.list_artifacts(child.info.run_id,
                                                                                     "hydra/.hydra")}
    best = client.get_model_version_by_alias("best-depth", "best")
    assert best.run_id in {r.info.run_id for r in children}
    assert "models:/best-depth@best" in out.stdout

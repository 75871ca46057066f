"""python -m depthbench.evaluate end to end on a tiny synthetic run: a logged model reproduces its run's metrics, a
folder round trip is exact, the alignments remove what they fit, and every bad input is refused before a run opens.

Frames are rendered at 120x160 (the crops scale onto any frame: evaluation.crop_mask) so that the 60 variants of the
full-resolution protocol cost seconds."""
import math
import shutil

import numpy as np
import pytest
import torch
from mlflow.tracking import MlflowClient
from omegaconf import open_dict
from PIL import Image

from depthbench import tracking
from depthbench.config import compose_config
from depthbench.data import load_splits
from depthbench.errors import DepthbenchError
from depthbench.evaluate import evaluate
from depthbench.evaluate.__main__ import main
from depthbench.evaluate.variants import GTS, parse
from depthbench.metrics import ALIGNMENTS, METRICS
from depthbench.runner import run
from tests.conftest import TINY

# one torch thread: many small tensors on a shared 2-core machine are slower with two (they wait for each other)
SMALL = ["data.source.frame_size=[120,160]", "data.source.test_size=3", "trainer.threads=1"]


def _cfg(tmp, *overrides):
    cfg = compose_config([*TINY, *SMALL, *overrides])
    with open_dict(cfg):
        cfg.tracking.uri = f"sqlite:///{tmp / 'mlflow.db'}"
        cfg.data.source.cache_dir = str(tmp / "frames")
        cfg.trainer.cache_dir = str(tmp / "frames")
    return cfg


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny fp32 pure run with its final model logged, then evaluated with its predictions written out."""
    tmp = tmp_path_factory.mktemp("evaluate")
    result = run(_cfg(tmp, "model=pure", "trainer.precision=fp32", "tracking.log_models=final"))
    uri = f"sqlite:///{tmp / 'mlflow.db'}"
    evaluated = evaluate(_cfg(tmp), f"runs:/{result['run_id']}/model", write_predictions=tmp / "preds")
    return {"tmp": tmp, "uri": uri, "run": MlflowClient(uri).get_run(result["run_id"]), "evaluated": evaluated}


def _same(a: dict, b: dict, keys, rel=0.0, abs_=0.0, pixel=0.0):
    """Equal to ``rel``/``abs_``; a δ to ``pixel`` (a pixel whose ratio lies on 1.25^k within rounding may flip)."""
    for k in keys:
        if math.isnan(a[k]):
            assert math.isnan(b[k]), k
        else:
            assert b[k] == pytest.approx(a[k], rel=rel, abs=pixel if "/delta" in k else abs_), k


def _scaled_folder(src, dst, fn):
    dst.mkdir()
    for f in sorted(src.glob("*.npy")):
        np.save(dst / f.name, fn(np.load(f)).astype(np.float32))
    return dst


def test_a_logged_model_reproduces_its_runs_test_metrics(trained):
    r, ev = trained["run"], trained["evaluated"]
    finals = [k for k in r.data.metrics if k.split("/")[0] in ("test_m", "test_norm")]
    assert len(finals) == 18
    _same(r.data.metrics, ev, finals, rel=1e-5, abs_=1e-7)
    client = MlflowClient(trained["uri"])
    e = client.get_run(ev["run_id"])
    assert e.info.status == "FINISHED" and e.info.experiment_id == r.info.experiment_id
    assert e.data.tags[tracking.KIND_TAG] == "evaluation" and e.data.tags["eval.source_run"] == r.info.run_id
    (model,) = client.search_logged_models([r.info.experiment_id], filter_string=f"source_run_id = '{r.info.run_id}'")
    assert e.data.tags["eval.source_model"] == model.model_id
    assert [m.model_id for m in e.inputs.model_inputs] == [model.model_id]  # the UI links the evaluation to it
    assert e.data.tags["eval.default_variant"] == "gt_filled-res_output-crop_none-cap_10-align_none"
    assert e.data.tags["eval.crop"] == r.data.tags["eval.crop"] and e.data.tags["eval.gt"] == r.data.tags["eval.gt"]
    variants = {k.split("/")[1] for k in e.data.metrics if k.startswith("eval_m/")}
    assert len(variants) == 2 * 2 * 3 * len(ALIGNMENTS)  # gt × resolution × crop × alignment at one cap
    assert len(e.data.metrics) == 18 + 2 * 9 * len(variants)
    assert {parse(v).gt for v in variants} == set(GTS) and {parse(v).cap for v in variants} == {10.0}


def test_round_trip_through_a_folder_is_exact(trained):
    ev, folder = trained["evaluated"], trained["tmp"] / "preds"
    assert sorted(p.name for p in folder.iterdir()) == ["test_00000.npy", "test_00001.npy", "test_00002.npy"]
    assert np.load(folder / "test_00000.npy").dtype == np.float32 and np.load(folder / "test_00000.npy").shape == (55, 74)
    again = evaluate(_cfg(trained["tmp"]), str(folder))
    keys = [k for k in ev if k != "run_id"]
    _same(ev, again, keys)  # bit for bit: the folder holds the very metres the model path scored
    e = MlflowClient(trained["uri"]).get_run(again["run_id"])
    (ds,) = e.inputs.dataset_inputs[1:] or [d for d in e.inputs.dataset_inputs if d.dataset.name.startswith("pred")]
    assert ds.dataset.digest == e.data.tags["eval.folder_digest"] and len(ds.dataset.digest) == 16
    assert e.data.tags["eval.metres_scale"] == "the predictions' own metres"


def test_scale_and_shift_are_what_the_alignments_remove(trained, tmp_path):
    ev, folder = trained["evaluated"], trained["tmp"] / "preds"
    scaled = evaluate(_cfg(trained["tmp"]), str(_scaled_folder(folder, tmp_path / "scaled", lambda a: 1.25 * a)))
    affine = evaluate(_cfg(trained["tmp"]), str(_scaled_folder(folder, tmp_path / "affine", lambda a: 0.8 * a + 0.3)))
    assert scaled["test_m/abs_rel"] > ev["test_m/abs_rel"]  # unaligned, the scale costs
    for key in (k for k in ev if k.startswith("eval_m/")):
        how = parse(key.split("/")[1]).alignment
        if how in ("median", "lsq_scale"):
            _same(ev, scaled, [key], rel=1e-5, abs_=1e-6, pixel=1e-3)
        if how == "lsq_scale_shift":
            _same(ev, affine, [key], rel=1e-5, abs_=1e-6, pixel=1e-3)
    none = "eval_m/gt_filled-res_output-crop_none-cap_10-align_none/abs_rel"
    assert affine[none] != pytest.approx(ev[none], rel=1e-3)


def test_a_final_weights_file_scores_as_its_logged_model(trained, tmp_path):
    r = trained["run"]
    path = MlflowClient(trained["uri"]).download_artifacts(r.info.run_id, "checkpoints/final.pt", str(tmp_path))
    got = evaluate(_cfg(trained["tmp"]), path, variants=["default"])  # the default variant alone
    assert sum(k.startswith("eval_m/") for k in got) == 9
    _same(trained["evaluated"], got, [k for k in got if k.startswith(("test_", "eval_"))], rel=1e-5, abs_=1e-7)
    tags = MlflowClient(trained["uri"]).get_run(got["run_id"]).data.tags
    assert tags["eval.source_kind"] == "checkpoint"


def test_a_folder_of_millimetre_pngs_at_full_resolution(trained, tmp_path):
    """The ground truth itself, as 16-bit millimetre PNGs at the frame's size: off by the millimetre rounding only."""
    cfg = _cfg(trained["tmp"], "data.eval.resolution=full")
    _, _, test = load_splits(cfg.data, 1, 0)
    (tmp_path / "png").mkdir()
    for k, i in enumerate(test.indices):
        mm = np.maximum(np.round(test.full[k, 0].numpy() * 1000), 1).astype(np.uint16)
        Image.fromarray(mm).save(tmp_path / "png" / f"test_{i:05d}.png")
    got = evaluate(cfg, str(tmp_path / "png"), variants=["gt_filled-res_output-crop_none-*"])
    assert got["test_m/abs_rel"] < 1e-3 and got["test_m/delta1"] == 1.0  # res_full: the PNG against its own source
    assert got["eval_m/gt_filled-res_output-crop_none-cap_10-align_none/abs_rel"] < 0.05  # averaged onto the grid


class Opaque:  # a pickled object: weights_only=True refuses to run its code
    pass


def _runs(trained) -> int:
    client = MlflowClient(trained["uri"])
    return len(client.search_runs([trained["run"].info.experiment_id]))


BAD = {
    "missing": (lambda d: (d / "test_00001.npy").unlink(), "test_00001.npy"),
    "extra": (lambda d: np.save(d / "test_00007.npy", np.ones((55, 74), np.float32)), "test_00007.npy"),
    "doubled": (lambda d: Image.fromarray(np.full((55, 74), 2000, np.uint16)).save(d / "test_00000.png"),
                "test_00000.png"),
    "shape": (lambda d: np.save(d / "test_00002.npy", np.ones((56, 74), np.float32)), "test_00002.npy (56, 74)"),
    "nan": (lambda d: np.save(d / "test_00000.npy", np.full((55, 74), np.nan, np.float32)), "test_00000.npy"),
    "negative": (lambda d: np.save(d / "test_00001.npy", -np.ones((55, 74), np.float32)), "test_00001.npy"),
    "integer": (lambda d: np.save(d / "test_00001.npy", np.ones((55, 74), np.int32)), "int32"),
    "millimetres": (lambda d: [np.save(f, np.load(f) * 1000) for f in d.glob("*.npy")], "millimetres"),
    "8-bit png": (lambda d: ((d / "test_00000.npy").unlink(),
                             Image.fromarray(np.full((55, 74), 3, np.uint8)).save(d / "test_00000.png")), "L PNG"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_a_bad_folder_is_refused_before_any_run(trained, tmp_path, case):
    damage, named = BAD[case]
    folder = shutil.copytree(trained["tmp"] / "preds", tmp_path / "preds")
    damage(folder)
    before = _runs(trained)
    with pytest.raises(DepthbenchError, match="predictions|test_0|PNG|npy") as e:
        evaluate(_cfg(trained["tmp"]), str(folder))
    assert named in str(e.value)
    assert _runs(trained) == before  # nothing half-logged


def test_an_unknown_source_and_a_non_depthbench_file_are_refused(trained, tmp_path):
    with pytest.raises(DepthbenchError, match="no such file or folder.*runs:/<run id>/model"):
        evaluate(_cfg(trained["tmp"]), str(tmp_path / "nowhere"))
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(DepthbenchError, match="none of what"):
        evaluate(_cfg(trained["tmp"]), str(tmp_path / "notes.txt"))
    torch.save({"weights": torch.ones(3)}, tmp_path / "other.pt")
    with pytest.raises(DepthbenchError, match="not depthbench weights"):
        evaluate(_cfg(trained["tmp"]), str(tmp_path / "other.pt"))
    torch.save({"model": Opaque()}, tmp_path / "pickled.pt")
    with pytest.raises(DepthbenchError, match="weights_only=True"):
        evaluate(_cfg(trained["tmp"]), str(tmp_path / "pickled.pt"))


def test_the_command_line(trained, capsys):
    uri = f"tracking.uri={trained['uri']}"
    frames = f"data.source.cache_dir={trained['tmp'] / 'frames'}"
    assert main([str(trained["tmp"] / "preds"), *SMALL, uri, frames, "--caps", "8", "--variants", "*-cap_8-*"]) == 0
    out = capsys.readouterr().out
    assert "evaluation run" in out and "61 variants" in out  # 60 at 8 m, and the default at 10 m
    assert main(["runs:/0123456789abcdef/model", uri]) == 2
    assert main([str(trained["tmp"] / "preds"), uri, "data.eval.crop=garg"]) == 2  # Garg's is KITTI's crop

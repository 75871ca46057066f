"""python -m depthbench.evaluate on folders of predictions made from tiny synthetic frames (no training): the run it
logs, the alignments removing what they fit, PNG millimetres at full resolution, and every bad input refused before
a run opens. Models (a logged model, a weights file, the exact round trip) are in test_evaluate_models.py (slow).

Frames are rendered at 120x160 (the crops scale onto any frame: evaluation.crop_mask) so that the 60 variants of the
full-resolution protocol cost seconds."""
import shutil

import numpy as np
import pytest
import torch
from mlflow.tracking import MlflowClient
from PIL import Image

from depthbench import tracking
from depthbench.data import load_splits
from depthbench.errors import DepthbenchError
from depthbench.evaluate import evaluate
from depthbench.evaluate.__main__ import main
from depthbench.evaluate.variants import GTS, parse
from depthbench.metrics import ALIGNMENTS, METRICS
from tests.helpers import SMALL, png_bomb, small_cfg, same_metrics, wobbled_predictions


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    """A store, the test frames, and a folder of wobbled_predictions."""
    tmp = tmp_path_factory.mktemp("evaluate")
    test = wobbled_predictions(small_cfg(tmp), tmp / "preds")
    return {"tmp": tmp, "uri": f"sqlite:///{tmp / 'mlflow.db'}", "test": test,
            "evaluated": evaluate(small_cfg(tmp), str(tmp / "preds"))}


def _scaled_folder(src, dst, fn):
    dst.mkdir()
    for f in sorted(src.glob("*.npy")):
        np.save(dst / f.name, fn(np.load(f)).astype(np.float32))
    return dst


def test_a_folder_is_scored_under_every_variant_in_a_run_of_its_own(case):
    ev = case["evaluated"]
    e = MlflowClient(case["uri"]).get_run(ev["run_id"])
    assert e.info.status == "FINISHED" and e.data.tags[tracking.KIND_TAG] == "evaluation"
    assert (e.data.tags["eval.source_kind"] == "folder"
            and e.data.tags["eval.metres_scale"] == "the predictions' own metres")
    assert e.data.tags["eval.default_variant"] == "gt_filled-res_output-crop_none-cap_10-align_none"
    variants = {k.split("/")[1] for k in e.data.metrics if k.startswith("eval_m/")}
    assert len(variants) == 2 * 2 * 3 * len(ALIGNMENTS)  # gt × resolution × crop × alignment at one cap
    assert len(e.data.metrics) == 18 + 2 * 9 * len(variants)  # and test_m/*, test_norm/*: the default's
    assert {parse(v).gt for v in variants} == set(GTS) and {parse(v).cap for v in variants} == {10.0}
    for k in METRICS:
        assert ev[f"test_m/{k}"] == ev[f"eval_m/{e.data.tags['eval.default_variant']}/{k}"]
    (ds,) = [d.dataset for d in e.inputs.dataset_inputs if d.dataset.name == "predictions-preds"]
    assert ds.digest == e.data.tags["eval.folder_digest"] and len(ds.digest) == 16
    assert 0.05 < ev["test_m/abs_rel"] < 0.2  # the ±20 % wobble
    assert ev["eval_m/gt_filled-res_output-crop_none-cap_10-align_none/abs_rel"] == ev["test_m/abs_rel"]


def test_scale_and_shift_are_what_the_alignments_remove(case, tmp_path):
    ev, folder = case["evaluated"], case["tmp"] / "preds"
    scaled = evaluate(small_cfg(case["tmp"]), str(_scaled_folder(folder, tmp_path / "scaled", lambda a: 1.25 * a)))
    affine = evaluate(small_cfg(case["tmp"]), str(_scaled_folder(folder, tmp_path / "affine", lambda a: 0.8 * a + 0.3)))
    assert scaled["test_m/abs_rel"] > ev["test_m/abs_rel"]  # unaligned, the scale costs
    for key in (k for k in ev if k.startswith("eval_m/")):
        how = parse(key.split("/")[1]).alignment
        if how in ("median", "lsq_scale"):
            same_metrics(ev, scaled, [key], rel=1e-5, abs_=1e-6, pixel=1e-3)
        if how == "lsq_scale_shift":
            same_metrics(ev, affine, [key], rel=1e-5, abs_=1e-6, pixel=1e-3)
    none = "eval_m/gt_filled-res_output-crop_none-cap_10-align_none/abs_rel"
    assert affine[none] != pytest.approx(ev[none], rel=1e-3)


def test_a_folder_of_millimetre_pngs_at_full_resolution(case, tmp_path):
    """The ground truth itself, as 16-bit millimetre PNGs at the frame's size: off by the millimetre rounding only."""
    cfg = small_cfg(case["tmp"], "data.eval.resolution=full")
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


def _runs(case) -> int:
    client = MlflowClient(case["uri"])
    return len(client.search_runs([client.get_experiment_by_name("depthbench").experiment_id]))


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
    # a real decompression bomb (3000 x 3000 16-bit zeros: 18 KB on disk, 18 MB decoded) against 120x160 frames
    "bomb": (lambda d: ((d / "test_00001.npy").unlink(), png_bomb(d / "test_00001.png", 3000, 3000)),
             "test_00001.png claims 3000 x 3000 = 9,000,000 pixels, more than the 76,800 (4 times a 120x160 frame) "
             "depthbench decodes: it was refused before decoding"),
    "claims past PIL's limit": (lambda d: ((d / "test_00001.npy").unlink(),
                                           png_bomb(d / "test_00001.png", 30000, 30000, whole=False)),
                                "claims 900,000,000 pixels"),
    # larger than a frame, under the bomb bound: named with the shapes, still undecoded (its data is cut short)
    "twice the frame": (lambda d: ((d / "test_00001.npy").unlink(),
                                   png_bomb(d / "test_00001.png", 320, 240, whole=False)), "test_00001.png (240, 320)"),
    "huge npy": (lambda d: np.lib.format.open_memmap(d / "test_00002.npy", "w+", np.float32, (10000, 10000)),
                 "test_00002.npy (10000, 10000)"),
}


@pytest.mark.parametrize("bad", sorted(BAD))
def test_a_bad_folder_is_refused_before_any_run(case, tmp_path, bad):
    damage, named = BAD[bad]
    folder = shutil.copytree(case["tmp"] / "preds", tmp_path / "preds")
    damage(folder)
    before = _runs(case)
    with pytest.raises(DepthbenchError, match="predictions|test_0|PNG|npy") as e:
        evaluate(small_cfg(case["tmp"]), str(folder))
    assert named in str(e.value)
    assert _runs(case) == before  # nothing half-logged


def test_an_unknown_source_and_a_non_depthbench_file_are_refused(case, tmp_path):
    with pytest.raises(DepthbenchError, match="no such file or folder.*runs:/<run id>/model"):
        evaluate(small_cfg(case["tmp"]), str(tmp_path / "nowhere"))
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(DepthbenchError, match="none of what"):
        evaluate(small_cfg(case["tmp"]), str(tmp_path / "notes.txt"))
    torch.save({"weights": torch.ones(3)}, tmp_path / "other.pt")
    with pytest.raises(DepthbenchError, match="not depthbench weights"):
        evaluate(small_cfg(case["tmp"]), str(tmp_path / "other.pt"))
    torch.save({"model": Opaque()}, tmp_path / "pickled.pt")
    with pytest.raises(DepthbenchError, match="weights_only=True"):
        evaluate(small_cfg(case["tmp"]), str(tmp_path / "pickled.pt"))


def test_the_command_line(case, capsys):
    uri = f"tracking.uri={case['uri']}"
    frames = f"data.source.cache_dir={case['tmp'] / 'frames'}"
    assert main([str(case["tmp"] / "preds"), *SMALL, uri, frames, "--caps", "8", "--variants", "*-cap_8-*"]) == 0
    out = capsys.readouterr().out
    assert "evaluation run" in out and "61 variants" in out  # 60 at 8 m, and the default at 10 m
    assert main(["runs:/0123456789abcdef/model", uri]) == 2
    assert main([str(case["tmp"] / "preds"), uri, "data.eval.crop=garg"]) == 2  # Garg's is KITTI's crop


def test_a_report_of_evaluations_alone(case, tmp_path):
    """A store holding only evaluation runs: the report is their by-protocol section, and no published row (synthetic
    frames are not NYU's 654) — each one listed with the reason."""
    from depthbench.report import build

    text = build(case["uri"], tmp_path / "report").read_text()
    assert "evaluation runs selected" in text and "## Trained and evaluated models, by protocol" in text
    assert "| trained |" not in text and "| evaluated |" in text and "| published |" not in text
    assert text.count("- ") >= 6 and "Published rows left out:" in text


def test_relative_depth_skips_the_units_check_and_aligns(case, tmp_path):
    """Depth known only up to scale (here: millimetres in a .npy) is scored with --relative; its median-aligned
    variants equal the metric folder's."""
    folder = _scaled_folder(case["tmp"] / "preds", tmp_path / "relative", lambda a: 1000 * a)
    got = evaluate(small_cfg(case["tmp"]), str(folder), relative=True, variants=["*-align_median"])
    key = "eval_m/gt_raw-res_full-crop_bts-cap_10-align_median/abs_rel"
    assert got[key] == pytest.approx(case["evaluated"][key], rel=1e-5)
    assert MlflowClient(case["uri"]).get_run(got["run_id"]).data.tags["eval.relative"] == "true"

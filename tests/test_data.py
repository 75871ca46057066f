"""Preprocessing, subset draws and the synthetic source's cache."""
import numpy as np
import pytest
import torch

from depthbench.data import draw_subset, load_splits
from depthbench.data import synthetic as synthetic_module
from depthbench.data.preprocess import normalize_depth, resize_depth, resize_rgb
from depthbench.errors import DepthbenchError
from depthbench.runner import run
from tests.helpers import option


def test_resize_depth_averages_only_measured_pixels():
    d = np.full((1, 4, 4), 2.0, dtype=np.float32)
    d[0, :2, :2] = [[0.0, 4.0], [0.0, 4.0]]  # top-left cell: half holes, half 4 m
    d[0, 2:, 2:] = [[0.0, 0.0], [0.0, 6.0]]  # bottom-right: 3/4 holes → stays a hole
    d[0, 2:, :2] = np.nan  # NaN is a hole too
    out = resize_depth(d, (2, 2))
    assert out.shape == (1, 1, 2, 2) and out.dtype == torch.float32
    assert out[0, 0].tolist() == [[4.0, 2.0], [0.0, 0.0]]


def test_resize_rgb_shape_dtype_and_constant_colour():
    rgb = np.zeros((2, 480, 640, 3), dtype=np.uint8)
    rgb[..., 0] = 200
    out = resize_rgb(rgb, (228, 304))
    assert out.shape == (2, 3, 228, 304) and out.dtype == torch.uint8
    assert (out[:, 0] == 200).all() and (out[:, 1:] == 0).all()


def test_normalize_depth_modes():
    d = torch.tensor([[[[1.0, 4.0]]], [[[0.0, 2.0]]]])
    n, s = normalize_depth(d, "per_image_max", 10.0)
    assert s.tolist() == [4.0, 2.0] and n.flatten().tolist() == [0.25, 1.0, 0.0, 1.0]
    n, s = normalize_depth(d, "max_depth", 10.0)
    assert torch.allclose(n, d / 10) and s.tolist() == [10.0, 10.0]
    n, s = normalize_depth(d, "none", 10.0)
    assert torch.equal(n, d) and s.tolist() == [1.0, 1.0]
    with pytest.raises(ValueError, match="per_image_max"):
        normalize_depth(d, "log", 10.0)


def test_draw_subset_is_deterministic_distinct_and_sorted():
    a, b = draw_subset(795, 32, seed=0), draw_subset(795, 32, seed=0)
    assert np.array_equal(a, b) and len(set(a)) == 32 and np.all(np.diff(a) > 0) and a.max() < 795
    assert not np.array_equal(a, draw_subset(795, 32, seed=1))
    assert np.array_equal(draw_subset(795, 795, seed=3), np.arange(795))


def test_synthetic_source_caches_frames(tmp_path, monkeypatch):
    src = option("data", "synthetic", train_size=10, test_size=2, seed=0, cache_dir=str(tmp_path),
                 frame_size=(120, 160))
    first = src.load("train", np.array([1, 3]), (57, 76), (14, 19))
    assert first.rgb.shape == (2, 3, 57, 76) and first.raw.shape == first.filled.shape == (2, 1, 14, 19)
    assert (first.filled > 0).all()
    assert ((first.raw == 0) | ((first.raw - first.filled).abs() < 0.1 * first.filled)).all()

    def no_render(*a, **k):
        raise AssertionError("rendered again despite the cache")

    monkeypatch.setattr(synthetic_module, "render_scene", no_render)
    again = src.load("train", np.array([1, 3]), (57, 76), (14, 19))
    assert torch.equal(first.rgb, again.rgb) and torch.equal(first.raw, again.raw)
    assert not list(tmp_path.rglob(".*.tmp"))  # no half-written frames left behind


def _cut(path):
    """The file's first half only: what a power cut leaves of a frame the disk had not written yet."""
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def test_a_cut_cache_file_is_produced_again(tmp_path, caplog):
    src = option("data", "synthetic", train_size=10, test_size=3, seed=0, cache_dir=str(tmp_path),
                 frame_size=(120, 160))
    first = src.load("test", np.array([0, 1, 2]), (57, 76), (14, 19), full="filled")
    (small,) = tmp_path.rglob("57x76-14x19/test_00001.npz")
    (large,) = tmp_path.rglob("full-filled/test_00002.npz")
    _cut(small)
    _cut(large)
    again = src.load("test", np.array([0, 1, 2]), (57, 76), (14, 19), full="filled")
    assert "2 cached test frames cannot be read" in caplog.text and "producing them again" in caplog.text
    for key in ("rgb", "raw", "filled", "full"):
        assert torch.equal(getattr(first, key), getattr(again, key)), key
    assert np.load(small)["rgb"].shape == (3, 57, 76)  # whole again, for the next run too


@pytest.mark.slow
def test_a_run_on_a_cut_cache_file_finishes(make_cfg, tmp_path):
    cfg = make_cfg()
    cfg.data.source.cache_dir = str(tmp_path / "cache")  # this test's own frames: it damages one
    first = run(cfg)
    frame = sorted((tmp_path / "cache").rglob("train_*.npz"))[0]
    _cut(frame)
    again = run(cfg)  # it used to fail here, and in every later run, until the cache was deleted
    assert again["run_id"] != first["run_id"] and again["test_norm/rmse"] == first["test_norm/rmse"]


def test_frames_depend_on_split_and_index_only(tmp_path):
    src = option("data", "synthetic", train_size=10, test_size=2, seed=0, cache_dir=str(tmp_path),
                 frame_size=(120, 160))
    pair = src.load("train", np.array([2, 5]), (57, 76), (14, 19))
    single = src.load("train", np.array([5]), (57, 76), (14, 19))
    assert torch.equal(pair.rgb[1], single.rgb[0])
    assert src.frame_seed("train", 0) != src.frame_seed("test", 0)


def test_subset_larger_than_the_split_is_rejected(make_cfg):
    cfg = make_cfg("data.source.train_size=3")
    with pytest.raises(DepthbenchError, match="subset=4 but the synthetic train split has 3 images"):
        load_splits(cfg.data, int(cfg.subset), 0)

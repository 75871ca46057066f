"""Tests for the procedural NYU-like scene renderer (depthbench.data.render)."""
import numpy as np
import pytest

from depthbench.data import render as R
from depthbench.data.render import NYU_INTRINSICS, render_scene

H, W = 120, 160
SEEDS = range(8)


@pytest.fixture(scope="module")
def small():
    return {s: render_scene(s, height=H, width=W) for s in SEEDS}


def test_public_api():
    assert {"render_scene", "NYU_INTRINSICS"} <= set(R.__all__) and all(hasattr(R, n) for n in R.__all__)
    assert NYU_INTRINSICS["fx"] == pytest.approx(518.8579)
    assert NYU_INTRINSICS["cy"] == pytest.approx(253.7362)


def test_full_size_shapes_and_dtypes():
    out = render_scene(0)
    assert set(out) == {"rgb", "depth", "raw"}
    assert out["rgb"].shape == (480, 640, 3) and out["rgb"].dtype == np.uint8
    assert out["depth"].shape == (480, 640) and out["depth"].dtype == np.float32
    assert out["raw"].shape == (480, 640) and out["raw"].dtype == np.float32


def test_small_shapes(small):
    for out in small.values():
        assert out["rgb"].shape == (H, W, 3) and out["rgb"].dtype == np.uint8
        assert out["depth"].shape == out["raw"].shape == (H, W)


def test_deterministic_per_seed(small):
    again = render_scene(3, height=H, width=W)
    for key in ("rgb", "depth", "raw"):
        assert again[key].tobytes() == small[3][key].tobytes()
    assert small[3]["depth"].tobytes() != small[4]["depth"].tobytes()
    assert small[3]["rgb"].tobytes() != small[4]["rgb"].tobytes()


def test_depth_finite_and_in_range(small):
    for out in small.values():
        d = out["depth"]
        assert np.isfinite(d).all()
        assert d.min() > 0.2 and d.max() < 15.0
        assert d.std() > 0.05            # not a flat image


def test_raw_close_to_depth_with_plausible_holes(small):
    for out in small.values():
        d, raw = out["depth"], out["raw"]
        valid = raw > 0
        assert ((raw == 0) | valid).all() and np.isfinite(raw).all()
        assert (np.abs(raw[valid] - d[valid]) < 0.05 * d[valid] + 0.01).all()
        assert 0.01 <= 1 - valid.mean() <= 0.40
        assert not np.array_equal(raw[valid], d[valid])      # noise / quantisation applied
        assert np.allclose(raw[valid] * 1000, np.round(raw[valid] * 1000), atol=2e-3)  # 1 mm steps


def test_floor_nearer_at_bottom_than_middle(small):
    # The camera looks slightly down, so bottom rows mostly see nearby floor.
    gaps = []
    for out in small.values():
        d = out["depth"]
        gaps.append(d[2 * H // 5: 3 * H // 5].mean() - d[-H // 10:].mean())
    assert np.mean(gaps) > 0
    assert sum(g > 0 for g in gaps) >= 6


def test_rgb_carries_depth_signal(small):
    corrs, edge_ratio = [], []
    for out in small.values():
        grey = out["rgb"].astype(np.float64).mean(axis=2)
        d = out["depth"].astype(np.float64)
        assert grey.std() > 5                                   # not constant
        corrs.append(abs(np.corrcoef(grey.ravel(), d.ravel())[0, 1]))
        # Depth discontinuities (occlusion edges) should also be visible as RGB edges.
        gd = np.abs(np.diff(d, axis=1)) > 0.1
        gg = np.abs(np.diff(grey, axis=1))
        if gd.sum() > 10:
            edge_ratio.append(gg[gd].mean() / gg[~gd].mean())
    assert np.mean(corrs) > 0.1
    assert len(edge_ratio) >= 4 and np.median(edge_ratio) > 2


def test_cast_exact_z_depth_on_known_scene():
    # Room 8x4x3, camera at (1, 2, 1.5) looking along +x, level: the far wall x=8
    # is at z-depth exactly 7 for every pixel, the floor at 1.5*fy/(v-cy), and a
    # box front face at x=2.5 at z-depth exactly 1.5.
    h, w = 48, 64
    rot = R.camera_rotation(0.0, 0.0, 0.0)
    np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(rot[:, 2], [1, 0, 0], atol=1e-12)
    dirs = R.ray_dirs(rot, h, w)
    origin = np.array([1.0, 2.0, 1.5])
    room = np.array([8.0, 4.0, 3.0])
    box = (np.array([2.5, 1.5, 0.0]), np.array([3.0, 2.5, 1.2]))
    t, surf, axis, normal = R.cast(origin, dirs, room, [box])
    t, surf = t.reshape(h, w), surf.reshape(h, w)
    far_wall = surf == R.WALL0 + 1
    assert far_wall.sum() > 0.1 * h * w
    np.testing.assert_allclose(t[far_wall], 7.0, rtol=1e-6)
    # Euclidean ray length differs from z-depth off-axis: z-depth is what we return.
    assert (np.linalg.norm(dirs, axis=0).reshape(h, w)[far_wall] * 7.0 > 7.0 + 1e-3).any()
    _, fy, _, cy = R.intrinsics(h, w)
    v = np.broadcast_to(np.arange(h)[:, None], (h, w))
    floor = surf == R.FLOOR
    assert floor.sum() > 0
    np.testing.assert_allclose(t[floor], 1.5 * fy / (v[floor] - cy), rtol=1e-5)
    front = (surf == R.BOX0) & (axis.reshape(h, w) == 0)
    assert front.sum() > 0
    np.testing.assert_allclose(t[front], 1.5, rtol=1e-6)
    assert (normal[:, front.ravel()] == np.array([[-1.0], [0.0], [0.0]])).all()


def test_kinect_shadow_is_one_sided():
    # Far background (3 m) on the left, near object (1 m) on the right: the projector
    # shadow falls on the background left of the edge, about fx*b*(1/1 - 1/3) px wide.
    h, w = 40, 400
    depth = np.full((h, w), 3.0, np.float32)
    depth[:, 100:] = 1.0
    scene = dict(dark_face=None, blobs=[])
    ones = np.ones((h, w), np.float32)
    zeros = np.zeros((h, w), int)
    fx = 200.0
    raw = R.kinect_raw(depth, zeros, zeros, ones, fx, scene, np.random.default_rng(0))
    missing_col = (raw == 0).mean(axis=0)
    width = round(fx * R.KINECT_BASELINE * (1 / 1.0 - 1 / 3.0))             # 10 px
    assert (missing_col[100 - width:100] == 1).all()                          # shadow, left side
    assert missing_col[102:150].mean() < 0.05                                 # right side intact
    assert missing_col[20:100 - width - 2].mean() < 0.05

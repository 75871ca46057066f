"""The NYU labeled-file reader on a file in the exact labeled layout; official split; bad files."""
import subprocess
import sys

import numpy as np
import pytest

from depthbench.data.nyu import official_split, read_labeled
from depthbench.errors import DepthbenchError
from tests.conftest import TINY
from tests.helpers import depthbench_env, option
from tests.nyu_file import RAW_OFFSET, filled_of, raw_of, rgb_of, write_damaged, write_labeled


@pytest.fixture(scope="module")
def labeled(tmp_path_factory):
    path = tmp_path_factory.mktemp("nyu") / "nyu_depth_v2_labeled.mat"
    write_labeled(path, n=5)
    return path


def test_file_has_the_matlab_header_and_is_hdf5(labeled):
    import h5py

    assert labeled.read_bytes()[:10] == b"MATLAB 7.3" and h5py.is_hdf5(labeled)
    with h5py.File(labeled) as f:
        assert f["images"].shape == (5, 3, 640, 480) and f["depths"].shape == (5, 640, 480)


def test_rgb_and_filled_depth_are_pixel_exact(labeled):
    out = read_labeled(labeled, [3, 0, 3])  # unsorted, repeated
    assert out["rgb"].shape == (3, 480, 640, 3) and out["rgb"].dtype == np.uint8
    assert out["depth"].shape == (3, 480, 640) and out["depth"].dtype == np.float32
    for k, i in enumerate([3, 0, 3]):
        assert np.array_equal(out["rgb"][k], rgb_of(i))
        assert np.array_equal(out["depth"][k], filled_of(i))
    assert out["depth"][0, 0, 0] < out["depth"][0, 0, -1] and out["depth"][0, 0, 0] < out["depth"][0, -1, 0]


def test_raw_depth_is_pixel_exact_with_holes(labeled):
    out = read_labeled(labeled, [1, 4], depth="raw")
    assert np.array_equal(out["depth"][0], raw_of(1)) and np.array_equal(out["depth"][1], raw_of(4))
    assert (out["depth"] == 0).any()


def test_out_of_range_says_how_many_images(labeled):
    with pytest.raises(DepthbenchError, match=r"has 5 images .*\[5\]"):
        read_labeled(labeled, [0, 5])


def test_missing_file_says_how_to_get_it(tmp_path):
    with pytest.raises(DepthbenchError, match="not found") as e:
        read_labeled(tmp_path / "nope.mat", [0])
    assert "python -m depthbench.data download nyu" in str(e.value) and "data.source.path=" in str(e.value)
    assert str(e.value).startswith(f"NYU Depth v2 labeled file not found at {tmp_path / 'nope.mat'}. ")


def test_truncated_file_is_reported(labeled, tmp_path):
    bad = tmp_path / "truncated.mat"
    bad.write_bytes(labeled.read_bytes()[:600])
    with pytest.raises(DepthbenchError, match="truncated or corrupt download|damaged"):
        read_labeled(bad, [0])
    txt = tmp_path / "page.mat"
    txt.write_text("<html>404</html>")
    with pytest.raises(DepthbenchError, match="not an HDF5"):
        read_labeled(txt, [0])


def test_a_damaged_chunk_names_the_file_the_frames_and_what_to_do(tmp_path):
    bad = tmp_path / "nyu_depth_v2_labeled.mat"
    write_damaged(bad, n=12)
    with pytest.raises(DepthbenchError) as e:
        read_labeled(bad, [7, 3])
    text = str(e.value)
    assert text.startswith(f"{bad} is damaged: its layout is the labeled file's, but HDF5 cannot read 'images' of "
                           f"frames 3, 7 (0-based; ")
    assert f"rm '{bad}'" in text and f"download nyu --dest {bad} --sha256" in text and "data.source.path" in text


@pytest.mark.slow
def test_a_run_on_a_damaged_file_ends_in_one_paragraph_and_exit_2(tmp_path, frame_cache):
    """Through ``python -m depthbench data=nyu``: the real file's 1449 frames (the official split's indices), every RGB
    chunk damaged; the run is told which file and what to do, exits 2 without a traceback, and its MLflow run is
    FAILED with that error."""
    from mlflow.tracking import MlflowClient

    bad = tmp_path / "nyu_depth_v2_labeled.mat"
    write_damaged(bad)
    tiny = [o for o in TINY if not o.startswith("data.source.")]
    done = subprocess.run([sys.executable, "-m", "depthbench", *tiny, "data=nyu", f"data.source.path={bad}",
                           f"data.source.cache_dir={tmp_path / 'cache'}", "data.test_limit=3", "trainer.threads=1"],
                          cwd=tmp_path, env=depthbench_env(frame_cache), capture_output=True, text=True, timeout=300)
    out = done.stdout + done.stderr
    assert done.returncode == 2 and "Traceback" not in out, out[-3000:]
    assert f"{bad} is damaged" in out and f"rm '{bad}'" in out
    client = MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    runs = client.search_runs([client.get_experiment_by_name("depthbench").experiment_id])
    assert [r.info.status for r in runs] == ["FAILED"] and f"{bad} is damaged" in runs[0].data.tags["error"]


def test_missing_key_and_wrong_shape_are_named(tmp_path):
    write_labeled(tmp_path / "a.mat", n=2, drop="rawDepths")
    with pytest.raises(DepthbenchError) as e:
        read_labeled(tmp_path / "a.mat", [0])
    assert str(e.value) == (f"{tmp_path / 'a.mat'} has no 'rawDepths' dataset: not the NYU Depth v2 labeled file "
                            f"(expected keys images, depths, rawDepths; found #refs#, depths, images, scenes).")
    write_labeled(tmp_path / "b.mat", n=2, bad_shape="depths")
    with pytest.raises(DepthbenchError, match=r"'depths' is float32 \(2, 639, 480\), expected float32 \(N, 640, 480\)"):
        read_labeled(tmp_path / "b.mat", [0])


def test_official_split_is_795_654_and_disjoint():
    train, test = official_split("train"), official_split("test")
    assert len(train) == 795 and len(test) == 654
    assert set(train).isdisjoint(test) and set(train) | set(test) == set(range(1449))
    assert train[0] == 2  # the text lists are 1-based: their first line is 3


def test_shipped_text_lists_equal_the_official_splits_mat():
    import hashlib
    from importlib import resources

    import scipy.io

    mat = resources.files("depthbench.data").joinpath("splits", "splits.mat")
    assert hashlib.sha256(mat.read_bytes()).hexdigest() == (
        # splits.mat, 2,626 bytes, as NYU publishes it
        "6e081404491a8bfba2f066beaa9713ef6046f9007aa5f799f2a350506a580cee")
    m = scipy.io.loadmat(str(mat))
    assert np.array_equal(official_split("train"), m["trainNdxs"].ravel().astype(int) - 1)
    assert np.array_equal(official_split("test"), m["testNdxs"].ravel().astype(int) - 1)


def test_source_preprocesses_and_caches(labeled, tmp_path):
    src = option("data", "nyu", path=str(labeled), cache_dir=str(tmp_path), chunk=2)
    src.splits = {"train": np.array([4, 1, 2]), "test": np.array([0])}  # the tiny file has 5 frames
    part = src.load("train", np.array([0, 2]), (228, 304), (55, 74))
    assert part.rgb.shape == (2, 3, 228, 304) and part.filled.shape == (2, 1, 55, 74)
    assert part.filled[0, 0, 0, 0] < part.filled[0, 0, -1, -1]  # orientation survives resizing
    assert abs(float(part.filled[0].mean()) - float(filled_of(4).mean())) < 1e-3
    assert len(list(tmp_path.rglob("train_*.npz"))) == 2
    # raw is raw: the hole block stays 0 (11 x 15 of the 55 x 74 cells: 96 rows of 8.7 per cell, 128 columns
    # of 8.6, the 15th column 80 % hole), 1 hole in 7 pixels is averaged over, and measured cells read
    # RAW_OFFSET above filled
    assert (part.filled > 0).all() and (part.raw[:, :, :11, :15] == 0).all()
    measured = part.raw > 0
    assert measured.sum() == 2 * (55 * 74 - 11 * 15)
    assert (part.raw - part.filled)[measured].sub(RAW_OFFSET).abs().max() < 0.02


@pytest.mark.parametrize("depth", ["raw", "filled"])
def test_the_full_resolution_ground_truth_is_the_depth_asked_for(labeled, tmp_path, depth):
    src = option("data", "nyu", path=str(labeled), cache_dir=str(tmp_path), chunk=2)
    src.splits = {"train": np.array([4, 1, 2]), "test": np.array([0, 3])}
    part = src.load("test", np.array([1, 0]), (228, 304), (55, 74), full=depth)
    of = raw_of if depth == "raw" else filled_of
    assert np.array_equal(part.full[:, 0].numpy(), np.stack([of(3), of(0)]))


def test_a_file_written_by_an_independent_matlab_v73_writer(tmp_path):
    """hdf5storage writes MAT v7.3 the way MATLAB does: arrays in MATLAB's own (H, W, 3, N) order,
    transposed on disk by the writer, not by us — the reader must still get every pixel right."""
    import hdf5storage  # a test dependency: fail, not skip, when it is missing
    n = 3
    images = np.stack([rgb_of(i) for i in range(n)], axis=-1)  # MATLAB: 480 x 640 x 3 x N
    depths = np.stack([filled_of(i) for i in range(n)], axis=-1)  # MATLAB: 480 x 640 x N
    raw = np.stack([raw_of(i) for i in range(n)], axis=-1)
    path = tmp_path / "matlab_written.mat"
    hdf5storage.savemat(str(path), {"images": images, "depths": depths, "rawDepths": raw}, format="7.3",
                        matlab_compatible=True)
    assert path.read_bytes()[:6] == b"MATLAB"
    out = read_labeled(path, [2, 0])
    assert np.array_equal(out["rgb"][0], rgb_of(2)) and np.array_equal(out["depth"][1], filled_of(0))
    assert np.array_equal(read_labeled(path, [1], depth="raw")["depth"][0], raw_of(1))


def test_read_labeled_names_a_bad_depth_choice(labeled):
    with pytest.raises(ValueError, match=r"^depth='holes': choose filled or raw$"):
        read_labeled(labeled, [0], depth="holes")


def test_out_of_range_names_the_first_five_bad_indices(labeled):
    with pytest.raises(DepthbenchError) as e:
        read_labeled(labeled, [0, 5, 6, 7, 8, 9, 10])
    assert str(e.value) == f"{labeled} has 5 images (0-based indices 0..4); asked for [5, 6, 7, 8, 9]."


def _rewrite(src, dst, key, value):
    import shutil

    import h5py

    shutil.copy(src, dst)
    with h5py.File(dst, "r+") as f:
        del f[key]
        f.create_dataset(key, data=value)


def test_a_wrong_dtype_or_frame_count_is_named(labeled, tmp_path):
    import h5py

    with h5py.File(labeled) as f:
        depths, raw = f["depths"][:], f["rawDepths"][:]
    _rewrite(labeled, tmp_path / "f64.mat", "depths", depths.astype(np.float64))
    with pytest.raises(DepthbenchError, match=r"'depths' is float64 \(5, 640, 480\), expected float32"):
        read_labeled(tmp_path / "f64.mat", [0])
    _rewrite(labeled, tmp_path / "short.mat", "rawDepths", raw[:4])
    with pytest.raises(DepthbenchError, match=r"'rawDepths' is float32 \(4, 640, 480\)"):
        read_labeled(tmp_path / "short.mat", [0])


def test_the_source_knows_the_official_split_and_reads_in_chunks(labeled, tmp_path):
    src = option("data", "nyu", path=str(labeled), cache_dir=str(tmp_path), chunk=1)
    assert (src.size("train"), src.size("test")) == (795, 654)
    src.splits = {"train": np.array([4, 1, 2]), "test": np.array([0])}
    part = src.load("train", np.array([0, 1, 2]), (228, 304), (55, 74))  # three chunks of one frame
    assert part.filled.shape == (3, 1, 55, 74)
    assert [float(part.filled[k].mean()) for k in range(3)] == pytest.approx(
        [float(filled_of(i).mean()) for i in (4, 1, 2)], abs=1e-3)

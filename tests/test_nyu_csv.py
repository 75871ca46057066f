"""DenseDepth's nyu_data layout (zip or folder) with both depth encodings, read back exactly."""
import io
import zipfile

import numpy as np
import pytest
from PIL import Image

from depthbench.data.nyu_csv import decode_depth
from depthbench.errors import DepthbenchError
from tests.helpers import option, png_bomb


def _png(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(array).save(buf, format="PNG")
    return buf.getvalue()


def _rgb(i):
    y, x, c = np.meshgrid(np.arange(480), np.arange(640), np.arange(3), indexing="ij")
    return ((x + 2 * y + 50 * c + 7 * i) % 256).astype(np.uint8)


def _depth8(i):  # train: 8-bit, metres = v / 255 * 10
    y, x = np.meshgrid(np.arange(480), np.arange(640), indexing="ij")
    return (20 + (x // 4 + i) % 200).astype(np.uint8)


def _depth16(i):  # test: 16-bit millimetres
    y, x = np.meshgrid(np.arange(480), np.arange(640), indexing="ij")
    return (500 + 8 * x + y + i).astype(np.uint16)


@pytest.fixture(scope="module")
def nyu_zip(tmp_path_factory):
    path = tmp_path_factory.mktemp("dd") / "nyu_data.zip"
    with zipfile.ZipFile(path, "w") as z:
        train, test = [], []
        for i in range(3):
            a, b = f"data/nyu2_train/room_{i}/1.png", f"data/nyu2_train/room_{i}/1_depth.png"
            z.writestr(a, _png(_rgb(i)))
            z.writestr(b, _png(_depth8(i)))
            train.append(f"{a},{b}")
        for i in range(2):
            a, b = f"data/nyu2_test/{i:05d}_colors.png", f"data/nyu2_test/{i:05d}_depth.png"
            z.writestr(a, _png(_rgb(10 + i)))
            z.writestr(b, _png(_depth16(i)))
            test.append(f"{a},{b}")
        z.writestr("data/nyu2_train.csv", "\n".join(train) + "\n")
        z.writestr("data/nyu2_test.csv", "\n".join(test) + "\n")
    return path


def test_both_depth_encodings_decode_to_metres():
    assert decode_depth(np.array([255, 51], dtype=np.uint8), "x").tolist() == pytest.approx([10.0, 2.0])
    assert decode_depth(np.array([1000, 4567], dtype=np.uint16), "x").tolist() == pytest.approx([1.0, 4.567])
    with pytest.raises(DepthbenchError, match="8-bit .* or 16-bit"):
        decode_depth(np.array([1.0], dtype=np.float32), "x")


def test_zip_and_extracted_folder_give_the_same_frames(nyu_zip, tmp_path):
    src = option("data", "nyu_csv", path=str(nyu_zip), cache_dir=str(tmp_path / "c1"))
    assert (src.size("train"), src.size("test")) == (3, 2)
    test = src.load("test", np.array([0, 1]), (228, 304), (55, 74), full="filled")
    assert test.full.shape == (2, 1, 480, 640)
    assert np.array_equal(test.full[1, 0].numpy(), _depth16(1).astype(np.float32) / 1000)
    train = src.load("train", np.array([2]), (228, 304), (55, 74), full="filled")
    assert np.allclose(train.full[0, 0].numpy(), _depth8(2) / 255 * 10, atol=1e-6)
    assert train.rgb.shape == (1, 3, 228, 304)
    folder = tmp_path / "extracted"
    zipfile.ZipFile(nyu_zip).extractall(folder)
    again = option("data", "nyu_csv", path=str(folder), cache_dir=str(tmp_path / "c2")).load("test", np.array([0, 1]),
                                                                                     (228, 304), (55, 74))
    assert np.array_equal(again.filled.numpy(), test.filled.numpy()) and np.array_equal(again.rgb, test.rgb)


def test_missing_and_wrong_layout_are_explained(tmp_path):
    with pytest.raises(DepthbenchError, match="data.source.path"):
        option("data", "nyu_csv", path=str(tmp_path / "nope.zip"), cache_dir=str(tmp_path)).size("train")
    other = tmp_path / "other.zip"
    with zipfile.ZipFile(other, "w") as z:
        z.writestr("readme.txt", "hi")
    with pytest.raises(DepthbenchError, match="has no data/nyu2_train.csv"):
        option("data", "nyu_csv", path=str(other), cache_dir=str(tmp_path)).size("train")
    broken = tmp_path / "broken.zip"
    broken.write_bytes(b"PK\x03\x04 not really")
    with pytest.raises(DepthbenchError, match="not a readable zip"):
        option("data", "nyu_csv", path=str(broken), cache_dir=str(tmp_path)).size("train")


@pytest.mark.parametrize("width,height,whole", [(3000, 3000, True), (30000, 30000, False)])
def test_a_frame_claiming_a_huge_size_is_refused_before_decoding(nyu_zip, tmp_path, width, height, whole):
    """A real decompression bomb as a train frame (3000 x 3000 zeros, deflated: ~18 KB on disk, 18 MB decoded), and
    a header claiming 900 M pixels (past PIL's own limit, which it checks while opening): refused unread, named."""
    folder = tmp_path / "extracted"
    zipfile.ZipFile(nyu_zip).extractall(folder)
    bomb = folder / "data/nyu2_train/room_1/1.png"
    png_bomb(bomb, width, height, bits=8, whole=whole)
    src = option("data", "nyu_csv", path=str(folder), cache_dir=str(tmp_path / "cache"))
    with pytest.raises(DepthbenchError) as e:
        src.load("train", np.array([1]), (228, 304), (55, 74))
    assert str(e.value).startswith(f"data/nyu2_train/room_1/1.png in {folder} claims ")
    assert f"{width * height:,} pixels, more than the 1,228,800" in str(e.value)
    assert "refused before decoding" in str(e.value) and "4 times DenseDepth's 640x480 frames" in str(e.value)
    assert not list((tmp_path / "cache").rglob("train_00001.npz"))

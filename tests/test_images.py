"""Image files read by size first (``depthbench.data.images.opened``): a photo for ``python -m depthbench.predict``
whose header claims more than it may decode is refused before any pixel is decoded, and before the model loads."""
import subprocess
import sys

import pytest

from depthbench import predict
from tests.helpers import png_bomb


def test_a_photo_bomb_is_refused_before_the_model_loads(tmp_path, caplog):
    bomb = png_bomb(tmp_path / "room.png", 9000, 8000, bits=8)  # 72 MP of zeros, 70 KB on disk
    rc = predict.main(["runs:/0123456789abcdef/model", str(bomb), "--tracking-uri", f"sqlite:///{tmp_path / 'x.db'}"])
    err = caplog.text  # the one-paragraph refusal (depthbench.command)
    assert rc == 2 and err.count("\n") == 1  # one paragraph
    assert f"{bomb} claims 9000 x 8000 = 72,000,000 pixels, more than the 64,000,000 (64 MP" in err
    assert "refused before decoding" in err and "downscale" in err and "0123456789abcdef" not in err  # no model asked


@pytest.mark.parametrize("whole", [True, False])
def test_decoding_is_never_started(tmp_path, whole):
    """In a process of its own, its peak memory measured (ru_maxrss): the 144 MP bomb (past PIL's warning, under its
    error, so PIL alone would decode it: 432 MB as RGB) and a 900 MP header cost nothing over the imports."""
    bomb = png_bomb(tmp_path / "bomb.png", 12000, 12000, bits=8) if whole else \
        png_bomb(tmp_path / "bomb.png", 30000, 30000, bits=8, whole=False)
    # predict.read_image's own steps (its bound, then RGB); the child's peak is counted from after its imports
    code = ("import resource, sys; import numpy as np\n"
            "from depthbench import errors; from depthbench.data import images\n"
            "before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
            "try:\n"
            f"    with images.opened(sys.argv[1], sys.argv[1], {predict.MAX_PIXELS}, 'bound', 'fix') as img:\n"
            "        np.array(img.convert('RGB'))\n"
            "except errors.DepthbenchError as e:\n    print(e)\n"
            "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before)")  # KB on Linux
    done = subprocess.run([sys.executable, "-c", code, str(bomb)], capture_output=True, text=True, timeout=120)
    message, grown_kb = done.stdout.strip().rsplit("\n", 1)
    assert "refused before decoding" in message, done.stdout + done.stderr
    assert int(grown_kb) < 20_000, f"{grown_kb} KB more than the imports"

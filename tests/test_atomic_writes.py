"""``safe_io.atomic_write``, the one way depthbench replaces a file, against real kills and a real full disk: a save
killed mid-write leaves a temp file that the next start removes (and a live writer's is left alone), and a disk with
no room left is named as a full disk, with nothing left behind."""
import sqlite3
import subprocess
import sys

import pytest
import torch

from depthbench.checkpoint import Checkpoints
from depthbench.errors import DepthbenchError
from depthbench.safe_io import atomic_write, disk_full
from tests.helpers import tiny_disk

# a checkpoint's save as Checkpoints.save makes it (torch.save into safe_io.atomic_write; not through Checkpoints
# itself, whose import brings MLflow's seconds), stopped inside torch.save's pickling by an object that waits for
# ever: the temp file exists and the checkpoint is not there yet, as when a SIGKILL, the OOM killer or a power cut
# comes in the middle of a save
SAVE_FOREVER = """
import sys, time
from pathlib import Path
import torch
from depthbench.safe_io import atomic_write

class Forever:
    def __reduce__(self):
        print("saving", flush=True)
        time.sleep(3600)

atomic_write(Path(sys.argv[1]), lambda f: torch.save({"model": {"w": torch.ones(1000)}, "x": Forever()}, f), "fix")
"""


def test_a_killed_saves_temp_file_is_removed_at_the_next_start(tmp_path):
    ckpts = Checkpoints(tmp_path / "checkpoints", "pure", "0123456789ab")
    ckpts.folder.mkdir()
    child = subprocess.Popen([sys.executable, "-c", SAVE_FOREVER, str(ckpts.path)], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline() == "saving\n"
        (temp,) = ckpts.folder.iterdir()
        assert temp.name == f".{ckpts.path.name}.{child.pid}.tmp"
        ckpts.check_writable()  # another job starting while the save goes on: a live writer's file is left alone
        assert temp.exists()
    finally:
        child.kill()  # SIGKILL: no finally of the save runs
        child.wait()
    assert temp.exists() and not ckpts.path.exists()  # what a kill used to leave for good
    ckpts.check_writable()  # the next start
    assert list(ckpts.folder.iterdir()) == []


def test_the_first_write_into_a_folder_removes_its_strays(tmp_path):
    """The frame cache, the probe's answers: no start check of their own, their first write sweeps the folder."""
    stray = tmp_path / ".train_00003.npz.999999999.tmp"  # a pid no process has: its lock is free
    stray.write_bytes(b"half a frame")
    keep = tmp_path / ".notes.tmp"  # not a name atomic_write makes
    keep.write_text("mine")
    atomic_write(tmp_path / "train_00004.npz", lambda f: f.write(b"a frame"), "fix")
    assert sorted(p.name for p in tmp_path.iterdir()) == [".notes.tmp", "train_00004.npz"]


def test_a_full_disk_is_named_and_leaves_nothing(tmp_path):
    with tiny_disk(tmp_path / "disk") as disk:
        ckpts = Checkpoints(disk, "pure", "0123456789ab")
        ckpts.check_writable()  # an empty probe file fits: the disk fills up during the save
        with pytest.raises(DepthbenchError) as e:
            ckpts.save({"model": {"w": torch.zeros(100_000)}, "loop": {"epoch": 1, "step": 2}})  # 400 KB on 64 KB
        text = str(e.value)
        assert text.startswith(f"{ckpts.path} could not be written: the disk under it is full (")
        assert "bytes free on it now). This is not an outage" in text and "trainer.checkpoint_dir=" in text
        assert list(disk.iterdir()) == []  # no temp file, no half checkpoint


def test_sqlite_on_a_full_disk_is_a_full_disk(tmp_path):
    """SQLite says SQLITE_FULL without an errno ("database or disk is full"): still a full disk, not an outage."""
    with tiny_disk(tmp_path / "disk") as disk:
        db = sqlite3.connect(disk / "mlflow.db")
        db.execute("CREATE TABLE t (x BLOB)")
        with pytest.raises(sqlite3.OperationalError) as e:
            for _ in range(100):
                db.execute("INSERT INTO t VALUES (?)", (b"x" * 8192,))
                db.commit()
        db.close()
    assert disk_full(e.value) and not disk_full(sqlite3.OperationalError("database is locked"))

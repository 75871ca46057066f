"""The checkpoint file by itself: its digest, where it lives, atomic save, every way a load refuses, and the lock that
gives a configuration one owner."""
import json
import os
import re
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from depthbench.checkpoint import NOT_TRAINING, Checkpoints, checkpoint_dir, config_digest
from depthbench.errors import DepthbenchError

CFG = {"model": {"name": "pure"}, "trainer": {"seed": 0, "threads": 2, "checkpoint_every": 5, "checkpoint_dir": "/x"},
       "data": {"source": {"cache_dir": "/c", "test_size": 3}}, "resume": False, "report": {"dir": "r"}}
GOLDEN = "182af0a3ca56"
STATE = {"model": {"w": torch.arange(3.0)}, "loop": {"epoch": 2, "step": 7}, "run_id": "abc"}


def _with(path: str, value, cfg=CFG):
    out = OmegaConf.to_container(OmegaConf.create(cfg))
    node = out
    *parents, last = path.split(".")
    for p in parents:
        node = node[p]
    node[last] = value
    return out


def test_the_digest_ignores_where_things_go_and_nothing_else():
    base = config_digest(CFG, "sqlite:///a.db")
    assert len(base) == 12 and int(base, 16) >= 0
    for key in NOT_TRAINING:
        assert config_digest(_with(key, "elsewhere"), "sqlite:///a.db") == base, key
    assert config_digest(_with("trainer.seed", 1), "sqlite:///a.db") != base
    assert config_digest(_with("data.source.test_size", 4), "sqlite:///a.db") != base
    assert config_digest(CFG, "sqlite:///b.db") != base  # a run id only means something in its store
    assert config_digest({**CFG, "trainer": "flat"}, "u") == config_digest({**CFG, "trainer": "flat", "resume": 1}, "u")
    assert config_digest({"x": Path("/p")}, "u") == config_digest({"x": "/p"}, "u")  # non-JSON values as text
    assert config_digest({**CFG, "data": "flat"}, "u") == config_digest({**CFG, "data": "flat", "report": 2}, "u")
    reordered = {k: CFG[k] for k in reversed(list(CFG))}
    assert config_digest(reordered, "sqlite:///a.db") == base  # key order is not content
    # checkpoint names must not change between versions, or an upgrade would lose every resumable run
    assert config_digest({"model": {"name": "pure"}}, "sqlite:///m.db") == GOLDEN


def test_checkpoints_live_where_the_config_or_the_store_says(tmp_path, monkeypatch):
    assert checkpoint_dir(OmegaConf.create({"checkpoint_dir": str(tmp_path / "c")}), "http://h") == tmp_path / "c"
    assert (checkpoint_dir(OmegaConf.create({"checkpoint_dir": None}), f"sqlite:///{tmp_path}/m.db")
            == tmp_path / "checkpoints")
    monkeypatch.chdir(tmp_path)
    assert checkpoint_dir(OmegaConf.create({"checkpoint_dir": None}), "http://h") == tmp_path / "checkpoints"
    monkeypatch.setenv("HOME", str(tmp_path))
    assert checkpoint_dir(OmegaConf.create({"checkpoint_dir": "~/k"}), "http://h") == tmp_path / "k"


def test_save_then_load_round_trips_atomically(tmp_path, caplog):
    caplog.set_level("INFO", logger="depthbench.checkpoint")
    ck = Checkpoints(tmp_path, "pure-rmse", "0123456789ab")
    assert ck.path == tmp_path / "pure-rmse-0123456789ab.pt" and not ck.exists()
    ck.check_writable()
    ck.save(STATE)
    assert ck.exists() and os.listdir(tmp_path) == [ck.path.name]  # no temp file, no probe left behind
    assert caplog.messages == [f"checkpoint at epoch 2 step 7: {ck.path}"]
    deep = Checkpoints(tmp_path / "a" / "b", "run", "d")
    deep.check_writable()  # creates the missing folders
    assert (tmp_path / "a" / "b").is_dir() and not os.listdir(tmp_path / "a" / "b")
    back = ck.load()
    assert back["digest"] == "0123456789ab" and back["loop"] == STATE["loop"] and back["run_id"] == "abc"
    assert torch.equal(back["model"]["w"], STATE["model"]["w"])
    ck.save({**STATE, "loop": {"epoch": 3, "step": 9}})
    assert ck.load()["loop"]["epoch"] == 3  # replaced
    ck.remove()
    assert not ck.exists()
    ck.remove()  # a second remove is fine


def test_a_failed_save_keeps_the_old_file_and_no_temp(tmp_path):
    ck = Checkpoints(tmp_path, "run", "d1")
    ck.save(STATE)
    with pytest.raises(Exception):
        ck.save({**STATE, "bad": lambda: 0})  # unpicklable
    assert os.listdir(tmp_path) == [ck.path.name] and ck.load()["loop"] == STATE["loop"]


def test_loads_that_refuse_name_the_file_and_the_fix(tmp_path):
    ck = Checkpoints(tmp_path, "run", "d1")
    fix = f"delete it (rm {ck.path}) to start again, or run with resume=false (which replaces it)."
    ck.path.write_bytes(b"\x00" * 10)
    with pytest.raises(DepthbenchError) as e:
        ck.load()
    assert str(e.value).startswith(f"the checkpoint {ck.path} cannot be read (") and str(e.value).endswith(
        f"it is damaged or not a torch file: {fix}")
    assert re.search(r"cannot be read \((?!NoneType)\w+: ", str(e.value))  # the error's own type
    for other in ({**STATE, "digest": "d2"}, {"digest": "d1", "model": {}}, [1, 2]):
        torch.save(other, ck.path)
        with pytest.raises(DepthbenchError) as e:
            ck.load()
        assert str(e.value) == f"the checkpoint {ck.path} is not one of this configuration's: {fix}"


def test_an_unwritable_folder_is_named_before_training(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    ck = Checkpoints(blocker / "sub", "run", "d1")  # a folder under a file cannot exist
    with pytest.raises(DepthbenchError) as e:
        ck.check_writable()
    assert str(e.value).startswith(f"cannot write checkpoints to {blocker / 'sub'} (Not a directory): make it writable")
    assert "trainer.checkpoint_dir=" in str(e.value)


# a real process that owns the configuration "run-d1" under the folder argv[1] until it is killed
HOLDER = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    from depthbench.checkpoint import Checkpoints
    with Checkpoints(Path(sys.argv[1]), "run", "d1").owned():
        print("owned", flush=True)
        time.sleep(600)
""")


def test_one_process_at_a_time_owns_a_configuration_and_a_kill_9_frees_it(tmp_path):
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    ck = Checkpoints(tmp_path, "run", "d1")
    try:
        assert holder.stdout.readline().strip() == "owned"
        assert ck.lock.parent == ck.path.parent  # beside the checkpoint, where resume looks for it
        for _ in range(2):  # refused each time, and the holder's lock survives a refusal
            with pytest.raises(DepthbenchError) as e:
                with ck.owned():
                    pytest.fail("a second owner got in")
            said = str(e.value)
            assert f"is being run by process {holder.pid} on host {socket.gethostname()}" in said, said
            assert str(ck.lock) in said and f"kill {holder.pid}" in said
        with Checkpoints(tmp_path, "run", "d2").owned():  # another configuration runs beside it
            pass
        holder.kill()  # SIGKILL: its lock file stays, but the kernel drops the lock with the process
        holder.wait()
        assert ck.lock.exists()
        with ck.owned():
            assert json.loads(ck.lock.read_text())["pid"] == os.getpid()
            with pytest.raises(DepthbenchError, match=f"process {os.getpid()} on host"):  # even in this process
                with ck.owned():
                    pass
        assert not ck.lock.exists()  # an owner that ends removes it
    finally:
        holder.kill()
        holder.wait()


def test_a_folder_that_cannot_take_the_lock_leaves_the_refusal_to_the_run(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    ck = Checkpoints(blocker / "sub", "run", "d1")
    with ck.owned():  # check_writable names the folder through the run, as without the lock
        with pytest.raises(DepthbenchError, match="cannot write checkpoints"):
            ck.check_writable()

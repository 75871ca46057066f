"""Torch files are read as tensors and plain values only: a crafted pickle put where ``resume=true`` reads the
checkpoint, or given as Model 0's ``coarse_from``, is refused with the one-paragraph error, its run ends FAILED,
and the code it carries never runs (each test checks for the marker file the pickle would write)."""
import pickle
import re

import pytest
import torch
from mlflow.tracking import MlflowClient

from depthbench.errors import DepthbenchError
from depthbench.runner import run
from depthbench.tracking import resolve_uri
from tests.conftest import TINY
from tests.helpers import EIGEN2014_FAST, checkpoints_of, depthbench, runs


def only_run(cfg):
    client = MlflowClient(resolve_uri(cfg.tracking))
    (r,) = client.search_runs([client.get_experiment_by_name(cfg.tracking.experiment).experiment_id])
    return r


class Payload:
    """Unpickling this calls ``open(marker, "w")``: the file appears if and only if the pickle was executed."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return open, (self.marker, "w")


def write_crafted(path, marker, content: dict, how: str) -> None:
    """A pickle that looks like one of ours (the keys a checkpoint has) with the payload inside."""
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {**content, "payload": Payload(marker)}
    if how == "torch.save":
        torch.save(state, path)
    else:  # a plain pickle, protocol 2: what torch.load reads as its legacy format
        with open(path, "wb") as f:
            pickle.dump(state, f, protocol=2)


def assert_payload_is_live(path, marker, how: str):
    """The control: the same file read the unsafe way does run the payload (so its absence above means something)."""
    assert not marker.exists()
    if how == "torch.save":
        torch.load(path, weights_only=False)
    else:
        with open(path, "rb") as f:
            pickle.load(f)
    assert marker.exists()


@pytest.mark.parametrize("how", ["torch.save", "pickle"])
def test_a_crafted_checkpoint_is_refused_on_resume_and_nothing_in_it_runs(make_cfg, tmp_path, how):
    cfg = make_cfg("resume=true")
    ckpts = checkpoints_of(cfg)
    marker = tmp_path / "marker"
    write_crafted(ckpts.path, marker, {"digest": ckpts.digest, "loop": {"epoch": 1, "batch": 0, "step": 2},
                                       "run_id": "0" * 32}, how)
    with pytest.raises(DepthbenchError) as e:
        run(cfg)
    message = str(e.value)
    assert message.startswith(f"the checkpoint {ckpts.path} is not a file depthbench wrote: ") and "\n" not in message
    assert re.search(r"its pickle calls [\w.]+, so it was refused unread and nothing in it ran", message), message
    assert f"rm {ckpts.path}" in message and "resume=false" in message
    assert not marker.exists()
    failed = only_run(cfg)  # the job's one run: FAILED, with the message as its error
    assert failed.info.status == "FAILED" and failed.data.tags["error"] == f"DepthbenchError: {message}"
    assert ckpts.path.exists()  # left for the user to look at or delete
    assert_payload_is_live(ckpts.path, marker, how)


def test_a_crafted_coarse_from_is_refused_with_a_failed_run(make_cfg, tmp_path, how="torch.save"):
    """Read by the same function as checkpoints (depthbench.safe_io.load_tensors): one way of writing the pickle."""
    weights, marker = tmp_path / "final.pt", tmp_path / "marker"
    write_crafted(weights, marker, {"model": {"coarse.conv1.weight": torch.zeros(1)}, "epochs": 1}, how)
    cfg = make_cfg(*EIGEN2014_FAST, "model.net.stage=fine", f"model.net.coarse_from={weights}")
    with pytest.raises(DepthbenchError) as e:
        run(cfg)
    message = str(e.value)
    assert message.startswith(f"model.net.coarse_from={weights} is not a file depthbench wrote: ")
    assert "\n" not in message
    assert re.search(r"its pickle calls [\w.]+, so it was refused unread and nothing in it ran", message), message
    assert "checkpoints/final.pt of a finished model=eigen2014 run" in message  # what to give instead
    assert not marker.exists()
    failed = only_run(cfg)
    assert failed.info.status == "FAILED" and failed.data.tags["error"] == f"DepthbenchError: {message}"
    assert_payload_is_live(weights, marker, how)


@pytest.mark.slow
def test_a_crafted_coarse_from_exits_nonzero_from_the_command_line(tmp_path, frame_cache):
    """Through ``python -m depthbench`` as a user runs it: exit 2, the one paragraph, no traceback, the run FAILED."""
    weights, marker = tmp_path / "final.pt", tmp_path / "marker"
    write_crafted(weights, marker, {"model": {"coarse.conv1.weight": torch.zeros(1)}, "epochs": 1}, "torch.save")
    out = depthbench(tmp_path, *TINY, *EIGEN2014_FAST, "model.net.stage=fine", f"model.net.coarse_from={weights}",
                     f"tracking.uri=sqlite:///{tmp_path / 'mlflow.db'}", cache=frame_cache)
    text = out.stdout + out.stderr
    assert out.returncode == 2 and "Traceback" not in text, text[-3000:]
    assert f"model.net.coarse_from={weights} is not a file depthbench wrote: " in text and "nothing in it ran" in text
    assert not marker.exists()
    (failed,) = runs(tmp_path)
    assert failed.info.status == "FAILED" and "is not a file depthbench wrote" in failed.data.tags["error"]

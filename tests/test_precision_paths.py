"""The probe checks each candidate path's gradients in a child process before timing or training it: a path whose
kernels give NaN, noise or a crash is never used (torch 2.13's bf16 channels_last backward of a dilated conv did all
of this on an AMD EPYC with AVX-512 bf16)."""
import time

import psutil
import pytest
import torch

from depthbench import precision
from depthbench.config import checked
from depthbench.errors import DepthbenchError
from tests.broken_kernels import BrokenPath

CPU = torch.device("cpu")
X = torch.rand(2, 3, 8, 8)
AMX = {"matmul_fp32": 5.0, "matmul_bf16": 1.0, "fp32": 0.40, "fp32-nhwc": 0.30, "bf16-nhwc": 0.09}


@pytest.mark.parametrize("how", ["nan", "noise", "segfault"])
def test_a_broken_path_is_found_and_the_others_still_checked(how):
    broken = precision.check_paths(BrokenPath(how, "bf16-nhwc"), X, CPU, ["fp32-nhwc", "bf16-nhwc", "bf16"], False)
    assert list(broken) == ["bf16-nhwc"]  # bf16 comes after the crash: a new child checked it
    assert {"nan": "non-finite", "noise": "disagree",
            "segfault": "crashed the process (exit code -11)"}[how] in broken["bf16-nhwc"]


@pytest.mark.slow
def test_a_hung_child_is_killed_on_timeout_and_the_other_paths_still_checked():
    """A kernel that deadlocks (the child sleeps for an hour inside bf16-nhwc's step): after ``timeout`` seconds
    without an answer the child is killed and reaped, its path named hung, and a new child checks the rest."""
    before = {p.pid for p in psutil.Process().children(recursive=True)}  # a session's servers, say
    tic = time.monotonic()
    broken = precision.check_paths(BrokenPath("hang", "bf16-nhwc"), X, CPU, ["fp32-nhwc", "bf16-nhwc", "bf16"], False,
                                   timeout=3)
    assert list(broken) == ["bf16-nhwc"] and broken["bf16-nhwc"] == "hung the process (no answer in 3 s; it was killed)"
    assert time.monotonic() - tic < 60  # not the hour the child would have slept
    left = [p for p in psutil.Process().children(recursive=True) if p.pid not in before]
    assert left == []  # killed and reaped: no child of the check is left, not even a zombie


def test_healthy_paths_pass():
    assert precision.check_paths(BrokenPath("nan", "nhwc"), X, CPU, ["bf16"], False) == {}


def test_a_broken_path_is_never_chosen_and_the_tags_say_why():
    c = precision.decide(AMX, (False, True), bf16_checked=True, broken={"bf16": "non-finite gradients"})
    assert (c.precision, c.channels_last) == ("bf16", True)  # bf16-nhwc was timed and is fine
    broken = {"bf16": "x", "bf16-nhwc": "crashed the process (exit code -11)"}
    c = precision.decide({k: v for k, v in AMX.items() if not k.startswith("bf16")}, (False, True), True, broken)
    assert c.precision == "fp32" and "no bf16 path" in c.why
    assert c.tags()["precision.broken"] == "bf16: x; bf16-nhwc: crashed the process (exit code -11)"


def test_the_probe_never_times_a_crashing_path_in_the_run_process():
    # a segfault in the run's own process would end it: the probe must survive and pick a working path
    # channels_last crashes in fp32 and bf16 alike: fp32-nhwc is a candidate on every CPU (bf16 only where its
    # matmuls are fast enough to be worth checking)
    c = precision.choose(BrokenPath("segfault", "nhwc"), (X * 255).to(torch.uint8), CPU, False, True)
    crashed = [p for p in ("fp32-nhwc", "bf16-nhwc") if p in c.broken]
    assert "fp32-nhwc" in crashed and not any(p in c.seconds for p in crashed), c
    assert all("crashed the process" in c.broken[p] for p in crashed)
    assert c.channels_last is False


def test_an_explicit_broken_path_is_refused_with_what_to_use(make_cfg):
    c = checked(make_cfg("trainer.precision=bf16", "model.channels_last=true", "model.bf16_checked=true",
                         "trainer.cache_features=false", "trainer.cache_dir=/nonexistent"))
    with pytest.raises(DepthbenchError, match="trainer.precision=bf16 with model.channels_last=true computes this "
                                              "model's gradients wrongly.*trainer.precision=auto"):
        precision.resolve(c.trainer, c.model, CPU, BrokenPath("nan", "bf16-nhwc"), (X * 255).to(torch.uint8))

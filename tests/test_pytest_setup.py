"""The test command is what CI runs: a plain ``pytest`` uses 2 xdist workers where pytest-xdist is installed, and runs
in one process where it is not (``-p no:xdist`` blocks the plugin as if it were missing)."""
import subprocess
import sys

import pytest

from depthbench.config import CONF_DIR

REPO = CONF_DIR.parent
FAST = "tests/test_sweep_progress.py::test_remaining_time_scales_by_how_the_jobs_done_compared_with_their_estimates"


def _pytest(*args: str) -> str:
    out = subprocess.run([sys.executable, "-m", "pytest", "-p", "no:cacheprovider", *args, FAST], cwd=REPO,
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    return out.stdout


def test_pytest_without_the_xdist_plugin_runs_in_one_process():
    out = _pytest("-p", "no:xdist")
    assert "1 passed" in out and "workers" not in out and "bringing up nodes" not in out, out[-2000:]


@pytest.mark.slow  # 2 workers start: ~20 s on 2 busy cores
def test_pytest_with_xdist_uses_two_workers_unless_told_otherwise():
    out = _pytest()
    assert "2 workers [1 item]" in out, out[-2000:]  # xdist's own count, in pytest's default verbosity
    assert "workers" not in _pytest("-n", "0")

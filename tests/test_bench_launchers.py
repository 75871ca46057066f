"""``python -m benchmarks launchers``: a real sweep timed, and launchers that cannot run here said so."""
import pytest

from benchmarks import main
from benchmarks.launchers import unavailable


def test_a_launcher_that_cannot_run_here_is_named_with_the_reason(capsys):
    assert unavailable("basic") is None
    assert "choose from basic, joblib, slurm" in unavailable("ray")
    with pytest.raises(SystemExit, match="no launcher to time.*unknown launcher 'ray'"):
        main(["launchers", "--launchers", "ray"])


@pytest.mark.slow
def test_the_basic_launcher_is_timed_from_a_real_sweep(tmp_path, frame_cache, monkeypatch):
    monkeypatch.setenv("DEPTHBENCH_CACHE", str(frame_cache))
    out = tmp_path / "launchers.md"
    main(["launchers", "--launchers", "basic,ray", "--jobs", "2", "--out", str(out)])
    (row,) = [line.split("|") for line in out.read_text().splitlines() if line.startswith("| basic |")]
    jobs, wall, runs, busy, per_job = (int(row[2]), float(row[4]), float(row[5]), float(row[6]),
                                       float(row[10].strip(" *")))
    assert jobs == 2 and 0 < runs <= busy + 0.1 < wall and per_job == pytest.approx((wall - busy) / 2, abs=0.1)
    assert "load average" in out.read_text() and "CPU:" in out.read_text()

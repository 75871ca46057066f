"""Checkpoints and ``resume=true``: an interrupted run continues in the same MLflow run and ends where an
uninterrupted one ends, with every metric step written once."""
import logging
import os
import signal

import pytest
import torch
from omegaconf import open_dict

from depthbench.checkpoint import Checkpoints, config_digest
from depthbench.errors import DepthbenchError
from depthbench.runner import run
from depthbench.tracking import RunTracker, resolve_uri
from tests.conftest import TINY, diverge_at_call
from tests.helpers import LONGER, checkpoints_of, runs_of, resume, history, uninterrupted, signal_at


@pytest.fixture(scope="module")
def reference(tmp_path_factory, frame_cache):
    """The uninterrupted run, in a store of its own, shared by the tests below."""
    return uninterrupted(tmp_path_factory.mktemp("reference"), frame_cache, [*TINY, *LONGER])


def _assert_same_as_reference(client, run_id, result, reference):
    ref_result, ref_hist = reference
    for key, hist in ref_hist.items():
        got = history(client, run_id, key)
        steps = [s for s, _ in got]
        assert len(steps) == len(set(steps)), f"{key}: duplicated steps {steps}"
        assert steps == [s for s, _ in hist], key
        assert [v for _, v in got] == pytest.approx([v for _, v in hist], rel=1e-6, abs=1e-9), key
    for key, value in ref_result.items():
        if key != "run_id":
            assert result[key] == pytest.approx(value, rel=1e-6, abs=1e-9), key


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_mid_epoch_checkpoints_and_resume_ends_like_an_uninterrupted_run(make_cfg, monkeypatch, reference,
                                                                                  sig):
    cfg = make_cfg(*LONGER)
    signal_at(monkeypatch, 3, sig)  # step 3: the first batch of epoch 2
    with pytest.raises(KeyboardInterrupt):
        run(cfg)
    monkeypatch.undo()
    ckpt = torch.load(checkpoints_of(cfg).path, weights_only=True)
    assert {k: ckpt["loop"][k] for k in ("epoch", "batch", "step")} == {"epoch": 1, "batch": 1, "step": 3}
    client, (killed,) = runs_of(cfg)
    assert killed.info.status == "KILLED" and ckpt["run_id"] == killed.info.run_id

    result, client, r = resume(cfg)  # the same run, continued: no second run
    assert r.info.run_id == killed.info.run_id == result["run_id"]
    assert r.info.status == "FINISHED" and r.data.tags["resumed"] == "epoch 1 batch 1 step 3"
    assert r.data.params["resume"] == "False"  # params stay as first logged
    _assert_same_as_reference(client, r.info.run_id, result, reference)
    assert not checkpoints_of(cfg).exists()  # a finished run leaves no checkpoint behind


def test_nan_keeps_the_last_good_checkpoint_and_resume_skips_steps_already_logged(make_cfg, monkeypatch, reference):
    """Step 5 (epoch 3) diverges after the epoch-2 checkpoint: that checkpoint stays, the run is FAILED. The
    FAILED run resumes from it; steps 5.. are recomputed and the ones the store holds are not written twice."""
    cfg = make_cfg(*LONGER)
    diverge_at_call(monkeypatch, 5)
    with pytest.raises(DepthbenchError, match="diverged.*The last good checkpoint is kept"):
        run(cfg)
    monkeypatch.undo()
    ckpts = checkpoints_of(cfg)
    ckpt = torch.load(ckpts.path, weights_only=True)
    assert ckpt["loop"]["step"] == 4 and ckpt["loop"]["epoch"] == 2
    assert all(torch.isfinite(v).all() for v in ckpt["model"].values() if v.is_floating_point())
    client, (failed,) = runs_of(cfg)
    assert failed.info.status == "FAILED"
    assert [s for s, _ in history(client, failed.info.run_id, "train/loss")] == [1, 2, 3, 4]

    result, client, r = resume(cfg)
    assert r.info.run_id == failed.info.run_id and r.info.status == "FINISHED"
    assert "error" not in r.data.tags and "diverged" in r.data.tags["error.before_resume"]  # repaired, not hidden
    _assert_same_as_reference(client, r.info.run_id, result, reference)


def test_metrics_logged_after_the_checkpoint_are_not_duplicated(make_cfg, monkeypatch, reference):
    """A crash (no checkpoint at the crash) after step 5 was logged and flushed: resume recomputes step 5."""
    cfg = make_cfg(*LONGER)
    real = RunTracker.log_metrics

    def crash_after_five(self, metrics, step):
        real(self, metrics, step=step)
        if step == 5 and "train/loss" in metrics:
            raise RuntimeError("power cut")

    monkeypatch.setattr(RunTracker, "log_metrics", crash_after_five)
    with pytest.raises(RuntimeError, match="power cut"):
        run(cfg)
    monkeypatch.undo()
    client, (crashed,) = runs_of(cfg)
    assert [s for s, _ in history(client, crashed.info.run_id, "train/loss")] == [1, 2, 3, 4, 5]
    result, client, r = resume(cfg)
    _assert_same_as_reference(client, r.info.run_id, result, reference)


def test_a_checkpoint_is_never_ahead_of_the_store(make_cfg, monkeypatch, reference):
    """A kill -9 right after the first checkpoint loses what the metric buffer held: it must be in the store by then."""
    cfg = make_cfg(*LONGER)
    real_save = Checkpoints.save

    def save_then_die(self, state):
        real_save(self, state)
        monkeypatch.setattr(RunTracker, "flush", lambda self, force=True: None)  # nothing more reaches the store
        raise RuntimeError("kill -9")

    monkeypatch.setattr(Checkpoints, "save", save_then_die)
    with pytest.raises(RuntimeError, match="kill -9"):
        run(cfg)
    monkeypatch.undo()
    client, (died,) = runs_of(cfg)
    assert [s for s, _ in history(client, died.info.run_id, "train/loss")] == [1, 2]
    result, client, r = resume(cfg)
    _assert_same_as_reference(client, r.info.run_id, result, reference)


@pytest.mark.slow
def test_a_stop_in_the_last_evaluation_resumes_to_one_model_and_a_leftover_checkpoint_is_done(make_cfg, monkeypatch,
                                                                                                  caplog):
    """SIGTERM during the final evaluation: the checkpoint is written after the last epoch, and the resume trains
    nothing, logs the model from the checkpoint's weights and ends FINISHED. That checkpoint put back beside the
    FINISHED run (as a job killed between its run's end and the checkpoint's removal leaves it) is reported done and
    removed: nothing reopened, retrained or logged twice."""
    caplog.set_level(logging.INFO, logger="depthbench")
    cfg = make_cfg(*LONGER, "tracking.log_models=final")
    real = RunTracker.log_metrics

    def stop_in_the_last_evaluation(self, metrics, step):
        real(self, metrics, step=step)
        if step == 6 and "test/epoch" in metrics:
            os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(RunTracker, "log_metrics", stop_in_the_last_evaluation)
    with pytest.raises(KeyboardInterrupt):
        run(cfg)
    monkeypatch.undo()
    path = checkpoints_of(cfg).path
    left, ckpt = path.read_bytes(), torch.load(path, weights_only=True)
    assert {k: ckpt["loop"][k] for k in ("epoch", "batch", "step")} == {"epoch": 3, "batch": 0, "step": 6}

    result, client, r = resume(cfg)
    assert r.info.status == "FINISHED" and not path.exists()
    assert "no model" not in caplog.text
    (model,) = client.search_logged_models([r.info.experiment_id], filter_string=f"source_run_id = '{r.info.run_id}'")
    assert model.name == "model" and str(model.status) == "READY"
    assert {m.key: m.step for m in model.metrics}["test_norm/abs_rel"] == 6  # linked to the last step's metrics
    final = torch.load(client.download_artifacts(r.info.run_id, "checkpoints/final.pt", str(path.parent)),
                       weights_only=True)
    assert all(torch.equal(final["model"][k], v) for k, v in ckpt["model"].items())  # trained no further
    assert [s for s, _ in history(client, r.info.run_id, "train/loss")] == [1, 2, 3, 4, 5, 6]

    path.write_bytes(left)
    before = client.get_run(r.info.run_id)
    caplog.clear()
    again = run(cfg)
    assert "which already FINISHED: removing it" in caplog.text and not path.exists()
    assert again == result
    after = client.get_run(r.info.run_id)
    assert (after.info.status, after.info.end_time, after.data.tags, after.data.metrics) == \
           (before.info.status, before.info.end_time, before.data.tags, before.data.metrics)
    assert [s for s, _ in history(client, r.info.run_id, "train/loss")] == [1, 2, 3, 4, 5, 6]
    assert len(client.search_logged_models([r.info.experiment_id])) == 1  # exactly one model
    assert len(runs_of(cfg)[1]) == 1


def test_resume_without_checkpoint_starts_once_then_reports_the_finished_run(make_cfg):
    cfg = make_cfg("resume=true")
    first = run(cfg)
    again = run(cfg)  # e.g. a whole sweep re-run with resume=true: finished jobs are not redone
    client, runs = runs_of(cfg)
    assert len(runs) == 1 and runs[0].info.status == "FINISHED"
    assert again["run_id"] == first["run_id"]
    assert again["test_norm/abs_rel"] == pytest.approx(first["test_norm/abs_rel"])


def test_the_digest_ignores_where_things_go_but_not_what_is_trained(make_cfg):
    from omegaconf import OmegaConf

    def digest(*overrides):
        cfg = make_cfg(*overrides)
        return config_digest(OmegaConf.to_container(cfg, resolve=True), resolve_uri(cfg.tracking))

    base = digest()
    assert digest("resume=true", "trainer.checkpoint_every=7", "trainer.threads=1") == base
    assert digest("trainer.seed=1") != base and digest("loss=silog") != base


def test_a_damaged_checkpoint_is_named_with_the_fix(make_cfg, monkeypatch):
    cfg = make_cfg(*LONGER)
    signal_at(monkeypatch, 3)
    with pytest.raises(KeyboardInterrupt):
        run(cfg)
    monkeypatch.undo()
    path = checkpoints_of(cfg).path
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])  # a disk that filled up, a copy that broke off
    with open_dict(cfg):
        cfg.resume = True
    with pytest.raises(DepthbenchError, match="cannot be read") as e:
        run(cfg)
    assert str(path) in str(e.value) and f"rm {path}" in str(e.value) and "resume=false" in str(e.value)
    client, runs = runs_of(cfg)
    failed = [r for r in runs if r.info.status == "FAILED"]
    assert len(failed) == 1 and "damaged" in failed[0].data.tags["error"]
    assert path.read_bytes() == data[: len(data) // 2]  # left for the user to look at or delete


@pytest.mark.parametrize("override,message", [
    ("trainer.checkpoint_every=-1", "trainer.checkpoint_every=-1"),
])
def test_bad_checkpoint_settings_are_named(make_cfg, override, message):
    with pytest.raises(DepthbenchError, match=message):
        run(make_cfg(override))

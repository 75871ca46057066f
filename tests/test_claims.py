"""The training claims a mutation could reverse unnoticed: a diverged state never replaces the last good
checkpoint, and the transfer model (cached stems) resumes exactly across a change of LR and batch size."""
import logging

import pytest
import torch
from omegaconf import open_dict

from depthbench import losses
from depthbench.errors import DepthbenchError
from depthbench.runner import run
from tests.helpers import LONGER, history, resume, runs_of, signal_at, checkpoints_of


def poison_gradient_at_call(monkeypatch, n: int) -> None:
    """The RMSE loss's n-th call keeps its finite value but sends NaN gradients back: the optimizer step
    turns the weights NaN while the loss that step logs looks fine."""
    calls = {"n": 0}
    real = losses.RMSELoss.forward

    def forward(self, pred, target):
        calls["n"] += 1
        value = real(self, pred, target)
        if calls["n"] != n:
            return value
        # the unused branch of a where: no effect on the value, NaN (0 x d sqrt(-1)) on the gradient
        return torch.where(torch.ones((), dtype=torch.bool), value, torch.sqrt(-value - 1))

    monkeypatch.setattr(losses.RMSELoss, "forward", forward)


def test_nan_weights_with_a_finite_loss_never_replace_the_last_good_checkpoint(make_cfg, monkeypatch, caplog):
    """Step 4, the last of epoch 2, has a finite loss and NaN gradients: the epoch-2 checkpoint would hold NaN
    weights. The epoch-1 checkpoint stays; step 5 then diverges and the run FAILS saying so."""
    cfg = make_cfg(*LONGER)
    poison_gradient_at_call(monkeypatch, 4)
    with caplog.at_level(logging.ERROR, logger="depthbench.engine"), \
            pytest.raises(DepthbenchError, match="diverged.*The last good checkpoint is kept"):
        run(cfg)
    monkeypatch.undo()
    assert "not writing a checkpoint: the model has non-finite weights" in caplog.text
    ckpt = torch.load(checkpoints_of(cfg).path, weights_only=True)
    assert {k: ckpt["loop"][k] for k in ("epoch", "batch", "step")} == {"epoch": 1, "batch": 0, "step": 2}
    assert all(torch.isfinite(v).all() for v in ckpt["model"].values() if v.is_floating_point())
    client, (failed,) = runs_of(cfg)
    assert failed.info.status == "FAILED"
    losses_logged = history(client, failed.info.run_id, "train/loss")
    assert [s for s, _ in losses_logged] == [1, 2, 3, 4] and all(v == v for _, v in losses_logged)  # all finite


# Model 2 with random frozen stems (cached); subset 2: phase 1 is epochs 1-2 at lr 1e-3 in batches of 2 (one
# step each), phase 2 epochs 3-4 at lr 1e-4 in batches of 1 (two steps each): steps 1 | 2 || 3, 4 | 5, 6
TRANSFER = ["model=transfer", "model.net.pretrained=none", "subset=2", "data.source.test_size=2",
            "schedule.phases=[{start:0,end:2,lr:1e-3,batch_size:2},{start:2,end:4,lr:1e-4,batch_size:1}]",
            "schedule.snapshot_epochs=[]", "trainer.eval_every=2", "trainer.checkpoint_every=0"]


def _curves(client, run_id):
    keys = ("train/loss", "train/lr", "train/batch_size", "test_norm/abs_rel", "test_m/rmse", "train/epoch_loss")
    return {k: history(client, run_id, k) for k in keys}


def test_the_transfer_model_resumes_exactly_across_a_change_of_lr_and_batch_size(make_cfg, monkeypatch, tmp_path):
    """Stopped at the phase boundary (after step 2), resumed, stopped again mid-epoch in phase 2 (after step 3),
    resumed: every logged value and the final weights equal an uninterrupted run's."""
    reference_cfg = make_cfg(*TRANSFER)
    (tmp_path / "reference").mkdir()
    with open_dict(reference_cfg):  # a store of its own
        reference_cfg.tracking.uri = f"sqlite:///{tmp_path / 'reference' / 'mlflow.db'}"
    reference = run(reference_cfg)
    ref_client, (ref_run,) = runs_of(reference_cfg)
    assert ref_run.data.tags["backbone_weights"] == "random"
    expected = _curves(ref_client, ref_run.info.run_id)
    assert [v for _, v in expected["train/lr"]] == pytest.approx([1e-3, 1e-3, 1e-4, 1e-4, 1e-4, 1e-4])
    assert [v for _, v in expected["train/batch_size"]] == [2, 2, 1, 1, 1, 1]

    cfg = make_cfg(*TRANSFER)
    for stop_at, where in ((2, {"epoch": 2, "batch": 0, "step": 2}), (3, {"epoch": 2, "batch": 1, "step": 3})):
        signal_at(monkeypatch, stop_at)
        with pytest.raises(KeyboardInterrupt):
            run(cfg) if stop_at == 2 else resume(cfg)
        monkeypatch.undo()
        ckpt = torch.load(checkpoints_of(cfg).path, weights_only=True)
        assert {k: ckpt["loop"][k] for k in where} == where
    result, client, r = resume(cfg)
    assert r.info.status == "FINISHED" and r.data.tags["resumed"] == "epoch 2 batch 1 step 3"
    got = _curves(client, r.info.run_id)
    for key, hist in expected.items():
        assert [s for s, _ in got[key]] == [s for s, _ in hist], key
        assert [v for _, v in got[key]] == pytest.approx([v for _, v in hist], rel=1e-6, abs=1e-9), key
    for key, value in reference.items():
        if key != "run_id":
            assert result[key] == pytest.approx(value, rel=1e-6, abs=1e-9), key

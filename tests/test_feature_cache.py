"""The frozen-stem feature cache: a file past the memory budget trains exactly as RAM does; bf16 storage is exact."""
import logging

import pytest
import torch
from mlflow.tracking import MlflowClient

from depthbench.data.feature_cache import SpilledFeatures, budget_bytes
from depthbench.errors import DepthbenchError
from depthbench.runner import run
from depthbench.tracking import resolve_uri
from tests.helpers import tiny_disk


def test_a_spilled_array_reads_back_what_was_written_and_leaves_no_file(tmp_path):
    data = torch.randn(7, 3, 4, 5)
    spilled = SpilledFeatures(tmp_path, tuple(data.shape), torch.float32)
    spilled[0:4] = data[0:4]
    spilled[4:7] = data[4:7]
    assert list(tmp_path.iterdir()) == []  # unlinked at once: a crash leaves nothing behind
    assert torch.equal(spilled[torch.tensor([6, 0, 3])], data[[6, 0, 3]])
    assert torch.equal(spilled[2:5], data[2:5]) and len(spilled) == 7 and spilled.numel() == data.numel()
    half = SpilledFeatures(tmp_path, tuple(data.shape), torch.bfloat16)
    half[0:7] = data
    assert torch.equal(half[torch.arange(7)], data.bfloat16())


def test_a_spill_onto_a_full_disk_is_named(tmp_path):
    """The file is sparse until written: a 64 KB disk takes its creation and refuses its rows."""
    with tiny_disk(tmp_path / "disk") as disk:
        spilled = SpilledFeatures(disk, (8, 16, 32, 32), torch.float32)  # 512 KB of features
        with pytest.raises(DepthbenchError, match=f"the frozen stems' feature cache under {disk} could not be written: "
                                                  f"the disk under it is full .*trainer.cache_dir"):
            spilled[0:8] = torch.ones(8, 16, 32, 32)
        del spilled


def test_the_budget_defaults_to_half_the_available_memory():
    assert budget_bytes(2.0) == 2 * 2**30
    assert 0 < budget_bytes(None)


def test_bf16_autocast_rounds_a_convolutions_input_so_bf16_storage_is_exact():
    """Why a bf16 run may cache its features in bf16: the head's first op sees the same numbers either way."""
    conv = torch.nn.Conv2d(8, 4, 3)
    x = torch.randn(2, 8, 9, 9)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        from_fp32, from_bf16 = conv(x), conv(x.bfloat16())
    assert from_fp32.dtype == torch.bfloat16 and torch.equal(from_fp32, from_bf16)


def test_a_cache_over_budget_spills_and_trains_identically(make_cfg, caplog):
    curves, finals = [], []
    for budget in ("null", "1.0e-6"):  # 1 kB: every feature goes to the file
        cfg = make_cfg("model=transfer", "model.net.pretrained=none", f"trainer.feature_cache_gb={budget}",
                       "trainer.precision=fp32", "model.channels_last=false")
        with caplog.at_level(logging.INFO, logger="depthbench.engine"):
            result = run(cfg)
        client = MlflowClient(resolve_uri(cfg.tracking))
        curves.append([m.value for m in client.get_metric_history(result["run_id"], "train/loss")])
        finals.append({k: v for k, v in result.items() if k.startswith("test_")})
    assert "spilled to a file" in caplog.text and len(curves[0]) == 4
    assert curves[0] == curves[1] and finals[0] == pytest.approx(finals[1], rel=0, abs=0, nan_ok=True)

"""``bench runs``: a whole run's parts, their FLOPs, and the table, on a tiny run."""
import pytest
import torch

from benchmarks import main
from benchmarks.runs import breakdown, flops_per_image
from depthbench.sweep.flops import train_flops
from tests.helpers import option, TINY_PURE


def test_flop_counter_agrees_with_the_layer_count_and_a_step_is_under_three_forwards():
    model = option("model", "pure", stem_channels=4, width=4, mix_channels=4)
    f = flops_per_image(model, cache_stems=False)
    assert f["forward"] == train_flops(model, model, torch.zeros(1, 3, 228, 304))[0]
    # backward is two forwards per layer, less the first layer's input gradient (the image needs none)
    assert 2 * f["forward"] < f["train"] < 3 * f["forward"] and f["stems"] == 0


def test_cached_stems_are_counted_once_per_image_and_not_in_the_step():
    model = option("model", "transfer", head_channels=(8, 8, 8, 8, 8, 8))
    f = flops_per_image(model, cache_stems=True)
    assert f["stems"] > 10 * f["forward"]  # the stems are most of the model: what caching them saves
    assert f["train"] < 3 * f["forward"]


def test_breakdown_groups_epochs_by_batch_size_and_the_rest_is_other():
    histories = {"train/epoch_seconds": [(2, 1.0), (4, 1.5), (5, 2.0)],  # epochs ending at steps 2, 4 (batch 2), 5 (4)
                 "train/batch_size": [(1, 2), (2, 2), (3, 2), (4, 2), (5, 4)],
                 "time/eval_seconds": [(2, 0.5), (5, 0.5)], "time/probe_seconds": [(0, 3.0)]}
    parts = {p["part"]: p for p in breakdown(4, histories, wall=20.0)}
    assert parts["train batch 2"]["images"] == 8 and parts["train batch 2"]["seconds"] == 2.5
    assert parts["train batch 4"]["images"] == 4 and parts["train batch 4"]["seconds"] == 2.0
    assert parts["eval"]["count"] == 2 and parts["checkpoint"]["seconds"] == 0
    assert parts["other"]["seconds"] == pytest.approx(20.0 - 2.5 - 2.0 - 1.0 - 3.0)


@pytest.mark.slow
def test_bench_runs_times_a_tiny_run_part_by_part(tmp_path, monkeypatch):
    monkeypatch.setenv("DEPTHBENCH_CACHE", str(tmp_path / "elsewhere"))  # the bench uses a fresh cache of its own
    out = tmp_path / "runs.md"
    main(["runs", "--models", "pure", "--steps", "1", "--out", str(out), "schedule=constant",
          "schedule.phases=[{start:0,end:1,lr:1e-3,batch_size:2},{start:1,end:2,lr:1e-3,batch_size:4}]",
          "schedule.snapshot_epochs=[1]", "subset=4", "data.source.test_size=3", "trainer.eval_every=1",
          "trainer.precision=fp32", "model.channels_last=false", "tracking.log_models=none", *TINY_PURE])
    text = out.read_text()
    rows = {line.split("|")[1].strip(): line for line in text.splitlines() if line.startswith("| ")}
    assert "CPU:" in text and "matmul fp32" in text
    assert rows["train batch 2"].split("|")[2].strip() == "4" and rows["train batch 4"].split("|")[2].strip() == "4"
    assert "evaluations ×2" in rows and "**whole run**" in rows
    assert float(rows["**whole run**"].split("|")[3].strip(" *")) > 0
    assert not (tmp_path / "elsewhere").exists()

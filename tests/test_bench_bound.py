"""``bench bound``: a training step's operators grouped by class, on a tiny model under the real profiler."""
import pytest
import torch

from benchmarks import main
from benchmarks.bound import (FLOP_GROUPS, GROUPS, conv_layers, group_flops, op_group, per_layer, profile_steps,
                                    step_bound, verdict)
from depthbench.sweep.flops import train_flops
from depthbench.engine import Machine
from tests.conftest import TINY
from tests.helpers import option, TINY_PURE


def test_an_operator_is_classed_by_the_first_name_in_its_callers_that_names_a_class():
    assert op_group(["aten::empty", "aten::mkldnn_convolution", "aten::_convolution", "aten::conv2d"]) == "conv_fwd"
    assert op_group(["aten::copy_", "aten::_to_copy", "aten::to", "aten::conv2d"]) == "casts"  # autocast's weight cast
    assert op_group(["aten::empty", "aten::convolution_backward", "ConvolutionBackward0"]) == "conv_bwd"
    assert op_group(["aten::lerp_", "Optimizer.step#Adam.step"]) == "optimizer"
    assert op_group(["aten::clamp_min_", "aten::relu_"]) == "elementwise"
    assert op_group(["aten::mul", "aten::native_batch_norm_backward"]) == "batch_norm"
    assert op_group(["aten::empty"]) == op_group(["torch::autograd::AccumulateGrad"]) == "other"


def test_a_tiny_steps_classes_add_up_to_it_and_its_convolutions_are_found():
    torch.manual_seed(0)
    model = option("model", "pure", stem_channels=4, width=8, mix_channels=4).train()
    x = torch.rand(2, 3, 64, 80)
    opt = torch.optim.Adam(model.parameters(), 1e-3)

    def step():
        opt.zero_grad(set_to_none=True)
        model(x).square().mean().backward()
        opt.step()

    prof = profile_steps(step, steps=2, warmup=1)
    groups = prof["groups"]
    assert set(groups) == set(GROUPS)
    # the classes partition the step: traced self times plus the time between operators are the step's wall time
    assert sum(groups.values()) == pytest.approx(prof["profiled"], rel=1e-9)
    traced = prof["profiled"] - groups["gaps"]
    assert 0.3 * prof["profiled"] < traced <= prof["profiled"] * 1.001  # no operator counted twice, most time traced
    for key in ("conv_fwd", "conv_bwd", "batch_norm", "elementwise", "optimizer"):
        assert groups[key] > 0, key
    flops = group_flops(step)
    assert flops["conv_fwd"] > 0 and flops["conv_bwd"] > flops["conv_fwd"] and flops["matmul"] == 0
    fwd, whole = train_flops(model, model, x[:1])
    assert flops["conv_fwd"] == pytest.approx(2 * fwd) and sum(flops.values()) == pytest.approx(2 * whole)
    # every conv layer's forward and backward lined up with the profile, FLOPs as FlopCounterMode counts them
    layers = per_layer(conv_layers(model, model, x, Machine(torch.device("cpu"), "fp32", False, 0)), prof["convs"], 2)
    assert layers is not None and len(layers) == 9 and all(r["fwd_s"] > 0 and r["bwd_s"] > 0 for r in layers)
    assert sum(r["flops"] for r in layers) == pytest.approx(flops["conv_fwd"])
    assert sum(r["bwd_flops"] for r in layers) == pytest.approx(flops["conv_bwd"])
    assert not layers[0]["input_grad"] and layers[1]["input_grad"]
    # at the peak the FLOP classes cost their FLOPs' time; the rest keeps its measured time
    peaks = {"conv_fp32": 100.0, "matmul_fp32": 200.0}
    b = step_bound(groups, flops, peaks, "fp32")
    assert b["kept"] == pytest.approx(sum(v for k, v in groups.items() if k not in FLOP_GROUPS))
    assert b["seconds"] == pytest.approx(b["kept"] + (flops["conv_fwd"] + flops["conv_bwd"]) / 100e9)
    slower = step_bound(groups, flops, {**peaks, "conv_bwd_fp32": 50.0}, "fp32")  # backward at its own measured speed
    assert slower["seconds_bwd_alone"] == pytest.approx(b["seconds"] + flops["conv_bwd"] / 50e9
                                                        - flops["conv_bwd"] / 100e9)


@pytest.mark.slow  # the machine's peaks (1024³ matmuls), a probe-free tiny run, an MLflow store: ~15 s
def test_bench_bound_writes_its_report_on_a_tiny_run(tmp_path):
    out = tmp_path / "bound.md"
    main(["bound", "--models", "pure", "--steps", "1", "--out", str(out), *TINY, *TINY_PURE,
          "trainer.precision=fp32", "model.channels_last=false", f"trainer.cache_dir={tmp_path}",
          f"data.source.cache_dir={tmp_path}"])
    text = out.read_text()
    assert "CPU:" in text and "## pure: a training step of 2 images" in text
    assert "| convolution forward |" in text and "**Bound.** pure's step:" in text and "85 % target" in text
    assert "| forward, batch 16 (the run's), fp32 |" in text and "| forward, batch 3, fp32 |" in text
    assert "engine.evaluate whole" in text and "480×640" in text and "## The bound, per model" in text


def test_the_verdict_says_reached_out_of_reach_or_within_reach():
    assert verdict(1.3, 1.2,
                   1.0).startswith("out of reach: even with every convolution at the 3×3 conv peak the step is 1.20×")
    assert verdict(1.1, 0.9, 1.0).startswith("within reach")
    assert verdict(0.9, 1.05, 1.0).startswith("reached: the step already takes 0.900 s (its convolutions beat")
    assert verdict(0.9, 0.8, 1.0) == "reached: the step already takes 0.900 s"

"""The benchmark command at tiny sizes, and how it counts FLOPs."""
import pytest
import torch
from torch import nn

from benchmarks import main
from depthbench.sweep.flops import train_flops
from tests.helpers import TINY_PURE



def test_train_flops_counts_what_autograd_runs():
    """2·MACs per image, FlopCounterMode's count: a trained layer's backward is a weight gradient, plus an input
    gradient only where a trained layer lies below it; a frozen layer below everything trained costs its forward."""
    net = nn.Sequential(nn.Conv2d(3, 4, 3, padding=1), nn.Flatten(), nn.Linear(4 * 8 * 8, 2))
    conv, linear = 2 * 4 * 8 * 8 * 3 * 9, 2 * 2 * 256
    x = torch.zeros(1, 3, 8, 8)
    assert train_flops(net, net, x) == (conv + linear, conv + conv + 3 * linear)  # conv: no gradient for the image
    net[0].weight.requires_grad_(False)
    net[0].bias.requires_grad_(False)  # frozen: forward only, and the linear needs no input gradient either
    assert train_flops(net, net, x) == (conv + linear, conv + 2 * linear)
    assert [p.grad for p in net.parameters()] == [None] * 4  # counted without touching the model's gradients


def test_bench_smoke_writes_the_table(tmp_path, frame_cache, monkeypatch):
    """... into reports/bench/ of the folder it runs in (an installed package must not write into site-packages)."""
    monkeypatch.setenv("DEPTHBENCH_CACHE", str(frame_cache))
    monkeypatch.chdir(tmp_path)
    main(["--steps", "1", "--bf16-steps", "1", "--batch", "1", "--test-images", "1", "--models", "pure",
          "--precisions", "fp32", "--peak-size", "64", "--peak-reps", "1", "--logging-steps", "8", *TINY_PURE])
    text = (tmp_path / "reports" / "bench" / "README.md").read_text()
    assert "| matmul 64³ |" in text and "load average" in text and "torch " + torch.__version__ in text
    rows = [line for line in text.splitlines() if line.startswith("| pure |")]
    assert [r.split("|")[2].strip() for r in rows] == ["textbook loop", "harness", "harness", "harness"]
    assert rows[1].split("|")[3].strip() in ("auto → fp32", "auto → bf16")  # the default path first: what auto chose
    assert {r.split("|")[5].strip() for r in rows[2:]} == {"contiguous", "channels_last"}  # fp32 in both layouts
    assert "pure: harness" in text and "MLflow logging" in text


def test_bench_rejects_an_unknown_subcommand_option():
    with pytest.raises(SystemExit):
        main(["--no-such-option"])


def test_bench_help_lists_every_subcommand_with_its_defaults(capsys):
    main(["--help"])
    out = capsys.readouterr().out
    for command in ("speed", "precision", "report", "launchers", "runs", "latency"):
        assert f"usage: python -m benchmarks {command}" in out
    assert "--steps STEPS" in out and "(default: 6)" in out

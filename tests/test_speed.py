"""Inference speed beside accuracy: ``speed.measure`` times in the precision and layout it is given within its budget;
a trained run logs ``speed/*`` in its own (``trainer.time_inference``); the report shows them per machine; ``python
-m benchmarks latency`` writes its table. Real runs into SQLite under tmp, a width-4 Model 1 (full-size frames)."""
import re
import time

import pandas as pd
import pytest
import torch
from mlflow.tracking import MlflowClient

from benchmarks import latency
from depthbench.config import compose_config
from depthbench.errors import DepthbenchError
from depthbench.evaluate import speed
from depthbench.report import build, published, tables
from depthbench.runner import run
from tests.helpers import TINY_PURE, frame, run_row, small_cfg


class Recorder(torch.nn.Module):
    """Records what each call ran under (autocast's dtype, the input's layout) and sleeps 10 ms per image."""

    def __init__(self):
        super().__init__()
        self.seen = []

    def forward(self, x):
        self.seen.append((torch.is_autocast_enabled("cpu") and torch.get_autocast_dtype("cpu"),
                          x.is_contiguous(memory_format=torch.channels_last), len(x), self.training))
        time.sleep(0.01 * len(x))
        return x[:, :1]


def test_measure_runs_in_the_precision_and_layout_given_within_its_budget():
    model = Recorder().train()
    rgb = torch.randint(0, 256, (32, 3, 8, 8), dtype=torch.uint8)
    s = speed.measure(model, rgb, "cpu", "bf16", True, "set here", repeats=2, budget=0.6)
    # eval while timed, then back
    assert {seen[:2] for seen in model.seen} == {(torch.bfloat16, True)} and model.training
    assert not any(seen[3] for seen in model.seen)
    # 10 ms per image: batches 1, 2, 4, 8 (warm-up + 2 calls each: 0.45 s) fit 0.6 s, with room for a loaded machine's
    # late wake-ups; 16 (0.45 + 2 × 0.16 s) and 32 would not
    assert list(s.calls) == [1, 2, 4, 8] and s.skipped == [16, 32] and all(len(c) == 2 for c in s.calls.values())
    m, tags = s.metrics(), s.tags()
    assert m["speed/ms_per_image_batch1"] == pytest.approx(1000 * min(s.calls[1])) and m["speed/best_batch"] in (1, 2,
                                                                                                                 4, 8)
    assert m["speed/images_per_s"] == pytest.approx(max(s.per_second().values())) and m["speed/images_per_s"] < 110
    assert (tags["speed.precision"], tags["speed.channels_last"], tags["speed.precision_why"]) == ("bf16", "true",
                                                                                                   "set here")
    assert (tags["speed.device"].startswith("cpu: ")
            and "not timed (over the 0.6 s budget): batch 16, 32" in tags["speed.batches"])
    plain = Recorder()
    speed.measure(plain, rgb[:2], budget=5)
    assert {seen[:2] for seen in plain.seen} == {(False, False)}  # fp32, the plain layout: the default


def test_measure_times_the_layout_it_says_and_refuses_nothing_to_time():
    conv = torch.nn.Conv2d(3, 4, 3).eval()  # an exported model's weights are contiguous
    speed.measure(conv, torch.randint(0, 256, (2, 3, 8, 8), dtype=torch.uint8), channels_last=True, budget=5)
    assert conv.weight.is_contiguous(memory_format=torch.channels_last) and not conv.weight.is_contiguous()
    with pytest.raises(DepthbenchError, match="0 test frames"):
        speed.measure(conv, torch.zeros(0, 3, 8, 8, dtype=torch.uint8))


def test_a_failed_timing_costs_the_run_its_speed_not_its_models(tmp_path, monkeypatch):
    """A fault injected into the timing (a device error, say): the run still ends FINISHED with its models logged."""
    def fails(*args, **kwargs):
        raise RuntimeError("injected: out of memory at batch 32")

    monkeypatch.setattr(speed, "measure", fails)
    cfg = small_cfg(tmp_path, "model=pure", *TINY_PURE, "trainer.time_inference=true", "trainer.precision=fp32",
                    "model.channels_last=false", "data.source.test_size=3")
    r = MlflowClient(cfg.tracking.uri).get_run(run(cfg)["run_id"])
    assert r.info.status == "FINISHED" and "speed/images_per_s" not in r.data.metrics
    assert r.data.tags["speed.error"] == "RuntimeError: injected: out of memory at batch 32"
    saved = [f.path for f in MlflowClient(cfg.tracking.uri).list_artifacts(r.info.run_id, "checkpoints")]
    assert saved == ["checkpoints/final.pt"]  # its weights are logged after the failed timing (TINY logs no models)


@pytest.fixture(scope="module")
def timed_run(tmp_path_factory):
    """A tiny Model 1 run that times its model at the end, trained fp32 channels_last (set: no probe)."""
    tmp = tmp_path_factory.mktemp("speed")
    cfg = small_cfg(tmp, "model=pure", *TINY_PURE, "trainer.time_inference=true", "trainer.precision=fp32",
                    "model.channels_last=true", "data.source.test_size=3")
    result = run(cfg)
    uri = cfg.tracking.uri
    return uri, MlflowClient(uri).get_run(result["run_id"]), tmp


def test_a_trained_run_logs_its_speed_in_its_precision_and_layout(timed_run):
    _, r, _ = timed_run
    m, t = r.data.metrics, r.data.tags
    assert m["speed/ms_per_image_batch1"] > 0 and m["speed/images_per_s"] >= 1000 / m["speed/ms_per_image_batch1"]
    assert m["speed/best_batch"] in (1.0, 2.0)  # 3 test frames: batches 1 and 2
    assert (t["speed.precision"], t["speed.channels_last"]) == (t["precision.chosen"], t["channels_last.chosen"]) \
        == ("fp32", "true")
    assert t["speed.device"].startswith("cpu: ") and t["speed.batches"].startswith("1: ")
    assert "stems included" in t["speed.what"] and "time/speed_seconds" in m


def test_the_default_is_on():
    assert compose_config([]).trainer.time_inference is True  # off in the tests' TINY: tests/test_runner.py checks it


def test_the_report_shows_speed_beside_accuracy_per_machine(timed_run):
    uri, r, tmp = timed_run
    text = build(uri, tmp / "report").read_text()
    section = text.split("## Inference speed beside accuracy")[1].split("\n## ")[0]
    assert f"**{r.data.tags['speed.device']}**" in section
    row = next(line for line in section.splitlines() if line.startswith("| pure"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[1:3] == ["fp32, channels_last", "1"]
    assert float(cells[5]) == pytest.approx(r.data.metrics["speed/ms_per_image_batch1"], abs=0.05)
    assert float(cells[6]) == pytest.approx(r.data.metrics["speed/images_per_s"], abs=0.05)


def _speed_run(run_id, device, ms, **extra):
    return run_row(run_id, **{"metric.speed/ms_per_image_batch1": ms, "metric.speed/images_per_s": 2000 / ms,
                              "metric.speed/best_batch": 2.0, "speed.device": device, "speed.precision": "bf16",
                              "speed.channels_last": "false", "speed.load_average": "1.00", "speed.threads": "2",
                              "eval.gt": "filled", "eval.crop": "none", "eval.resolution": "55x74 output grid",
                              "eval.depth_range": "(0.001, 10]", "eval.median_scaling": "false",
                              "data_source": "synthetic", "n_test": 3, **extra})


def test_speeds_of_two_machines_never_share_a_column():
    runs = frame(_speed_run("a", "cpu: A", 10.0), _speed_run("b", "cpu: A", 20.0, seed=1),
                 _speed_run("c", "cuda: B", 1.0, seed=2))
    sp = tables.speed(runs)
    assert list(sp["device"]) == ["cpu: A", "cuda: B"] and list(sp["n"]) == [2, 1]
    assert sp["ms_batch1"].tolist() == [15.0, 1.0] and sp["timed_as"].iloc[0] == "bf16 autocast"
    # the by-protocol tables: each row names its machine, and a table of two machines says so under it
    variant = "gt_filled-res_output-crop_none-cap_10-align_none"
    ev = _speed_run("e", "cuda: B", 2.0, seed=3, kind="evaluation", **{"eval.default_variant": variant},
                    **{f"metric.eval_m/{variant}/{k}": 0.3 for k in published.SHOWN})
    section = published.section(pd.concat([runs, frame(ev)]))
    assert "cpu: A, bf16 autocast" in section and "cuda: B, bf16 autocast" in section
    assert "measured on 2 machines (cpu: A; cuda: B): compare rows timed on the same one only" in section


def test_bench_latency_writes_its_table(tmp_path):
    out = tmp_path / "latency.md"
    latency.main(["--models", "pure", "--resolution", "57x76", "--batches", "1,2", "--repeats", "2", "--precisions",
                  "fp32,bf16", "--out", str(out), *TINY_PURE])
    text = out.read_text()
    assert text.startswith("# Inference latency of Models 0, 1 and 2")
    assert "- command: `python -m benchmarks latency --models pure" in text and "torch " + torch.__version__ in text
    assert re.search(r"- CPU: .+, \d+ logical cores, \d+ torch threads; load average", text)
    rows = [line for line in text.splitlines() if line.startswith("| Model 1 (pure)")]
    assert [r.split("|")[3].strip() for r in rows] == ["fp32", "bf16 autocast"]
    for row in rows:
        cells = [c.strip().strip("*") for c in row.strip("|").split("|")]
        fastest, (median, low, high) = float(cells[3]), map(float, re.findall(r"[\d.]+", cells[4]))
        assert 0 < fastest == low <= median <= high
        assert cells[7] in ("1", "2") and cells[8] == "1, 2"

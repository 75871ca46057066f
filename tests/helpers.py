"""What several test modules share: the command line in a subprocess, tiny configs, stores read back, fake frames and
checkpoints, hostile files and a disk that fills up. Public names only; a test module imports from here (or
conftest's fixtures), never from another test module (tests/test_conventions.py checks it)."""
from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
from contextlib import contextmanager

import numpy as np
import pandas as pd
import pytest
import torch
from mlflow.tracking import MlflowClient
from omegaconf import OmegaConf, open_dict

from depthbench import engine
from depthbench.checkpoint import Checkpoints, checkpoint_dir, config_digest
from depthbench.config import compose_config
from depthbench.config_roots import group_dir
from depthbench.data import load_splits
from depthbench.metrics import METRICS
from depthbench.runner import build, run, run_name
from depthbench.tracking import RunTracker, resolve_uri
from tests.conftest import TINY, premade_store


# -- a shipped option built outside a job ---------------------------------------------------------

OPTION_NODE = {"model": "net", "loss": "fn", "data": "source"}  # the node of each group that names a class


def option(group: str, name: str, **overrides):
    """The object ``<group>=<name>`` builds in a job: its YAML's values (the one place they are written: the classes
    have no defaults) with ``overrides`` over them."""
    node = OmegaConf.load(group_dir(group) / f"{name}.yaml")[OPTION_NODE[group]]
    return build(OmegaConf.merge(node, {k: list(v) if isinstance(v, tuple) else v for k, v in overrides.items()}))


# -- the command line, in a subprocess -------------------------------------------------------------

def depthbench(cwd, *args, cache):
    """``python -m depthbench *args`` in ``cwd``, to its end (``start`` and ``finish``: in the background)."""
    return subprocess.run([sys.executable, "-m", "depthbench", *args], cwd=cwd, env=depthbench_env(cache),
                          capture_output=True, text=True, timeout=900)


def runs(cwd):
    """The runs of ``cwd/mlflow.db``'s depthbench experiment."""
    client = MlflowClient(f"sqlite:///{cwd / 'mlflow.db'}")
    exp = client.get_experiment_by_name("depthbench")
    return client.search_runs([exp.experiment_id])


# -- configs a process runs, and its environment ---------------------------------------------------

# 12 epochs of 2 steps (24 steps), a checkpoint after every epoch: long enough to kill after the first
# Model 1 at width 4: a full-size image through a model that costs next to nothing
TINY_PURE = ["model.net.stem_channels=4", "model.net.width=4", "model.net.mix_channels=4"]
LONG = [*TINY, "schedule.phases=[{start:0,end:12,lr:1e-3,batch_size:2}]", "schedule.snapshot_epochs=[]",
        "trainer.eval_every=4", "trainer.checkpoint_every=1", "trainer.threads=1"]
ONE_EPOCH = ["schedule.phases=[{start:0,end:1,lr:1e-3,batch_size:2}]", "schedule.snapshot_epochs=[]"]


def depthbench_env(cache, **extra):
    """A depthbench process's environment: the test session's frame cache, no parent run inherited."""
    env = {**os.environ, "DEPTHBENCH_CACHE": str(cache), "TQDM_DISABLE": "1", "MLFLOW_DISABLE_TELEMETRY": "true",
           **extra}
    env.pop("DEPTHBENCH_PARENT_RUN_ID", None)
    return env


def start(cwd, *args, cache, prefix=(), **env):
    return subprocess.Popen([*prefix, sys.executable, "-m", "depthbench", *args], cwd=cwd,
                            env=depthbench_env(cache, **env), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)


def finish(proc, timeout=300) -> tuple[int, str]:
    out, _ = proc.communicate(timeout=timeout)
    return proc.returncode, out


def checkpoint_files(folder):
    return sorted(folder.glob("*.pt")) if folder.is_dir() else []


# -- a run interrupted and resumed, in process -----------------------------------------------------

# 3 epochs of 2 steps, a checkpoint after each epoch, evaluation after each
LONGER = ["schedule.phases=[{start:0,end:3,lr:1e-3,batch_size:2}]", "trainer.checkpoint_every=1"]


def checkpoints_of(cfg) -> Checkpoints:
    """Where ``resume=true`` looks for this config's checkpoint (as the runner names it)."""
    from omegaconf import OmegaConf

    uri = resolve_uri(cfg.tracking)
    return Checkpoints(checkpoint_dir(cfg.trainer, uri), run_name(cfg),
                       config_digest(OmegaConf.to_container(cfg, resolve=True), uri))


def runs_of(cfg):
    client = MlflowClient(resolve_uri(cfg.tracking))
    return client, client.search_runs([client.get_experiment_by_name("depthbench").experiment_id])


def resume(cfg):
    """The same command again with resume=true: its result, then the store's client and (only) run."""
    with open_dict(cfg):
        cfg.resume = True
    result = run(cfg)
    client, (r,) = runs_of(cfg)
    return result, client, r


def history(client, run_id, key):
    return [(m.step, m.value) for m in sorted(client.get_metric_history(run_id, key), key=lambda m: m.step)]


def uninterrupted(folder, frame_cache, overrides: list[str]):
    """``overrides`` run to the end in a store of its own in ``folder``: its result, and each metric's
    (step, value) history (timings and system metrics left out): what an interrupted and resumed run must end with."""
    cfg = compose_config(overrides)
    with open_dict(cfg):
        cfg.tracking.uri = premade_store(folder)
        cfg.data.source.cache_dir = str(frame_cache)
    result = run(cfg)
    client = MlflowClient(resolve_uri(cfg.tracking))
    run_ = client.get_run(result["run_id"])
    return result, {k: history(client, result["run_id"], k) for k in run_.data.metrics
                    if not k.endswith("seconds") and not k.startswith("system/")}  # timings and machine load differ


def signal_at(monkeypatch, at: int, sig=signal.SIGTERM):
    """Sends ``sig`` to this process when the metrics of ``step`` are logged: mid-epoch for odd steps."""
    real = RunTracker.log_metrics

    def log_metrics(self, metrics, step):
        real(self, metrics, step=step)
        if step == at and "train/loss" in metrics:
            os.kill(os.getpid(), sig)

    monkeypatch.setattr(RunTracker, "log_metrics", log_metrics)


# -- a search at smoke size ------------------------------------------------------------------------

# TINY with schedule=searched's own keys in place of its schedule: 3 epochs, batches that fit 4 images
SEARCH_TINY = [*(o for o in TINY if not o.startswith("schedule")), "schedule.epochs=3", "schedule.snapshot_epochs=[1]",
               "schedule.phases.0.batch_size=2", "schedule.phases.1.batch_size=2", "schedule.phases.2.batch_size=4",
               "trainer.threads=1", "trainer.precision=fp32", "model.channels_last=false"]


# -- Model 0 at smoke size -------------------------------------------------------------------------

# no probe, no mid-run checkpoint (850 MB with Adam's state)
EIGEN2014_FAST = ["model=eigen2014", "loss=silog", "trainer.threads=1", "trainer.precision=fp32",
                  "model.channels_last=false", "trainer.checkpoint_every=0"]


# -- python -m depthbench.evaluate on small frames -------------------------------------------------

# one torch thread: many small tensors on a shared 2-core machine are slower with two (they wait for each other)
SMALL = ["data.source.frame_size=[120,160]", "data.source.test_size=3", "trainer.threads=1"]


def small_cfg(tmp, *overrides):
    cfg = compose_config([*TINY, *SMALL, *overrides])
    with open_dict(cfg):
        cfg.tracking.uri = premade_store(tmp)
        cfg.data.source.cache_dir = str(tmp / "frames")
        cfg.trainer.cache_dir = str(tmp / "frames")
    return cfg


def same_metrics(a: dict, b: dict, keys, rel=0.0, abs_=0.0, pixel=0.0):
    """Equal to ``rel``/``abs_``; a δ to ``pixel`` (a pixel whose ratio lies on 1.25^k within rounding may flip)."""
    for k in keys:
        if math.isnan(a[k]):
            assert math.isnan(b[k]), k
        else:
            assert b[k] == pytest.approx(a[k], rel=rel, abs=pixel if "/delta" in k else abs_), k


# -- a tracker in memory ---------------------------------------------------------------------------

class ListTracker(engine.Tracker):
    """A tracker keeping metrics in memory."""

    def __init__(self):
        self.metrics = []

    def log_metrics(self, metrics, step):
        self.metrics.append((step, dict(metrics)))

    def log_figure(self, fig, path):
        import matplotlib.pyplot as plt
        plt.close(fig)

    def log_text(self, text, path):
        pass

    def log_state(self, state, path):
        pass

    def flush(self, force=True):
        pass


# -- ImageNet checkpoints with torchvision's keys (small files) ------------------------------------

def _t(*shape, real: bool):
    return torch.randn(*shape) if real else torch.zeros(1).expand(*shape)


def vgg19_state() -> dict:
    state, cin = {}, 3
    convs = [0, 2, 5, 7, 10, 12, 14, 16, 19, 21, 23, 25, 28, 30, 32, 34]
    widths = [64, 64, 128, 128, 256, 256, 256, 256, 512, 512, 512, 512, 512, 512, 512, 512]
    for i, cout in zip(convs, widths):
        state[f"features.{i}.weight"] = _t(cout, cin, 3, 3, real=i <= 14)
        state[f"features.{i}.bias"] = _t(cout, real=i <= 14)
        cin = cout
    for i, (o, n) in {0: (4096, 25088), 3: (4096, 4096), 6: (1000, 4096)}.items():
        state[f"classifier.{i}.weight"], state[f"classifier.{i}.bias"] = _t(o, n, real=False), _t(o, real=False)
    return state


def _bn(state, prefix, c, real):
    for k in ("weight", "bias", "running_mean"):
        state[f"{prefix}.{k}"] = _t(c, real=real)
    state[f"{prefix}.running_var"] = torch.rand(c) + 0.5 if real else torch.ones(1).expand(c)
    state[f"{prefix}.num_batches_tracked"] = torch.tensor(0)


def resnet50_state() -> dict:
    state = {"conv1.weight": _t(64, 3, 7, 7, real=True)}
    _bn(state, "bn1", 64, True)
    cin = 64
    for layer, (blocks, width) in enumerate([(3, 64), (4, 128), (6, 256), (3, 512)], start=1):
        for b in range(blocks):
            p = f"layer{layer}.{b}"
            real = p == "layer1.0"
            state[f"{p}.conv1.weight"] = _t(width, cin, 1, 1, real=real)
            _bn(state, f"{p}.bn1", width, real)
            state[f"{p}.conv2.weight"] = _t(width, width, 3, 3, real=real)
            _bn(state, f"{p}.bn2", width, real)
            state[f"{p}.conv3.weight"] = _t(width * 4, width, 1, 1, real=False)
            _bn(state, f"{p}.bn3", width * 4, False)
            if b == 0:
                state[f"{p}.downsample.0.weight"] = _t(width * 4, cin, 1, 1, real=False)
                _bn(state, f"{p}.downsample.1", width * 4, False)
            cin = width * 4
    state["fc.weight"], state["fc.bias"] = _t(1000, 2048, real=False), _t(1000, real=False)
    return state


# -- report frames in memory -----------------------------------------------------------------------

PHASES = [{"start": 0, "end": 2, "lr": 1e-3, "batch_size": 4}, {"start": 2, "end": 4, "lr": 1e-4, "batch_size": 8}]


def run_row(run_id, model="pure", loss="rmse", seed=0, abs_rel=0.2, rmse=0.1, status="FINISHED", subset=32, **extra):
    """One run as the report's frame holds it: its factors, and every final metric from ``abs_rel`` and ``rmse``."""
    row = {"run_id": run_id, "name": f"{model}-{loss}-s{seed}", "status": status, "model": model, "loss": loss,
           "schedule": "quick", "subset": subset, "data": "synthetic", "precision": "fp32",
           "depth_norm": "per_image_max", "seed": seed, "backbone_weights": "none" if model == "pure" else "random",
           "n_parameters": 711_697 if model == "pure" else 3_717_425, "wall_s": 60.0 * (1 + seed),
           "phases": PHASES, "error": None}
    for unit, k in (("norm", 1.0), ("m", 4.0)):
        for i, m in enumerate(METRICS):
            row[f"metric.test_{unit}/{m}"] = abs_rel + i / 10 if m != "rmse" else rmse * k
        row[f"metric.test_{unit}/abs_rel"] = abs_rel
    row.update(extra)
    return row


def frame(*rows):
    """The report's frame of runs (``run_row`` each), indexed by run id."""
    return pd.DataFrame(rows).set_index("run_id")


# -- a sweep's runs and report, checked ------------------------------------------------------------

def assert_steps_once(client, run, n_steps):
    for key in run.data.metrics:
        steps = [m.step for m in client.get_metric_history(run.info.run_id, key)]
        assert len(steps) == len(set(steps)), f"{run.info.run_name} {key}: a step logged twice: {steps}"
    assert sorted(m.step for m in client.get_metric_history(run.info.run_id, "train/loss")) == list(range(1,
                                                                                                          n_steps + 1))
    assert [m.step for m in client.get_metric_history(run.info.run_id, "test_norm/rmse")] == [n_steps]


def assert_report_lists(readme, children):
    assert readme.is_file(), readme
    text = readme.read_text()
    assert f"{len(children)} runs selected: {len(children)} complete" in text
    assert sorted(pd.read_csv(readme.parent / "runs.csv", index_col=0).index) == sorted(r.info.run_id for r in children)
    figures = {p.name for p in (readme.parent / "figures").iterdir()}
    assert "qualitative_epoch_00001.png" in figures, figures  # drawn from predictions/*.pt, downloaded


def wobbled_predictions(cfg, folder):
    """A folder of predictions made from the test frames' ground truth (no training): the filled depth on the output
    grid, off by a smooth per-pixel factor between 0.8 and 1.2. Returns the test split."""
    _, _, test = load_splits(cfg.data, 1, 0)
    h, w = test.filled.shape[-2:]
    wobble = 1 + 0.2 * np.sin(np.linspace(0, 7, h * w)).reshape(h, w)
    folder.mkdir()
    for k, i in enumerate(test.indices):
        gt = test.filled[k, 0].numpy()
        np.save(folder / f"test_{i:05d}.npy", (np.where(gt > 0, gt, 3.0) * wobble).astype(np.float32))
    return test


# -- hostile files -----------------------------------------------------------------------------------

def png_bomb(path, width: int, height: int, bits: int = 16, whole: bool = True):
    """A grayscale PNG of ``width`` x ``height`` zeros: with ``whole``, every row really deflated (a decompression
    bomb: ~1/1000 of its decoded size on disk), else only its first row (a header that claims the size, for sizes
    too large to deflate in a test). Written chunk by chunk, as any PNG encoder would: PIL is not asked to make it."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    row = b"\0" * (1 + width * bits // 8)  # filter byte 0, then the row's samples
    z = zlib.compressobj(9)
    rows_at_once = max(1, (1 << 24) // len(row))
    idat = [z.compress(row * min(rows_at_once, height - y)) for y in range(0, height if whole else 1, rows_at_once)]
    idat.append(z.flush())
    header = struct.pack(">IIBBBBB", width, height, bits, 0, 0, 0, 0)  # gray, deflate, no filter, no interlace
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", b"".join(idat))
                     + chunk(b"IEND", b""))
    return path


@contextmanager
def tiny_disk(folder, size: str = "64k"):
    """A tmpfs of ``size`` mounted on ``folder`` for the ``with``: a disk that really fills up (ENOSPC). Mounting needs
    root; elsewhere the test is skipped, saying so."""
    folder.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0:
        pytest.skip("a full disk is a tiny tmpfs mounted for the test, and mounting needs root")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(folder)], capture_output=True,
                          text=True)
    if done.returncode:
        pytest.skip(f"cannot mount a tmpfs on {folder} here: {done.stderr.strip()}")
    try:
        yield folder
    finally:
        subprocess.run(["umount", "-l", str(folder)], check=False)

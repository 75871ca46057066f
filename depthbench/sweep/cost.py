"""How long a job or a sweep takes on a CPU: each job's training and test images × measured seconds per image.

Training images = Σ over phases of epochs × subset; test images = evaluations (every eval_every epochs, each
snapshot, the end) × the test split. A test image costs ``EVAL_RATIO`` of a training image (forward only: the ratio
of eval to train images/s in reports/bench/README.md). ``scripts/study_cost.py`` prints this model for every study
and machine of ``MACHINES``; the sweep callback prints it for its own jobs on this machine at its start
(``rates``: where the seconds per image come from is said beside the estimate). A model option measured nowhere
(a newcomer's) is costed from its own train-step FLOP count at pure's seconds per train GFLOP.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from pathlib import Path

from hydra.core.global_hydra import GlobalHydra
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf, open_dict

from depthbench.safe_io import atomic_write

__all__ = ["MACHINES", "EVAL_RATIO", "TRAIN_GFLOP", "EVAL_GFLOP", "ESTIMATED", "counted_gflop", "gflop",
           "train_seconds", "variant", "job_images", "seconds", "human", "sweep_jobs", "table_row", "bf16_hardware",
           "rates",
           "record", "JobCost", "job_costs", "MIN_RECORDED_IMAGES"]

log = logging.getLogger(__name__)

# Train seconds per image, where they come from: sweeps/README.md. EPYC: whole runs' wall time
# (reports/quick-2x2-synthetic/README.md), their evaluations taken out at EVAL_RATIO (fixed costs stay in);
# fine-tuned there was not measured: the frozen-stem time scaled by the FLOP ratio. Xeon: the harness's
# `auto` rows of reports/bench/README.md (pure 9.40, transfer with cached stems 7.65 train img/s; steps only, no
# fixed costs); fine-tuned: transfer's scaled by the FLOP ratio (not measured).
# Model 0 (eigen2014, fp32: not bf16-checked): an Adam step of batch 4 timed beside pure's on the Xeon (fp32,
# 2 threads, best of 5; `python scripts/step_time.py pure eigen2014`): 0.824 s vs 0.529 s; the EPYC's is
# pure's scaled by that ratio (not measured there).
FINETUNED_FLOPS = 128.55 / 43.31  # fine-tuned over frozen-stem train GFLOP per image (TRAIN_GFLOP)
MACHINES = {
    "2-core AMD EPYC, fp32": {"pure": 0.266, "transfer": 0.632, "finetuned": 0.632 * FINETUNED_FLOPS,
                              "eigen2014": 0.266 * 0.824 / 0.529},
    "2-core Intel Xeon (AMX), precision=auto": {"pure": 1 / 9.40, "transfer": 1 / 7.65,
                                                "finetuned": FINETUNED_FLOPS / 7.65, "eigen2014": 0.824 / 4},
}
# which processor each row was measured on (/proc/cpuinfo's model name contains it, and its core count): a sweep
# on such a machine costs its jobs with that row
# (and the bf16 hardware it had: another EPYC with AVX-512 bf16 trains Model 1 in bf16 5-7x faster than the row's)
MACHINE_CPUS = {"2-core AMD EPYC, fp32": ("AMD EPYC", 2, False),
                "2-core Intel Xeon (AMX), precision=auto": ("Xeon", 2, True)}
# eval/train s per image, reports/bench/README.md (eigen2014: assumed, forward ≈ 1/3 of a step)
EVAL_RATIO = {"pure": 0.27, "transfer": 0.34, "finetuned": 0.34, "eigen2014": 0.33}
# GFLOP per image at 228×304, as the benchmark counts them (depthbench.sweep.flops.train_flops: torch's
# FlopCounterMode over the forward, and over a step's forward and autograd backward): frozen stems cost nothing in
# transfer's step and evaluation (cached features), fine-tuned stems are trained too. Eval: the forward.
# ``python scripts/study_cost.py --count`` counts them again.
TRAIN_GFLOP = {"pure": 17.77, "transfer": 43.31, "finetuned": 128.55, "eigen2014": 12.40}
EVAL_GFLOP = {"pure": 5.96, "transfer": 16.57, "finetuned": 43.04, "eigen2014": 4.39}
ESTIMATED: dict[str, tuple[float, float]] = {}  # (train, eval) GFLOP per image of the variants measured nowhere
# a run's fixed costs (start-up, probe, stem cache: ~10 s) are ≤ 5 % of its time at 0.266 s per image from here on: only
# such runs are cached as this machine's measured cost per image (a quick job of pure is ~1,240)
MIN_RECORDED_IMAGES = 500


def counted_gflop(cfg) -> tuple[float, float]:
    """(train step, forward) GFLOP of one image through ``cfg``'s model, counted as TRAIN_GFLOP's are."""
    import torch

    from depthbench.sweep.flops import train_flops
    from depthbench.runner import build

    model = build(cfg.model.net)
    fwd, step = train_flops(model, model, torch.rand(1, 3, *cfg.data.input_size))
    return step / 1e9, fwd / 1e9


def gflop(v: str) -> tuple[float, float]:
    """(train, eval) GFLOP per image: from the table, or counted for a newcomer's model."""
    return (TRAIN_GFLOP[v], EVAL_GFLOP[v]) if v in TRAIN_GFLOP else ESTIMATED[v]


def train_seconds(machine: dict[str, float], v: str) -> float:
    return machine[v] if v in machine else machine["pure"] / TRAIN_GFLOP["pure"] * gflop(v)[0]


def variant(cfg) -> str:
    if cfg.model.name != "transfer":
        return cfg.model.name
    return "transfer" if cfg.model.net.freeze_backbone else "finetuned"


def job_images(cfg) -> tuple[int, int]:
    """(training images, test images) one job processes."""
    phases, end = cfg.schedule.phases, cfg.schedule.phases[-1].end
    train = sum((p.end - p.start) * cfg.subset for p in phases)
    every = cfg.trainer.eval_every
    evals = {e for e in range(1, end + 1) if e % every == 0} | {e for e in cfg.schedule.snapshot_epochs
                                                                if e <= end} | {end}
    n_test = instantiate(cfg.data.source).size("test")
    if cfg.data.get("test_limit"):
        n_test = min(n_test, cfg.data.test_limit)
    return train, len(evals) * n_test


def seconds(by: dict[str, tuple[int, int]], train_s: dict[str, float]) -> float:
    return sum(train_seconds(train_s, v) * (train + EVAL_RATIO.get(v, EVAL_RATIO["pure"]) * test)
               for v, (train, test) in by.items())


def human(seconds: float) -> str:
    hours = seconds / 3600
    return f"{seconds / 60:.0f} min" if hours < 1 else f"{hours:.1f} h" if hours < 48 else f"{hours / 24:.1f} days"


def sweep_jobs(sweep: DictConfig) -> list[list[str]]:
    """Each job's overrides: the grid's jobs (``jobs.job_overrides``) or, for a search, each trial of each study with
    the command line's values (whatever values it draws, a trial trains subset × epochs images: an upper bound, as a
    pruned trial stops early)."""
    from depthbench.sweep.jobs import is_basic, job_overrides
    from depthbench.search.sweeper import studies

    if is_basic(sweep):
        return job_overrides(sweep)
    return [[*sweep.hydra.overrides.task, *(f"{k}={v}" for k, v in apart.items())]
            for _, apart in studies(sweep.hydra.sweeper.study_name, sweep.hydra.sweeper.get("per"))
            for _ in range(sweep.hydra.sweeper.n_trials)]


class JobCost:
    """One job's model variant, images and input size (what its seconds are estimated from)."""

    def __init__(self, cfg, overrides: list[str]) -> None:
        self.overrides = " ".join(overrides)
        self.variant = variant(cfg)
        self.train, self.test = job_images(cfg)
        self.key = f"{self.variant}@{'x'.join(map(str, cfg.data.input_size))}"
        self.cfg = cfg

    def images(self) -> float:
        """Training-image equivalents: test images at ``EVAL_RATIO`` of a training image."""
        return self.train + EVAL_RATIO.get(self.variant, EVAL_RATIO["pure"]) * self.test


def job_costs(sweep: DictConfig, jobs: list[list[str]] | None = None,
              composed: list[tuple[list[str], DictConfig]] | None = None) -> list[JobCost]:
    """Each job of ``sweep`` composed as it will be launched, with its images (``composed``: the jobs as
    ``jobs.check_jobs`` composed them already)."""
    if composed is not None:
        return [JobCost(cfg, overrides) for overrides, cfg in composed]
    loader = GlobalHydra.instance().config_loader()
    return [JobCost(loader.load_sweep_config(sweep, list(job)), job) for job in (jobs or sweep_jobs(sweep))]


def bf16_hardware() -> bool:
    """Whether this CPU has bf16 instructions (AVX-512 bf16 or AMX): what makes ``precision=auto`` train in bf16."""
    from depthbench.precision import cpu_flags

    return bool({"avx512_bf16", "amx_bf16"} & cpu_flags())


def table_row(cpu: str, cores: int | None, bf16: bool) -> str | None:
    """The ``MACHINES`` row measured on this processor (its name, core count and bf16 hardware), if any."""
    return next((row for row, (name, n, b) in MACHINE_CPUS.items() if name in cpu and cores == n and bf16 == b), None)


def _cache_file(cache_dir: str, machine: str) -> Path:
    digest = hashlib.sha256(machine.encode()).hexdigest()[:16]
    return Path(os.path.expanduser(cache_dir)) / "costs" / f"{digest}.json"


def _read(path: Path) -> dict:
    try:
        return json.loads(path.read_text()).get("rates", {}) if path.exists() else {}
    except (OSError, ValueError, AttributeError):
        log.warning("ignoring an unreadable cost cache %s", path)
        return {}


def _write(path: Path, machine: str, found: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps({"machine": machine, "rates": {**_read(path), **found}}, indent=1).encode()
    atomic_write(path, lambda f: f.write(text), "point trainer.cache_dir at a disk with room")


def _device(cfg):
    import torch

    wanted = str(cfg.trainer.device)
    return torch.device(("cuda" if torch.cuda.is_available() else "cpu") if wanted == "auto" else wanted)


def _timed_step(job: JobCost) -> tuple[float, str]:
    """(seconds per image of the job's training step on this machine, the path it was timed on): the precision
    probe's own step (``precision.resolve`` on random images of the job's probe batch: its answer is cached where the
    job's probe finds it, so the job does not probe again), else, where the config fixes precision and layout, one
    step of that path (``precision.time_step``)."""
    import torch

    from depthbench import precision
    from depthbench.config import checked
    from depthbench.models import has_frozen_stems
    from depthbench.runner import build

    from depthbench.config import hydra_node_set

    # the job as its launcher runs it: its Hydra node set (a launcher's keys interpolate it, e.g. joblib's threads
    # per job), then the task alone resolved and checked
    hydra_node = job.cfg.copy()
    with open_dict(hydra_node):
        hydra_node.hydra.job.num = 0
    with hydra_node_set(hydra_node):
        task = job.cfg.copy()
        with open_dict(task):
            task.pop("hydra", None)
        OmegaConf.resolve(task)
    c = checked(task)
    torch.manual_seed(0)
    model = build(job.cfg.model.net)
    batch = min(int(c.subset), precision.probe_batch_size(c.schedule.phases))
    rgb = torch.randint(0, 256, (batch, 3, *c.data.input_size), dtype=torch.uint8,
                        generator=torch.Generator().manual_seed(0))
    device = _device(job.cfg)
    choice = precision.resolve(c.trainer, c.model, device, model, rgb)
    path = precision.path_name(choice.precision, choice.channels_last)
    for key, images in ((f"{path} batch {batch}", batch), (path, min(batch, precision.CHECKED_IMAGES))):
        if key in choice.seconds:
            return choice.seconds[key] / images, f"{key}, the precision probe's step"
    cache_stems = c.trainer.cache_features and has_frozen_stems(model)
    return precision.time_step(model, rgb, device, path, cache_stems) / batch, f"{path} batch {batch}"


def rates(jobs: list[JobCost], cache_dir: str) -> tuple[dict[str, float], dict[str, str]]:
    """({job key: train seconds per image on this machine}, {job key: where that number comes from}). In order:
    this machine's earlier sweeps (whole runs, cached under ``<cache_dir>/costs/`` by ``record``), the ``MACHINES``
    row measured on this processor, else the precision probe's training step, timed now and cached (steps only:
    start-up, evaluation and larger batches are not in it)."""
    from depthbench.precision import cpu_name, machine

    device = _device(jobs[0].cfg) if jobs else None
    here = machine(device) if device is not None else ""
    path = _cache_file(cache_dir, here)
    # the rows are CPU times: a job on a GPU is costed from this GPU's own runs or a step timed on it
    cached, row = _read(path), table_row(cpu_name(), os.cpu_count(),
                                         bf16_hardware()) if device and device.type == "cpu" else None
    found: dict[str, float] = {}
    where: dict[str, str] = {}
    timed: dict[str, dict] = {}
    for job in jobs:
        k = job.key
        if k in found:
            continue
        if k in cached:
            found[k], where[k] = float(cached[k]["train_s"]), cached[k]["source"]
        elif row is not None and list(job.cfg.data.input_size) == [228, 304]:  # the size the rows were measured at
            if job.variant not in MACHINES[row] and job.variant not in TRAIN_GFLOP and job.variant not in ESTIMATED:
                ESTIMATED[job.variant] = counted_gflop(job.cfg)
            found[k] = train_seconds(MACHINES[row], job.variant)
            where[k] = (f"scripts/study_cost.py's row '{row}'" +
                        ("" if job.variant in MACHINES[row] else ", scaled by the model's FLOP count"))
        else:
            tic = time.perf_counter()
            found[k], timed_on = _timed_step(job)
            where[k] = (f"a training step ({timed_on}) timed on this machine at {time.strftime('%Y-%m-%d %H:%M')} "
                        f"(steps only)")
            timed[k] = {"train_s": found[k], "source": where[k]}
            log.info("timed a %s training step for the sweep's estimate in %.1f s", k, time.perf_counter() - tic)
    if timed:
        _write(path, here, timed)
    return found, where


def record(jobs: list[JobCost], walls: dict[str, float], cache_dir: str, sweep: str) -> dict[str, float]:
    """Caches this machine's measured train seconds per image (whole runs' wall time over their training-image
    equivalents) of each job key with finished runs, ``walls`` being {a job's overrides: its run's wall seconds}; the
    next sweep here estimates from them. Returns them. Runs of fewer than ``MIN_RECORDED_IMAGES`` are left out: their
    start-up (~10 s a run) would pass for a cost per image."""
    from depthbench.precision import machine

    total: dict[str, list[float]] = {}  # job key: [Σ wall seconds, Σ images, runs]
    for job in jobs:
        if job.overrides in walls and job.images() >= MIN_RECORDED_IMAGES:
            wall, images, n = total.get(job.key, [0.0, 0.0, 0])
            total[job.key] = [wall + walls[job.overrides], images + job.images(), n + 1]
    if total:
        here = machine(_device(jobs[0].cfg))
        _write(_cache_file(cache_dir, here), here, {
            k: {"train_s": wall / images, "source": f"{n} whole run(s) of sweep {sweep} on this machine "
                                                    f"({time.strftime('%Y-%m-%d %H:%M')})"}
            for k, (wall, images, n) in total.items()})
    return {k: wall / images for k, (wall, images, _) in total.items()}

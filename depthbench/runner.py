"""One job: config in, one tracked MLflow run out. ``run(cfg)`` is what tests call without Hydra.

The composed config is checked and converted once (``config.checked``); the runner, the engine and the evaluator
read that typed ``schema.Config`` as it is, and so do the tracking and search calls it makes. The ``DictConfig``
itself is kept for what is about the config as written: its resolved text (params, ``config.yaml``, the digest).
"""
from __future__ import annotations

import dataclasses
import logging
import os
import signal
import socket
from contextlib import contextmanager

import torch
from hydra.errors import InstantiationException
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from depthbench import allocator, precision, tracking
from depthbench.checkpoint import Checkpoints, checkpoint_dir, config_digest
from depthbench.config import checked
from depthbench.data import load_splits
from depthbench.engine import Machine, resolve_device, timed, total_steps, train
from depthbench.evaluate import speed
from depthbench.errors import DepthbenchError, TrialPruned
from depthbench.data.feature_cache import budget_bytes
from depthbench.models import check_model, count_parameters
from depthbench.evaluation import protocol_tags
from depthbench.config.schema import Config
from depthbench.search.trial import pruning_hook
from depthbench.sweep import slurm
from depthbench.tracking import stale

__all__ = ["run", "run_name", "build", "fast_path", "describe"]

log = logging.getLogger(__name__)
GROUPS = ("model", "loss", "schedule", "data")  # config groups whose choice is logged by name


def run_name(cfg: DictConfig | Config) -> str:
    return f"{cfg.model.name}-{cfg.loss.name}-{cfg.schedule.name}-n{cfg.subset}-seed{cfg.trainer.seed}"


class _Signals:
    """SIGTERM (a scheduler's kill, ``kill PID``, a SLURM requeue), SIGINT (Ctrl-C) and submitit's warning signal
    (USR2: time limit or preemption ahead) end the run as KILLED, with a checkpoint.

    Outside training they raise KeyboardInterrupt at once. While ``deferring`` (the training loop)
    the first one is only noted: the loop writes a checkpoint at the next step boundary, where the
    state is consistent, then raises. A second signal raises at once.
    """

    def __init__(self) -> None:
        self.pending: int | None = None
        self.deferring = False
        self.seen: set[int] = set()

    def __call__(self, signum, frame):
        self.seen.add(signum)
        if self.deferring and self.pending is None:
            self.pending = signum
            log.warning("signal %d: stopping after this step with a checkpoint (signal again to stop now)", signum)
            return
        raise KeyboardInterrupt(f"signal {signum}")

    def requested(self) -> bool:
        return self.pending is not None


@contextmanager
def _handle_signals():
    """``_Signals`` installed for the run. When the warning signal stopped it, the handler that was there before
    (submitit's, in a SLURM job) runs once the run is closed: it requeues the job, and the requeued job resumes."""
    handler, warning = _Signals(), slurm.preempt_signal()
    try:
        previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGTERM, signal.SIGINT, warning)}
    except ValueError:  # not the main thread: leave signals alone
        yield handler
        return
    try:
        yield handler
    except KeyboardInterrupt:
        for sig, old in previous.items():
            signal.signal(sig, old)
        if warning in handler.seen and callable(previous[warning]):
            log.warning("signal %d: checkpoint written, run KILLED until the requeued job continues it", warning)
            previous[warning](warning, None)  # submitit: checkpoint the Hydra job, scontrol requeue, exit
        raise
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def build(node: DictConfig | dict):
    """``instantiate``, with our own errors unwrapped from Hydra's InstantiationException."""
    try:
        return instantiate(node)
    except InstantiationException as e:
        if isinstance(e.__cause__, DepthbenchError):
            raise e.__cause__ from None
        raise


def _missing_depth(*splits) -> dict[str, str]:
    """Share of depth cells that are holes (0, NaN or inf in the source, masked everywhere), per split and map."""
    out = {}
    for name, part in zip(("train", "test"), splits):
        for kind in ("raw", "filled"):
            d = part.depth(kind)
            out[f"data.{name}_{kind}_missing"] = f"{float((~(torch.isfinite(d) & (d > 0))).float().mean()):.4f}"
    return out


@dataclasses.dataclass
class _Start:
    """Where ``resume`` says a job starts: a checkpoint's run, a FINISHED run's metrics, or a new run."""
    checkpoint: dict | None = None  # continue this state, in run ``run_id``
    run_id: str | None = None
    unreadable: DepthbenchError | None = None  # a damaged checkpoint: reported through a FAILED run
    finished: dict | None = None  # nothing to do: this configuration's FINISHED run's test metrics


def _finished(c: Config, uri: str, done) -> _Start:
    """Nothing to do: ``done``, this configuration's FINISHED run, reported as it is (its test metrics)."""
    if os.environ.get(tracking.PARENT_ENV):  # a sweep re-run with resume=true: its parent lists every job
        tracking.set_parent(uri, done.info.run_id, os.environ[tracking.PARENT_ENV])
    log.info("resume=true: %s already finished as run %s; nothing to do", run_name(c), done.info.run_id)
    return _Start(finished={**{k: tracking.logged_value(v) for k, v in done.data.metrics.items()
                               if k.startswith("test")}, "run_id": done.info.run_id})


def _start(c: Config, uri: str, digest: str, ckpts: Checkpoints) -> _Start:
    resume = c.resume
    if (resume or slurm.restart_count()) and ckpts.exists():
        try:
            checkpoint = ckpts.load()
        except DepthbenchError as e:
            if resume:
                return _Start(unreadable=e)
            checkpoint = {}
        if not resume and slurm.wrote(checkpoint):  # SLURM requeued this job after it wrote the checkpoint
            log.info("SLURM requeued job %s (restart %d): continuing its checkpoint as resume=true would",
                     slurm.job_id(), slurm.restart_count())
            resume = True
        if resume:
            done = tracking.finished_run(uri, checkpoint["run_id"])
            if done is None:
                return _Start(checkpoint=checkpoint, run_id=checkpoint["run_id"])
            # its job ended between the run's end and the checkpoint's removal (a kill, a spooled end replayed since)
            log.info("the checkpoint %s belongs to run %s, which already FINISHED: removing it", ckpts.path,
                     done.info.run_id)
            ckpts.remove()
            return _finished(c, uri, done)
    if resume:
        done = tracking.find_finished_run(uri, c.tracking.experiment, digest)
        if done is not None:
            return _finished(c, uri, done)
        log.info("resume=true but no checkpoint at %s: starting a new run", ckpts.path)
    elif ckpts.exists():
        log.warning("resume=false: starting a new run; the first checkpoint replaces %s (add resume=true to "
                    "continue it instead)", ckpts.path)
    return _Start()


def _load_data(c: Config, tracker, new_run: bool):
    """The train subset and the test split, with their identity and holes as tags and (new runs) lineage."""
    source, train_set, test_set = load_splits(c.data, c.subset, c.subset_seed)
    tracker.set_tags({"data_identity": source.identity, "n_train": len(train_set), "n_test": len(test_set),
                      "data.test_limit": str(c.data.test_limit), **_missing_depth(train_set, test_set)})
    if new_run:
        tracker.log_text("\n".join(str(int(i)) for i in train_set.indices), "data/train_indices.txt")
        for split, part in (("train", train_set), ("test", test_set)):
            tracker.log_dataset(part.indices, f"{source.identity}/{split}-n{len(part)}", source.location, split)
    return train_set, test_set


def describe(cfg: DictConfig | Config, backbone_weights: str) -> str:
    """A run's description (the UI's "Description"): its configuration and what its numbers do not show."""
    lines = [f"**{run_name(cfg)}**: model `{cfg.model.name}`, loss `{cfg.loss.name}`, schedule `{cfg.schedule.name}`, "
             f"{cfg.subset} training images (subset_seed {cfg.subset_seed}), seed {cfg.trainer.seed}, data "
             f"`{cfg.data.name}`, depth in `{cfg.data.depth_norm}` units, evaluation gt={cfg.data.eval.gt} "
             f"crop={cfg.data.eval.crop} resolution={cfg.data.eval.resolution}.", ""]
    if cfg.data.name == "synthetic":
        lines.append("- Caveat: synthetic data (rendered rooms), not NYU Depth v2: the numbers test the harness, not "
                     "the paper's claim (data=nyu for that).")
    if backbone_weights == "random":
        lines.append("- Caveat: random stems: Model 2's VGG19/ResNet-50 layers are not ImageNet-pretrained "
                     "(put torchvision's weights in $TORCH_HOME/hub/checkpoints/).")
    if cfg.data.depth_norm == "per_image_max":
        lines.append("- The model predicts depth relative to each image's farthest point (per_image_max units); "
                     "test_m/* uses each test image's ground-truth maximum as the scale (an oracle).")
    lines.append("- Model: `runs:/<this run>/model` (`mlflow.pytorch.load_model`): RGB (B,3,228,304) in [0,1] → "
                 "depth (B,1,55,74).")
    return "\n".join(lines)


def _log_models(c: Config, tracker, model, snapshots: list, test_set, final_step: int) -> None:
    """The trained ``model`` as ``model`` at the schedule's last step and (``tracking.log_models=snapshots``) each
    earlier snapshot epoch's weights as ``model-epoch-NNNNN`` at its step, after training: never inside the loop.

    ``model`` holds the last epoch's weights whether this process trained them or restored them from a checkpoint
    written after the last epoch (a resume of a job killed in its tail), so the final model is always logged."""
    if c.tracking.log_models == "none":
        return
    example = test_set.rgb[torch.arange(2) % len(test_set)].float() / 255  # 2 frames: the batch size stays dynamic
    others = [(f"model-epoch-{epoch:05d}", step, state) for epoch, step, state in snapshots]
    tracker.log_models(model, example, final_step, others)
    log.info("logged %d model(s) in %.1f s", 1 + len(others), tracker.model_seconds)


def _build_model(c: Config, tracker, new_run: bool):
    """The model (initial weights from ``trainer.seed`` alone) and the loss, with the stems' and counts' records."""
    torch.manual_seed(c.trainer.seed)
    model = check_model(build(c.model.net), c.model.net["_target_"])
    tracker.set_tags({"backbone_weights": model.backbone_weights,
                      tracking.DESCRIPTION_TAG: describe(c, model.backbone_weights)})
    loss_fn = build(c.loss.fn)
    if new_run:
        tracker.log_params({"n_parameters": str(count_parameters(model)),
                            "n_trainable": str(sum(p.numel() for p in model.parameters() if p.requires_grad))})
    return model, loss_fn


def _time_inference(tracker, model, test_set, machine: Machine, step: int) -> None:
    """``speed/*`` (and ``speed.*`` tags) of the trained model on the test frames, in the precision and layout it
    trained in (``trainer.time_inference``): the whole model, stems included, within ``speed.RUN_BUDGET`` seconds."""
    why = "the run's (precision.chosen, channels_last.chosen)"
    try:
        with timed(tracker, "speed", step):
            measured = speed.measure(model, test_set.rgb, machine.device, machine.precision, machine.channels_last, why,
                                     budget=speed.RUN_BUDGET)
    except Exception as e:  # a trained run is not lost to its timing: its models are still logged, the tag says why
        log.warning("inference speed not measured (%s: %s); the run goes on to log its models", type(e).__name__, e)
        tracker.set_tags({"speed.error": f"{type(e).__name__}: {e}"[:500]})
        return
    tracker.log_metrics(measured.metrics(), step=step)
    tracker.set_tags(measured.tags())
    log.info("inference: %.1f ms/image at batch 1, %.1f images/s at batch %d (%s, %s)",
             *measured.metrics().values(), measured.precision, measured.device)


def fast_path(c: Config, model, train_set, batch_size: int) -> tuple[Machine, precision.Choice]:
    """(the ``Machine`` this run trains on: its device, the precision and layout ``trainer.precision=auto`` and
    ``model.channels_last=null`` leave to a probe of this model on a batch of its own images, the feature cache's
    budget; the ``precision.Choice`` with the probe's timings)."""
    device = resolve_device(c.trainer.device)
    choice = precision.resolve(c.trainer, c.model, device, model, train_set.rgb[:min(len(train_set), batch_size)])
    return Machine(device, choice.precision, choice.channels_last, budget_bytes(c.trainer.feature_cache_gb)), choice


def _machine_for(c: Config, model, train_set, checkpoint: dict | None, tracker) -> Machine:
    """The fast path measured for this run (tagged), or, for a resumed run, the one its checkpoint was trained with."""
    if checkpoint is not None and "fast_path" in checkpoint:
        return Machine(resolve_device(c.trainer.device), **checkpoint["fast_path"],
                       feature_budget=budget_bytes(c.trainer.feature_cache_gb))
    machine, choice = fast_path(c, model, train_set, precision.probe_batch_size(c.schedule.phases))
    tracker.set_tags(choice.tags())
    return machine


@dataclasses.dataclass
class _Job:
    """What one job knows before its run opens: the typed config, its store, its resolved text and its checkpoint."""
    c: Config
    uri: str
    resolved: dict  # the config as resolved, credentials redacted: params, config.yaml, final.pt
    digest: str
    ckpts: Checkpoints
    kept: bool  # trainer.keep_freed_memory took effect (glibc only)


def _prepare(cfg: DictConfig, c: Config) -> _Job:
    """Threads, allocator, the store checked, and the stale runs of killed processes ended KILLED first (a rerun of
    one of them never shows beside it as a second live run)."""
    if c.trainer.threads:
        torch.set_num_threads(c.trainer.threads)
    kept = c.trainer.keep_freed_memory and allocator.keep_freed_memory()
    uri = tracking.resolve_uri(c.tracking)
    tracking.check_store(uri)
    resolved = tracking.redact(OmegaConf.to_container(cfg, resolve=True))
    digest = config_digest(resolved, uri)
    job = _Job(c, uri, resolved, digest, Checkpoints(checkpoint_dir(c.trainer, uri), run_name(c), digest), kept)
    stale.end_stale(uri, c.tracking.experiment, c.tracking.stale_after)
    return job


def _open_run(job: _Job, start: _Start, overrides: list[str] | None) -> tracking.RunTracker:
    """The job's MLflow run: a new one, or the one its checkpoint continues."""
    c = job.c
    tags = {**tracking.user_tags(c.tracking), "overrides": " ".join(overrides or []), "data_source": c.data.name,
            "host": socket.gethostname(), "config_digest": job.digest, "checkpoint": str(job.ckpts.path),
            **slurm.job_tags()}
    return tracking.RunTracker(job.uri, c.tracking.experiment, run_name(c), tags, run_id=start.run_id,
                               spool_dir=job.ckpts.folder, heartbeat=c.tracking.heartbeat_interval,
                               stale_after=c.tracking.stale_after,
                               system_metrics=c.tracking.system_metrics_interval if c.tracking.system_metrics else None)


def _record_start(job: _Job, start: _Start, tracker) -> None:
    """Params and config (a new run) or where it resumes, after the stale run it replaces is named."""
    c = job.c
    for old in tracking.mark_replaced(job.uri, tracker.experiment_id, "config_digest", job.digest, tracker.run_id):
        log.info("run %s continues the configuration of the stale run %s (tagged %s)", tracker.run_id, old,
                 tracking.REPLACED_BY)
    if start.checkpoint is None:  # a resumed run has its params already (and MLflow params cannot change)
        tracker.log_params({**tracking.flatten(job.resolved), **{g: str(getattr(c, g).name) for g in GROUPS}})
        tracker.log_dict(job.resolved, "config.yaml")
    else:
        loop = start.checkpoint["loop"]
        tracker.set_tags({"resumed": f"epoch {loop['epoch']} batch {loop['batch']} step {loop['step']}"})
    if start.unreadable is not None:
        raise start.unreadable
    job.ckpts.check_writable()
    tracker.set_tags({"device": str(resolve_device(c.trainer.device)), "allocator.keeps_freed": str(job.kept).lower(),
                      **protocol_tags(c.data)})


def _fit(job: _Job, start: _Start, tracker, signals, model, loss_fn, data, machine: Machine) -> tuple[dict, list]:
    """Trains (or continues) the model; returns the final test metrics and the snapshots kept for logging. A pruned
    trial's checkpoint is removed; an interrupted run's is kept and named."""
    c, (train_set, test_set), total = job.c, data, job.c.schedule.phases[-1].end
    snapshots = []  # (epoch, step, weights) at each snapshot epoch before the last, logged once training is over

    def keep(epoch: int, step: int) -> None:  # the last epoch's weights are the model's own at the end: not copied
        if c.tracking.log_models == "snapshots" and epoch != total:
            snapshots.append((epoch, step, {k: v.detach().to("cpu", copy=True) for k, v in model.state_dict().items()}))

    signals.deferring = True
    try:
        final = train(model, loss_fn, train_set, test_set, cfg=c, machine=machine,
                      optimizer_factory=instantiate(c.trainer.optimizer), tracker=tracker, resume=start.checkpoint,
                      save=lambda state: job.ckpts.save({**state, "run_id": tracker.run_id, **slurm.job_stamp()}),
                      stop=signals.requested, snapshot=keep, after_eval=pruning_hook(c.search))
    except TrialPruned:
        job.ckpts.remove()  # a pruned trial is not continued
        raise
    except KeyboardInterrupt:
        if job.ckpts.exists():
            log.warning("stopped: run %s is KILLED; %s holds its last checkpoint. Run the same command with "
                        "resume=true to continue it.", tracker.run_id, job.ckpts.path)
        raise
    signals.deferring = False
    return final, snapshots


def _finish(job: _Job, tracker, model, data, machine: Machine, snapshots: list) -> None:
    """What a trained run records after its loop: its inference speed, its models and ``checkpoints/final.pt``."""
    c, (train_set, test_set) = job.c, data
    step = total_steps(len(train_set), c.schedule.phases)
    if c.trainer.time_inference:
        _time_inference(tracker, model, test_set, machine, step)
    with timed(tracker, "log_models"):
        _log_models(c, tracker, model, snapshots, test_set, step)
        tracker.log_state({"model": model.state_dict(), "epochs": c.schedule.phases[-1].end, "config": job.resolved},
                          "checkpoints/final.pt")


def run(cfg: DictConfig, overrides: list[str] | None = None, opened=None,
        typed: Config | None = None) -> dict[str, float]:
    """Trains and evaluates one configuration, logging everything to MLflow; returns the final test metrics.

    One process at a time runs a configuration (``Checkpoints.owned``): a second one is refused, naming the first.
    ``resume=true`` continues the configuration's checkpoint (same MLflow run), returns the metrics of its FINISHED
    run when there is no checkpoint left or the checkpoint's run has FINISHED (the checkpoint is then removed), and
    otherwise starts a new run. ``opened(run_id)`` is
    called once the run exists (a job attaches its log to it even when it fails). ``typed``: ``config.checked(cfg)``
    when the caller has made the job's one check already (``hydra_job.run_job``); else it is made here.
    """
    c = checked(cfg) if typed is None else typed  # every value and the rules between them, before any store or run
    job = _prepare(cfg, c)
    with job.ckpts.owned():  # the configuration's checkpoint and run are this process' until it ends
        return _own(job, overrides, opened)


def _own(job: _Job, overrides: list[str] | None, opened) -> dict[str, float]:
    """The job, while this process owns its configuration: continue, report or start its run, and train it."""
    c = job.c
    start = _start(c, job.uri, job.digest, job.ckpts)
    if start.finished is not None:
        return start.finished
    with _handle_signals() as signals, _open_run(job, start, overrides) as tracker:
        if opened is not None:
            opened(tracker.run_id)
        _record_start(job, start, tracker)
        with timed(tracker, "data"):
            data = _load_data(c, tracker, start.checkpoint is None)
        model, loss_fn = _build_model(c, tracker, start.checkpoint is None)
        with timed(tracker, "probe"):  # ~0 when cached
            machine = _machine_for(c, model, data[0], start.checkpoint, tracker)
        log.info("%s: %s parameters, %d train / %d test images, %d epochs on %s", run_name(c),
                 f"{count_parameters(model):,}", len(data[0]), len(data[1]), c.schedule.phases[-1].end, machine.device)
        final, snapshots = _fit(job, start, tracker, signals, model, loss_fn, data, machine)
        _finish(job, tracker, model, data, machine, snapshots)
        final["run_id"] = tracker.run_id
    job.ckpts.remove()  # the run is complete and in the store (final.pt holds the weights)
    return final

"""One job: config in, one tracked MLflow run out. ``run(cfg)`` is what tests call without Hydra."""
from __future__ import annotations

import logging
import os
import signal
import socket
from contextlib import contextmanager

import torch
from hydra.errors import InstantiationException
from hydra.utils import instantiate
from mlflow.tracking import MlflowClient
from mlflow.utils.mlflow_tags import MLFLOW_PARENT_RUN_ID
from omegaconf import DictConfig, OmegaConf

from depthbench import tracking
from depthbench.checkpoint import Checkpoints, checkpoint_dir, config_digest
from depthbench.data import load_splits
from depthbench.data.preprocess import DEPTH_NORMS
from depthbench.engine import TrainSettings, resolve_device, train
from depthbench.errors import DepthbenchError
from depthbench.models import count_parameters
from depthbench.protocol import check_protocol, protocol_tags
from depthbench.schedule import parse_phases, snapshot_epochs

__all__ = ["run", "run_name"]

log = logging.getLogger(__name__)
GROUPS = ("model", "loss", "schedule", "data")  # config groups whose choice is logged by name


def run_name(cfg: DictConfig) -> str:
    return f"{cfg.model.name}-{cfg.loss.name}-{cfg.schedule.name}-n{cfg.subset}-seed{cfg.trainer.seed}"


class _Signals:
    """SIGTERM (a scheduler's kill, ``kill PID``) and SIGINT (Ctrl-C) end the run as KILLED, with a checkpoint.

    Outside training they raise KeyboardInterrupt at once. While ``deferring`` (the training loop)
    the first one is only noted: the loop writes a checkpoint at the next step boundary, where the
    state is consistent, then raises. A second signal raises at once.
    """

    def __init__(self) -> None:
        self.pending: int | None = None
        self.deferring = False

    def __call__(self, signum, frame):
        if self.deferring and self.pending is None:
            self.pending = signum
            log.warning("signal %d: stopping after this step with a checkpoint (signal again to stop now)", signum)
            return
        raise KeyboardInterrupt(f"signal {signum}")

    def requested(self) -> bool:
        return self.pending is not None


@contextmanager
def _handle_signals():
    handler = _Signals()
    try:
        previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGTERM, signal.SIGINT)}
    except ValueError:  # not the main thread: leave signals alone
        yield handler
        return
    try:
        yield handler
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def _build(node: DictConfig):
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


def _settings(cfg: DictConfig, total_epochs: int) -> TrainSettings:
    t, d = cfg.trainer, cfg.data
    if int(t.eval_every) <= 0:
        raise DepthbenchError(f"trainer.eval_every={t.eval_every}: evaluate every N epochs with N ≥ 1.")
    if int(t.checkpoint_every) < 0:
        raise DepthbenchError(f"trainer.checkpoint_every={t.checkpoint_every}: write a checkpoint every N ≥ 1 "
                              f"epochs, or 0 for only when the run is stopped.")
    if t.precision not in ("fp32", "bf16"):
        raise DepthbenchError(f"trainer.precision={t.precision!r}: choose fp32 or bf16.")
    if d.depth_norm not in DEPTH_NORMS:
        raise DepthbenchError(f"data.depth_norm={d.depth_norm!r}: choose one of {', '.join(DEPTH_NORMS)}.")
    if d.train_depth not in ("raw", "filled"):
        raise DepthbenchError(f"data.train_depth={d.train_depth!r}: choose raw (Kinect, holes masked) or filled.")
    check_protocol(d.eval)
    for key, value in (("trainer.compile", t.get("compile", False)), ("model.channels_last", cfg.model.get("channels_last", False))):
        if not isinstance(value, bool):  # a YAML typo ("ture", "maybe") arrives as a string
            raise DepthbenchError(f"{key}={value!r}: choose true or false (trainer.compile: torch.compile the trained "
                                  f"forward; model.channels_last: NHWC weights and inputs).")
    return TrainSettings(
        device=resolve_device(t.device), precision=t.precision, seed=int(t.seed),
        eval_every=int(t.eval_every), eval_batch_size=int(t.eval_batch_size),
        snapshot_epochs=snapshot_epochs(cfg.schedule, total_epochs),
        snapshot_images=int(t.snapshot_images), cache_features=bool(t.cache_features),
        depth_norm=d.depth_norm, min_depth=float(d.min_depth), max_depth=float(d.max_depth),
        train_depth=d.train_depth, eval_gt=d.eval.gt, eval_crop=d.eval.crop, eval_full=d.eval.resolution == "full",
        median_scaling=bool(d.eval.median_scaling), checkpoint_every=int(t.checkpoint_every),
        compile=t.get("compile", False), channels_last=cfg.model.get("channels_last", False),
    )


def _finished_run(uri: str, experiment: str, digest: str):
    """A FINISHED run of this configuration in the store, if any (what ``resume=true`` finds after success)."""
    client = MlflowClient(uri)
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        return None
    runs = client.search_runs([exp.experiment_id], max_results=1, order_by=["attributes.end_time DESC"],
                              filter_string=f"tags.config_digest = '{digest}' and attributes.status = 'FINISHED'")
    return runs[0] if runs else None


def run(cfg: DictConfig, overrides: list[str] | None = None) -> dict[str, float]:
    """Trains and evaluates one configuration, logging everything to MLflow; returns the final test metrics.

    ``resume=true`` continues the configuration's checkpoint (same MLflow run), returns the metrics
    of its FINISHED run when there is no checkpoint left, and otherwise starts a new run.
    """
    if cfg.trainer.get("threads"):
        torch.set_num_threads(int(cfg.trainer.threads))
    uri = tracking.resolve_uri(cfg.tracking)
    tracking.check_store(uri)
    resolved = OmegaConf.to_container(cfg, resolve=True)
    digest = config_digest(resolved, uri)
    ckpts = Checkpoints(checkpoint_dir(cfg.trainer, uri), run_name(cfg), digest)
    tags = {
        "overrides": " ".join(overrides or []),
        "data_source": cfg.data.name,
        "host": socket.gethostname(),
        "config_digest": digest,
        "checkpoint": str(ckpts.path),
    }
    resume, run_id, unreadable = None, None, None
    if cfg.get("resume") and ckpts.exists():
        try:
            resume = ckpts.load()
            run_id = resume["run_id"]
        except DepthbenchError as e:  # reported through a FAILED run of its own below
            unreadable = e
    elif cfg.get("resume"):
        done = _finished_run(uri, cfg.tracking.experiment, digest)
        if done is not None:
            if os.environ.get(tracking.PARENT_ENV):  # a sweep re-run with resume=true: its parent lists every job
                MlflowClient(uri).set_tag(done.info.run_id, MLFLOW_PARENT_RUN_ID, os.environ[tracking.PARENT_ENV])
            log.info("resume=true: %s already finished as run %s; nothing to do", run_name(cfg), done.info.run_id)
            return {**{k: tracking.logged_value(v) for k, v in done.data.metrics.items() if k.startswith("test")},
                    "run_id": done.info.run_id}
        log.info("resume=true but no checkpoint at %s: starting a new run", ckpts.path)
    elif ckpts.exists():
        log.warning("resume=false: starting a new run; the first checkpoint replaces %s (add resume=true to "
                    "continue it instead)", ckpts.path)
    with _handle_signals() as signals, tracking.RunTracker(uri, cfg.tracking.experiment, run_name(cfg), tags,
                                                            run_id=run_id, spool_dir=ckpts.folder) as tracker:
        if resume is None:  # a resumed run has its params already (and MLflow params cannot change)
            tracker.log_params({**tracking.flatten(resolved), **{g: str(cfg[g].name) for g in GROUPS}})
            tracker.log_dict(resolved, "config.yaml")
        else:
            loop = resume["loop"]
            tracker.set_tags({"resumed": f"epoch {loop['epoch']} batch {loop['batch']} step {loop['step']}"})
        if unreadable is not None:
            raise unreadable
        # everything that can be wrong with the input is checked before the first training step
        phases = parse_phases(cfg.schedule, int(cfg.subset))
        settings = _settings(cfg, phases[-1].end)
        ckpts.check_writable()
        tracker.set_tags({"device": str(settings.device),
                          **protocol_tags(cfg.data.eval, cfg.data, cfg.data.output_size)})
        source, train_set, test_set = load_splits(cfg.data, int(cfg.subset), int(cfg.subset_seed))
        tracker.set_tags({"data_identity": source.identity, "n_train": len(train_set), "n_test": len(test_set),
                          "data.test_limit": str(cfg.data.test_limit),
                          **_missing_depth(train_set, test_set)})
        if resume is None:
            tracker.log_text("\n".join(str(int(i)) for i in train_set.indices), "data/train_indices.txt")
            for split, part in (("train", train_set), ("test", test_set)):
                tracker.log_dataset(part.indices, f"{source.identity}/{split}-n{len(part)}", source.location, split)
        torch.manual_seed(settings.seed)  # the model's initial weights depend on trainer.seed alone
        model = _build(cfg.model.net)
        tracker.set_tags({"backbone_weights": model.backbone_weights})
        loss_fn = _build(cfg.loss.fn)
        n_params = count_parameters(model)
        if resume is None:
            tracker.log_params({"n_parameters": str(n_params),
                                "n_trainable": str(sum(p.numel() for p in model.parameters() if p.requires_grad))})
        log.info("%s: %s parameters, %d train / %d test images, %d epochs on %s", run_name(cfg), f"{n_params:,}",
                 len(train_set), len(test_set), phases[-1].end, settings.device)
        signals.deferring = True
        try:
            final = train(model, loss_fn, train_set, test_set, phases=phases,
                          optimizer_factory=instantiate(cfg.trainer.optimizer), settings=settings, tracker=tracker,
                          resume=resume, save=lambda state: ckpts.save({**state, "run_id": tracker.run_id}),
                          stop=signals.requested)
        except KeyboardInterrupt:
            if ckpts.exists():
                log.warning("stopped: run %s is KILLED; %s holds its last checkpoint. Run the same command with "
                            "resume=true to continue it.", tracker.run_id, ckpts.path)
            raise
        signals.deferring = False
        tracker.log_state({"model": model.state_dict(), "epochs": phases[-1].end, "config": resolved},
                          "checkpoints/final.pt")
        final["run_id"] = tracker.run_id
    ckpts.remove()  # the run is complete and in the store (final.pt holds the weights)
    return final

"""One job: config in, one tracked MLflow run out. ``run(cfg)`` is what tests call without Hydra."""
from __future__ import annotations

import logging
import signal
import socket
from contextlib import contextmanager

import torch
from hydra.errors import InstantiationException
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from depthbench import tracking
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


@contextmanager
def _sigterm_as_interrupt():
    """SIGTERM (a scheduler's kill, ``kill PID``) ends the run as KILLED, like Ctrl-C, instead of leaving it RUNNING."""
    def handler(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    try:
        previous = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread: leave signals alone
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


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
        median_scaling=bool(d.eval.median_scaling),
        compile=t.get("compile", False), channels_last=cfg.model.get("channels_last", False),
    )


def run(cfg: DictConfig, overrides: list[str] | None = None) -> dict[str, float]:
    """Trains and evaluates one configuration, logging everything to MLflow; returns the final test metrics."""
    if cfg.trainer.get("threads"):
        torch.set_num_threads(int(cfg.trainer.threads))
    uri = tracking.resolve_uri(cfg.tracking)
    tags = {
        "overrides": " ".join(overrides or []),
        "data_source": cfg.data.name,
        "host": socket.gethostname(),
    }
    with _sigterm_as_interrupt(), tracking.RunTracker(uri, cfg.tracking.experiment, run_name(cfg), tags) as tracker:
        resolved = OmegaConf.to_container(cfg, resolve=True)
        tracker.log_params({**tracking.flatten(resolved), **{g: str(cfg[g].name) for g in GROUPS}})
        tracker.log_dict(resolved, "config.yaml")
        # everything that can be wrong with the input is checked before the first training step
        phases = parse_phases(cfg.schedule, int(cfg.subset))
        settings = _settings(cfg, phases[-1].end)
        tracker.set_tags({"device": str(settings.device),
                          **protocol_tags(cfg.data.eval, cfg.data, cfg.data.output_size)})
        source, train_set, test_set = load_splits(cfg.data, int(cfg.subset), int(cfg.subset_seed))
        tracker.set_tags({"data_identity": source.identity, "n_train": len(train_set), "n_test": len(test_set),
                          "data.test_limit": str(cfg.data.test_limit),
                          **_missing_depth(train_set, test_set)})
        tracker.log_text("\n".join(str(int(i)) for i in train_set.indices), "data/train_indices.txt")
        for split, part in (("train", train_set), ("test", test_set)):
            tracker.log_dataset(part.indices, f"{source.identity}/{split}-n{len(part)}", source.location, split)
        torch.manual_seed(settings.seed)  # the model's initial weights depend on trainer.seed alone
        model = _build(cfg.model.net)
        tracker.set_tags({"backbone_weights": model.backbone_weights})
        loss_fn = _build(cfg.loss.fn)
        n_params = count_parameters(model)
        tracker.log_params({"n_parameters": str(n_params),
                            "n_trainable": str(sum(p.numel() for p in model.parameters() if p.requires_grad))})
        log.info("%s: %s parameters, %d train / %d test images, %d epochs on %s", run_name(cfg), f"{n_params:,}",
                 len(train_set), len(test_set), phases[-1].end, settings.device)
        final = train(model, loss_fn, train_set, test_set, phases=phases,
                      optimizer_factory=instantiate(cfg.trainer.optimizer), settings=settings, tracker=tracker)
        tracker.log_state({"model": model.state_dict(), "epochs": phases[-1].end, "config": resolved},
                          "checkpoints/final.pt")
        final["run_id"] = tracker.run_id
        return final

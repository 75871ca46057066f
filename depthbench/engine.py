"""The training loop in plain torch. It knows nothing of MLflow: it reports through a ``Tracker``.

Every metric carries the optimizer step as its x-axis (per-step values also log ``epoch`` so curves
can be redrawn per epoch). ``train`` is the loop; ``evaluate`` scores, logs and snapshots the test split.
The loop reads the run's settings from the typed config (``schema.Config``, from ``config.checked``) as it is;
its own record, ``Machine``, holds only what this machine decides.
"""
from __future__ import annotations

import logging
import math
import os
import time
from contextlib import contextmanager, nullcontext
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Protocol

import torch
from tqdm.auto import tqdm

from depthbench.data.preprocess import normalize_depth
from depthbench.data.split import DepthSplit
from depthbench.errors import DepthbenchError, TrialPruned
from depthbench.evaluation import Evaluator
from depthbench.data.feature_cache import SpilledFeatures
from depthbench.figures import prediction_grid
from depthbench.losses import valid_mask
from depthbench.models import has_frozen_stems
from depthbench.schedule import phase_at, snapshot_epochs
from depthbench.config.schema import Config, Phase, Trainer
from depthbench.console import bar_disabled

__all__ = ["Tracker", "Machine", "timed", "LoopState", "train", "evaluate", "resolve_device", "as_input", "predict",
           "training_inputs", "fast_forward", "total_steps", "step_loss"]

log = logging.getLogger(__name__)


class Tracker(Protocol):
    """Where the loop reports: ``tracking.RunTracker`` (MLflow), or anything with these methods."""

    def log_metrics(self, metrics: dict[str, float], step: int) -> None: ...
    def log_figure(self, fig, path: str) -> None: ...  # a matplotlib figure, closed by the tracker
    def log_text(self, text: str, path: str) -> None: ...
    def log_state(self, state: dict, path: str) -> None: ...  # tensors, written with torch.save
    def flush(self, force: bool = True) -> None: ...  # buffered metrics out (force: now, else when due)


@dataclass(frozen=True)
class Machine:
    """What this machine decides for a run, where the config leaves it open; everything else the loop reads from the
    typed config. ``runner.fast_path`` makes it: ``precision.resolve`` measures what ``trainer.precision=auto`` and
    ``model.channels_last=null`` leave open (a resumed run takes its checkpoint's)."""
    device: torch.device  # trainer.device (auto: cuda when there is one)
    precision: str  # fp32 | bf16
    channels_last: bool  # NHWC weights and inputs
    feature_budget: int  # bytes of cached stem features kept in RAM; beyond it they spill to a file (feature_cache)

    def __post_init__(self) -> None:
        if self.precision not in ("fp32", "bf16") or not isinstance(self.channels_last, bool):
            raise ValueError(f"precision {self.precision!r}, channels_last {self.channels_last!r}: resolve them first "
                             f"(precision.resolve measures auto on this machine)")


@dataclass
class LoopState:
    """Where the loop is: with the model, optimizer and RNG states, all a resume needs to continue exactly."""
    epoch: int = 0  # the epoch being trained (0-based); all before it are complete
    batch: int = 0  # batches of ``epoch`` already trained
    step: int = 0  # optimizer steps so far: every metric's x-axis
    epoch_loss: float = 0.0  # sum of loss × batch size over ``epoch``'s batches so far
    order: torch.Tensor | None = None  # batch-order generator state at the start of ``epoch``
    final: dict = field(default_factory=dict)  # the latest test metrics


@contextmanager
def timed(tracker: Tracker, name: str, step: int = 0):
    """Logs the block's wall time as ``time/<name>_seconds`` at ``step``: the parts of a run besides its training
    epochs (``train/epoch_seconds``), which ``python -m benchmarks runs`` sets against their FLOPs."""
    tic = time.perf_counter()
    yield
    tracker.log_metrics({f"time/{name}_seconds": time.perf_counter() - tic}, step=step)


def resolve_device(name: str) -> torch.device:
    """auto | cpu | cuda (``rules.check`` has refused the rest, and cuda without a GPU)."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def autocast(m: Machine):
    return torch.autocast(m.device.type, dtype=torch.bfloat16) if m.precision == "bf16" else nullcontext()


def as_input(x: torch.Tensor, device: torch.device) -> torch.Tensor:
    """uint8 RGB → float in [0, 1] on ``device``; cached features pass through."""
    x = x.to(device, non_blocking=True)
    return x.float().div_(255) if x.dtype == torch.uint8 else x


@torch.no_grad()
def predict(fn, model: torch.nn.Module, inputs, m: Machine, batch_size: int, out=None):
    """``fn`` over ``inputs`` in eval-mode batches (``trainer.eval_batch_size``), results on the CPU as float32, or
    written into ``out``."""
    was_training = model.training
    model.eval()
    parts = []
    for i in range(0, len(inputs), batch_size):
        with autocast(m):
            y = fn(as_input(inputs[i : i + batch_size], m.device)).float().cpu()
        if out is None:
            parts.append(y)
        else:
            out[i : i + len(y)] = y
    model.train(was_training)
    return torch.cat(parts) if out is None else out


def training_inputs(model: torch.nn.Module, train_set: DepthSplit, test_set: DepthSplit, trainer: Trainer, m: Machine):
    """(forward, train inputs, test inputs): RGB through the whole model, or (``trainer.cache_features``) cached
    frozen-stem features.

    With frozen stems and no augmentation a stem sees the same image every epoch, so its output is
    computed once; the trainable rest is then all a step costs. The features are kept in the dtype the
    head reads and, past ``m.feature_budget`` bytes, in a file under ``trainer.cache_dir`` (``feature_cache``).
    """
    if not (trainer.cache_features and has_frozen_stems(model)):
        return model, _pinned(train_set.rgb, m), test_set.rgb
    tic = time.perf_counter()
    dtype = torch.bfloat16 if m.precision == "bf16" else torch.float32  # bf16 autocast rounds the head's input anyway
    shape = predict(model.forward_stems, model, train_set.rgb[:1], m, trainer.eval_batch_size).shape[1:]
    size = (len(train_set) + len(test_set)) * shape.numel() * torch.empty((), dtype=dtype).element_size()
    spill = size > m.feature_budget
    spill_dir = Path(os.path.expanduser(trainer.cache_dir)) / "features"  # where a spilled cache's unlinked file lives
    cached = []
    for rgb in (train_set.rgb, test_set.rgb):
        if spill:
            out = SpilledFeatures(spill_dir, (len(rgb), *shape), dtype)
        else:
            out = torch.empty((len(rgb), *shape), dtype=dtype)
        cached.append(predict(model.forward_stems, model, rgb, m, trainer.eval_batch_size, out=out))
    where = f"spilled to a file in {spill_dir} (budget {m.feature_budget / 2**20:.0f} MB)" if spill else "in memory"
    log.info("cached frozen-stem features of %d images in %.1f s: %.0f MB of %s, %s", len(train_set) + len(test_set),
             time.perf_counter() - tic, size / 2**20, str(dtype).removeprefix("torch."), where)
    return model.forward_from_stems, cached[0] if spill else _pinned(cached[0], m), cached[1]


def _pinned(x: torch.Tensor, m: Machine) -> torch.Tensor:
    """Page-locked on a CUDA run, so each batch's copy to the GPU is asynchronous (``as_input``'s non_blocking)."""
    return x.pin_memory() if m.device.type == "cuda" else x


def fast_forward(forward, model: torch.nn.Module, m: Machine, compile: bool):
    """The trained forward in the machine's memory layout, compiled with ``trainer.compile``.

    channels_last converts the weights once and each batch (RGB or cached features) as it enters.
    torch.compile compiles at the first call of each new graph (eval, train, new batch shape), so
    its failures surface there; they are re-raised as a DepthbenchError that says what to set.
    """
    if m.channels_last:
        model.to(memory_format=torch.channels_last)
        plain = forward
        forward = lambda x: plain(x.contiguous(memory_format=torch.channels_last))  # noqa: E731
    if not compile:
        return forward
    compiled = torch.compile(forward)

    def compiled_forward(x: torch.Tensor) -> torch.Tensor:
        try:
            return compiled(x)
        except torch._dynamo.exc.TorchDynamoException as e:
            first = str(e).strip().splitlines()[0] if str(e).strip() else ""
            raise DepthbenchError(
                f"trainer.compile=true but torch.compile failed on this machine ({type(e).__name__}: {first[:300]}). "
                f"Set trainer.compile=false (the default: eager PyTorch, same results), or fix the compiler "
                f"toolchain (on CPU, inductor needs a working C++ compiler such as gcc)."
            ) from e

    return compiled_forward


def total_steps(n_train: int, phases) -> int:
    """Optimizer steps of a whole schedule: the x-axis of what a run logs once training is over."""
    return sum(math.ceil(n_train / p.batch_size) * (p.end - p.start) for p in phases)


def train(model: torch.nn.Module, loss_fn: torch.nn.Module, train_set: DepthSplit, test_set: DepthSplit, *,
          cfg: Config, machine: Machine, optimizer_factory, tracker: Tracker,
          resume: dict | None = None, save: Callable[[dict], None] | None = None,
          stop: Callable[[], bool] = lambda: False,
          snapshot: Callable[[int, int], None] | None = None,
          after_eval: Callable[[dict, int, int], bool] | None = None) -> dict[str, float]:
    """Trains through ``cfg.schedule``'s phases; returns the final test metrics (keys ``test_m/*``, ``test_norm/*``).

    ``cfg``: the run's typed config (``config.checked``), read as it is (``trainer``, ``schedule``, ``data``);
    ``machine``: what this machine decided (``runner.fast_path``).

    ``resume``: a checkpoint dict to continue from. ``save(dict)`` stores one (every
    ``checkpoint_every`` epochs; with ``checkpoint_every`` > 0 also once the last step is trained, before the final
    evaluation, so that a job killed in its tail (final evaluation, timing, model logging) resumes without training;
    and when ``stop()`` turns true, checked between steps; then the
    loop raises KeyboardInterrupt). Checkpoints are only taken at step boundaries, so they are
    always a consistent state. ``snapshot(epoch, step)`` is called after each snapshot epoch's evaluation
    (the runner keeps a copy of the weights there, to log as a model once training is over).
    ``after_eval(metrics, epoch, step)`` is asked after each evaluation before the last (a search's pruner:
    ``search.trial``); true stops training there with ``TrialPruned``.
    """
    m, t, data, phases = machine, cfg.trainer, cfg.data, cfg.schedule.phases
    _use_tensor_cores(m)
    torch.manual_seed(t.seed)
    model.to(m.device)
    optimizer = optimizer_factory([p for p in model.parameters() if p.requires_grad], lr=phases[0].lr)
    target, measured = _training_target(train_set, data)
    evaluator = Evaluator(test_set, data)
    gen = torch.Generator().manual_seed(t.seed)  # own stream: batch order does not depend on model init draws
    state = LoopState(order=gen.get_state()) if resume is None else _restore(resume, model, optimizer)
    # before the feature cache: it is computed from the restored (frozen) stems
    with timed(tracker, "inputs"):  # the frozen stems' features, where they are cached
        forward, train_x, test_x = training_inputs(model, train_set, test_set, t, m)
    forward = fast_forward(forward, model, m, t.compile)
    _check_output_size(forward, model, train_x[:1], target, train_set, m)
    checkpoint = _checkpointer(save, model, optimizer, state, tracker, m)

    def stopped() -> bool:  # a signal came: checkpoint here, at a step boundary, and stop
        if stop():
            checkpoint()
            return True
        return False

    def evaluated(done: int, line: str) -> str:  # the test metrics, a snapshot, and the pruner's say
        with timed(tracker, "eval", state.step):
            state.final = evaluate(forward, model, test_x, test_set, evaluator, tracker, done, state.step, cfg, m)
        line += (f" | test abs_rel {state.final['test_norm/abs_rel']:.4f} "
                 f"rmse {state.final['test_norm/rmse']:.4f} (norm)")
        if snapshot is not None and done in snapshots:
            snapshot(done, state.step)
        if after_eval is not None and done < total_epochs and after_eval(state.final, done, state.step):
            log.info(line + " | pruned")
            raise TrialPruned(done, state.step)
        return line

    _log_references(tracker, evaluator, target, test_set, t.snapshot_images)
    total_epochs, snapshots = phases[-1].end, snapshot_epochs(cfg.schedule)
    model.train()
    with tqdm(total=total_steps(len(train_set), phases), initial=state.step, desc="train", disable=bar_disabled(),
              dynamic_ncols=True) as bar:
        while state.epoch < total_epochs:
            tic, phase = time.perf_counter(), phase_at(phases, state.epoch)
            _train_epoch(forward, loss_fn, optimizer, train_x, target, measured, train_set.indices, phase, gen, state,
                         tracker, bar, m, data.train_depth, stopped)
            done, line = state.epoch + 1, _log_epoch(tracker, state, phase, len(train_set), tic, total_epochs)
            if t.checkpoint_every and done == total_epochs:  # the tail: a kill from here on loses no training
                checkpoint()  # mid-epoch with every batch done: a resume trains nothing, then evaluates
            if done % t.eval_every == 0 or done in snapshots or done == total_epochs:  # and at every snapshot
                line = evaluated(done, line)
            log.info(line)
            tracker.flush(force=False)  # at most every few seconds: the UI follows the run
            # the epoch is complete: the state now points at the next one
            state.epoch, state.batch, state.epoch_loss, state.order = done, 0, 0.0, gen.get_state()
            if t.checkpoint_every and done % t.checkpoint_every == 0 and done < total_epochs:
                checkpoint()
            if stopped():
                raise KeyboardInterrupt("stopped by signal; checkpoint written")
    return state.final


def _use_tensor_cores(m: Machine) -> None:
    """On CUDA, fp32 matmuls and convs on tensor cores (TF32): the field's default for training."""
    if m.device.type == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = True
        torch.backends.cudnn.benchmark = True  # the input sizes are fixed: pick the fastest conv algorithm once


def _training_target(train_set: DepthSplit, data) -> tuple[torch.Tensor, torch.Tensor]:
    """The training depth in the run's units, and per image whether its loss sees any pixel (none at all: refused)."""
    target, _ = normalize_depth(train_set.depth(data.train_depth), data.depth_norm, data.max_depth)
    measured = valid_mask(target).flatten(1).any(1)
    if not measured.any():
        raise DepthbenchError(f"none of the {len(train_set)} training images has a valid "
                              f"data.train_depth={data.train_depth} "
                              f"pixel, so no loss can be computed: use data.train_depth=filled, or check the data.")
    return target, measured


def _checkpointer(save, model: torch.nn.Module, optimizer, state: LoopState, tracker: Tracker, m: Machine):
    """``checkpoint()``: the loop's state through ``save``, at a step boundary, never of non-finite weights."""
    def checkpoint() -> None:
        if save is None:
            return
        if not all(bool(torch.isfinite(p).all()) for p in model.parameters()):
            log.error("not writing a checkpoint: the model has non-finite weights")  # the last good one stays
            return
        with timed(tracker, "checkpoint", state.step):
            # the store (or its spool) is never behind a checkpoint: a resume skips those steps
            tracker.flush(force=True)
            save({"model": model.state_dict(), "optimizer": optimizer.state_dict(), "loop": asdict(state),
                  "torch_rng": torch.get_rng_state(),
                  "fast_path": {"precision": m.precision, "channels_last": m.channels_last},
                  **({"cuda_rng": torch.cuda.get_rng_state_all()} if m.device.type == "cuda" else {})})
    return checkpoint


def _log_epoch(tracker: Tracker, state: LoopState, phase: Phase, n: int, tic: float, total_epochs: int) -> str:
    """The epoch's loss and seconds, logged at its last step; returns its log line."""
    tracker.log_metrics({"train/epoch_loss": state.epoch_loss / n, "train/epoch_seconds": time.perf_counter() - tic},
                        step=state.step)
    return (f"epoch {state.epoch + 1}/{total_epochs} step {state.step} lr {phase.lr:g} batch {phase.batch_size} "
            f"loss {state.epoch_loss / n:.5f}")


def _restore(resume: dict, model: torch.nn.Module, optimizer) -> LoopState:
    model.load_state_dict(resume["model"])
    optimizer.load_state_dict(resume["optimizer"])
    torch.set_rng_state(resume["torch_rng"])
    if "cuda_rng" in resume and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(resume["cuda_rng"])
    state = LoopState(**resume["loop"])
    log.info("resumed at epoch %d, batch %d, step %d", state.epoch, state.batch, state.step)
    return state


def _check_output_size(forward, model, x, target, train_set, m: Machine) -> None:
    out = predict(forward, model, x, m, len(x)).shape[-2:]
    if out != target.shape[-2:]:
        raise DepthbenchError(
            f"the model predicts {tuple(out)} depth maps for {tuple(train_set.rgb.shape[-2:])} images but "
            f"data.output_size is {tuple(target.shape[-2:])}: the models are built for data.input_size=[228, 304] "
            f"→ data.output_size=[55, 74]; change both together with the model's layers, or keep the defaults."
        )


def _log_references(tracker: Tracker, evaluator: Evaluator, target: torch.Tensor, test_set: DepthSplit,
                    snapshot_images: int) -> None:
    """What "no model" scores (every pixel the mean valid training depth, at step 0), and what the
    snapshot predictions are of (once per run; a resume rewrites it)."""
    valid = valid_mask(target)
    baseline = torch.full((len(test_set), 1, *target.shape[-2:]), float(target[valid].mean()))
    tracker.log_metrics(evaluator.summary(baseline, "baseline")[0], step=0)
    k = min(snapshot_images, len(test_set))
    tracker.log_state({"rgb": test_set.rgb[:k], "gt": evaluator.gt_grid_n[:k],
                       "index": torch.as_tensor(test_set.indices[:k])}, "predictions/inputs.pt")


def step_loss(forward, loss_fn, x: torch.Tensor, target: torch.Tensor, m: Machine) -> torch.Tensor:
    """A training batch's loss as the loop computes it: the forward under the machine's autocast, the loss in fp32
    (``bench.bound`` profiles the same step)."""
    with autocast(m):
        pred = forward(as_input(x, m.device))
    return loss_fn(pred.float(), target.to(m.device))


def _train_epoch(forward, loss_fn, optimizer, train_x, target, measured, indices, phase: Phase, gen: torch.Generator,
                 state: LoopState, tracker: Tracker, bar, m: Machine, train_depth: str,
                 stopped: Callable[[], bool]) -> None:
    """The batches of ``state.epoch`` not trained yet, at the phase's LR and batch size (the schedule's alone).

    ``stopped()`` is asked before each step; true (it has written a checkpoint) ends the loop.
    """
    for group in optimizer.param_groups:
        group["lr"] = phase.lr
    gen.set_state(state.order)  # a resumed epoch draws the same order, then skips the batches done
    order = torch.randperm(len(train_x), generator=gen)
    for i in range(state.batch * phase.batch_size, len(train_x), phase.batch_size):
        if stopped():
            raise KeyboardInterrupt("stopped by signal; checkpoint written")
        idx = order[i : i + phase.batch_size]
        if not measured[idx].any():  # a zero loss would still move Adam's weights, on no evidence
            raise DepthbenchError(
                f"the training batch at step {state.step + 1} (epoch {state.epoch}, "
                f"images {indices[idx.numpy()].tolist()}) "
                f"has no valid data.train_depth={train_depth} pixel, so its loss measures nothing: use "
                f"data.train_depth=filled, a larger batch, or drop those images from the data.")
        loss = step_loss(forward, loss_fn, train_x[idx], target[idx], m)
        if not torch.isfinite(loss):  # stop at once: later steps would only spread the NaN
            raise DepthbenchError(
                f"the {type(loss_fn).__name__} became {loss.item()} at step {state.step + 1} (epoch {state.epoch}, "
                f"lr {phase.lr}): training diverged. Lower the schedule's lr, try trainer.precision=fp32, "
                f"or another seed. The last good checkpoint is kept."
            )
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        state.step += 1
        state.batch += 1
        value = loss.item()
        state.epoch_loss += value * len(idx)
        tracker.log_metrics({"train/loss": value, "train/lr": phase.lr, "train/batch_size": phase.batch_size,
                             "train/epoch": state.epoch}, step=state.step)
        bar.update(1)
        bar.set_postfix(epoch=state.epoch + 1, loss=f"{value:.4f}")


@torch.no_grad()
def evaluate(forward, model: torch.nn.Module, test_x: torch.Tensor, test_set: DepthSplit, evaluator: Evaluator,
             tracker: Tracker, epoch: int, step: int, cfg: Config, m: Machine) -> dict[str, float]:
    """Scores the test split after ``epoch`` (``test_m/*``, ``test_norm/*`` at ``step``) with its per-image rows,
    and at a snapshot epoch logs the prediction grid and its array; returns the metrics."""
    pred = predict(forward, model, test_x, m, cfg.trainer.eval_batch_size)
    final, per_image = evaluator.summary(pred, "test")
    not_finite = sorted(k for k, v in final.items() if not math.isfinite(v))
    if not_finite:  # a run never finishes with NaN metrics
        raise DepthbenchError(f"the evaluation after epoch {epoch} gave non-finite {', '.join(not_finite)}: no test "
                              f"image had a valid pixel to score; check data.min_depth, data.max_depth and "
                              f"data.eval.crop against the test split's depth.")
    final["test/epoch"] = epoch
    tracker.log_metrics(final, step=step)
    # per-image rows: what paired bootstrap comparisons between runs need
    tracker.log_text(per_image.to_csv(index=False), f"metrics/per_image_epoch_{epoch:05d}.csv")
    if epoch in snapshot_epochs(cfg.schedule):
        k = min(cfg.trainer.snapshot_images, len(test_set))
        fig = prediction_grid(test_set.rgb[:k], evaluator.gt_grid_n[:k], [("prediction", pred[:k])], f"epoch {epoch}")
        tracker.log_figure(fig, f"predictions/epoch_{epoch:05d}.png")
        # the array too, so the report redraws every run's snapshots on one shared depth scale
        tracker.log_state({"pred": pred[:k].half(), "epoch": epoch}, f"predictions/epoch_{epoch:05d}.pt")
    return final

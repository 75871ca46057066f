"""The training loop in plain torch. It knows nothing of MLflow: it reports through ``tracker``.

A ``tracker`` has ``log_metrics(dict, step)``, ``log_figure(fig, path)``, ``log_text(text, path)``,
``log_state(dict, path)`` and ``flush(force)``. Every metric carries the optimizer step as its x-axis
(per-step values also log ``epoch`` so curves can be redrawn per epoch).
"""
from __future__ import annotations

import logging
import math
import time
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field

import numpy as np
import pandas as pd
import torch
import torch.nn.functional as F
from tqdm.auto import tqdm

from depthbench.data.dataset import DepthSplit
from depthbench.data.preprocess import normalize_depth
from depthbench.errors import DepthbenchError
from depthbench.figures import prediction_grid
from depthbench.losses import valid_mask
from depthbench.metrics import average, per_image_metrics
from depthbench.protocol import crop_mask
from depthbench.schedule import Phase, phase_at

__all__ = ["TrainSettings", "LoopState", "train", "resolve_device"]

log = logging.getLogger(__name__)


@dataclass
class TrainSettings:
    device: torch.device
    precision: str  # fp32 | bf16
    seed: int
    eval_every: int  # epochs
    eval_batch_size: int
    snapshot_epochs: list[int]
    snapshot_images: int
    cache_features: bool  # frozen stems: compute their features once per image, train the rest on them
    depth_norm: str
    min_depth: float
    max_depth: float
    train_depth: str  # raw | filled
    eval_gt: str  # raw | filled
    eval_crop: str  # none | eigen | bts
    eval_full: bool  # upsample predictions to the frame size instead of scoring at the output grid
    median_scaling: bool
    checkpoint_every: int = 0  # epochs between checkpoints; 0 = only when interrupted
    compile: bool = False  # torch.compile the trained forward (trainer.compile)
    channels_last: bool = False  # NHWC weights and inputs (model.channels_last): faster for some models on CPU


@dataclass
class LoopState:
    """Where the loop is: with the model, optimizer and RNG states, all a resume needs to continue exactly."""
    epoch: int = 0  # the epoch being trained (0-based); all before it are complete
    batch: int = 0  # batches of ``epoch`` already trained
    step: int = 0  # optimizer steps so far: every metric's x-axis
    epoch_loss: float = 0.0  # sum of loss × batch size over ``epoch``'s batches so far
    order: torch.Tensor | None = None  # batch-order generator state at the start of ``epoch``
    final: dict = field(default_factory=dict)  # the latest test metrics


def resolve_device(name: str) -> torch.device:
    """auto | cpu | cuda (``rules.check`` has refused the rest, and cuda without a GPU)."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def _autocast(s: TrainSettings):
    return torch.autocast(s.device.type, dtype=torch.bfloat16) if s.precision == "bf16" else nullcontext()


def _as_input(x: torch.Tensor, device: torch.device) -> torch.Tensor:
    """uint8 RGB → float in [0, 1] on ``device``; cached features pass through."""
    x = x.to(device, non_blocking=True)
    return x.float().div_(255) if x.dtype == torch.uint8 else x


@torch.no_grad()
def _apply(fn, model: torch.nn.Module, inputs: torch.Tensor, s: TrainSettings) -> torch.Tensor:
    """``fn`` over ``inputs`` in eval-mode batches, results on the CPU as float32."""
    was_training = model.training
    model.eval()
    out = []
    for i in range(0, len(inputs), s.eval_batch_size):
        with _autocast(s):
            out.append(fn(_as_input(inputs[i : i + s.eval_batch_size], s.device)).float().cpu())
    model.train(was_training)
    return torch.cat(out)


def _inputs(model: torch.nn.Module, train_set: DepthSplit, test_set: DepthSplit, s: TrainSettings):
    """(forward, train inputs, test inputs): RGB through the whole model, or cached frozen-stem features.

    With frozen stems and no augmentation a stem sees the same image every epoch, so its output is
    computed once; the trainable rest is then all a step costs.
    """
    if s.cache_features and getattr(model, "freeze_backbone", False):
        tic = time.perf_counter()
        train_x = _apply(model.forward_stems, model, train_set.rgb, s)
        test_x = _apply(model.forward_stems, model, test_set.rgb, s)
        log.info("cached frozen-stem features of %d images in %.1f s (%.0f MB)", len(train_x) + len(test_x),
                 time.perf_counter() - tic, (train_x.numel() + test_x.numel()) * 4 / 2**20)
        return model.forward_from_stems, train_x, test_x
    return model, train_set.rgb, test_set.rgb


def _fast(forward, model: torch.nn.Module, s: TrainSettings):
    """The trained forward in the memory layout and compilation the settings ask for.

    channels_last converts the weights once and each batch (RGB or cached features) as it enters.
    torch.compile compiles at the first call of each new graph (eval, train, new batch shape), so
    its failures surface there; they are re-raised as a DepthbenchError that says what to set.
    """
    if s.channels_last:
        model.to(memory_format=torch.channels_last)
        plain = forward
        forward = lambda x: plain(x.contiguous(memory_format=torch.channels_last))  # noqa: E731
    if not s.compile:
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


class _Evaluator:
    """Scores predictions on the test split in metres and in the normalised units the run trains on."""

    def __init__(self, test: DepthSplit, s: TrainSettings) -> None:
        self.gt_m = test.full if s.eval_full else test.depth(s.eval_gt)
        self.indices = test.indices
        self.gt_n, self.scale = normalize_depth(self.gt_m, s.depth_norm, s.max_depth)
        self.mask = crop_mask(s.eval_crop, tuple(self.gt_m.shape[-2:]))
        valid = torch.isfinite(self.gt_m) & (self.gt_m > s.min_depth) & (self.gt_m < s.max_depth) & self.mask
        if not valid.any():  # every metric would be NaN: the run measures nothing
            known = self.gt_m[torch.isfinite(self.gt_m) & (self.gt_m > 0)]
            spans = f"it spans {float(known.min()):.3g}-{float(known.max()):.3g} m" if known.numel() else "it has none"
            raise DepthbenchError(
                f"no ground-truth pixel of the {len(test)} test images lies between data.min_depth={s.min_depth} and "
                f"data.max_depth={s.max_depth} m inside data.eval.crop={s.eval_crop} ({spans}), so nothing can be "
                f"measured: widen the depth range to cover it (e.g. data.min_depth=0.001 data.max_depth=10.0).")
        # the grids show ground truth on the prediction's grid, whatever resolution is scored
        k = min(s.snapshot_images, len(test))
        self.grid_gt = normalize_depth(test.depth(s.eval_gt)[:k], s.depth_norm, s.max_depth)[0]
        self.s = s

    def scores(self, pred_n: torch.Tensor) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        s, scale = self.s, self.scale.double().numpy()
        if s.eval_full:  # the field's way: the 55x74 prediction upsampled onto the 480x640 ground truth
            pred_n = F.interpolate(pred_n, size=self.gt_m.shape[-2:], mode="bilinear", align_corners=False)
        pred_m = pred_n * self.scale.view(-1, 1, 1, 1)
        metres = per_image_metrics(pred_m, self.gt_m, s.min_depth, s.max_depth, self.mask, s.median_scaling)
        norm = per_image_metrics(pred_n, self.gt_n, s.min_depth / scale, s.max_depth / scale, self.mask,
                                 s.median_scaling)
        return metres, norm

    def summary(self, pred_n: torch.Tensor, prefix: str) -> tuple[dict[str, float], pd.DataFrame]:
        """Mean metrics (``<prefix>_m/*``, ``<prefix>_norm/*``) and the per-image table they average."""
        metres, norm = self.scores(pred_n)
        means = {f"{prefix}_{unit}/{k}": v for unit, rows in (("m", metres), ("norm", norm))
                 for k, v in average(rows).items()}
        table = pd.DataFrame({"index": self.indices, **{f"{k}_m": v for k, v in metres.items()},
                              **{f"{k}_norm": v for k, v in norm.items()}})
        return means, table


def _finite(model: torch.nn.Module) -> bool:
    return all(bool(torch.isfinite(p).all()) for p in model.parameters())


def train(model: torch.nn.Module, loss_fn: torch.nn.Module, train_set: DepthSplit, test_set: DepthSplit, *,
          phases: list[Phase], optimizer_factory, settings: TrainSettings, tracker,
          resume: dict | None = None, save=None, stop=lambda: False) -> dict[str, float]:
    """Trains through all phases; returns the final test metrics (keys ``test_m/*``, ``test_norm/*``).

    ``resume``: a checkpoint dict to continue from. ``save(dict)`` stores one (every
    ``checkpoint_every`` epochs, and when ``stop()`` turns true, checked between steps; then the
    loop raises KeyboardInterrupt). Checkpoints are only taken at step boundaries, so they are
    always a consistent state.
    """
    s = settings
    torch.manual_seed(s.seed)
    model.to(s.device)
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = optimizer_factory(params, lr=phases[0].lr)
    target, _ = normalize_depth(train_set.depth(s.train_depth), s.depth_norm, s.max_depth)
    evaluator = _Evaluator(test_set, s)
    n, total_epochs = len(train_set), phases[-1].end
    gen = torch.Generator().manual_seed(s.seed)  # own stream: batch order does not depend on model init draws
    state = LoopState(order=gen.get_state())
    if resume is not None:  # before the feature cache: it is computed from the restored (frozen) stems
        model.load_state_dict(resume["model"])
        optimizer.load_state_dict(resume["optimizer"])
        state = LoopState(**resume["loop"])
        torch.set_rng_state(resume["torch_rng"])
        log.info("resumed at epoch %d, batch %d, step %d", state.epoch, state.batch, state.step)
    forward, train_x, test_x = _inputs(model, train_set, test_set, s)
    forward = _fast(forward, model, s)
    out = _apply(forward, model, train_x[:1], s).shape[-2:]
    if out != target.shape[-2:]:
        raise DepthbenchError(
            f"the model predicts {tuple(out)} depth maps for {tuple(train_set.rgb.shape[-2:])} images but "
            f"data.output_size is {tuple(target.shape[-2:])}: the models are built for data.input_size=[228, 304] "
            f"→ data.output_size=[55, 74]; change both together with the model's layers, or keep the defaults."
        )

    def checkpoint() -> None:
        if save is None:
            return
        if not _finite(model):  # never replace the last good checkpoint with a diverged state
            log.error("not writing a checkpoint: the model has non-finite weights")
            return
        tracker.flush(force=True)  # the store (or its spool) is never behind a checkpoint: a resume skips those steps
        save({"model": model.state_dict(), "optimizer": optimizer.state_dict(), "loop": asdict(state),
              "torch_rng": torch.get_rng_state()})

    def stop_here() -> None:
        if stop():
            checkpoint()
            raise KeyboardInterrupt("stopped by signal; checkpoint written")

    # 1. what "no model" scores: every pixel the mean valid training depth (in training units)
    valid = valid_mask(target)
    measured = valid.flatten(1).any(1)  # per training image: does its loss see any pixel
    if not measured.any():
        raise DepthbenchError(f"none of the {n} training images has a valid data.train_depth={s.train_depth} pixel, "
                              f"so no loss can be computed: use data.train_depth=filled, or check the data.")
    baseline = torch.full((len(test_set), 1, *target.shape[-2:]), float(target[valid].mean()))
    tracker.log_metrics(evaluator.summary(baseline, "baseline")[0], step=0)

    # what the snapshot predictions are of, once per run (the end is always a snapshot; a resume rewrites it)
    k = len(evaluator.grid_gt)
    tracker.log_state({"rgb": test_set.rgb[:k], "gt": evaluator.grid_gt,
                       "index": torch.as_tensor(test_set.indices[:k])}, "predictions/inputs.pt")

    steps_total = sum(math.ceil(n / p.batch_size) * (p.end - p.start) for p in phases)
    model.train()
    with tqdm(total=steps_total, initial=state.step, desc="train", disable=None, dynamic_ncols=True) as bar:
        while state.epoch < total_epochs:
            epoch = state.epoch
            tic = time.perf_counter()
            phase = phase_at(phases, epoch)
            for group in optimizer.param_groups:  # 2. LR and batch size come from the schedule alone
                group["lr"] = phase.lr
            gen.set_state(state.order)  # a resumed epoch draws the same order, then skips the batches done
            order = torch.randperm(n, generator=gen)
            for i in range(state.batch * phase.batch_size, n, phase.batch_size):
                stop_here()
                idx = order[i : i + phase.batch_size]
                if not measured[idx].any():  # a zero loss would still move Adam's weights, on no evidence
                    raise DepthbenchError(
                        f"the training batch at step {state.step + 1} (epoch {epoch}, images {train_set.indices[idx.numpy()].tolist()}) "
                        f"has no valid data.train_depth={s.train_depth} pixel, so its loss measures nothing: use "
                        f"data.train_depth=filled, a larger batch, or drop those images from the data.")
                x = _as_input(train_x[idx], s.device)
                y = target[idx].to(s.device)
                with _autocast(s):
                    pred = forward(x)
                loss = loss_fn(pred.float(), y)
                if not torch.isfinite(loss):  # 3. stop at once: later steps would only spread the NaN
                    raise DepthbenchError(
                        f"the {type(loss_fn).__name__} became {loss.item()} at step {state.step + 1} (epoch {epoch}, "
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
                tracker.log_metrics({"train/loss": value, "train/lr": phase.lr,
                                     "train/batch_size": phase.batch_size, "train/epoch": epoch}, step=state.step)
                bar.update(1)
                bar.set_postfix(epoch=epoch + 1, loss=f"{value:.4f}")
            done, step, epoch_loss = epoch + 1, state.step, state.epoch_loss
            tracker.log_metrics({"train/epoch_loss": epoch_loss / n, "train/epoch_seconds": time.perf_counter() - tic},
                                step=step)
            line = f"epoch {done}/{total_epochs} step {step} lr {phase.lr:g} batch {phase.batch_size} loss {epoch_loss / n:.5f}"
            # 4. evaluate every eval_every epochs, at every snapshot and at the end
            if done % s.eval_every == 0 or done in s.snapshot_epochs or done == total_epochs:
                pred = _apply(forward, model, test_x, s)
                final, per_image = evaluator.summary(pred, "test")
                not_finite = sorted(k for k, v in final.items() if not math.isfinite(v))
                if not_finite:  # a run never finishes with NaN metrics
                    raise DepthbenchError(f"the evaluation after epoch {done} gave non-finite {', '.join(not_finite)}: "
                                          f"no test image had a valid pixel to score; check data.min_depth, "
                                          f"data.max_depth and data.eval.crop against the test split's depth.")
                final["test/epoch"] = done
                state.final = final
                tracker.log_metrics(final, step=step)
                # per-image rows: what paired bootstrap comparisons between runs need
                tracker.log_text(per_image.to_csv(index=False), f"metrics/per_image_epoch_{done:05d}.csv")
                line += f" | test abs_rel {final['test_norm/abs_rel']:.4f} rmse {final['test_norm/rmse']:.4f} (norm)"
                if done in s.snapshot_epochs:
                    fig = prediction_grid(test_set.rgb[:k], evaluator.grid_gt, pred[:k], title=f"epoch {done}")
                    tracker.log_figure(fig, f"predictions/epoch_{done:05d}.png")
                    # the array too, so the report redraws every run's snapshots on one shared depth scale
                    tracker.log_state({"pred": pred[:k].half(), "epoch": done}, f"predictions/epoch_{done:05d}.pt")
            log.info(line)
            tracker.flush(force=False)  # at most every few seconds: the UI follows the run
            # 5. the epoch is complete: the state now points at the next one
            state.epoch, state.batch, state.epoch_loss, state.order = done, 0, 0.0, gen.get_state()
            if s.checkpoint_every and done % s.checkpoint_every == 0 and done < total_epochs:
                checkpoint()
            stop_here()
    return state.final

"""``python -m depthbench.evaluate SOURCE [overrides]``: score any model or folder of predictions on the test split,
under every protocol variant at once, in one MLflow run of its own (``depthbench.kind=evaluation``).

The data and the default protocol come from the same Hydra overrides as training (``data=...``, ``data.eval.*``,
``data.max_depth``, ``data.test_limit``), composed with the project's config; the run goes into
``tracking.experiment`` of ``tracking.uri``, beside the training runs. ``evaluate(cfg, source)`` is what the command
and the tests call. docs/evaluate.md says what each key means and how a number is measured.
"""
from __future__ import annotations

import dataclasses
import hashlib
import logging
import math
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from omegaconf import OmegaConf

from depthbench import tracking
from depthbench.data import n_test_frames
from depthbench.errors import DepthbenchError
from depthbench.evaluate import folder, speed
from depthbench.evaluate.sources import Source, open_source, predict
from depthbench.evaluate.variants import (GTS, KEY_GRAMMAR, default_keys, default_variant, grid, metres_scale,
                                          score)
from depthbench.evaluation import protocol_tags
from depthbench.config import checked
from depthbench.config.schema import Config

__all__ = ["evaluate", "run_name", "KIND"]

log = logging.getLogger(__name__)
KIND = "evaluation"  # the value of tracking.KIND_TAG on every evaluation run


def run_name(src: Source) -> str:
    if src.kind == "folder":
        return f"eval-folder-{Path(src.text).name}"
    if src.kind == "checkpoint":
        return f"eval-file-{Path(src.text).stem}"
    return "eval-" + src.text.replace(":/", "-").replace("/", "-").replace("@", "-")


def _description(src: Source, c: Config, default, n: int) -> str:
    lines = [f"**Evaluation** of `{src.text}` ({src.kind.replace('_', ' ')}) on {n} test frames of data "
             f"`{c.data.name}`. `test_m/*` and `test_norm/*`: the default protocol `{default.name}` (as a training "
             f"run logs them); every variant under `eval_m/<variant>/*` and `eval_norm/<variant>/*`.", ""]
    if src.kind == "folder":
        lines.append("- The predictions' own metres: no scale is taken from the ground truth (unless a variant "
                     "aligns).")
    elif c.data.depth_norm == "per_image_max":
        lines.append("- The model predicts depth relative to each image's farthest point: metres use each test "
                     "image's ground-truth maximum as the scale (an oracle), as the training run's test_m/* did.")
    if c.data.name == "synthetic":
        lines.append("- Caveat: synthetic data (rendered rooms), not NYU Depth v2.")
    return "\n".join(lines)


def _speed_path(src: Source) -> tuple[str, bool, str]:
    """(precision, channels_last, why) an evaluated model is timed in: those its training run chose
    (``precision.chosen``, ``channels_last.chosen``), so that its speed is the one it was trained and tested at;
    fp32 in the plain layout for a model no run's tags describe (a weights file). Its accuracy is scored in fp32
    either way (``sources.predict``)."""
    chosen, layout = src.tags.get("precision.chosen"), src.tags.get("channels_last.chosen")
    if chosen in ("fp32", "bf16") and layout in ("true", "false"):
        return chosen, layout == "true", (f"the source run's (precision.chosen={chosen}, "
                                          f"channels_last.chosen={layout}); the metrics are scored in fp32")
    return "fp32", False, "fp32, plain layout: no source run says what it trained in"


@dataclasses.dataclass
class _Scored:
    """An evaluation's numbers, all computed before its run opens."""
    data: object  # the data source
    n: int
    test: object  # the default ground truth's test split
    variants: list
    default: object
    pred_m: torch.Tensor
    means: dict
    per_image: dict
    final: dict
    timed: dict
    speed_tags: dict


def _settled(cfg, source: str, trust_model_code: bool) -> tuple[Config, str, Source]:
    """The typed config (checked and converted once), its store, and the source opened; the data group in the
    model's own units (those it was trained in, whatever this command's default)."""
    c = checked(cfg)
    if c.trainer.threads:
        torch.set_num_threads(int(c.trainer.threads))
    uri = tracking.resolve_uri(c.tracking)
    tracking.check_store(uri)
    src = open_source(source, uri, cfg, trust_model_code)
    if src.depth_norm and src.depth_norm != c.data.depth_norm:
        log.info("%s predicts in data.depth_norm=%s units (its run's): scoring it in those", source, src.depth_norm)
    return dataclasses.replace(c, data=dataclasses.replace(c.data, depth_norm=src.depth_norm or c.data.depth_norm)), \
        uri, src


def _score(c: Config, src: Source, caps, variants, relative: bool, timing: bool) -> _Scored:
    """Every variant's metrics of the source's test predictions, and a model's inference speed."""
    from depthbench.runner import build  # the one instantiate with our errors unwrapped; imported late: runner is heavy

    variants, default = grid(c.data, caps, variants), default_variant(c.data)
    units_max = float(src.units_max or c.data.max_depth)
    data = build(c.data.source)
    n = n_test_frames(c.data, data)
    sizes = (tuple(c.data.input_size), tuple(c.data.output_size))
    splits = {gt: data.load("test", np.arange(n), *sizes, full=gt) for gt in GTS}
    test = splits[default.gt]
    out_grid, frame = tuple(c.data.output_size), tuple(test.full.shape[-2:])
    if src.model is not None:
        pred_n = predict(src.model, test.rgb, int(c.trainer.eval_batch_size), out_grid)
        pred_m = pred_n * metres_scale(test, c.data.depth_norm, units_max, default.gt).view(-1, 1, 1, 1)
    else:
        known = test.filled[torch.isfinite(test.filled) & (test.filled > 0)]
        pred_m = folder.read(Path(src.text), test.indices, out_grid, frame, float(known.median()), relative)
    timed, speed_tags = {}, {}
    if src.model is not None and timing:
        measured = speed.measure(src.model, test.rgb, "cpu", *_speed_path(src))
        timed, speed_tags = measured.metrics(), measured.tags()
    means, per_image = score(pred_m, splits, variants, c.data, c.data.depth_norm, units_max)
    final = default_keys(means, default)
    not_finite = sorted(k for k, v in final.items() if not math.isfinite(v))
    if not_finite:
        raise DepthbenchError(f"the default protocol {default.name} gave non-finite {', '.join(not_finite)}: no test "
                              f"image has a valid pixel under it; check data.min_depth, data.max_depth and "
                              f"data.eval.crop against the test split's depth.")
    return _Scored(data, n, test, variants, default, pred_m, means, per_image, final, timed, speed_tags)


def _tags(c: Config, src: Source, r: _Scored, overrides, relative: bool) -> dict[str, str]:
    """What the evaluation run is tagged with: its source, data, protocol and speed, and where the source came from."""
    tags = {tracking.KIND_TAG: KIND, "eval.source": src.text, "eval.source_kind": src.kind,
            "data_source": c.data.name, "data_identity": r.data.identity, "n_test": r.n,
            "data.test_limit": str(c.data.test_limit), "overrides": " ".join(overrides),
            **protocol_tags(c.data),
            "eval.default_variant": r.default.name, "eval.variant_keys": KEY_GRAMMAR,
            "eval.caps": ", ".join(sorted({f"{v.cap:g}" for v in r.variants})),
            tracking.DESCRIPTION_TAG: _description(src, c, r.default, r.n), **r.speed_tags}
    if src.kind == "checkpoint":  # a file has no store to link: its bytes say which weights were scored
        tags["eval.source_digest"] = hashlib.sha256(Path(src.text).read_bytes()).hexdigest()[:16]
    if src.kind == "folder":
        tags["eval.metres_scale"] = "the predictions' own metres"
        tags["eval.folder_digest"] = folder.digest(Path(src.text), r.test.indices)
        tags["eval.relative"] = str(relative).lower()
    for key, value in (("eval.source_run", src.run_id), ("eval.source_model", src.model_id),
                       ("eval.source_data_identity", src.tags.get("data_identity"))):
        if value:
            tags[key] = value
    return tags


def evaluate(cfg, source: str, overrides=(), write_predictions: Path | None = None, caps=(),
             relative: bool = False, variants=(), timing: bool = True,
             trust_model_code: bool = False) -> dict[str, float]:
    """Scores ``source`` under every variant and logs one evaluation run; returns its metrics and ``run_id``.

    Every input is checked (the source, the folder's files, the caps) and every number computed before the run
    opens, so a bad input leaves nothing half-logged; a failure after it opens marks the run FAILED. A model's
    inference speed is measured too (``speed/*``), unless ``timing`` is false. ``trust_model_code``: an MLflow model
    is loaded even when it is pickled or carries code (``--trust-model-code``).
    """
    c, uri, src = _settled(cfg, source, trust_model_code)
    if write_predictions is not None and src.kind == "folder":
        raise DepthbenchError(f"--write-predictions writes a model's predictions; {source} is already a folder of "
                              f"them: drop --write-predictions, or pass a model.")
    r = _score(c, src, caps, variants, relative, timing)
    if write_predictions is not None:
        written = folder.write(Path(write_predictions), r.pred_m, r.test.indices)
        log.info("wrote %d predictions (float32 metres, %dx%d) to %s", len(written), *c.data.output_size,
                 write_predictions)
    trained_on = (src.tags.get("data_identity"), src.tags.get("n_test"))
    if trained_on[0] and trained_on != (r.data.identity, str(r.n)):
        log.warning("%s was scored by its run on %s test frames of %s; this evaluation scores %d of %s (pass the "
                    "run's data overrides to compare key by key)", source, trained_on[1], trained_on[0], r.n,
                    r.data.identity)
    tags = _tags(c, src, r, overrides, relative)
    # the data group as resolved (its params), in the units it was scored in
    resolved = {**OmegaConf.to_container(cfg.data, resolve=True), "depth_norm": c.data.depth_norm}
    with tracking.RunTracker(uri, c.tracking.experiment, run_name(src), tags) as tracker:
        tracker.log_params({**tracking.flatten(resolved, "data."), "data": c.data.name, "source": src.text,
                            **({"model": src.model_name} if src.model_name else {})})
        tracker.log_metrics({**r.final, **r.means, **r.timed}, step=0)
        tracker.log_dict({"default": r.default.name, "keys": KEY_GRAMMAR,
                          "variants": {v.name: v.as_dict() for v in r.variants}}, "eval/protocols.json")
        rows = pd.DataFrame({"index": r.test.indices, **r.per_image[r.default.name]})
        tracker.log_text(rows.to_csv(index=False), "eval/per_image_default.csv")
        tracker.log_dataset(r.test.indices, f"{r.data.identity}/test-n{r.n}", r.data.location, "test")
        tracker.log_origin(model_id=src.model_id,
                           folder=(f"predictions-{Path(src.text).name}", tags["eval.folder_digest"], src.text)
                           if src.kind == "folder" else None)
        run_id = tracker.run_id
    log.info("evaluation run %s: %s abs_rel %.4f rmse %.4f (metres)", run_id, r.default.name, r.final["test_m/abs_rel"],
             r.final["test_m/rmse"])
    return {**r.final, **r.means, **r.timed, "run_id": run_id}

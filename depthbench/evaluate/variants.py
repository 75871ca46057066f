"""The protocol variants an evaluation scores at once, their metric keys, and the scoring itself.

A variant is one choice on each axis: ground truth (filled | raw), resolution (output: the 55x74 grid | full: the
frame), crop (``evaluation.CROPS``: none | eigen | bts), depth cap (metres) and alignment (``metrics.ALIGNMENTS``).
Its metrics are logged as ``eval_m/<variant>/<metric>`` and ``eval_norm/<variant>/<metric>``, the variant named
``gt_raw-res_full-crop_bts-cap_10-align_none``: the key says how the number was measured. The default protocol
(``data.eval.*``, ``data.max_depth``) is also logged under ``test_m/*`` and ``test_norm/*``, the keys a training
run logs, so an evaluation and a training run compare key by key.

Garg's crop is KITTI's (a fraction of a 375x1242 frame), not NYU's: it is not offered here (docs/evaluate.md).
"""
from __future__ import annotations

import fnmatch
import itertools
from dataclasses import asdict, dataclass, replace

import numpy as np
import torch

from depthbench.data.preprocess import normalize_depth
from depthbench.data.split import DepthSplit
from depthbench.errors import DepthbenchError
from depthbench.evaluation import CROPS, RESOLUTIONS, Evaluator
from depthbench.metric_names import FINAL_PREFIXES
from depthbench.metrics import ALIGNMENTS, METRICS, average
from depthbench.config.schema import Data, Eval

__all__ = ["GTS", "Variant", "grid", "default_variant", "parse", "score", "metres_scale", "default_keys", "PREFIXES",
           "KEY_GRAMMAR"]

GTS = ("filled", "raw")
PREFIXES = ("eval_m", "eval_norm")  # every variant, in metres and in the run's units
KEY_GRAMMAR = ("eval_m/<variant>/<metric> (metres) and eval_norm/<variant>/<metric> (the units of data.depth_norm); "
               "<variant> = gt_{filled|raw}-res_{output|full}-crop_{none|eigen|bts}-cap_<metres>-align_{"
               + "|".join(ALIGNMENTS) + "}; test_m/* and test_norm/* are the default variant (tag "
                                        "eval.default_variant)")
CHUNK = 32  # images scored at a time: a 480x640 variant of NYU's 654 frames at once would take gigabytes


@dataclass(frozen=True)
class Variant:
    gt: str
    resolution: str
    crop: str
    cap: float
    alignment: str

    @property
    def name(self) -> str:
        return (f"gt_{self.gt}-res_{self.resolution}-crop_{self.crop}-cap_{self.cap:g}-align_{self.alignment}")

    def as_dict(self) -> dict:
        return asdict(self)


def parse(name: str) -> Variant:
    """``Variant.name`` back into its fields (the report reads a key's protocol from its name)."""
    fields = dict(part.split("_", 1) for part in name.split("-"))
    return Variant(fields["gt"], fields["res"], fields["crop"], float(fields["cap"]), fields["align"])


def default_variant(data_cfg) -> Variant:
    e = data_cfg.eval
    return Variant(e.gt, e.resolution, e.crop, float(data_cfg.max_depth), "median" if e.median_scaling else "none")


def grid(data_cfg, caps=(), patterns=()) -> list[Variant]:
    """Every variant: each ground truth, resolution, crop and alignment, at ``data.max_depth`` and each of ``caps``;
    with ``patterns`` (shell globs of variant names, e.g. ``gt_raw-res_full-*``; ``default``: none) only those, and the
    default."""
    caps = sorted({float(data_cfg.max_depth), *map(float, caps)})
    for cap in caps:
        if not float(data_cfg.min_depth) < cap or "e" in f"{cap:g}":
            raise DepthbenchError(f"--caps {cap:g}: a depth cap is in metres, above data.min_depth="
                                  f"{data_cfg.min_depth} (e.g. --caps 8,10).")
    every = [Variant(*v) for v in itertools.product(GTS, RESOLUTIONS, CROPS, caps, ALIGNMENTS)]
    if not patterns:
        return every
    chosen = [v for v in every if v == default_variant(data_cfg)
              or any(fnmatch.fnmatchcase(v.name, p) for p in patterns)]
    if len(chosen) == 1 and "default" not in patterns and not any(fnmatch.fnmatchcase(chosen[0].name, p)
                                                                  for p in patterns):
        raise DepthbenchError(f"--variants {','.join(patterns)} matches no variant: names read like "
                              f"{every[-1].name} (globs such as 'gt_raw-res_full-*' or '*-align_median').")
    return chosen


def metres_scale(split: DepthSplit, depth_norm: str, units_max: float, gt: str) -> torch.Tensor:
    """(N,) metres per unit of a model's output: what a training run's ``test_m/*`` multiplies by (the ground truth's
    per-image max under ``per_image_max``: an oracle scale)."""
    return normalize_depth(split.depth(gt), depth_norm, units_max)[1]


def _part(split: DepthSplit, i: int, j: int) -> DepthSplit:
    return DepthSplit(split.rgb[i:j], split.raw[i:j], split.filled[i:j], split.indices[i:j],
                      None if split.full is None else split.full[i:j])


def score(pred_m: torch.Tensor, splits: dict[str, DepthSplit], variants: list[Variant], data: Data, depth_norm: str,
          units_max: float) -> tuple[dict[str, float], dict[str, dict[str, np.ndarray]]]:
    """Every variant's mean metrics (``eval_m/<variant>/*``, ``eval_norm/<variant>/*``) of ``pred_m`` (N,1,h,w metres,
    on the output grid or at the frame's size), and each variant's per-image rows (``<metric>_m``, ``<metric>_norm``).

    ``splits[gt]`` is the test split holding that ground truth at the frame's size. Each variant is scored by the one
    ``Evaluator``, given ``data`` (the typed ``data`` group) with the variant's protocol in place of ``data.eval`` and
    the model's units (``depth_norm``, ``units_max``): the prediction goes into those units with that variant's
    ground-truth scale, and the Evaluator scores it in them and in metres, as a training run's evaluation does.
    """
    rows: dict[str, dict[str, list]] = {v.name: {} for v in variants}
    n = len(pred_m)
    for i in range(0, n, CHUNK):
        j = min(n, i + CHUNK)
        parts = {gt: _part(split, i, j) for gt, split in splits.items()}
        for v in variants:
            protocol = replace(data, depth_norm=depth_norm, max_depth=units_max,
                               eval=Eval(gt=v.gt, crop=v.crop, resolution=v.resolution, median_scaling=False))
            try:
                ev = Evaluator(parts[v.gt], protocol, v.alignment, v.cap)
            except DepthbenchError:  # no valid pixel in these images under this variant: NaN rows, as metrics gives
                nan = np.full(j - i, np.nan)
                metres = norm = {k: nan for k in METRICS}
            else:
                metres, norm = ev.scores(pred_m[i:j] / ev.scale.view(-1, 1, 1, 1))
            for unit, values in (("m", metres), ("norm", norm)):
                for k in METRICS:
                    rows[v.name].setdefault(f"{k}_{unit}", []).append(values[k])
    per_image = {name: {k: np.concatenate(parts) for k, parts in cols.items()} for name, cols in rows.items()}
    means = {}
    for name, cols in per_image.items():
        for unit, prefix in (("m", "eval_m"), ("norm", "eval_norm")):
            for k, value in average({k: cols[f"{k}_{unit}"] for k in METRICS}).items():
                means[f"{prefix}/{name}/{k}"] = value
    return means, per_image


def default_keys(means: dict[str, float], default: Variant) -> dict[str, float]:
    """The default variant's metrics under the keys a training run logs (``test_m/*``, ``test_norm/*``)."""
    m, norm = FINAL_PREFIXES[1], FINAL_PREFIXES[0]
    return {**{f"{m}/{k}": means[f"eval_m/{default.name}/{k}"] for k in METRICS},
            **{f"{norm}/{k}": means[f"eval_norm/{default.name}/{k}"] for k in METRICS}}

"""``python -m depthbench.evaluate SOURCE [overrides] [--write-predictions DIR] [--caps 8,10] [--relative]
[--trust-model-code]``."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hydra.errors import HydraException
from omegaconf.errors import OmegaConfBaseException

from depthbench import command
from depthbench.config import compose_config
from depthbench.errors import DepthbenchError
from depthbench.evaluate import evaluate
from depthbench.tracking import TRUST_HELP

DESCRIPTION = ("Score a model (runs:/<id>/model, models:/<name>@<alias>, a checkpoints/final.pt) or a folder of "
               "predictions (test_NNNNN.npy metres, 16-bit .png millimetres) on the test split under every protocol "
               "variant, in an MLflow run of its own. The data and the default protocol take the same overrides as "
               "training: data=nyu data.eval.crop=eigen data.eval.gt=raw data.eval.resolution=full ...")


def _caps(text: str) -> list[float]:
    try:
        return [float(c) for c in text.split(",") if c.strip()]
    except ValueError:
        raise DepthbenchError(f"--caps {text}: give depth caps in metres, comma separated (e.g. --caps "
                              "8,10).") from None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m depthbench.evaluate", description=DESCRIPTION)
    parser.add_argument("source", help="runs:/<run id>/model, models:/<name>@<alias>, models:/<model id>, a .pt "
                                       "weights file, or a folder of predictions")
    parser.add_argument("overrides", nargs="*", help="Hydra overrides, as for training (data=..., data.eval.*, "
                                                     "tracking.uri=..., tracking.experiment=...)")
    parser.add_argument("--write-predictions", type=Path, metavar="DIR",
                        help="also write the model's test predictions to DIR as test_NNNNN.npy (float32 metres)")
    parser.add_argument("--caps", default="", help="depth caps in metres scored beside data.max_depth (e.g. 8,10)")
    parser.add_argument("--variants", default="", help="only the variants matching these comma-separated globs, "
                                                       "and the default (e.g. 'gt_raw-res_full-*'; 'default' for it "
                                                       "alone); all 60 by default")
    parser.add_argument("--no-timing", action="store_true", help="do not time the model's inference (speed/*)")
    parser.add_argument("--trust-model-code", action="store_true", help=TRUST_HELP)
    parser.add_argument("--relative", action="store_true",
                        help="a folder of depth known only up to scale: skip the units check (read the aligned "
                             "variants)")
    return command.run(parser, _evaluate, argv, intermixed=True)


def _evaluate(args) -> None:
    try:
        cfg = compose_config(args.overrides)
    except (HydraException, OmegaConfBaseException) as e:
        raise DepthbenchError(f"the overrides {' '.join(args.overrides)} do not compose "
                              f"({' '.join(str(e).split())[:400]}): use the keys and options python -m depthbench "
                              "--help lists.") from None
    result = evaluate(cfg, args.source, args.overrides, args.write_predictions, _caps(args.caps), args.relative,
                      [v for v in args.variants.split(",") if v.strip()], not args.no_timing, args.trust_model_code)
    keys = ("abs_rel", "rmse", "delta1")
    speed = f", {result['speed/ms_per_image_batch1']:.1f} ms/image at batch 1" if "speed/images_per_s" in result else ""
    print(f"evaluation run {result['run_id']}: " + ", ".join(f"test_m/{k} {result[f'test_m/{k}']:.4f}" for k in keys)
          + f" ({sum(k.startswith('eval_m/') for k in result) // 9} variants under eval_m/*, eval_norm/*){speed}")


if __name__ == "__main__":
    sys.exit(main())

"""What ``python -m depthbench.evaluate SOURCE`` scores: an MLflow model, a depthbench weights file, or a folder.

A model source (``runs:/<id>/model``, ``models:/<model id>``, ``models:/<name>@<alias>``, ``models:/<name>/<v>``, or
a ``checkpoints/final.pt`` / training checkpoint read with ``weights_only=True``) predicts in the units it was
trained in (``data.depth_norm`` of the run that made it, read from its params or the file's config); a folder holds
metres already (``folder.py``).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch

from depthbench import tracking
from depthbench.errors import DepthbenchError
from depthbench.safe_io import load_tensors
from depthbench.models import check_model
from depthbench.models.options import saved_net

__all__ = ["Source", "open_source", "predict", "KINDS"]

KINDS = ("mlflow_model", "checkpoint", "folder")


@dataclass
class Source:
    text: str  # as given
    kind: str  # one of KINDS
    model: object = None  # RGB (B,3,228,304) in [0,1] → depth (B,1,55,74) in the units of ``depth_norm``
    depth_norm: str | None = None  # the model's units; None: as the composed config says (a folder: metres)
    units_max: float | None = None  # data.max_depth the model's units were made with (depth_norm=max_depth)
    model_name: str | None = None  # the config group option (pure, transfer, eigen2014), when known
    run_id: str | None = None  # the training run that logged the model
    model_id: str | None = None  # its LoggedModel
    tags: dict = field(default_factory=dict)  # that run's tags (data_identity: which frames it was scored on)


def _unknown(text: str) -> DepthbenchError:
    missing = " (no such file or folder)" if not Path(text).exists() else ""
    return DepthbenchError(
        f"SOURCE {text!r}{missing} is none of what python -m depthbench.evaluate scores: an MLflow model URI "
        f"(runs:/<run id>/model, models:/<name>@<alias>, models:/<name>/<version>, models:/<model id>), a depthbench "
        f"weights file (a run's checkpoints/final.pt, or a training checkpoint .pt), or a folder of predictions "
        f"(test_NNNNN.npy metres or 16-bit .png millimetres). Pass one of them (docs/evaluate.md).")


def _part(node, key: str):
    """``node[key]`` where ``node`` is a dict, else None: a file's config is read without trusting its shape."""
    return node.get(key) if isinstance(node, dict) else None


def _from_file(path: Path, cfg) -> Source:
    state = load_tensors(path, f"the weights file {path}", "pass a run's checkpoints/final.pt (mlflow artifacts "
                         "download -r <run id> -a checkpoints/final.pt) or a training checkpoint")
    if not isinstance(state, dict) or not isinstance(state.get("model"), dict):
        raise DepthbenchError(f"{path} is a torch file but not depthbench weights (no 'model' state dict in it): "
                              f"pass a run's checkpoints/final.pt or a training checkpoint.")
    config = state.get("config")  # final.pt carries the run's resolved config; a training checkpoint does not
    saved, data = _part(config, "model"), _part(config, "data")
    # the file's network only as one of depthbench's model options, checked before anything is imported or built
    net = saved_net(_part(saved, "net"), f"the config saved in {path}") if config else cfg.model.net
    where = (f"the config saved in {path}" if config
             else f"model={cfg.model.name} of this command (the file has no config)")
    from depthbench.runner import build  # the one instantiate with our errors unwrapped; imported late: runner is heavy

    model = check_model(build(net), net._target_)
    try:
        model.load_state_dict(state["model"])
    except RuntimeError as e:
        raise DepthbenchError(f"the weights in {path} do not fit the network of {where} "
                              f"({str(e).splitlines()[0][:200]}):"
                              f" pass model=<the option it was trained with> "
                              f"(and its model.net.* overrides).") from None
    return Source(str(path), "checkpoint", model.eval(), _part(data, "depth_norm"), _part(data, "max_depth"),
                  _part(saved, "name") or (None if config else str(cfg.model.name)))


def open_source(text: str, uri: str, cfg, trust_model_code: bool = False) -> Source:
    """The source ``text`` names, loaded (a model) or located (a folder); a DepthbenchError when it is none.
    ``trust_model_code``: an MLflow model is loaded even when pickled or carrying code (``tracking.load_model``)."""
    if text.startswith(("runs:/", "models:/")):
        model = tracking.load_model(tracking.ready_model_uri(text, uri), uri, trust_model_code)  # READY, never cut off
        origin = tracking.model_origin(text, uri)
        p = origin["params"]
        return Source(text, "mlflow_model", model, p.get("data.depth_norm"),
                      float(p["data.max_depth"]) if "data.max_depth" in p else None, p.get("model"),
                      origin["run_id"], origin["model_id"], origin["tags"])
    path = Path(text).expanduser()
    if path.is_dir():
        return Source(str(path.resolve()), "folder")
    if path.is_file() and path.suffix in (".pt", ".pth"):
        return _from_file(path, cfg)
    raise _unknown(text)


@torch.no_grad()
def predict(model, rgb: torch.Tensor, batch_size: int, grid: tuple[int, int]) -> torch.Tensor:
    """(N,1,h,w) float32 predictions of ``rgb`` (N,3,H,W uint8) in batches, on the CPU in fp32 (a torch.export
    module cannot be put in eval mode: it was exported in it)."""
    parts = [model(rgb[i : i + batch_size].float() / 255).float() for i in range(0, len(rgb), batch_size)]
    pred = torch.cat(parts)
    if tuple(pred.shape[1:]) != (1, *grid):
        raise DepthbenchError(f"the model predicts {tuple(pred.shape[1:])} per image, not (1, {grid[0]}, {grid[1]}) "
                              f"(data.output_size): evaluate it with the data.output_size it was trained with.")
    if not torch.isfinite(pred).all():
        raise DepthbenchError("the model predicts NaN or inf on some test images: its weights are broken (a diverged "
                              "run); evaluate another snapshot or run.")
    return pred

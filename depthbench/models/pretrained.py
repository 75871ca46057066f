"""ImageNet weights for the transfer stems from torchvision's published checkpoints, without torchvision.

``pretrained`` modes: ``imagenet`` (required: fail fast naming the files and where to put them),
``auto`` (ImageNet when found or fetchable, otherwise random stems with a loud warning),
``none`` (random by choice). Files are looked up in ``checkpoint_dir`` or
``$TORCH_HOME/hub/checkpoints`` and, unless ``DEPTHBENCH_OFFLINE=1``, fetched there with
``torch.hub.load_state_dict_from_url`` (which checks the hash in the file name).
Only the stem's own keys are taken from a checkpoint, all of them, each with its exact shape.
"""
from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Literal, get_args

import torch
from torch import nn

from depthbench.errors import DepthbenchError
from depthbench.safe_io import load_tensors

__all__ = ["CHECKPOINTS", "Pretrained", "load_stem", "apply_pretrained"]

log = logging.getLogger(__name__)
_URL = "https://download.pytorch.org/models/"
# stem attribute → accepted torchvision files, the first one fetched when missing
CHECKPOINTS = {"vgg": ("vgg19-dcbb9e9d.pth",), "resnet": ("resnet50-0676ba61.pth", "resnet50-11ad3fa6.pth")}
Pretrained = Literal["auto", "imagenet", "none"]  # the modes above, as TransferCNN types its pretrained
MODES = get_args(Pretrained)


def _checkpoint_dir(directory: str | None) -> Path:
    return Path(os.path.expanduser(directory)) if directory else Path(torch.hub.get_dir()) / "checkpoints"


def load_stem(stem: nn.Module, state: dict[str, torch.Tensor], source: str, expected: tuple[str, ...] = ()) -> None:
    """Copies the stem's keys from a full torchvision state dict; any missing key or other shape is an error."""
    own = stem.state_dict()
    # checkpoints saved before PyTorch 0.4.1 have no BatchNorm step counter; it does not affect the weights
    optional = [k for k in own if k.endswith("num_batches_tracked") and k not in state]
    missing = [k for k in own if k not in state and k not in optional]
    wrong = [f"{k} {tuple(state[k].shape)} (expected {tuple(own[k].shape)})"
             for k in own if k in state and state[k].shape != own[k].shape]
    if missing or wrong:
        raise DepthbenchError(
            f"{source} does not fit the {type(stem).__name__}: missing {missing[:4] or 'none'}, "
            f"wrong shapes {wrong[:4] or 'none'}. Use torchvision's own file "
            f"({', '.join(expected) or 'vgg19-dcbb9e9d.pth, resnet50-0676ba61.pth'}, from "
            "https://download.pytorch.org/models/)."
        )
    stem.load_state_dict({k: own[k] if k in optional else state[k] for k in own}, strict=True)


def _state_for(attr: str, directory: Path, may_fetch: bool) -> tuple[dict | None, str]:
    for name in CHECKPOINTS[attr]:
        path = directory / name
        if path.exists():
            return load_tensors(path, str(path), f"delete it and download it again from {_URL}{name}"), str(path)
    if may_fetch:
        name = CHECKPOINTS[attr][0]
        try:
            return torch.hub.load_state_dict_from_url(_URL + name, model_dir=str(directory), map_location="cpu",
                                                      check_hash=True, progress=False, weights_only=True), _URL + name
        except Exception as e:
            log.debug("fetching %s failed: %s", name, e)
    return None, ""


def apply_pretrained(stems: dict[str, nn.Module], mode: str, directory: str | None = None) -> str:
    """Loads ImageNet weights into ``stems`` (``{"vgg": …, "resnet": …}``) as ``mode`` asks; returns
    ``"imagenet"`` or ``"random"`` — what the run's ``backbone_weights`` tag records."""
    if mode not in MODES:
        raise DepthbenchError(f"model.net.pretrained={mode!r}: choose auto, imagenet or none.")
    if mode == "none":
        return "random"
    folder = _checkpoint_dir(directory)
    may_fetch = os.environ.get("DEPTHBENCH_OFFLINE", "") not in ("1", "true")
    found = {attr: _state_for(attr, folder, may_fetch) for attr in stems}
    absent = [CHECKPOINTS[a][0] for a, (state, _) in found.items() if state is None]
    if absent:
        message = (f"ImageNet checkpoints {', '.join(absent)} not found in {folder} and not fetchable. Put "
                   f"torchvision's files there (from {_URL}<file>) or set model.net.checkpoint_dir to their folder")
        if mode == "imagenet":
            raise DepthbenchError(message + ".")
        log.warning("%s. The stems stay RANDOM: this is not transfer learning (tag backbone_weights=random).", message)
        return "random"
    for attr, (state, source) in found.items():
        load_stem(stems[attr], state, source, CHECKPOINTS[attr])
        log.info("loaded ImageNet weights into %s from %s", attr, source)
    return "imagenet"

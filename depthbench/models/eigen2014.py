"""Model 0: Eigen, Puhrsch & Fergus (NIPS 2014), the coarse (global) and fine (local) networks.

Coarse: five convolutions (11×11/4 96 ch + 2×2 max-pool; 5×5 256 + pool; 3×3 384; 3×3 384; 3×3 256 + pool),
fc 4096 with dropout, fc 4070 = 55×74 reshaped to the map (linear). Fine: 9×9/2 63 ch + pool → 55×74,
concatenated with the coarse map (64 ch), 5×5 64, 5×5 1 (linear). ReLU after every other layer; no
BatchNorm (2014). The paper's figure states the maps (W×H) coarse1 37×27, coarse2-4 18×13, coarse5 8×6,
fine1 74×55; unpadded coarse1/fine1, "same" coarse2-4 and coarse5 padded (1, 0) reproduce them all
(docs/models.md: why, and what the symmetric reading would cost in fc6).

Both networks predict log depth, as Eigen et al.'s do; ``forward`` returns its exponential, so the
harness sees positive depth like every other model, and SILog's ln p is the network's own output.

``stage`` (``model.net.stage``) picks what is trained: ``joint`` (default) trains both networks through the
fine output; ``coarse`` trains the coarse network alone on its own output (the fine network is frozen and
unused); ``fine`` loads the coarse network from ``coarse_from`` (a previous run's ``checkpoints/final.pt``),
freezes it (eval mode: no dropout) and trains the fine network — the published two-step training, as two jobs.
"""
from __future__ import annotations

from collections import OrderedDict
from pathlib import Path
import os
from typing import Annotated, Literal, Sequence, get_args

import torch
from torch import nn

from depthbench.errors import DepthbenchError
from depthbench.safe_io import load_tensors
from depthbench.models.layers import ImageNetNormalize
from depthbench.config.ranges import Range

__all__ = ["EigenCoarseFine", "STAGES", "coarse_shapes"]

Stage = Literal["joint", "coarse", "fine"]
STAGES = get_args(Stage)
INPUT = (228, 304)   # H, W: the paper's input, and depthbench's data.input_size
OUTPUT = (55, 74)    # H, W: fc 4070 = 74×55
LOG_RANGE = 20.0     # log depth clamped to ±20 so exp gives a finite positive depth in any units


def _out(size: int, kernel: int, stride: int = 1, padding: int = 0) -> int:
    return (size + 2 * padding - kernel) // stride + 1


def coarse_shapes(coarse5_padding: Sequence[int] = (1, 0)) -> dict[str, tuple[int, int]]:
    """(H, W) after each coarse layer's pooling, for the 228×304 input (what fc6's width follows from)."""
    h, w = INPUT
    h, w = _out(h, 11, 4) // 2, _out(w, 11, 4) // 2          # coarse1: 55×74 → pool 27×37
    shapes = {"coarse1": (h, w)}
    h, w = _out(h, 5, 1, 2) // 2, _out(w, 5, 1, 2) // 2      # coarse2: same, pool 13×18
    shapes.update(coarse2=(h, w), coarse3=(h, w), coarse4=(h, w))  # coarse3-4: 3×3 same
    ph, pw = coarse5_padding
    shapes["coarse5"] = (_out(h, 3, 1, ph) // 2, _out(w, 3, 1, pw) // 2)
    return shapes


def _load_coarse(path: str) -> dict[str, torch.Tensor]:
    """The ``coarse.*`` weights of a saved model: a run's ``checkpoints/final.pt`` or a plain state dict."""
    fix = ("give model.net.coarse_from the checkpoints/final.pt of a finished model=eigen2014 run (e.g. "
           "`mlflow artifacts download -r <run id> -a checkpoints/final.pt`), or train jointly (model.net.stage=joint)")
    if not Path(path).expanduser().is_file():
        raise DepthbenchError(f"model.net.coarse_from={path} is not a file: {fix}.")
    state = load_tensors(Path(path).expanduser(), f"model.net.coarse_from={path}", fix)
    state = state.get("model", state) if isinstance(state, dict) else {}
    coarse = {k[len("coarse."):]: v for k, v in state.items() if isinstance(k, str) and k.startswith("coarse.")}
    if not coarse:
        raise DepthbenchError(f"model.net.coarse_from={path} holds no coarse.* weights: {fix}.")
    return coarse


class EigenCoarseFine(nn.Module):
    backbone_weights = "none"  # nothing pretrained (stage=fine: the coarse net is a previous run's, see coarse_from)

    def __init__(self, *, stage: Stage, coarse_from: str | None,
                 dropout: Annotated[float, Range(min=0, lt=1)],
                 coarse5_padding: Annotated[Sequence[int], Range(min=0, max=2, length=2)]) -> None:
        super().__init__()
        if stage not in STAGES:
            raise DepthbenchError(f"model.net.stage={stage}: choose one of {', '.join(STAGES)}.")
        self.stage = stage
        self.normalize = ImageNetNormalize()
        c5 = coarse_shapes(coarse5_padding)["coarse5"]
        self.coarse = nn.Sequential(OrderedDict([
            ("conv1", nn.Conv2d(3, 96, 11, stride=4)), ("relu1", nn.ReLU(inplace=True)), ("pool1", nn.MaxPool2d(2)),
            ("conv2", nn.Conv2d(96, 256, 5, padding=2)), ("relu2", nn.ReLU(inplace=True)), ("pool2", nn.MaxPool2d(2)),
            ("conv3", nn.Conv2d(256, 384, 3, padding=1)), ("relu3", nn.ReLU(inplace=True)),
            ("conv4", nn.Conv2d(384, 384, 3, padding=1)), ("relu4", nn.ReLU(inplace=True)),
            ("conv5", nn.Conv2d(384, 256, 3, padding=tuple(coarse5_padding))), ("relu5", nn.ReLU(inplace=True)),
            ("pool5", nn.MaxPool2d(2)),
            ("flatten", nn.Flatten()),
            ("fc6", nn.Linear(256 * c5[0] * c5[1], 4096)), ("relu6", nn.ReLU(inplace=True)),
            ("drop6", nn.Dropout(dropout)),
            ("fc7", nn.Linear(4096, OUTPUT[0] * OUTPUT[1])),  # log depth, linear
        ]))
        self.fine1 = nn.Sequential(OrderedDict([  # 228×304 → 110×148 → 55×74
            ("conv1", nn.Conv2d(3, 63, 9, stride=2)), ("relu1", nn.ReLU(inplace=True)), ("pool1", nn.MaxPool2d(2))]))
        self.fine = nn.Sequential(OrderedDict([  # on fine1's 63 maps + the coarse map
            ("conv3", nn.Conv2d(64, 64, 5, padding=2)), ("relu3", nn.ReLU(inplace=True)),
            ("conv4", nn.Conv2d(64, 1, 5, padding=2)),  # log depth, linear
        ]))
        if coarse_from:
            self.coarse.load_state_dict(_load_coarse(coarse_from))
        frozen = {"coarse": [self.fine1, self.fine], "fine": [self.coarse]}.get(stage, [])
        for part in frozen:
            for p in part.parameters():
                p.requires_grad_(False)

    @staticmethod
    def config_problems(net: dict, key: str) -> list[str]:
        """stage=fine trains on a frozen coarse network, which must come from a file (``net``: its keyword
        arguments, ``key``: where they are, e.g. model.net)."""
        if net["coarse_from"] is None:
            if net["stage"] != "fine":
                return []
            return [f"{key}.stage=fine but {key}.coarse_from is null: the fine network trains on a frozen coarse "
                    f"one, so first run {key}.stage=coarse, then pass its weights (e.g. {key}.coarse_from="
                    "final.pt after `mlflow artifacts download -r <that run id> -a checkpoints/final.pt`), or train "
                    f"both at once with {key}.stage=joint."]
        if os.path.isfile(os.path.expanduser(net["coarse_from"])):
            return []
        return [f"{key}.coarse_from={net['coarse_from']} is not a file: give the checkpoints/final.pt of a finished "
                f"model=eigen2014 run (`mlflow artifacts download -r <run id> -a checkpoints/final.pt`), or "
                f"{key}.coarse_from=null."]

    def train(self, mode: bool = True) -> "EigenCoarseFine":
        super().train(mode)
        if self.stage == "fine":  # the fixed coarse network predicts as it was trained to: no dropout
            self.coarse.eval()
        return self

    def forward_coarse(self, x: torch.Tensor) -> torch.Tensor:
        """ImageNet-normalised RGB → the coarse log-depth map (B, 1, 55, 74)."""
        return self.coarse(x).view(-1, 1, *OUTPUT)

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        """(B, 3, 228, 304) RGB in [0, 1] → (B, 1, 55, 74) positive depth (stage=coarse: the coarse map's)."""
        x = self.normalize(rgb)
        log_depth = self.forward_coarse(x)
        if self.stage != "coarse":
            log_depth = self.fine(torch.cat([self.fine1(x), log_depth], dim=1))
        return torch.exp(log_depth.clamp(-LOG_RANGE, LOG_RANGE))

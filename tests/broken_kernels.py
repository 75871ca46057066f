"""Tiny models whose bf16 or channels_last path is broken the ways real kernels were (a NaN gradient, noise, a
segfault, a hang), for the precision probe's path check. Importable by its child process (it runs from the repo
root)."""
import os
import signal
import time

import torch
from torch import nn

__all__ = ["BrokenPath"]


class BrokenPath(nn.Module):
    """A 1x1 conv whose output turns bad on one path: ``how`` (nan | noise: wrong gradients | segfault | hang: a
    deadlock, never returning) under ``when``
    (bf16: inside bf16 autocast | nhwc: on a channels_last input | bf16-nhwc: both)."""

    def __init__(self, how: str, when: str) -> None:
        super().__init__()
        self.how, self.when = how, when
        self.conv = nn.Conv2d(3, 1, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        bf16 = torch.is_autocast_enabled("cpu")
        nhwc = x.is_contiguous(memory_format=torch.channels_last) and not x.is_contiguous()
        broken = {"bf16": bf16, "nhwc": nhwc, "bf16-nhwc": bf16 and nhwc}[self.when]
        y = self.conv(x)
        if not broken:
            return y
        if self.how == "segfault":
            os.kill(os.getpid(), signal.SIGSEGV)
        if self.how == "hang":
            time.sleep(3600)
        if self.how == "nan":
            return y * float("nan")
        return 2 * y.detach() - y  # the same values, gradients pointing the other way (finite, cosine -1)

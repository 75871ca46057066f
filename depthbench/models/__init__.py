"""Depth models: ``pure`` (paper's Model 1) and ``transfer`` (Model 2)."""
from depthbench.models.pure import PureCNN
from depthbench.models.transfer import TransferCNN

__all__ = ["PureCNN", "TransferCNN", "count_parameters"]


def count_parameters(model) -> int:
    """Trainable and frozen ``nn.Parameter`` values (BatchNorm's running statistics are buffers, not counted)."""
    return sum(p.numel() for p in model.parameters())

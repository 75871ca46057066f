"""Layer tables generated from the models themselves: ``python -m depthbench.models.summary``.

Each row is one conv/BN/pool/fully-connected leaf layer with its output shape and parameter count, as Keras'
``model.summary()`` shows them, so the architecture in the docs is always the code's.
"""
from __future__ import annotations

import torch
from torch import nn

from depthbench.models import count_parameters

__all__ = ["layer_table", "markdown_table"]

_SHOWN = (nn.Conv2d, nn.BatchNorm2d, nn.MaxPool2d, nn.Linear)


def layer_table(model: nn.Module, input_size=(1, 3, 228, 304)) -> list[tuple[str, str, tuple[int, ...], int]]:
    """(name, type, output shape, parameters) for each shown layer, in execution order."""
    rows, hooks = [], []
    for name, module in model.named_modules():
        if isinstance(module, _SHOWN):
            def hook(m, _inp, out, name=name):
                rows.append((name, type(m).__name__, tuple(out.shape[1:]), sum(p.numel() for p in m.parameters())))
            hooks.append(module.register_forward_hook(hook))
    was_training = model.training
    model.eval()
    with torch.no_grad():
        model(torch.zeros(input_size))
    model.train(was_training)
    for h in hooks:
        h.remove()
    return rows


def markdown_table(model: nn.Module, input_size=(1, 3, 228, 304)) -> str:
    lines = ["| layer | type | output (C, H, W) | parameters |", "|---|---|---|---:|"]
    lines += [f"| `{n}` | {t} | {s} | {p:,} |" for n, t, s, p in layer_table(model, input_size)]
    lines.append(f"| **total** | | | **{count_parameters(model):,}** |")
    return "\n".join(lines)


if __name__ == "__main__":  # one table per conf/model/*.yaml, built as a run builds it
    from hydra.utils import instantiate

    from depthbench.config import CONF_DIR, compose_config
    from depthbench.report.paper import model_name

    for name in sorted(p.stem for p in (CONF_DIR / "model").glob("*.yaml")):
        title = f"{name} ({model_name(name).split(' (')[0]})" if model_name(name) != name else name
        print(f"### {title}\n\n{markdown_table(instantiate(compose_config([f'model={name}']).model.net))}\n")

"""Where Hydra finds depthbench's configs: the package's ``conf/`` (the primary config and its groups), the studies
and launcher profiles of ``sweeps/`` (groups ``experiment`` and ``launcher``), and a user's own ``./conf`` and
``./sweeps`` in the folder a command runs from (docs/install.md). Light: Hydra's plugin scan imports it at each
start."""
from __future__ import annotations

from pathlib import Path

__all__ = ["CONF_DIR", "SWEEPS_DIR", "group_dir", "extra_roots", "is_depthbench_root"]

PACKAGE = Path(__file__).resolve().parent
# conf/ and sweeps/ live at the repo's top level; a wheel ships them inside the package (setup.py's package_dir)
CONF_DIR = PACKAGE / "conf" if (PACKAGE / "conf").is_dir() else PACKAGE.parent / "conf"
SWEEPS_DIR = PACKAGE / "sweeps" if (PACKAGE / "sweeps").is_dir() else PACKAGE.parent / "sweeps"


def group_dir(group: str) -> Path:
    """The shipped folder of a config group: ``experiment`` and ``launcher`` in sweeps/, the others in conf/."""
    return (SWEEPS_DIR if (SWEEPS_DIR / group).is_dir() else CONF_DIR) / group


def is_depthbench_root(path: str) -> bool:
    """Whether a search-path entry is the package's conf/ (``@hydra.main`` and the compose API both name the folder)."""
    return not path.startswith("pkg://") and Path(path.removeprefix("file://")).resolve() == CONF_DIR


def extra_roots(cwd: Path | None = None) -> list[Path]:
    """The config roots after the package's conf/, in Hydra's order (the first to hold a name wins): the studies,
    then ``./conf`` and ``./sweeps`` of ``cwd`` where they exist. A user's file therefore adds an option (a model,
    a study, ``local/default.yaml``) but cannot replace a shipped one of the same name: give it its own name."""
    cwd = Path.cwd() if cwd is None else cwd
    roots = [SWEEPS_DIR, cwd / "conf", cwd / "sweeps"]
    seen, out = {CONF_DIR}, []
    for root in roots:
        root = root.resolve()
        if root.is_dir() and root not in seen:
            seen.add(root)
            out.append(root)
    return out

"""Local training checkpoints: one file per configuration, written atomically, read back on ``resume=true``.

The file is keyed by a digest of the resolved config without the keys that do not change what
is trained (``resume``, where checkpoints and caches live, thread count), so re-running the same
command finds it. It is a plain dict: model and optimizer state, the loop position (epoch, batch,
step), the batch-order generator and torch RNG states, and the MLflow run it belongs to: tensors and plain values
only, which is all ``files.load_tensors`` (weights only) reads back, so a file planted in its place runs nothing.

One process at a time owns a configuration: ``Checkpoints.owned()`` holds ``<name>-<digest>.lock`` beside the file for
the life of the job, so a second process of the same configuration (a double submission, a sweep re-run while the
first still runs) is refused, naming the first one's host and pid, instead of writing into its checkpoint and run.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
from contextlib import contextmanager
from pathlib import Path

import torch

from depthbench.errors import DepthbenchError
from depthbench.lockfile import Held, hold
from depthbench.safe_io import atomic_write, load_tensors, probe_writable, remove_strays
from depthbench.tracking import sqlite_path

__all__ = ["config_digest", "checkpoint_dir", "Checkpoints"]

log = logging.getLogger(__name__)
# keys that say where things go or how fast, not what is trained: a resumed run may change them
NOT_TRAINING = ("resume", "trainer.checkpoint_every", "trainer.checkpoint_dir", "trainer.threads",
                "trainer.cache_dir", "trainer.feature_cache_gb", "data.source.cache_dir", "report")


def config_digest(resolved: dict, uri: str) -> str:
    """12 hex digits of the training config plus the store (a run id only means something in its store)."""
    data = json.loads(json.dumps(resolved, default=str))
    for key in NOT_TRAINING:
        *parents, last = key.split(".")
        node = data
        for p in parents:
            node = node.get(p, {}) if isinstance(node, dict) else {}
        if isinstance(node, dict):
            node.pop(last, None)
    text = json.dumps({"config": data, "uri": uri}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def checkpoint_dir(trainer_cfg, uri: str) -> Path:
    """``trainer.checkpoint_dir``, or ``checkpoints/`` beside a SQLite store (the launch dir for a server)."""
    if trainer_cfg.checkpoint_dir:
        return Path(os.path.expanduser(str(trainer_cfg.checkpoint_dir))).resolve()
    if (db := sqlite_path(uri)) is not None:
        return db.parent / "checkpoints"
    return Path("checkpoints").resolve()


class Checkpoints:
    """The checkpoint file of one configuration: ``save`` replaces it atomically, ``load`` checks it."""

    def __init__(self, folder: Path, name: str, digest: str) -> None:
        self.folder, self.digest = folder, digest
        self.path = folder / f"{name}-{digest}.pt"
        self.lock = folder / f"{name}-{digest}.lock"

    @contextmanager
    def owned(self):
        """This configuration's lock for the block (the job's life), or a DepthbenchError naming the process that
        has it. The kernel drops the lock when its holder dies, ``kill -9`` included, so a rerun after a kill is
        never refused."""
        try:
            with hold(self.lock):
                yield
        except Held as e:
            who = e.holder
            owner = (f"process {who.get('pid')} on host {who.get('host')} (since {who.get('since')})" if who else
                     "another process (it has not written its host and pid yet)")
            raise DepthbenchError(
                f"this configuration ({self.path.stem}) is being run by {owner}, which holds {self.lock}: two "
                f"processes of one configuration would write into one checkpoint and one MLflow run. Wait for it to "
                f"end (then resume=true continues or reports its run), or stop it first (kill {who.get('pid', 'PID')}"
                f" on {who.get('host', 'its host')}); a config that differs (another trainer.seed) runs beside it."
            ) from None

    def check_writable(self) -> None:
        """Fails before any training when the folder cannot take a checkpoint; removes the temp files of saves that a
        kill cut short (``safe_io.remove_strays``), so that they do not pile up for good."""
        try:
            probe_writable(self.folder)
        except OSError as e:
            raise DepthbenchError(
                f"cannot write checkpoints to {self.folder} ({e.strerror or e}): make it writable, or point "
                f"trainer.checkpoint_dir=<a writable folder> elsewhere (null puts them beside the SQLite store)."
            ) from None
        for stray in remove_strays(self.folder):
            log.info("removed %s, left by a save that was killed", stray)

    def exists(self) -> bool:
        return self.path.exists()

    def save(self, state: dict) -> None:
        """``safe_io.atomic_write``: a kill at any moment leaves the old file or the new one, never half."""
        atomic_write(self.path, lambda f: torch.save({**state, "digest": self.digest}, f),
                     "point trainer.checkpoint_dir=<a folder on a disk with room> elsewhere")
        log.info("checkpoint at epoch %d step %d: %s", state["loop"]["epoch"], state["loop"]["step"], self.path)

    def load(self) -> dict:
        fix = f"delete it (rm {self.path}) to start again, or run with resume=false (which replaces it)"
        state = load_tensors(self.path, f"the checkpoint {self.path}", fix)
        if not isinstance(state, dict) or state.get("digest") != self.digest or "loop" not in state:
            raise DepthbenchError(f"the checkpoint {self.path} is not one of this configuration's: {fix}.")
        return state

    def remove(self) -> None:
        self.path.unlink(missing_ok=True)

"""Credentials never recorded: ``redact`` cuts the user info out of every URL in a value, ``redact_files`` out of
files on disk. Light (no MLflow, no torch), so a job can clean Hydra's files before anything else runs."""
from __future__ import annotations

import re
from pathlib import Path

__all__ = ["redact", "redact_files"]

_USERINFO = re.compile(r"(?<=://)[^/\s'\"]*@")  # the user info of a URL: scheme://user:secret@host


def redact(value):
    """``value`` with the user info cut out of every URL in it (``http://user:secret@host:5000`` → ``http://host:5000``;
    strings inside dicts and lists too): what depthbench writes wherever a URI can land — params, tags, the logged
    config, Hydra's files, checkpoints, reports, log lines, error messages. The cut URI is also what the client uses
    (its credentials come from the environment), so a record and the store it names agree."""
    if isinstance(value, str):
        return _USERINFO.sub("", value)
    if isinstance(value, dict):
        return {k: redact(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(redact(v) for v in value)
    return value


def redact_files(paths) -> None:
    """Rewrites, in place, each text file under ``paths`` (files or folders) whose text ``redact`` changes: Hydra has
    written the command line's overrides (a ``tracking.uri`` with a password in it) into ``.hydra/`` before any of
    depthbench runs."""
    for path in map(Path, paths):
        for f in ([path] if path.is_file() else sorted(path.rglob("*")) if path.is_dir() else []):
            try:
                text = f.read_text(encoding="utf-8")
            except (OSError, UnicodeDecodeError):
                continue
            if (clean := redact(text)) != text:
                f.write_text(clean, encoding="utf-8")

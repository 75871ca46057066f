"""Credentials never recorded: ``redact`` cuts the user info out of every URL in a value, ``redact_files`` out of
files on disk, ``credentials_to_env`` moves a tracking URI's credentials to where MLflow's client reads them, and
``command_line_without_credentials`` does so for ``tracking.uri=`` on the command line before Hydra reads it. Light
(no MLflow, no torch), so that all of it runs before anything else does."""
from __future__ import annotations

import os
import re
from pathlib import Path
from urllib.parse import unquote, urlsplit

from depthbench.errors import DepthbenchError

__all__ = ["CREDENTIAL_ENV", "MOVED_WARNING", "redact", "redact_files", "credentials_to_env",
           "command_line_without_credentials"]

_USERINFO = re.compile(r"(?<=://)[^/\s'\"]*@")  # the user info of a URL: scheme://user:secret@host
# where MLflow's client reads a server's credentials; the only place depthbench takes them from
CREDENTIAL_ENV = ("MLFLOW_TRACKING_USERNAME", "MLFLOW_TRACKING_PASSWORD")
MOVED_WARNING = ("the tracking URI carried credentials: they are used from MLFLOW_TRACKING_USERNAME / "
                 "MLFLOW_TRACKING_PASSWORD and every record names the store as {uri}. Set those variables and drop "
                 "them from the URI (a URI is kept in shell history, shown by ps and written into Hydra's files).")
_URI_OVERRIDE = re.compile(r"^(\+{0,2}tracking\.uri=)(.*)$", re.S)  # Hydra's override of it, added or forced too
_HTTP_URL = re.compile(r"https?://[^\s,'\"]+")


def redact(value):
    """``value`` with the user info cut out of every URL in it
    (``http://user:secret@host:5000`` → ``http://host:5000``;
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


def credentials_to_env(uri: str) -> str:
    """``uri`` without its user info; credentials found in it move to the environment variables MLflow's client
    reads, so the client still authenticates while nothing depthbench records holds them. Accepted rather than
    refused because MLflow's own client accepts such a URI and cluster job scripts export one: refusing would break
    them, redacting closes the leak. A user name or password that differs from one already in the environment is
    refused (which one would the client use?)."""
    parts = urlsplit(uri)
    if parts.scheme not in ("http", "https") or "@" not in parts.netloc:
        return uri
    clean = redact(uri)
    for name, value in zip(CREDENTIAL_ENV, (parts.username, parts.password)):
        if value is None:
            continue
        value = unquote(value)
        if (os.environ.get(name) or value) != value:  # an empty variable is unset, as MLflow's client takes it
            raise DepthbenchError(
                f"the tracking URI {clean} carries a user name or password in it that differs from ${name}: give the "
                f"credentials once, in MLFLOW_TRACKING_USERNAME and MLFLOW_TRACKING_PASSWORD, and the URI without "
                f"them ({clean}).")
        os.environ[name] = value
    if os.environ.get("MLFLOW_TRACKING_URI") == uri:  # what subprocesses and MLflow's fluent calls inherit
        os.environ["MLFLOW_TRACKING_URI"] = clean
    return clean


def command_line_without_credentials(args: list[str]) -> tuple[list[str], str | None]:
    """``args`` (a ``python -m depthbench`` command line) with the credentials of a ``tracking.uri=`` override, and
    of ``$MLFLOW_TRACKING_URI``, moved to the environment (``credentials_to_env``), and ``MOVED_WARNING`` when any
    were. Run before Hydra parses the command line: Hydra writes the overrides into ``.hydra/`` and
    ``multirun.yaml``, logs each job's, and a launcher ships them to its jobs (submitit pickles them, with the
    whole config, into ``.submitit/``); none of that sees a password it was never given. The jobs inherit the
    environment, so they still authenticate."""
    moved = None

    def clean(url: str) -> str:
        nonlocal moved
        without = credentials_to_env(url)
        if without != url:
            moved = MOVED_WARNING.format(uri=without)
        return without

    if os.environ.get("MLFLOW_TRACKING_URI"):
        clean(os.environ["MLFLOW_TRACKING_URI"])
    out = []
    for arg in args:
        override = _URI_OVERRIDE.match(arg)
        out.append(override[1] + _HTTP_URL.sub(lambda m: clean(m[0]), override[2]) if override else arg)
    return out, moved

"""``python -m depthbench.tracking.server``: a team's MLflow tracking server that lets in only its team
(docs/team-server.md).

    python -m depthbench.tracking.server --backend-store-uri postgresql+psycopg2://mlflow@db.lan/mlflow \\
        --artifacts-destination /srv/mlflow/artifacts --host 10.0.0.5        # a team's server
    python -m depthbench.tracking.server                                      # a try-out: SQLite, 127.0.0.1:5000
    python -m depthbench.tracking.server grant --experiment depthbench --owners alice --readers bob,carol

``start`` (the default) runs ``mlflow server --app-name basic-auth``: every request needs a user and password, the
admin's password is never MLflow's old default, the Flask secret key is set, artifacts are proxied (clients need no
access to the artifact store), and the server listens on loopback unless ``--host`` says otherwise. ``--no-auth``
is for a try-out on loopback only. Secrets (the admin password, the secret key) come from the environment
(``MLFLOW_AUTH_ADMIN_PASSWORD``, ``MLFLOW_FLASK_SERVER_SECRET_KEY``) or are generated once into 0600 files of
``--state-dir``; they are never printed, logged or put on a command line (``ps`` shows every command line).

``grant`` (run by the admin: ``MLFLOW_TRACKING_USERNAME=admin MLFLOW_TRACKING_PASSWORD=…``) creates the study's
experiment and the users it names (each new user's password goes to a 0600 file), and gives EDIT on the experiment
to its owners and READ to its readers, through MLflow's own permission API.

The MLflow calls here are the server's administration (the auth app's client), not a job's: those stay in
``tracking.py``.
"""
from __future__ import annotations

import argparse
import ipaddress
import logging
import os
import secrets
import signal
import subprocess
import sys
import time
from pathlib import Path

import requests

from depthbench import command
from depthbench.errors import DepthbenchError

__all__ = ["main", "parse_args", "start_command", "allowed_hosts", "grant", "is_loopback", "LEGACY_ADMIN_PASSWORD"]

log = logging.getLogger("depthbench.server")
LEGACY_ADMIN_PASSWORD = "password1234"  # what MLflow's basic_auth.ini shipped before 3.x; must never work here
PERMISSIONS = ("NO_PERMISSIONS", "READ", "EDIT", "MANAGE")
LOOPBACK_HOSTS = ("localhost", "localhost:*", "127.0.0.1", "127.0.0.1:*", "[::1]", "[[]::1]:*")  # MLflow's own patterns


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name: it may resolve anywhere
        return False


def _secret(file: Path, env: str | None = None, nbytes: int = 24) -> str:
    """``$env`` when set, else the 0600 ``file``'s content, made once with a random value."""
    if env and os.environ.get(env):
        return os.environ[env]
    if file.exists():
        return file.read_text().strip()
    file.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    fd = os.open(file, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    value = secrets.token_urlsafe(nbytes)
    with os.fdopen(fd, "w") as f:
        f.write(value + "\n")
    return value


def allowed_hosts(names: str) -> str:
    """``--allowed-hosts`` as MLflow gets it: each name given, on any port too (``name:*``; a TLS proxy forwards the
    bare name, a client of the port itself sends ``name:5000``), and loopback, which a list of one's own would drop."""
    given = [n.strip() for n in names.split(",") if n.strip()]
    out = [*given, *(f"{n}:*" for n in given if ":" not in n and "*" not in n), *LOOPBACK_HOSTS]
    return ",".join(dict.fromkeys(out))


def start_command(args: argparse.Namespace) -> tuple[list[str], dict[str, str]]:
    """The ``mlflow server`` command line and environment the recipe runs (secrets only in the environment)."""
    state = Path(args.state_dir).resolve()
    state.mkdir(parents=True, exist_ok=True)
    os.chmod(state, 0o700)
    if not is_loopback(args.host) and args.no_auth:
        raise DepthbenchError(
            f"--host {args.host} is not a loopback address and --no-auth is set: anyone who can reach the port could "
            f"read, overwrite or delete every run. Drop --no-auth (the default: basic auth), or listen on 127.0.0.1.")
    backend = args.backend_store_uri or f"sqlite:///{state / 'mlflow.db'}"
    if backend.startswith("sqlite:") and not is_loopback(args.host):
        log.warning("a SQLite backend is a try-out: a team's server needs --backend-store-uri postgresql+psycopg2://…")
    env = {**os.environ, "MLFLOW_BACKEND_STORE_URI": backend,  # by environment: a PostgreSQL password stays out of ps
           "MLFLOW_ARTIFACTS_DESTINATION": str(args.artifacts_destination or state / "artifacts"),
           "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false", "MLFLOW_DISABLE_TELEMETRY": "true"}
    argv = [sys.executable, "-m", "mlflow", "server", "--host", args.host, "--port", str(args.port),
            "--workers", str(args.workers)]
    if not args.no_auth:
        ini = state / "basic_auth.ini"
        auth_db = args.auth_database_uri or f"sqlite:///{state / 'basic_auth.db'}"
        ini.write_text("[mlflow]\n"  # no secret in it: the admin password goes by environment
                       f"default_permission = {args.default_permission}\n"
                       f"database_uri = {auth_db}\n"
                       f"admin_username = {args.admin_username}\n"
                       # a checked password is trusted this long: each check is PBKDF2, ~0.25 s of a core per request
                       f"auth_cache_ttl_seconds = {args.auth_cache_seconds}\n"
                       "authorization_function = mlflow.server.auth:authenticate_request_basic_auth\n")
        os.chmod(ini, 0o600)
        password = _secret(state / "admin_password", "MLFLOW_AUTH_ADMIN_PASSWORD")
        if password == LEGACY_ADMIN_PASSWORD or len(password) < 12:
            raise DepthbenchError("MLFLOW_AUTH_ADMIN_PASSWORD is MLflow's old default or shorter than 12 characters: "
                                  "set a strong one, or unset it and the recipe makes one in --state-dir.")
        env.update(MLFLOW_AUTH_CONFIG_PATH=str(ini), MLFLOW_AUTH_ADMIN_PASSWORD=password,
                   MLFLOW_FLASK_SERVER_SECRET_KEY=_secret(state / "secret_key", "MLFLOW_FLASK_SERVER_SECRET_KEY"))
        argv += ["--app-name", "basic-auth"]
    # MLflow 3 answers only Host headers it allows (localhost and private IPs by default) and browser origins it allows
    # (localhost): a server reached by a DNS name, or through a TLS proxy that forwards the name, needs both named
    if args.allowed_hosts:  # a list replaces MLflow's defaults: loopback stays allowed (jobs here, the lock check)
        argv += ["--allowed-hosts", allowed_hosts(args.allowed_hosts)]
    if args.cors_allowed_origins:
        argv += ["--cors-allowed-origins", args.cors_allowed_origins]
    if not is_loopback(args.host) and not args.allowed_hosts:
        log.warning("--host %s without --allowed-hosts: MLflow refuses requests that reach it by a DNS name (or "
                    "through a proxy): add --allowed-hosts mlflow.example.org --cors-allowed-origins "
                    "https://mlflow.example.org", args.host)
    return argv, env


def _wait_ready(url: str, proc: subprocess.Popen, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise DepthbenchError(f"mlflow server exited with status {proc.returncode} before answering (its output "
                                  f"above says why: a port in use, a backend it cannot reach).")
        try:
            if requests.get(f"{url}/health", timeout=2).ok:
                return
        except requests.RequestException:
            pass
        time.sleep(0.5)
    raise DepthbenchError(f"mlflow server did not answer on {url} within {timeout:.0f} s.")


def _check_locked(url: str, admin: str) -> None:
    """The server the recipe started refuses an anonymous request and the old default admin password."""
    probe = f"{url}/api/2.0/mlflow/experiments/search?max_results=1"
    for auth in (None, (admin, LEGACY_ADMIN_PASSWORD)):
        status = requests.get(probe, auth=auth, timeout=10).status_code
        if status != 401:
            raise DepthbenchError(f"the server on {url} answered {status} to a request "
                                  f"{'without credentials' if auth is None else 'with the old default admin password'}"
                                  f": it is not locked, so it is stopped. Check --state-dir's basic_auth.ini.")


def start(args: argparse.Namespace) -> int:
    argv, env = start_command(args)
    host = f"[{args.host}]" if ":" in args.host else args.host
    url = f"http://{'127.0.0.1' if args.host in ('0.0.0.0', '::') else host}:{args.port}"
    proc = subprocess.Popen(argv, env=env)

    def stop(signum, frame):  # the recipe's own SIGTERM/Ctrl-C stops the server it started
        proc.terminate()

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    try:
        _wait_ready(url, proc, args.ready_timeout)
        if not args.no_auth:
            _check_locked(url, args.admin_username)
    except DepthbenchError:
        proc.terminate()
        proc.wait(30)
        raise
    state = Path(args.state_dir).resolve()
    where = ("MLFLOW_AUTH_ADMIN_PASSWORD" if os.environ.get("MLFLOW_AUTH_ADMIN_PASSWORD")
             else f"{state / 'admin_password'} (mode 0600)")
    print(f"depthbench.tracking.server: MLflow on {url} (basic auth: "
          f"{'off, loopback try-out' if args.no_auth else 'on'}); "
          + ("" if args.no_auth else f"admin user {args.admin_username!r}, password in {where}. Give each member an "
             f"account and a study: python -m depthbench.tracking.server grant --tracking-uri {url} --experiment NAME "
             f"--owners A --readers B,C"), flush=True)
    return proc.wait()


def grant(uri: str, experiment: str, owners: list[str], readers: list[str], passwords_dir: Path) -> dict[str, str]:
    """``tracking.access.grant``: EDIT on ``experiment`` to ``owners``, READ to ``readers``; a user made here gets a
    password in ``passwords_dir/<user>`` (0600). Returns {user: permission}."""
    from depthbench.tracking import access

    def new_password(user: str) -> str:
        file = Path(passwords_dir) / user
        password = _secret(file)
        print(f"creating user {user!r}; password in {file} (mode 0600): hand it over, then delete the file")
        return password

    return access.grant(uri, experiment, owners, readers, new_password)


def _users(text: str) -> list[str]:
    return [u for u in (text or "").split(",") if u.strip()]


def with_command(argv: list[str]) -> list[str]:
    """``start`` is the command when none is named."""
    return argv if argv and argv[0] in ("start", "grant", "-h", "--help") else ["start", *argv]


def parse_args(argv: list[str]) -> argparse.Namespace:
    """``start`` (the default when no command is named) or ``grant`` with its options."""
    return parser().parse_args(with_command(argv))


def parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m depthbench.tracking.server", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    s = sub.add_parser("start", help="start the team server (the default)")
    s.add_argument("--backend-store-uri", help="postgresql+psycopg2://user@host/db (its password in PGPASSWORD or "
                                               "~/.pgpass); default: a SQLite try-out in --state-dir")
    s.add_argument("--artifacts-destination", help="where the server keeps artifacts (default: <state-dir>/artifacts)")
    s.add_argument("--state-dir", default="mlflow-server", help="auth config, auth database, secrets (mode 0700)")
    s.add_argument("--auth-database-uri", help="the auth app's own database (default: SQLite in --state-dir)")
    s.add_argument("--default-permission", default="NO_PERMISSIONS", choices=PERMISSIONS,
                   help="what a user may do on experiments nobody granted them (default: nothing)")
    s.add_argument("--admin-username", default="admin")
    s.add_argument("--auth-cache-seconds", type=int, default=60,
                   help="how long a checked password is trusted (0: check every request, ~0.25 s of CPU each); a "
                        "changed or deleted password may still work this long on the server's other workers")
    s.add_argument("--host", default="127.0.0.1", help="listen address (default: loopback only)")
    s.add_argument("--port", type=int, default=5000)
    s.add_argument("--workers", type=int, default=2)
    s.add_argument("--ready-timeout", type=float, default=120.0)
    s.add_argument("--no-auth", action="store_true", help="no basic auth: a try-out, refused off loopback")
    s.add_argument("--allowed-hosts", help="comma-separated Host headers MLflow answers (its default: localhost, "
                                           "private IPs): the server's DNS name, e.g. mlflow.example.org; loopback "
                                           "stays allowed (docs/team-server.md)")
    s.add_argument("--cors-allowed-origins", help="comma-separated browser origins allowed to call the API, e.g. "
                                                  "https://mlflow.example.org (the UI's address behind a TLS proxy)")
    g = sub.add_parser("grant", help="create users and give a study's experiment EDIT (owners) / READ (readers)")
    g.add_argument("--tracking-uri", help="the server (default: $MLFLOW_TRACKING_URI)")
    g.add_argument("--experiment", required=True, help="the study's MLflow experiment (tracking.experiment)")
    g.add_argument("--owners", default="", help="comma-separated users given EDIT")
    g.add_argument("--readers", default="", help="comma-separated users given READ")
    g.add_argument("--passwords-dir", default="mlflow-server/users", help="new users' passwords, one 0600 file each")
    return parser


def main(argv: list[str] | None = None) -> int:
    return command.run(parser(), _serve, with_command(sys.argv[1:] if argv is None else argv))


def _serve(args) -> int | None:
    if args.command == "start":
        return start(args)
    from depthbench.tracking import resolve_uri

    uri = resolve_uri(args.tracking_uri)
    if not uri.startswith(("http://", "https://")):
        raise DepthbenchError("grant needs the server: pass --tracking-uri http://host:port (or set "
                              "MLFLOW_TRACKING_URI).")
    for user, permission in grant(uri, args.experiment, _users(args.owners), _users(args.readers),
                                  Path(args.passwords_dir)).items():
        print(f"{user}: {permission} on experiment {args.experiment!r}")

if __name__ == "__main__":
    sys.exit(main())

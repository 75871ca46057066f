"""Real servers for the tests, on 127.0.0.1 only, each stopped by its fixture or context even on failure.

- ``postgres_cluster`` (session): a throwaway PostgreSQL cluster (``initdb`` in a temp dir, a free
  loopback port, its unix socket in that dir); ``postgres`` is its database's SQLAlchemy URI and
  ``postgres_db`` a fresh database per test.
- ``mlflow_server(backend_uri, artifacts_dir)``: a light ``mlflow server`` with proxied artifacts
  (``--artifacts-destination``: clients read and write them as ``mlflow-artifacts:``, no shared disk).

A missing engine binary skips on a developer machine and fails when ``$CI`` is set (CI installs them).
"""
from __future__ import annotations

import glob
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import pytest

__all__ = ["free_port", "wait_for", "engine_missing", "Postgres", "postgres_cluster", "postgres", "postgres_db",
           "MlflowServer", "start_mlflow_server", "stop_server", "mlflow_server"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(predicate, timeout=120, what="condition"):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def engine_missing(why: str):
    """Skip on a developer machine; fail in CI, where a skip would hide a check that never ran."""
    if os.environ.get("CI"):
        pytest.fail(f"{why} (CI installs it: .ci/run)")
    pytest.skip(why)


# ---------------------------------------------------------------- PostgreSQL

def _pg_bindir() -> Path | None:
    """$PG_BINDIR, else Debian's newest /usr/lib/postgresql/<v>/bin, else wherever ``initdb`` is on PATH."""
    candidates = [os.environ.get("PG_BINDIR")] + sorted(glob.glob("/usr/lib/postgresql/*/bin"),
                                                        key=lambda p: int(Path(p).parent.name), reverse=True)
    if shutil.which("initdb"):
        candidates.append(str(Path(shutil.which("initdb")).parent))
    return next((Path(c) for c in candidates if c and (Path(c) / "initdb").is_file()), None)


@dataclass
class Postgres:
    """A running cluster: superuser ``postgres``, trust auth, reachable only on 127.0.0.1:``port``."""
    bindir: Path
    root: Path
    port: int
    as_user: tuple[str, ...]  # root runs the binaries as the postgres user (PostgreSQL refuses root)

    def uri(self, db: str = "mlflow") -> str:
        return f"postgresql+psycopg2://postgres@127.0.0.1:{self.port}/{db}"

    def create_database(self, name: str) -> str:
        """A new empty database; returns its URI."""
        import psycopg2

        conn = psycopg2.connect(host="127.0.0.1", port=self.port, user="postgres", dbname="postgres")
        try:
            conn.autocommit = True  # CREATE/DROP DATABASE cannot run in a transaction
            with conn.cursor() as cur:
                cur.execute(f'CREATE DATABASE "{name}"')
        finally:
            conn.close()
        return self.uri(name)

    def drop_database(self, name: str) -> None:
        """Drops it even while an MLflow server holds connections (PostgreSQL 13+: WITH (FORCE))."""
        import psycopg2

        conn = psycopg2.connect(host="127.0.0.1", port=self.port, user="postgres", dbname="postgres")
        try:
            conn.autocommit = True
            with conn.cursor() as cur:
                cur.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
        finally:
            conn.close()

    def pg_ctl(self, *args: str) -> subprocess.CompletedProcess:
        return subprocess.run([*self.as_user, str(self.bindir / "pg_ctl"), "-D", str(self.root / "data"), *args],
                              capture_output=True, text=True, timeout=60)


def _start_postgres() -> Postgres:
    bindir = _pg_bindir()
    if bindir is None:
        engine_missing("PostgreSQL's initdb is not installed (Debian: apt-get install postgresql)")
    as_user: tuple[str, ...] = ()
    root = Path(tempfile.mkdtemp(prefix="depthbench-pg-"))  # under /tmp: pytest's own tmp dirs are root-only (0700)
    if os.geteuid() == 0:
        if not shutil.which("runuser"):
            engine_missing("running as root without runuser: PostgreSQL refuses to run as root")
        as_user = ("runuser", "-u", "postgres", "--")
        shutil.chown(root, "postgres", "postgres")
    pg = Postgres(bindir, root, free_port(), as_user)
    init = subprocess.run([*as_user, str(bindir / "initdb"), "-D", str(root / "data"), "-U", "postgres",
                           "--auth=trust", "--no-sync", "-E", "UTF8"], capture_output=True, text=True, timeout=120)
    if init.returncode != 0:
        shutil.rmtree(root, ignore_errors=True)
        raise AssertionError(f"initdb failed: {init.stdout}{init.stderr}")
    # a throwaway cluster: durability off (fsync) buys speed; loopback TCP, socket in its own dir
    opts = (f"-c listen_addresses=127.0.0.1 -p {pg.port} -c unix_socket_directories={root} -c fsync=off "
            f"-c synchronous_commit=off -c full_page_writes=off")
    started = pg.pg_ctl("-w", "-t", "60", "-l", str(root / "postgres.log"), "-o", opts, "start")
    if started.returncode != 0:
        log = (root / "postgres.log").read_text() if (root / "postgres.log").exists() else ""
        pg.pg_ctl("stop", "-m", "immediate")
        shutil.rmtree(root, ignore_errors=True)
        raise AssertionError(f"PostgreSQL did not start: {started.stdout}{started.stderr}{log[-2000:]}")
    return pg


@pytest.fixture(scope="session")
def postgres_cluster():
    pg = _start_postgres()
    try:
        pg.create_database("mlflow")
        yield pg
    finally:
        pg.pg_ctl("stop", "-m", "immediate")
        shutil.rmtree(pg.root, ignore_errors=True)


@pytest.fixture(scope="session")
def postgres(postgres_cluster) -> str:
    """The session's database ``mlflow``: a SQLAlchemy URI
    (``postgresql+psycopg2://postgres@127.0.0.1:<port>/mlflow``)."""
    return postgres_cluster.uri("mlflow")


@pytest.fixture
def postgres_db(postgres_cluster, request) -> str:
    """A fresh database for this test, dropped after it."""
    name = f"t_{abs(hash(request.node.nodeid)) % 10**10}_{os.getpid()}"
    uri = postgres_cluster.create_database(name)
    try:
        yield uri
    finally:
        postgres_cluster.drop_database(name)


# ---------------------------------------------------------------- MLflow server

@dataclass
class MlflowServer:
    url: str
    port: int
    proc: subprocess.Popen
    log: Path


def _answers(url: str) -> bool:
    try:
        return urllib.request.urlopen(f"{url}/health", timeout=1).status == 200
    except urllib.error.HTTPError as e:  # it answers, behind auth (basic-auth app): up
        return e.code < 500
    except OSError:
        return False


def start_mlflow_server(backend_uri: str, artifacts_dir, port: int | None = None, extra_args=(), env=None,
                        log: Path | None = None) -> MlflowServer:
    """A light MLflow server (one worker, no job runner: see ECOSYSTEM.md) on 127.0.0.1 with proxied
    artifacts in ``artifacts_dir``; returns once ``/health`` answers. Its output goes to ``log``
    (default: beside ``artifacts_dir``) and is quoted when it fails to start."""
    port = port or free_port()
    artifacts_dir = Path(artifacts_dir)
    log = log or artifacts_dir.parent / f"mlflow-server-{port}.log"
    full_env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false", "MLFLOW_DISABLE_TELEMETRY": "true",
                **(env or {})}
    full_env.pop("MLFLOW_TRACKING_URI", None)
    with open(log, "ab") as out:
        proc = subprocess.Popen([sys.executable, "-m", "mlflow", "server", "--backend-store-uri", backend_uri,
                                 "--artifacts-destination", str(artifacts_dir), "--host", "127.0.0.1",
                                 "--port", str(port), "--workers", "1", *extra_args],
                                env=full_env, start_new_session=True, stdout=out, stderr=subprocess.STDOUT)
    server = MlflowServer(f"http://127.0.0.1:{port}", port, proc, log)
    try:
        wait_for(lambda: _answers(server.url) or proc.poll() is not None, timeout=90, what="the MLflow server")
    except AssertionError:
        stop_server(server)
        raise
    if proc.poll() is not None:
        raise AssertionError(f"mlflow server exited with {proc.returncode}:\n{log.read_text()[-3000:]}")
    return server


def stop_server(server: MlflowServer, sig=signal.SIGTERM) -> None:
    """Stops its whole process group (the server and its worker); SIGKILL after 10 s, or at once when asked."""
    if server.proc.poll() is None:
        try:
            os.killpg(server.proc.pid, sig)
            server.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(server.proc.pid, signal.SIGKILL)
            server.proc.wait()
        except ProcessLookupError:
            pass
    try:  # a worker may outlive a leader killed first
        os.killpg(server.proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass


@contextmanager
def mlflow_server(backend_uri: str, artifacts_dir, extra_args=(), env=None, port: int | None = None):
    """``with mlflow_server(uri, dir) as s:`` → an :class:`MlflowServer` (``s.url``), stopped at the end."""
    server = start_mlflow_server(backend_uri, artifacts_dir, port=port, extra_args=extra_args, env=env)
    try:
        yield server
    finally:
        stop_server(server)

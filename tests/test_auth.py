"""A team server that lets in only its team (issue 16): a real ``mlflow server --app-name basic-auth`` on 127.0.0.1,
configured by ``depthbench.tracking.server`` on a real PostgreSQL, users and permissions made by its ``grant``.

alice owns the study (EDIT), bob reads it (READ). alice's sweep lands whole; bob builds its report but cannot log
to it, nor start a sweep in it; a wrong password is named in seconds; no password (given in the environment and in a
URI) is left in the store, the artifacts, the report, Hydra's files or the jobs' logs.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import psycopg2
import pytest
import requests
from mlflow.tracking import MlflowClient

from depthbench.tracking import server as recipe
from depthbench import tracking
from depthbench.errors import DepthbenchError
from tests.conftest import TINY
from tests.servers import free_port, start_mlflow_server, stop_server, wait_for
from tests.helpers import ONE_EPOCH, assert_report_lists, assert_steps_once

LOSSES = ["rmse", "rmsle"]
JOB = [*TINY, ONE_EPOCH[0], "trainer.threads=1", "tracking=server"]  # one epoch, 2 steps, its snapshot kept
CREDENTIALS = ("MLFLOW_TRACKING_USERNAME", "MLFLOW_TRACKING_PASSWORD", "MLFLOW_TRACKING_TOKEN", "MLFLOW_TRACKING_URI")


def _env(cache, **extra) -> dict[str, str]:
    """The environment of a user's process: no credential inherited from the test's own."""
    env = {k: v for k, v in os.environ.items() if k not in CREDENTIALS and k != tracking.PARENT_ENV}
    return {**env, "DEPTHBENCH_CACHE": str(cache), "TQDM_DISABLE": "1", "MLFLOW_DISABLE_TELEMETRY": "true",
            "MLFLOW_HTTP_REQUEST_TIMEOUT": "60", **extra}  # one server worker on 2 busy cores: the report's reads queue


def _run(args, cwd, env, timeout=900) -> tuple[int, str, float]:
    tic = time.monotonic()
    p = subprocess.run([sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    return p.returncode, p.stdout + p.stderr, time.monotonic() - tic


def _as(user: str, password: str):
    """Credentials of ``user`` in this process' environment (MLflow's client reads them per request)."""
    for k in CREDENTIALS:
        os.environ.pop(k, None)
    os.environ.update(MLFLOW_TRACKING_USERNAME=user, MLFLOW_TRACKING_PASSWORD=password)


def _recipe_args(state: Path, **kw) -> list[str]:
    return ["start", "--state-dir", str(state), *[x for k, v in kw.items() for x in (f"--{k.replace('_', '-')}", v)]]


class Team:
    def __init__(self, url, state, passwords, db_uri, artifacts):
        self.url, self.state, self.passwords, self.db_uri, self.artifacts = url, state, passwords, db_uri, artifacts

    def password(self, user: str) -> str:
        return (self.state / "admin_password" if user == "admin" else self.passwords / user).read_text().strip()

    def client(self, user: str) -> MlflowClient:
        _as(user, self.password(user))
        return MlflowClient(self.url)

    def runs(self):
        client = self.client("admin")
        return client.search_runs([client.get_experiment_by_name("depthbench").experiment_id])


@pytest.fixture(scope="module")
def team(postgres_cluster, tmp_path_factory):
    """The recipe's configuration (auth ini, admin password, secret key: ``recipe.start_command``) run by the shared
    starter on its own PostgreSQL database; alice EDIT and bob READ on experiment ``depthbench`` by ``grant``."""
    root = tmp_path_factory.mktemp("team")
    db = postgres_cluster.create_database("team_auth")
    state, artifacts = root / "state", root / "artifacts"
    _, env = recipe.start_command(recipe.parse_args(_recipe_args(state, backend_store_uri=db)))
    extra = {k: env[k] for k in ("MLFLOW_AUTH_CONFIG_PATH", "MLFLOW_AUTH_ADMIN_PASSWORD",
                                 "MLFLOW_FLASK_SERVER_SECRET_KEY")}
    server = start_mlflow_server(db, artifacts, extra_args=["--app-name", "basic-auth"], env=extra)
    saved = {k: os.environ.get(k) for k in CREDENTIALS}
    try:
        t = Team(server.url, state, root / "passwords", db, artifacts)
        _as("admin", t.password("admin"))
        assert recipe.main(["grant", "--tracking-uri", server.url, "--experiment", "depthbench", "--owners", "alice",
                            "--readers", "bob", "--passwords-dir", str(t.passwords)]) == 0
        yield t
    finally:
        stop_server(server)
        for k, v in saved.items():
            os.environ.pop(k, None) if v is None else os.environ.__setitem__(k, v)
        postgres_cluster.drop_database("team_auth")


@pytest.fixture(scope="module")
def alice_sweep(team, tmp_path_factory, frame_cache):
    """alice's 2-job sweep, her password in the environment and in the command line's URI (the worst case). Its report
    is bob's to build (test_a_reader_builds_the_report_but_cannot_log)."""
    launch = tmp_path_factory.mktemp("alice")
    pw = team.password("alice")
    uri = team.url.replace("http://", f"http://alice:{pw}@")
    rc, out, seconds = _run(["-m", "depthbench", "-m", *JOB, f"loss={','.join(LOSSES)}", f"tracking.uri={uri}",
                             "report.auto=false"], launch, _env(frame_cache, MLFLOW_TRACKING_PASSWORD=pw))
    assert rc == 0, out[-4000:]
    return launch, out, seconds


def test_redact_cuts_user_info_and_moves_credentials_to_the_environment(monkeypatch, tmp_path):
    for k in CREDENTIALS:  # empty is unset to MLflow's client, and setenv has them removed again after the test
        monkeypatch.setenv(k, "")
    assert tracking.redact("http://u:s3cr%40t@h:5000/x and postgresql+psycopg2://pg:pw@db/mlflow, sqlite:////a@b.db") \
        == "http://h:5000/x and postgresql+psycopg2://db/mlflow, sqlite:////a@b.db"
    assert tracking.redact({"tracking": {"uri": "https://t@h"}, "l": ["http://a:b@c"], "n": 3}) == \
        {"tracking": {"uri": "https://h"}, "l": ["http://c"], "n": 3}
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://u:s3cr%40t@127.0.0.1:5000")
    assert tracking.resolve_uri(None) == "http://127.0.0.1:5000"
    assert os.environ["MLFLOW_TRACKING_USERNAME"] == "u" and os.environ["MLFLOW_TRACKING_PASSWORD"] == "s3cr@t"
    assert os.environ["MLFLOW_TRACKING_URI"] == "http://127.0.0.1:5000"  # what children and MLflow's fluent API see
    with pytest.raises(DepthbenchError, match="differs from") as e:
        tracking.resolve_uri("http://u:other-secret@127.0.0.1:5000")
    assert "other-secret" not in str(e.value)
    hydra = tmp_path / ".hydra"
    hydra.mkdir()
    (hydra / "overrides.yaml").write_text("- tracking.uri=http://u:s3cr3t@127.0.0.1:5000\n")
    tracking.redact_files([hydra])
    assert (hydra / "overrides.yaml").read_text() == "- tracking.uri=http://127.0.0.1:5000\n"


def test_empty_credential_variables_count_as_unset(monkeypatch):
    """``MLFLOW_TRACKING_USERNAME=`` (a job script's template left blank) beside a URI with credentials: MLflow's client
    takes an empty variable as unset, so the URI's credentials are used, not refused as a conflicting user."""
    for k in CREDENTIALS:
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setenv("MLFLOW_TRACKING_USERNAME", "")
    monkeypatch.setenv("MLFLOW_TRACKING_PASSWORD", "")
    assert tracking.resolve_uri("http://u:s3cr%40t@127.0.0.1:5000") == "http://127.0.0.1:5000"
    assert os.environ["MLFLOW_TRACKING_USERNAME"] == "u" and os.environ["MLFLOW_TRACKING_PASSWORD"] == "s3cr@t"
    monkeypatch.setenv("MLFLOW_TRACKING_PASSWORD", "another")  # a non-empty one that differs is still refused
    with pytest.raises(DepthbenchError, match="differs from"):
        tracking.resolve_uri("http://u:s3cr%40t@127.0.0.1:5000")


def test_the_recipe_refuses_an_open_address_without_auth(tmp_path, caplog):
    assert recipe.main(_recipe_args(tmp_path, host="0.0.0.0") + ["--no-auth"]) == 2
    assert "not a loopback address and --no-auth" in caplog.text
    assert not (tmp_path / "admin_password").exists()


def test_the_recipes_server_refuses_anonymous_requests_and_the_old_default_admin_password(tmp_path, postgres_db):
    """A user store bootstrapped by an old MLflow (admin / password1234) is rotated by the recipe before it serves."""
    from mlflow.server.auth.sqlalchemy_store import SqlAlchemyStore

    state, port = tmp_path / "state", free_port()
    state.mkdir()
    old = SqlAlchemyStore()
    old.init_db(f"sqlite:///{state / 'basic_auth.db'}")  # where the recipe keeps its user store
    old.create_user("admin", recipe.LEGACY_ADMIN_PASSWORD, is_admin=True)
    proc = subprocess.Popen([sys.executable, "-m", "depthbench.tracking.server", *_recipe_args(
        state, backend_store_uri=postgres_db, port=str(port), workers="1")], cwd=tmp_path, env=_env(tmp_path),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    url, lines = f"http://127.0.0.1:{port}", []
    try:
        wait_for(lambda: proc.poll() is not None or any("depthbench.tracking.server: MLflow on" in x for x in lines) or
                 lines.append(proc.stdout.readline()), timeout=120, what="the recipe's server")
        assert proc.poll() is None, "".join(lines)[-3000:]
        admin_pw = (state / "admin_password").read_text().strip()
        assert (state / "admin_password").stat().st_mode & 0o777 == 0o600
        assert (state / "secret_key").stat().st_mode & 0o777 == 0o600
        probe = f"{url}/api/2.0/mlflow/experiments/search?max_results=1"
        assert requests.get(probe, timeout=10).status_code == 401
        assert requests.get(probe, auth=("admin", recipe.LEGACY_ADMIN_PASSWORD), timeout=10).status_code == 401
        assert requests.get(probe, auth=("admin", admin_pw), timeout=10).status_code == 200
        # rotated in the store, not just blocked
        assert not old.authenticate_user("admin", recipe.LEGACY_ADMIN_PASSWORD)
        assert admin_pw not in "".join(lines) and admin_pw not in (state / "basic_auth.ini").read_text()
    finally:
        os.killpg(proc.pid, signal.SIGTERM)  # the recipe stops the server it started
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def test_a_wrong_password_fails_in_seconds(team, tmp_path, frame_cache):
    rc, out, seconds = _run(["-m", "depthbench", *JOB, f"tracking.uri={team.url}"], tmp_path,
                            _env(frame_cache, MLFLOW_TRACKING_USERNAME="alice",
                                 MLFLOW_TRACKING_PASSWORD="not-her-pw-1"))
    assert rc == 2 and "Traceback" not in out, out[-3000:]
    assert f"the MLflow tracking server {team.url} refused user 'alice' (HTTP 401" in out, out[-3000:]
    assert "Nothing was spooled" in out and not list(tmp_path.rglob("*.spool.jsonl"))
    assert seconds < 60, f"{seconds:.1f} s (interpreter and imports included)"
    _as("alice", "not-her-pw-1")  # the check itself, without the imports: one request, no retry
    tic = time.monotonic()
    with pytest.raises(DepthbenchError, match=r"HTTP 401"):
        tracking.check_store(team.url)
    assert time.monotonic() - tic < 5
    print(f"wrong password: job refused in {seconds:.1f} s, check_store in {time.monotonic() - tic:.2f} s")


@pytest.mark.slow
def test_an_owners_sweep_lands_whole(team, alice_sweep):
    launch, out, seconds = alice_sweep
    runs = team.runs()
    (parent,) = [r for r in runs if r.data.tags.get("sweep") == "true"]
    children = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == parent.info.run_id]
    assert len(runs) == 1 + len(LOSSES) and parent.info.status == "FINISHED"
    client = team.client("alice")
    for r in children:
        assert r.info.status == "FINISHED" and r.data.params["tracking.uri"] == team.url  # the URI, cut
        assert_steps_once(client, r, 2)
    print(f"alice's 2-job sweep: {seconds:.1f} s")


@pytest.mark.slow
def test_a_reader_builds_the_report_but_cannot_log(team, alice_sweep, tmp_path, frame_cache):
    before = {r.info.run_id for r in team.runs()}
    (parent,) = [r for r in team.runs() if r.data.tags.get("sweep") == "true"]
    # bob's URI carries his password (in the environment's MLFLOW_TRACKING_URI): redacted, and still works
    env = _env(frame_cache, MLFLOW_TRACKING_URI=team.url.replace("http://", f"http://bob:{team.password('bob')}@"))
    rc, out, _ = _run(["-m", "depthbench.report", "--sweep", parent.info.run_id, "--out", "bob-report"], tmp_path, env)
    assert rc == 0, out[-3000:]
    children = [r for r in team.runs() if r.data.tags.get("mlflow.parentRunId") == parent.info.run_id]
    assert_report_lists(tmp_path / "bob-report" / "README.md", children)

    for args in (JOB, ["-m", *JOB, f"loss={','.join(LOSSES)}"]):  # a run, then a sweep: refused before any run
        rc, out, seconds = _run(["-m", "depthbench", *args], tmp_path, env)
        assert rc == 2 and "Traceback" not in out, out[-3000:]
        assert f"the MLflow tracking server {team.url} refused user 'bob' (HTTP 403" in out, out[-3000:]
        assert "experiment 'depthbench'" in out and "--owners USER" in out
        assert {r.info.run_id for r in team.runs()} == before, "a refused user left a run behind"
        assert not list(tmp_path.rglob("*.spool.jsonl")) and "sweep parent run" not in out
    pw = team.password("bob").encode()
    assert [f for f, data in _texts(tmp_path) if pw in data] == [] and pw.decode() not in out


def test_a_permission_revoked_mid_run_is_not_spooled(team, tmp_path):
    """alice loses EDIT while her run is open: the next write ends the job with the paragraph; nothing is spooled."""
    from mlflow.server import get_app_client

    admin = get_app_client("basic-auth", tracking_uri=team.url)
    _as("alice", team.password("alice"))
    exp_id = MlflowClient(team.url).get_experiment_by_name("depthbench").experiment_id
    with pytest.raises(DepthbenchError, match=r"refused user 'alice' \(HTTP 403") as e:
        with tracking.RunTracker(team.url, "depthbench", "revoked", spool_dir=tmp_path) as tracker:
            _as("admin", team.password("admin"))
            admin.revoke_user_permission("alice", "experiment", exp_id)
            admin.grant_user_permission("alice", "experiment", exp_id, "READ")
            _as("alice", team.password("alice"))
            try:
                tracker.log_metrics({"train/loss": 1.0}, step=1)
                tracker.flush()
            finally:  # give EDIT back for the other tests, after the refused write
                _as("admin", team.password("admin"))
                admin.revoke_user_permission("alice", "experiment", exp_id)
                admin.grant_user_permission("alice", "experiment", exp_id, "EDIT")
                _as("alice", team.password("alice"))
    assert "Nothing was spooled" in str(e.value) and not list(tmp_path.rglob("*.spool*"))
    run = team.client("admin").get_run(tracker.run_id)
    # alice has EDIT again by the time the run is closed, so the server allows it: FAILED, with the reason
    assert run.info.status == "FAILED" and "HTTP 403" in run.data.tags["error"]
    team.client("admin").delete_run(tracker.run_id)  # out of the other tests' counts


def _texts(root: Path):
    """Every file under ``root`` as bytes, with the members of zip files (torch.save's checkpoints) unpacked."""
    for f in (p for p in root.rglob("*") if p.is_file()):
        data = f.read_bytes()
        yield f, data
        if zipfile.is_zipfile(f):
            with zipfile.ZipFile(f) as z:
                for name in z.namelist():
                    yield Path(f"{f}!{name}"), z.read(name)


@pytest.mark.slow
def test_no_password_is_left_anywhere(team, alice_sweep, tmp_path):
    launch, out, _ = alice_sweep
    secrets = {user: team.password(user).encode() for user in ("alice", "bob")}
    found = [f"{who} in the sweep's output" for who, pw in secrets.items() if pw.decode() in out]
    for root in (launch, team.artifacts):  # reports, Hydra's .hydra/ and job logs, multirun.yaml; every artifact
        found += [f"{who} in {f}" for f, data in _texts(root) for who, pw in secrets.items() if pw in data]
    with psycopg2.connect(team.db_uri.replace("postgresql+psycopg2", "postgresql")) as conn, conn.cursor() as cur:
        cur.execute("SELECT table_name FROM information_schema.tables WHERE table_schema = 'public'")
        for (table,) in cur.fetchall():  # the whole backend store, row by row, as text
            cur.execute(f'SELECT t::text FROM "{table}" t')
            found += [f"{who} in table {table}" for (row,) in cur.fetchall() for who, pw in secrets.items()
                      if pw.decode() in row]
    assert found == [], found
    assert list(launch.rglob("overrides.yaml")) and list(team.artifacts.rglob("config.yaml"))  # what was searched


def test_a_refused_config_leaves_no_password_in_hydras_files(tmp_path):
    """A job refused by the rules (before any store is touched) has cleaned Hydra's .hydra/ files and its message."""
    secret = "s3cr3t-refused"
    done = subprocess.run([sys.executable, "-m", "depthbench", "tracking=server",
                           f"tracking.uri=http://u:{secret}@127.0.0.1:9",
                           "subset=-1", f"hydra.run.dir={tmp_path / 'out'}"], cwd=tmp_path, capture_output=True,
                          text=True,
                          timeout=120, env={**{k: v for k, v in os.environ.items() if k not in CREDENTIALS},
                                            "TQDM_DISABLE": "1"})  # not the credentials _as left in this process
    assert done.returncode == 2, done.stderr[-2000:]
    written = [f for f in (tmp_path / "out").rglob("*") if f.is_file()]
    assert any(f.parent.name == ".hydra" for f in written)
    assert not [f for f in written if secret in f.read_text(errors="ignore")]
    assert secret not in done.stdout + done.stderr

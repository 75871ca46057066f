"""The team-server recipe reached by a DNS name, as through the TLS proxy docs/team-server.md describes: MLflow 3
answers only the Host headers and browser origins it allows, so the recipe's --allowed-hosts / --cors-allowed-origins
must let the server's name in, keep loopback working (jobs on the machine, the recipe's own lock check) and keep every
other name out. The requests go to 127.0.0.1 carrying the name in their Host header, which is what a reverse proxy
forwards; nothing leaves loopback and no /etc/hosts entry is needed."""
import os
import signal
import subprocess
import sys

import pytest
import requests

from depthbench.tracking.server import allowed_hosts
from tests.servers import free_port, wait_for

NAME = "mlflow.team.example"


def test_allowed_hosts_keeps_loopback_and_adds_each_name_on_any_port():
    hosts = allowed_hosts(f"{NAME}, 10.0.0.5:5000").split(",")
    assert hosts[:3] == [NAME, "10.0.0.5:5000", f"{NAME}:*"]
    assert {"127.0.0.1", "127.0.0.1:*", "localhost:*"} <= set(hosts)


@pytest.mark.slow
def test_the_recipes_server_answers_its_name_and_refuses_others(tmp_path):
    state, port = tmp_path / "state", free_port()
    env = {**os.environ, "MLFLOW_DISABLE_TELEMETRY": "true"}
    for name in ("MLFLOW_AUTH_ADMIN_PASSWORD", "MLFLOW_TRACKING_URI", "MLFLOW_SERVER_ALLOWED_HOSTS"):
        env.pop(name, None)
    proc = subprocess.Popen([sys.executable, "-m", "depthbench.tracking.server", "start", "--state-dir", str(state),
                             "--port", str(port), "--workers", "1", "--allowed-hosts", NAME,
                             "--cors-allowed-origins", f"https://{NAME}"], cwd=tmp_path, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    lines = []
    try:  # the recipe prints its line only after its lock check (over 127.0.0.1) passed
        wait_for(lambda: proc.poll() is not None or any("depthbench.tracking.server: MLflow on" in x for x in lines) or
                 lines.append(proc.stdout.readline()), timeout=180, what="the recipe's server")
        assert proc.poll() is None, "".join(lines)[-3000:]
        admin = ("admin", (state / "admin_password").read_text().strip())
        url = f"http://127.0.0.1:{port}"
        search = f"{url}/api/2.0/mlflow/experiments/search?max_results=1"

        def status(host, **kw):
            return requests.get(search, headers={"Host": host}, auth=admin, timeout=10, **kw).status_code

        assert status(NAME) == 200  # through a TLS proxy: the bare name
        assert status(f"{NAME}:{port}") == 200  # a client of the port itself
        assert status(f"127.0.0.1:{port}") == 200 and status(f"localhost:{port}") == 200  # loopback kept
        assert status("evil.example") == 403 and status(f"evil.example:{port}") == 403
        assert requests.get(search, headers={"Host": NAME}, timeout=10).status_code == 401  # still locked

        create = f"{url}/api/2.0/mlflow/experiments/create"
        ok = requests.post(create, json={"name": "from-the-ui"}, auth=admin, timeout=10,
                           headers={"Host": NAME, "Origin": f"https://{NAME}"})
        assert ok.status_code == 200 and ok.headers["Access-Control-Allow-Origin"] == f"https://{NAME}"
        refused = requests.post(create, json={"name": "from-elsewhere"}, auth=admin, timeout=10,
                                headers={"Host": NAME, "Origin": "https://evil.example"})
        assert refused.status_code == 403
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()

"""Downloads against a real HTTP server on 127.0.0.1: full, resumed, short, corrupt, unreachable."""
import hashlib
import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest

from depthbench.data.__main__ import main
from depthbench.data.download import fetch
from depthbench.errors import DepthbenchError

PAYLOAD = bytes(range(256)) * 4096  # 1 MiB
SHA = hashlib.sha256(PAYLOAD).hexdigest()


class _Handler(BaseHTTPRequestHandler):
    body = PAYLOAD
    served: list = []

    def do_GET(self):
        start = 0
        rng = self.headers.get("Range")
        if rng:
            start = int(rng.split("=")[1].split("-")[0])
        chunk = self.body[start:]
        type(self).served.append(len(chunk))  # before sending: the client may read it all and assert first
        self.send_response(206 if rng else 200)
        self.send_header("Content-Length", str(len(chunk)))
        self.end_headers()
        self.wfile.write(chunk)

    def log_message(self, *args):
        pass


@pytest.fixture
def server():
    _Handler.served = []
    httpd = ThreadingHTTPServer(("127.0.0.1", 0), _Handler)
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{httpd.server_address[1]}/nyu_depth_v2_labeled.mat"
    httpd.shutdown()
    httpd.server_close()


def test_full_download_is_checked_and_renamed(server, tmp_path):
    dest = fetch(server, tmp_path / "f.mat", len(PAYLOAD), SHA)
    assert dest.read_bytes() == PAYLOAD and not (tmp_path / "f.mat.part").exists()
    fetch(server, dest, len(PAYLOAD))  # present with the right size: nothing fetched
    assert _Handler.served == [len(PAYLOAD)]


def test_partial_download_resumes_where_it_stopped(server, tmp_path):
    (tmp_path / "f.mat.part").write_bytes(PAYLOAD[:300_000])
    dest = fetch(server, tmp_path / "f.mat", len(PAYLOAD), SHA)
    assert dest.read_bytes() == PAYLOAD
    assert _Handler.served == [len(PAYLOAD) - 300_000]


def test_wrong_size_keeps_the_part_and_no_final_file(server, tmp_path):
    with pytest.raises(DepthbenchError, match="expected 2,000,000"):
        fetch(server, tmp_path / "f.mat", 2_000_000)
    assert not (tmp_path / "f.mat").exists() and (tmp_path / "f.mat.part").exists()


def test_wrong_checksum_is_deleted(server, tmp_path):
    with pytest.raises(DepthbenchError, match="SHA-256"):
        fetch(server, tmp_path / "f.mat", len(PAYLOAD), "0" * 64)
    assert not (tmp_path / "f.mat").exists() and not (tmp_path / "f.mat.part").exists()


def test_unreachable_host_fails_fast_with_a_message(tmp_path, caplog):
    with socket.socket() as s:  # a loopback port with nobody listening
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    tic = time.perf_counter()
    code = main(["download", "nyu", "--dest", str(tmp_path / "n.mat"), "--url", f"http://127.0.0.1:{port}/x",
                 "--timeout", "5"])
    assert code == 2 and time.perf_counter() - tic < 10
    assert "cannot download" in caplog.text  # the command's one-paragraph refusal (depthbench.command)


def test_splits_download_checks_the_official_checksum(server, tmp_path, caplog):
    # the test server serves 1 MiB, not the 2,626-byte splits.mat: the size check must refuse it
    code = main(["download", "splits", "--dest", str(tmp_path / "splits.mat"), "--url", server])
    assert code == 2 and "expected 2,626" in caplog.text
    assert not (tmp_path / "splits.mat").exists()

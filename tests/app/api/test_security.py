"""The API's defences, through HTTP: cross-site writes, DNS
rebinding, tokens, CORS, bounded JSON, unknown parameters, slow and aborted clients, upload
memory, a killed worker's 503, and the viewer's WebSocket origin check. The slow-client cases
run against a real ``shapespace serve`` subprocess.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import psutil
import pytest
from fastapi.testclient import TestClient
from shapespace.app.api import create_app
from shapespace.app.api.guard import LOOPBACK_HOSTS
from shapespace.core.data.io import cloud_to_bytes

from tests._service_models import blob_meshes, mesh_bytes

POSE = {"name": "grasp", "position": [0.06, 0.0, 0.06], "quaternion": [1, 0, 0, 0]}


@pytest.fixture
def models_dir(trained_dir: Path, tmp_path: Path) -> Path:
    d = tmp_path / "models"
    shutil.copytree(trained_dir, d)
    return d


def training_form() -> tuple[list, dict]:
    files = [("files", (f"{k}.ply", mesh_bytes(m))) for k, m in list(blob_meshes(1).items())[:3]]
    return files, {"name": "cups", "category": "blob", "points": "50"}


# ----------------------------------------------------------------------------- 4: trust


def test_cross_site_writes_are_refused(models_dir: Path) -> None:
    with TestClient(create_app(models_dir)) as c:
        files, form = training_form()
        r = c.post("/models", files=files, data=form, headers={"Origin": "http://evil.example"})
        assert r.status_code == 403 and "cross-origin" in r.json()["detail"]
        r = c.put("/models/blob/grasps", json={"version": 0, "grasps": []},
                  headers={"Origin": "null"})
        assert r.status_code == 403
        assert not (models_dir / "cups").exists() and c.get("/jobs").status_code == 404
        # reads are not state-changing; the service's own origin may write
        assert c.get("/models", headers={"Origin": "http://evil.example"}).status_code == 200
        r = c.put("/models/blob/grasps", json={"version": 0, "grasps": []},
                  headers={"Origin": "http://testserver"})
        assert r.status_code in (200, 409)
        # CORS is off: no Access-Control headers for anyone
        r = c.get("/models", headers={"Origin": "http://evil.example"})
        assert not any(k.lower().startswith("access-control") for k in r.headers)


def test_cors_and_extra_origins_only_when_configured(models_dir: Path) -> None:
    app = create_app(models_dir, cors_origins=["http://robot.lan:3000"])
    with TestClient(app) as c:
        r = c.get("/models", headers={"Origin": "http://robot.lan:3000"})
        assert r.headers["access-control-allow-origin"] == "http://robot.lan:3000"
        r = c.put("/models/blob/grasps", json={"version": 0, "grasps": []},
                  headers={"Origin": "http://robot.lan:3000"})
        assert r.status_code in (200, 409)
        r = c.get("/models", headers={"Origin": "http://evil.example"})
        assert "access-control-allow-origin" not in r.headers


def test_unknown_host_headers_are_refused_on_loopback(models_dir: Path) -> None:
    app = create_app(models_dir, allowed_hosts=LOOPBACK_HOSTS)
    with TestClient(app, base_url="http://127.0.0.1:8000") as c:
        assert c.get("/health").status_code == 200
        assert c.get("/health", headers={"Host": "localhost:8000"}).status_code == 200
        assert c.get("/health", headers={"Host": "[::1]:8000"}).status_code == 200
        r = c.get("/models", headers={"Host": "attacker.example"})
        assert r.status_code == 403 and "Host" in r.json()["detail"]


def test_a_token_guards_everything_but_the_public_pages(models_dir: Path) -> None:
    with TestClient(create_app(models_dir, token="s3cret")) as c:
        for path in ("/health", "/", "/docs", "/openapi.json"):
            assert c.get(path).status_code == 200, path
        r = c.get("/models")
        assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
        assert c.get("/models", headers={"Authorization": "Bearer wrong"}).status_code == 401
        assert c.get("/models", headers={"Authorization": "Bearer s3cret"}).status_code == 200
        r = c.post("/models/blob/shape", json={"latent": [0.0]})
        assert r.status_code == 401


def test_serve_beyond_loopback_requires_a_token(models_dir: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k != "SHAPESPACE_TOKEN"}
    r = subprocess.run(
        [sys.executable, "-m", "shapespace.app.cli", "serve", "--models", str(models_dir),
         "--host", "0.0.0.0", "--port", "0", "--no-viewer"],
        capture_output=True, text=True, timeout=60, env=env,
    )
    assert r.returncode != 0 and "--token" in r.stderr


# ----------------------------------------------------------------------------- 2: JSON bounds


def test_json_bodies_are_bounded_far_below_the_cloud_limit(models_dir: Path) -> None:
    with TestClient(create_app(models_dir)) as c:
        big = {"version": 0, "grasps": [{"name": "g", "poses": [POSE] * 16}] * 2000}
        raw = json.dumps(big).encode()
        assert 1 << 20 < len(raw) < 64 << 20
        t0 = time.perf_counter()
        r = c.put("/models/blob/grasps", content=raw,
                  headers={"content-type": "application/json"})
        assert r.status_code == 413 and "JSON body" in r.json()["detail"]
        assert time.perf_counter() - t0 < 2
        # counts are bounded in the schema: grasps per model, poses per grasp, poses per warp
        r = c.put("/models/blob/grasps", json={"version": 0, "grasps": [
            {"name": f"g{i}", "poses": [POSE]} for i in range(65)]})
        assert r.status_code == 422 and "grasps" in r.json()["detail"]
        r = c.put("/models/blob/grasps", json={"version": 0, "grasps": [
            {"name": "g", "poses": [POSE] * 17}]})
        assert r.status_code == 422
        q = len(c.get("/models/blob").json()["latent_std"])
        r = c.post("/models/blob/warp", json={"latent": [0.0] * q, "poses": [POSE] * 257})
        assert r.status_code == 422 and "poses" in r.json()["detail"]
        r = c.post("/models/blob/warp", json={"latent": [0.0] * q, "poses": [POSE] * 256})
        assert r.status_code == 200 and len(r.json()["poses"]) == 256


# ----------------------------------------------------------------------------- strictness


def test_unknown_query_parameters_and_fields_are_422_naming_them(models_dir: Path) -> None:
    with TestClient(create_app(models_dir)) as c:
        for method, path in (("get", "/models"), ("get", "/health"), ("get", "/models/blob"),
                             ("get", "/models/blob/grasps"), ("get", "/jobs/" + "0" * 32)):
            r = getattr(c, method)(path, params={"colour": "red"})
            assert r.status_code == 422 and "'colour'" in r.json()["detail"], (path, r.text)
        q = len(c.get("/models/blob").json()["latent_std"])
        r = c.post("/models/blob/shape", params={"latnt": "1"}, json={"latent": [0.0] * q})
        assert r.status_code == 422 and "'latnt'" in r.json()["detail"]
        pts = np.random.default_rng(0).normal(size=(50, 3)) * 0.05
        r = c.post("/models/blob/complete", params={"start": "4"}, content=cloud_to_bytes(pts))
        assert r.status_code == 422 and "'start'" in r.json()["detail"]
        assert "starts" in r.json()["detail"]  # it lists what the endpoint takes
        r = c.post("/models/blob/complete", json={"points": pts.tolist(), "strts": 4})
        assert r.status_code == 422 and "strts" in r.json()["detail"]
        r = c.post("/models/blob/shape", json={"latent": [0.0] * q, "extra": 1})
        assert r.status_code == 422 and "extra" in r.json()["detail"]
        r = c.post("/models/blob/complete", files={"file": ("a.ply", cloud_to_bytes(pts))},
                   data={"starts": "4"})
        assert r.status_code == 422 and "starts" in r.json()["detail"]
        files, form = training_form()
        r = c.post("/models", files=files, data={**form, "point": "50"})
        assert r.status_code == 422 and "point" in r.json()["detail"]


def test_a_cloud_in_millimetres_is_422_unless_rescale(models_dir: Path) -> None:
    with TestClient(create_app(models_dir)) as c:
        q = len(c.get("/models/blob").json()["latent_std"])
        pts = np.asarray(c.post("/models/blob/shape", json={"latent": [0.0] * q}).json()["points"])
        mm = cloud_to_bytes(pts * 1000.0)
        r = c.post("/models/blob/complete", content=mm, params={"starts": 2})
        assert r.status_code == 422 and "millimetres" in r.json()["detail"]
        r = c.post("/models/blob/complete", content=mm, params={"starts": 2, "rescale": "true"})
        assert r.status_code == 200 and r.json()["fit_quality"] > 0.9
        assert abs(r.json()["scale"] - 1000.0) < 50


# ----------------------------------------------------------------------------- 9: dead worker


def test_a_worker_dying_twice_is_a_retryable_503(models_dir: Path) -> None:
    from tests._service_models import SLOW, slow_cloud

    app = create_app(models_dir, max_concurrent_fits=1, fit_timeout_s=60)
    with TestClient(app) as c:
        svc = app.state.service
        svc.warm_up()
        import threading

        box: dict = {}
        t = threading.Thread(target=lambda: box.update(r=c.post(
            "/models/blob/complete", params=SLOW, content=cloud_to_bytes(slow_cloud()))))
        t.start()
        killed: set = set()
        t0 = time.monotonic()
        while len(killed) < 2 and time.monotonic() - t0 < 30:
            pid = svc._pool.workers[0].pid
            if svc.busy()["running_fits"] and pid is not None and pid not in killed:
                time.sleep(0.2)  # mid-load
                os.kill(pid, signal.SIGKILL)
                killed.add(pid)
            time.sleep(0.01)
        t.join(60)
        r = box["r"]
        assert r.status_code == 503 and r.headers["retry-after"] == "2", r.text


# ----------------------------------------------------------------------------- serve: 7, 8


@pytest.fixture(scope="module")
def server(trained_dir: Path, tmp_path_factory: pytest.TempPathFactory):
    """A real ``shapespace serve`` with short head and body timeouts; yields (url, proc, log)."""
    d = tmp_path_factory.mktemp("serve-models")
    shutil.copytree(trained_dir / "blob", d / "blob")
    log = d / "serve.log"
    fh = log.open("w")
    proc = subprocess.Popen(
        [sys.executable, "-m", "shapespace.app.cli", "serve", "--models", str(d), "--port", "0",
         "--no-viewer", "--head-timeout", "1", "--body-timeout", "1"],
        stdout=fh, stderr=subprocess.STDOUT,
    )
    url = None
    t0 = time.monotonic()
    while url is None and time.monotonic() - t0 < 60:
        m = re.search(r"API:\s+(http://\S+?)/ ", log.read_text())
        url = m.group(1) if m else None
        time.sleep(0.1)
    assert url, log.read_text()
    try:
        yield url, proc, log
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
        fh.close()


def _addr(url: str) -> tuple[str, int]:
    host, port = url.split("//")[1].rsplit(":", 1)
    return host, int(port)


def test_slow_request_heads_and_bodies_are_timed_out(server) -> None:
    url, _, log = server
    slow = []
    for _ in range(20):
        s = socket.create_connection(_addr(url))
        s.sendall(b"GET /health HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: ")  # never finished
        slow.append(s)
    t0 = time.monotonic()
    for s in slow:
        s.settimeout(5)
        assert s.recv(100) == b""  # closed by the server
        s.close()
    assert time.monotonic() - t0 < 4
    s = socket.create_connection(_addr(url))
    s.sendall(b"POST /models/blob/complete HTTP/1.1\r\nHost: 127.0.0.1\r\n"
              b"Content-Type: application/octet-stream\r\nContent-Length: 100000\r\n\r\nply\n")
    s.settimeout(5)
    answer = s.recv(4096)
    s.close()
    assert answer.startswith(b"HTTP/1.1 408"), answer
    assert httpx.get(url + "/health", timeout=5).status_code == 200


def test_an_aborted_upload_logs_one_line(server) -> None:
    url, _, log = server
    before = log.read_text()
    s = socket.create_connection(_addr(url))
    s.sendall(b"POST /models/blob/complete HTTP/1.1\r\nHost: 127.0.0.1\r\n"
              b"Content-Type: application/octet-stream\r\nContent-Length: 1000000\r\n\r\n"
              + b"x" * 50000)
    time.sleep(0.3)
    s.close()
    time.sleep(1.0)
    new = log.read_text()[len(before):]
    assert "Traceback" not in new and "ERROR" not in new, new
    assert len([ln for ln in new.splitlines() if "disconnected" in ln]) == 1, new


def test_uploads_are_streamed_not_expanded_in_the_server(server) -> None:
    url, proc, _ = server
    me = psutil.Process(proc.pid)
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(1_200_000, 3)) * 0.05  # a 30 MB ASCII cloud
    body = cloud_to_bytes(pts, "xyz")
    assert len(body) > 25 << 20
    rss0 = me.memory_info().rss
    peak = rss0
    r = httpx.post(url + "/models/blob/complete", content=body, params={"format": "xyz",
                   "starts": 1, "max_iterations": 1}, timeout=120)
    peak = max(peak, me.memory_info().rss)
    hwm = int(re.search(r"VmHWM:\s+(\d+)", Path(f"/proc/{proc.pid}/status").read_text())[1])
    assert r.status_code in (200, 413, 422, 504), r.text
    assert hwm * 1024 - rss0 < 150 << 20, (hwm, rss0)  # ~1 GB before: parsed in the server


# ----------------------------------------------------------------------------- 4: viewer


def test_the_viewer_websocket_refuses_other_origins(trained_dir: Path) -> None:
    import viser
    from shapespace.app.viewer.origin import install_origin_check
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        port = int(server.get_port())
        install_origin_check(server, "127.0.0.1", port)
        proto = [f"viser-v{viser.__version__}"]
        ws_url = f"ws://127.0.0.1:{port}"
        with connect(ws_url, origin="http://evil.example", subprotocols=proto) as ws:
            with pytest.raises(ConnectionClosed) as e:
                for _ in range(1000):
                    ws.recv(timeout=5)
            assert e.value.rcvd is not None and e.value.rcvd.code == 1008
        with connect(ws_url, origin=f"http://localhost:{port}", subprotocols=proto) as ws:
            assert ws.recv(timeout=5)  # the viewer talks to its own page
        with connect(ws_url, origin=f"http://127.0.0.1:{port}", subprotocols=proto,
                     additional_headers={"Host": "attacker.example"}) as ws:
            with pytest.raises(ConnectionClosed):
                for _ in range(1000):
                    ws.recv(timeout=5)
    finally:
        server.stop()

"""app/api/ through HTTP: every endpoint, every documented error, concurrency, ``serve``.

The app runs for real (``with TestClient(app)`` runs the lifespan; fits run in the service's
worker processes); reference values come from the stored model arrays and known transforms.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient
from shapespace.app.api import create_app
from shapespace.core.data.io import cloud_to_bytes, parse_cloud

from tests._service_models import blob_meshes, mesh_bytes, rotation_z

ROOT = Path(__file__).resolve().parents[3]
POSE = {
    "name": "grasp",
    "position": [0.06, 0.0, 0.06],
    "quaternion": [1, 0, 0, 0],
    "params": {"opening": 0.08},
}
GRASPS = [{"name": "side", "poses": [POSE]}]


@pytest.fixture
def models_dir(trained_dir: Path, tmp_path: Path) -> Path:
    d = tmp_path / "models"
    shutil.copytree(trained_dir, d)
    return d


@pytest.fixture
def client(models_dir: Path):
    app = create_app(models_dir, fit_timeout_s=60, queue_timeout_s=60)
    with TestClient(app) as c:
        yield c


@pytest.fixture(scope="module")
def ro_client(trained_dir: Path):
    """One app (and its warm fit workers) for the tests that only read and fit."""
    app = create_app(trained_dir, fit_timeout_s=60, queue_timeout_s=60)
    with TestClient(app) as c:
        yield c


def stored(models_dir: Path) -> dict[str, np.ndarray]:
    with np.load(models_dir / "blob" / "arrays.npz", allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def observation(client: TestClient, latent, deg: float, t) -> np.ndarray:
    pts = np.asarray(
        client.post("/models/blob/shape", json={"latent": list(latent)}).json()["points"]
    )
    return pts @ rotation_z(deg).T + np.asarray(t)


def detail(r: httpx.Response) -> str:
    body = r.json()
    assert set(body) == {"detail"} and isinstance(body["detail"], str), body
    return body["detail"]


# ----------------------------------------------------------------------------- read endpoints


def test_health_models_and_index(ro_client: TestClient, trained_dir: Path) -> None:
    client, models_dir = ro_client, trained_dir
    h = client.get("/health").json()
    assert h["status"] == "ok" and h["models"] == 1 and h["viewer_port"] is None
    a = stored(models_dir)
    assert client.get("/models").json() == [
        {
            "name": "blob",
            "category": "blob",
            "instances": 5,
            "q": a["components"].shape[0],
            "points": a["canonical"].shape[0],
            "source": "user",
        }
    ]
    info = client.get("/models/blob").json()
    assert info["source"] == "user" and info["folder"] == str((models_dir / "blob").resolve())
    np.testing.assert_allclose(info["latent_std"], a["latent_std"])
    np.testing.assert_allclose(info["training_latents"]["blob_002"], a["training_latents"][2])
    page = client.get("/")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert 'href="/docs"' in page.text and "/health" in page.text
    assert client.get("/docs").status_code == 200
    schema = client.get("/openapi.json").json()
    assert "/models/{name}/complete" in schema["paths"]


def test_unknown_things_are_404(ro_client: TestClient) -> None:
    client = ro_client
    for path in (
        "/models/nope",
        "/models/nope/canonical",
        "/models/nope/grasps",
        "/models/..%2Fblob",
        "/jobs/" + "0" * 32,
        "/jobs/nope",
        "/no/such/route",
    ):
        r = client.get(path)
        assert r.status_code == 404, path
        detail(r)
    r = client.post("/models/nope/shape", json={"latent": [0.0]})
    assert r.status_code == 404


def test_canonical_shape_and_interpolate(ro_client: TestClient, trained_dir: Path) -> None:
    client, models_dir = ro_client, trained_dir
    a = stored(models_dir)
    q = a["components"].shape[0]
    can = client.get("/models/blob/canonical").json()
    np.testing.assert_allclose(can["points"], a["center"] + a["scale"] * a["canonical"], atol=1e-12)
    # METHOD.md §2: deformed = C + B0 + Σ x_k B_k; compare the shape endpoint at latents x and 0
    x = (np.arange(q) - 1.0) * 0.5 * a["latent_std"]
    s0 = np.asarray(client.post("/models/blob/shape", json={"latent": [0.0] * q}).json()["points"])
    sx = np.asarray(client.post("/models/blob/shape", json={"latent": x.tolist()}).json()["points"])
    # linear in x: shape(x) - shape(0) = scale * Σ x_k G (s ⊙ L_k)
    from scipy.spatial.distance import cdist

    beta = json.loads((models_dir / "blob" / "model.json").read_text())["parameters"]["beta"]
    G = np.exp(-cdist(a["canonical"], a["canonical"], "sqeuclidean") / (2.0 * beta**2))
    delta = a["scale"] * G @ (a["weights_std"] * np.tensordot(x, a["components"], axes=1))
    np.testing.assert_allclose(sx - s0, delta, atol=1e-9)
    mid = client.post(
        "/models/blob/interpolate", json={"a": "blob_001", "b": "blob_004", "alpha": 0.5}
    ).json()
    np.testing.assert_allclose(
        mid["latent"], 0.5 * (a["training_latents"][1] + a["training_latents"][4]), atol=1e-12
    )
    r = client.post("/models/blob/interpolate", json={"a": x.tolist(), "b": "blob_001", "alpha": 0})
    np.testing.assert_allclose(r.json()["latent"], x, atol=1e-12)


@pytest.mark.parametrize(
    "path, body",
    [
        ("/models/blob/shape", {"latent": [True, 0.0]}),  # booleans are not numbers
        ("/models/blob/shape", {"latent": ["1", "2"]}),
        ("/models/blob/shape", {"latent": [0.0]}),  # wrong length
        ("/models/blob/shape", {"latent": [1e300] * 4}),
        ("/models/blob/shape", {}),
        ("/models/blob/shape", {"latent": [0.0] * 4, "extra": 1}),
        ("/models/blob/interpolate", {"a": "blob_001", "b": "blob_002", "alpha": True}),
        ("/models/blob/interpolate", {"a": "blob_001", "b": "blob_002"}),
        ("/models/blob/interpolate", {"a": "blob_001", "b": [0.0], "alpha": 0.5}),
    ],
)
def test_bad_shape_requests_are_422(ro_client: TestClient, path: str, body: dict) -> None:
    r = ro_client.post(path, json=body)
    assert r.status_code == 422, r.text
    assert detail(r)


def test_malformed_json_is_422(ro_client: TestClient) -> None:
    client = ro_client
    r = client.post(
        "/models/blob/shape", content=b"{not json", headers={"content-type": "application/json"}
    )
    assert r.status_code == 422
    detail(r)


# ----------------------------------------------------------------------------- completion


def check_fit(out: dict, obs: np.ndarray, n_model: int) -> None:
    completed = np.asarray(out["points"])
    assert completed.shape == (n_model, 3)
    assert np.sqrt(np.mean(np.sum((completed - obs) ** 2, axis=1))) < 2e-3
    assert out["fit_quality"] > 0.9
    assert abs(np.linalg.norm(out["rotation"]) - 1) < 1e-9


def test_complete_json_multipart_and_raw(client: TestClient, models_dir: Path) -> None:
    a = stored(models_dir)
    m = a["canonical"].shape[0]
    client.put("/models/blob/grasps", json={"version": 1, "grasps": GRASPS})
    obs = observation(client, a["training_latents"][3], 30.0, [0.2, 0.1, -0.05])

    r = client.post(
        "/models/blob/complete?starts=8&estimate_scale=false", json={"points": obs.tolist()}
    )
    assert r.status_code == 200, r.text
    out = r.json()
    check_fit(out, obs, m)
    assert out["scale"] == 1.0 and out["grasps"][0]["name"] == "side"

    r = client.post(
        "/models/blob/complete", files={"file": ("scan.pcd", cloud_to_bytes(obs, "pcd"))}
    )
    assert r.status_code == 200, r.text
    check_fit(r.json(), obs, m)

    r = client.post(
        "/models/blob/complete?format=npy",
        content=cloud_to_bytes(obs, "npy"),
        headers={"content-type": "application/octet-stream"},
    )
    assert r.status_code == 200, r.text
    check_fit(r.json(), obs, m)

    # sniffed from the content, no name, no format
    r = client.post(
        "/models/blob/complete",
        content=cloud_to_bytes(obs, "ply"),
        headers={"content-type": "application/octet-stream"},
    )
    check_fit(r.json(), obs, m)


def test_complete_ply_download_has_the_summary_header(
    ro_client: TestClient, trained_dir: Path
) -> None:
    client, models_dir = ro_client, trained_dir
    a = stored(models_dir)
    obs = observation(client, a["training_latents"][1], -20.0, [0.0, 0.3, 0.0])
    r = client.post("/models/blob/complete?output=ply&starts=8", json={"points": obs.tolist()})
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/octet-stream"
    assert 'filename="blob-completed.ply"' in r.headers["content-disposition"]
    pts = parse_cloud(r.content, "x.ply")
    summary = json.loads(r.headers["x-shapespace-fit"])
    assert {"latent", "rotation", "translation", "scale", "fit_quality"} <= set(summary)
    assert "points" not in summary
    check_fit({**summary, "points": pts.tolist()}, obs, a["canonical"].shape[0])


def test_complete_errors(ro_client: TestClient) -> None:
    client = ro_client
    ok = np.random.default_rng(0).normal(size=(40, 3)) * 0.05
    cases = [
        # (kwargs, status)
        ({"files": {"file": ("scan.docx", b"1 2 3\n")}}, 415),
        (
            {
                "content": b"1 2 3\n" * 20,
                "params": {"format": "docx"},
                "headers": {"content-type": "application/octet-stream"},
            },
            415,
        ),
        (
            {
                "content": b"\x00\x01garbage\xff" * 10,  # no recognisable format
                "headers": {"content-type": "application/octet-stream"},
            },
            415,
        ),
        ({"content": b"", "headers": {"content-type": "application/octet-stream"}}, 422),
        (
            {
                "content": b"0 0 0\n1 1 1\nnan 0 0\n" * 5,
                "params": {"format": "xyz"},
                "headers": {"content-type": "application/octet-stream"},
            },
            422,
        ),
        ({"json": {"points": [[0, 0, 0]] * 5}}, 422),  # tiny
        ({"json": {"points": [[True, 0, 0]] * 20}}, 422),
        ({"json": {"points": [[0, 0]] * 20}}, 422),
        ({"json": {"points": ok.tolist(), "starts": True}}, 422),
        ({"json": {"points": ok.tolist(), "bogus": 1}}, 422),
        ({"json": {"points": ok.tolist()}, "params": {"starts": 0}}, 422),
        ({"json": {"points": ok.tolist()}, "params": {"output": "docx"}}, 422),
        (
            {
                "content": b'{"points": [[NaN, 0, 0]]}',
                "headers": {"content-type": "application/json"},
            },
            422,
        ),
        ({"files": {"other": ("a.ply", b"x")}}, 422),  # wrong field
        (
            {
                "content": b"--xx\r\nbroken",
                "headers": {"content-type": "multipart/form-data; boundary=xx"},
            },
            422,
        ),
    ]
    for kwargs, status in cases:
        r = client.post("/models/blob/complete", **kwargs)
        assert r.status_code == status, (kwargs.get("params"), r.status_code, r.text)
        assert detail(r)


def test_oversized_bodies_are_413(models_dir: Path) -> None:
    limit = 200_000
    app = create_app(models_dir, max_body_bytes=limit)
    with TestClient(app) as c:
        big = b"0 0 0\n" * (limit // 6 + 10)
        # by Content-Length
        r = c.post(
            "/models/blob/complete",
            content=big,
            headers={"content-type": "application/octet-stream"},
        )
        assert r.status_code == 413 and str(limit) in detail(r)

        # streamed (chunked, no Content-Length): the received bytes are counted
        def chunks():
            for _ in range(limit // 10_000 + 5):
                yield b"0 0 0\n" * 1700

        r = c.post(
            "/models/blob/complete",
            content=chunks(),
            headers={"content-type": "application/octet-stream"},
        )
        assert r.status_code == 413, r.text
        detail(r)
        r = c.post("/models/blob/complete", files={"file": ("a.xyz", big)})
        assert r.status_code == 413
        r = c.put(
            "/models/blob/grasps",
            content=b" " * (limit + 1),
            headers={"content-type": "application/json"},
        )
        assert r.status_code == 413
        # under the limit still works
        assert c.get("/health").status_code == 200


def slow_body() -> dict:
    pts = np.random.default_rng(1).normal(size=(20000, 3)) * np.array([0.05, 0.04, 0.06])
    # a legitimately long fit (a few seconds here): 64 yaw angles x 6 tilts of starts
    return {"points": pts.tolist(), "starts": 64, "max_iterations": 1000, "rotations": "full"}


def test_health_answers_while_fits_run(models_dir: Path) -> None:
    app = create_app(models_dir, max_concurrent_fits=1, fit_timeout_s=60, queue_timeout_s=60)
    body = slow_body()
    with TestClient(app) as c:
        app.state.service.warm_up()
        results: list[int] = []
        threads = [
            threading.Thread(
                target=lambda: results.append(
                    c.post("/models/blob/complete", json=body).status_code
                )
            )
            for _ in range(1)
        ]
        for t in threads:
            t.start()
        deadline = time.monotonic() + 30
        while c.get("/health").json()["running_fits"] < 1:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        # a fit is running in the only worker: health and cheap reads stay fast
        for _ in range(5):
            t0 = time.perf_counter()
            h = c.get("/health")
            assert h.status_code == 200 and h.json()["running_fits"] == 1
            assert c.get("/models").status_code == 200
            assert time.perf_counter() - t0 < 1.0
        for t in threads:
            t.join(120)
        assert results == [200]


def test_busy_is_503_and_time_limit_is_504(models_dir: Path) -> None:
    app = create_app(models_dir, max_concurrent_fits=1, fit_timeout_s=60, queue_timeout_s=0.3)
    body = slow_body()
    with TestClient(app) as c:
        app.state.service.warm_up()
        first: list[httpx.Response] = []
        t = threading.Thread(
            target=lambda: first.append(c.post("/models/blob/complete", json=body))
        )
        t.start()
        while c.get("/health").json()["running_fits"] < 1:
            time.sleep(0.05)
        r = c.post("/models/blob/complete", json=body)
        assert r.status_code == 503 and r.headers["retry-after"]
        detail(r)
        t.join(120)
        assert first[0].status_code == 200
    app = create_app(models_dir, max_concurrent_fits=1, fit_timeout_s=0.3)
    with TestClient(app) as c:
        t0 = time.perf_counter()
        r = c.post("/models/blob/complete", json=body)
        assert r.status_code == 504, r.text
        assert "0.3" in detail(r)
        assert time.perf_counter() - t0 < 15


# ----------------------------------------------------------------------------- grasps, warp


def test_grasps_roundtrip_and_conflict(client: TestClient, models_dir: Path) -> None:
    g = client.get("/models/blob/grasps").json()
    assert g == {"version": 1, "grasps": []}
    r = client.put("/models/blob/grasps", json={"version": 1, "grasps": GRASPS})
    assert r.status_code == 200 and r.json()["version"] == 2
    assert r.json()["source"] == "user"  # which copy the save went to
    got = client.get("/models/blob/grasps").json()
    assert got["version"] == 2
    assert got["grasps"][0]["poses"][0]["position"] == POSE["position"]
    r = client.put("/models/blob/grasps", json={"version": 1, "grasps": []})
    assert r.status_code == 409 and "version 2" in detail(r)
    for bad in (
        {"version": 2, "grasps": [{"name": "x", "poses": []}]},
        {"version": 2, "grasps": [{"name": "x", "poses": [{"position": [0, 0]}]}]},
        {
            "version": 2,
            "grasps": [
                {"name": "x", "poses": [{"position": [0, 0, 0], "quaternion": [0, 0, 0, 0]}]}
            ],
        },
        {"version": 2, "grasps": GRASPS + GRASPS},  # duplicate names
        {"version": "2", "grasps": []},
        {"version": True, "grasps": []},
        {"grasps": []},
    ):
        r = client.put("/models/blob/grasps", json=bad)
        assert r.status_code == 422, (bad, r.text)
        detail(r)
    assert json.loads((models_dir / "blob" / "grasps.json").read_text())["version"] == 2
    assert client.put("/models/nope/grasps", json={"version": 0, "grasps": []}).status_code == 404


def test_warp_pose_and_poses(ro_client: TestClient, trained_dir: Path) -> None:
    client, models_dir = ro_client, trained_dir
    a = stored(models_dir)
    q = a["components"].shape[0]
    x = (0.5 * a["latent_std"]).tolist()
    # a pose at canonical point 11 lands on point 11 of the shape, then the rigid transform
    c11 = (a["center"] + a["scale"] * a["canonical"][11]).tolist()
    shape = np.asarray(client.post("/models/blob/shape", json={"latent": x}).json()["points"])
    R, t, s = rotation_z(90.0), np.array([1.0, 2.0, 3.0]), 0.5
    from shapespace.core.transforms import matrix_to_quaternion

    r = client.post(
        "/models/blob/warp",
        json={
            "latent": x,
            "poses": [{"name": "p", "position": c11}, POSE],
            "rotation": matrix_to_quaternion(R).tolist(),
            "translation": t.tolist(),
            "scale": s,
        },
    )
    assert r.status_code == 200, r.text
    poses = r.json()["poses"]
    np.testing.assert_allclose(poses[0]["position"], s * R @ shape[11] + t, atol=1e-9)
    single = client.post("/models/blob/warp", json={"latent": [0.0] * q, "pose": POSE}).json()
    assert len(single["poses"]) == 1
    for bad in (
        {"latent": x},  # neither
        {"latent": x, "pose": POSE, "poses": [POSE]},  # both
        {"latent": [0.0], "pose": POSE},
        {"latent": x, "pose": POSE, "scale": 0},
        {"latent": x, "pose": POSE, "scale": True},
        {"latent": x, "pose": POSE, "rotation": [0, 0, 0, 0]},
        {"latent": x, "pose": {**POSE, "position": [0, 0, True]}},
    ):
        r = client.post("/models/blob/warp", json=bad)
        assert r.status_code == 422, (bad, r.text)
        detail(r)


# ----------------------------------------------------------------------------- training


def test_training_job_end_to_end(client: TestClient, models_dir: Path) -> None:
    meshes = blob_meshes(2)
    files = [
        ("files", (f"{k}.ply", mesh_bytes(m), "application/octet-stream"))
        for k, m in meshes.items()
    ]
    form = {
        "name": "blob2",
        "category": "blob",
        "points": "50",
        "canonical": "blob_000",
        "max_iterations": "30",
    }
    r = client.post("/models", files=files, data=form)
    assert r.status_code == 202, r.text
    job = r.json()
    assert r.headers["location"] == f"/jobs/{job['id']}"
    deadline = time.monotonic() + 120
    while job["state"] not in ("done", "failed"):
        assert time.monotonic() < deadline, job
        time.sleep(0.2)
        job = client.get(f"/jobs/{job['id']}").json()
    assert job["state"] == "done", job
    assert job["progress"] == 1.0
    assert "blob2" in [m["name"] for m in client.get("/models").json()]
    info = client.get("/models/blob2").json()
    assert info["instances"] == sorted(meshes)
    assert (models_dir / "blob2" / "model.json").is_file()
    q = info["q"]
    assert client.post("/models/blob2/shape", json={"latent": [0.0] * q}).status_code == 200

    assert client.post("/models", files=files, data=form).status_code == 409
    bad_ext = [("files", ("a.ply", mesh_bytes(meshes["blob_000"]))), ("files", ("b.exe", b"MZ"))]
    r = client.post("/models", files=bad_ext, data={**form, "name": "other"})
    assert r.status_code == 415
    detail(r)
    r = client.post("/models", files=files[:1], data={**form, "name": "other"})
    assert r.status_code == 422
    detail(r)
    r = client.post("/models", files=files, data={**form, "name": "Bad Name"})
    assert r.status_code == 422
    r = client.post("/models", files=files, data={**form, "name": "x2", "points": "true"})
    assert r.status_code == 422
    r = client.post("/models", data=form)
    assert r.status_code == 422
    detail(r)


# ----------------------------------------------------------------------------- viewer, serve


def test_the_api_does_not_import_the_viewer() -> None:
    # the front ends meet only in app.service; serve wires them (a fresh interpreter: other
    # tests may have imported the viewer into this one)
    code = (
        "import sys, shapespace.app.api, shapespace.app.api.factory; "
        "bad = sorted(m for m in sys.modules if m.startswith(('shapespace.app.viewer', 'viser'))); "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr


def test_companions_run_beside_the_app_in_order(models_dir: Path) -> None:
    from contextlib import contextmanager

    events: list[str] = []

    def companion(tag: str):
        @contextmanager
        def run(app, service):
            assert service is app.state.service and service.model_names() == ["blob"]
            events.append(f"start {tag}")
            try:
                yield
            finally:
                events.append(f"stop {tag}")

        return run

    app = create_app(
        models_dir,
        companions=[companion("a"), companion("b")],
        on_started=lambda app: events.append("started"),
    )
    with TestClient(app) as c:
        assert c.get("/health").json()["viewer_port"] is None
        assert events == ["start a", "start b", "started"]
    assert events == ["start a", "start b", "started", "stop b", "stop a"]


def test_serve_app_starts_and_stops_the_viewer(models_dir: Path) -> None:
    from shapespace.app.cli.serve import create_serving_app

    app = create_serving_app(models_dir, viewer_port=0)
    assert app.state.viewer is None and app.state.viewer_port is None
    with TestClient(app) as c:
        port = c.get("/health").json()["viewer_port"]
        assert isinstance(port, int) and port > 0 and app.state.viewer.port == port
        assert httpx.get(f"http://127.0.0.1:{port}/", timeout=10).status_code == 200
    assert app.state.viewer is None and app.state.viewer_port is None
    with pytest.raises(httpx.HTTPError):
        httpx.get(f"http://127.0.0.1:{port}/", timeout=2)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_shapespace_serve_starts_and_answers(models_dir: Path) -> None:
    viewer_args = ["--viewer-port", str(free_port())]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "shapespace.app.cli",
            "serve",
            "--models",
            str(models_dir),
            "--port",
            "0",
            *viewer_args,
            "--log-level",
            "warning",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
        cwd=ROOT,
    )
    try:
        lines: list[str] = []
        port = None
        deadline = time.monotonic() + 60
        while port is None and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            m = re.search(r"shapespace API:\s+http://127\.0\.0\.1:(\d+)/", line)
            port = int(m.group(1)) if m else None
        assert port, "".join(lines)
        base = f"http://127.0.0.1:{port}"
        for _ in range(100):
            try:
                h = httpx.get(f"{base}/health", timeout=5)
                break
            except httpx.ConnectError:
                time.sleep(0.1)
        # the served folder's blob over the shipped models (--models overlays them)
        from shapespace.core.space.store import shipped_models

        assert h.json()["status"] == "ok"
        assert h.json()["models"] == 1 + len(shipped_models())
        # serve started the viewer beside the API, on the port it printed
        vport = h.json()["viewer_port"]
        out = proc.stdout.readline()
        assert f"shapespace viewer: http://127.0.0.1:{vport}/" in out, out
        assert httpx.get(f"http://127.0.0.1:{vport}/", timeout=10).status_code == 200
        assert "shapespace" in httpx.get(f"{base}/", timeout=5).text
        assert httpx.get(f"{base}/models/blob", timeout=5).json()["name"] == "blob"
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    assert proc.returncode in (0, 130), proc.stdout.read()  # 130: the CLI's Ctrl-C code


def test_serve_rejects_a_missing_models_folder(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "shapespace.app.cli",
            "serve",
            "--models",
            str(tmp_path / "none"),
            "--port",
            str(free_port()),
        ],
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
        timeout=60,
    )
    assert r.returncode == 2 and "does not exist" in r.stderr


# ----------------------------------------------------------------------------- shipped models


def test_default_app_serves_the_shipped_models() -> None:
    if not (ROOT / "models" / "mug" / "model.json").is_file():
        pytest.skip("models/mug not built")
    with TestClient(create_app()) as c:  # default: the user's folder over the shipped models
        names = [m["name"] for m in c.get("/models").json()]
        assert "mug" in names


def test_complete_a_generated_mug_view_with_the_shipped_model(tmp_path: Path) -> None:
    if not (ROOT / "models" / "mug" / "model.json").is_file():
        pytest.skip("models/mug not built")
    from shapespace.core.data.categories import CATEGORIES, instance_params
    from shapespace.core.data.sampling import partial_view, view_directions

    shutil.copytree(ROOT / "models" / "mug", tmp_path / "mug")  # never write into models/
    mesh = CATEGORIES["mug"].make_mesh(instance_params("mug", 3, 4242))
    view = partial_view(mesh, view_directions(6)[1])
    R, t = rotation_z(20.0), np.array([0.3, 0.1, 0.0])
    obs = view @ R.T + t
    with TestClient(create_app(tmp_path)) as c:
        r = c.post("/models/mug/complete", files={"file": ("view.ply", cloud_to_bytes(obs))})
        assert r.status_code == 200, r.text
        out = r.json()
    assert out["fit_quality"] > 0.8
    assert {g["name"] for g in out["grasps"]} >= {"handle", "rim"}
    # the completed mug lies where the observed one is: its points near the observed ones
    from scipy.spatial import cKDTree

    d, _ = cKDTree(np.asarray(out["points"])).query(obs)
    assert np.median(d) < 0.005
    # a partial view: the refinement left out the points hidden behind it
    assert any("not hidden behind it" in n for n in out["notes"])


def test_complete_takes_the_viewpoint_as_json_field_or_query(tmp_path: Path) -> None:
    if not (ROOT / "models" / "mug" / "model.json").is_file():
        pytest.skip("models/mug not built")
    from shapespace.core.data.categories import CATEGORIES, instance_params
    from shapespace.core.data.sampling import partial_view

    shutil.copytree(ROOT / "models" / "mug", tmp_path / "mug")
    mesh = CATEGORIES["mug"].make_mesh(instance_params("mug", 3, 4242))
    d = np.array([0.94, -0.27, 0.22])
    eye = mesh.centroid + 0.4 * d / np.linalg.norm(d)
    obs = partial_view(mesh, d, distance=0.4) - eye  # camera coordinates: the eye at 0
    with TestClient(create_app(tmp_path)) as c:
        a = c.post("/models/mug/complete",
                   json={"points": obs.tolist(), "viewpoint": [0.0, 0.0, 0.0]})
        b = c.post("/models/mug/complete?viewpoint=0&viewpoint=0&viewpoint=0",
                   files={"file": ("view.ply", cloud_to_bytes(obs))})
        off = c.post("/models/mug/complete?occlusion=false",
                     files={"file": ("view.ply", cloud_to_bytes(obs))})
        bad = [
            c.post("/models/mug/complete", json={"points": obs.tolist(), "viewpoint": [0, 0]}),
            c.post("/models/mug/complete",
                   json={"points": obs.tolist(), "viewpoint": [0, 0, "x"]}),
            c.post("/models/mug/complete?viewpoint=0&viewpoint=1",
                   files={"file": ("view.ply", cloud_to_bytes(obs))}),
            c.post("/models/mug/complete",
                   json={"points": obs.tolist(), "viewpoint": [0, 0, 1e300]}),
        ]
    for r in (a, b, off):
        assert r.status_code == 200, r.text
    for r in (a, b):
        assert any("given viewpoint)" in n for n in r.json()["notes"])
    np.testing.assert_allclose(a.json()["points"], b.json()["points"], atol=1e-9)
    assert not any("hidden" in n for n in off.json()["notes"])
    assert [r.status_code for r in bad] == [422, 422, 422, 422], [r.text for r in bad]


def test_a_hidden_handle_is_put_behind_the_body_unless_free_space_is_off(tmp_path: Path) -> None:
    """A held-out mug seen from behind its handle, in camera coordinates: with the viewpoint
    the fit chooses its pose by what the camera saw around the cloud (a note says so);
    ``free_space=false`` (query or JSON) keeps the lowest-energy pose; a non-boolean is 422."""
    if not (ROOT / "models" / "mug" / "model.json").is_file():
        pytest.skip("models/mug not built")
    from shapespace.core.data.categories import CATEGORIES, instance_params
    from shapespace.core.data.sampling import partial_view, view_eye

    shutil.copytree(ROOT / "models" / "mug", tmp_path / "mug")
    mesh = CATEGORIES["mug"].make_mesh(instance_params("mug", 2, 1000))  # handle at +x
    d = np.array([-1.0, 0.0, 0.1])
    obs = partial_view(mesh, d) - view_eye(mesh, d)  # camera coordinates: the eye at 0
    body = {"points": obs.tolist(), "viewpoint": [0.0, 0.0, 0.0]}
    with TestClient(create_app(tmp_path)) as c:
        on = c.post("/models/mug/complete", json=body)
        off_json = c.post("/models/mug/complete", json={**body, "free_space": False})
        off_query = c.post("/models/mug/complete?free_space=false&viewpoint=0&viewpoint=0"
                           "&viewpoint=0", files={"file": ("view.ply", cloud_to_bytes(obs))})
        bad = c.post("/models/mug/complete", json={**body, "free_space": "no"})
    for r in (on, off_json, off_query):
        assert r.status_code == 200, r.text
    swept = ["free space:" in " ".join(r.json()["notes"]) for r in (on, off_json, off_query)]
    assert swept == [True, False, False]
    assert on.json()["ambiguous"] and off_json.json()["ambiguous"]
    assert bad.status_code == 422, bad.text


def test_an_orientation_prior_puts_a_hidden_handle_on_its_true_side(tmp_path: Path) -> None:
    """The grasp trials' hardest view (26° off straight behind the handle of a held-out mug,
    in the mug's own frame): the view leaves the handle anywhere in an arc whose edge is the
    truth. ``rotation_prior`` (query or JSON) says the mug stands roughly as the model's
    canonical one: the warped handle grasp then lands on the true handle (+x), without it in
    the arc's middle, with ``up`` too; a negative, huge or non-numeric weight is 422."""
    if not (ROOT / "models" / "mug" / "model.json").is_file():
        pytest.skip("models/mug not built")
    from shapespace.core.data.categories import CATEGORIES, instance_params
    from shapespace.core.data.sampling import partial_view, view_eye

    shutil.copytree(ROOT / "models" / "mug", tmp_path / "mug")
    mesh = CATEGORIES["mug"].make_mesh(instance_params("mug", 1, 1000))  # handle at +x
    a = math.radians(-153.7)
    d = np.array([math.cos(a), math.sin(a), 0.05])
    obs, eye = partial_view(mesh, d), view_eye(mesh, d)
    body = {"points": obs.tolist(), "viewpoint": eye.tolist()}
    query = "&".join(f"viewpoint={float(v)!r}" for v in eye)
    with TestClient(create_app(tmp_path)) as c:
        plain = c.post("/models/mug/complete", json=body)
        prior_json = c.post("/models/mug/complete", json={**body, "rotation_prior": 20})
        prior_query = c.post(f"/models/mug/complete?rotation_prior=20&{query}",
                             files={"file": ("view.ply", cloud_to_bytes(obs))})
        bad = [c.post("/models/mug/complete", json={**body, "rotation_prior": v})
               for v in (-1, "x", 1e9)]
        with_up = c.post("/models/mug/complete",
                         json={**body, "rotation_prior": 20, "up": [0, 0, 1]})
    for r in (plain, prior_json, prior_query, with_up):
        assert r.status_code == 200, r.text

    def handle_side(r) -> float:  # degrees about the body's axis from +x (the true handle)
        (g,) = [g for g in r.json()["grasps"] if g["name"] == "handle"]
        x, y = np.asarray(g["poses"][-1]["position"])[:2] - [mesh.bounds[0][0] + 0.046, 0.0]
        return abs(math.degrees(math.atan2(y, x)))

    assert handle_side(plain) > 20.0
    assert handle_side(prior_json) < 10.0 and handle_side(prior_query) < 10.0
    assert handle_side(with_up) < 10.0  # the prior is turned with the cloud onto up
    assert [r.status_code for r in bad] == [422] * 3, [r.text for r in bad]


def test_docs_are_served_from_local_assets_when_installed(ro_client: TestClient) -> None:
    page = ro_client.get("/docs")
    assert page.status_code == 200 and "swagger-ui" in page.text
    try:
        import swagger_ui_bundle  # noqa: F401
    except ImportError:
        pytest.skip("swagger-ui-bundle-v2 not installed: /docs loads Swagger UI from a CDN")
    assert 'src="/_docs-assets/swagger-ui-bundle.js"' in page.text
    js = ro_client.get("/_docs-assets/swagger-ui-bundle.js")
    assert js.status_code == 200 and len(js.content) > 100_000

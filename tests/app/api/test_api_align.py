"""``POST /models`` with ``align``: a scrambled folder (turned, moved, one file in mm) trained
through the real FastAPI app and its training child; the job's answer carries the alignment
(one line per mesh, units, outliers), the report and contact sheet download from the model
folder; bad alignment options are refused before any work."""

from __future__ import annotations

import io
import json
import time
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from shapespace.app.api import create_app
from shapespace.core.data.categories import CATEGORIES
from shapespace.core.space import load_model
from shapespace.core.transforms import random_rotation

from tests._service_models import assert_surface_on_points


def _ply(mesh) -> bytes:
    buf = io.BytesIO()
    mesh.export(buf, file_type="ply")
    return buf.getvalue()


@pytest.fixture(scope="module")
def scrambled() -> list[tuple[str, bytes]]:
    mug = CATEGORIES["mug"]
    rng = np.random.default_rng(5)
    out = []
    for i in range(3):
        mesh = mug.make_mesh(mug.sample_params(rng))
        t = np.eye(4)
        t[:3, :3] = random_rotation(rng)
        t[:3, 3] = rng.uniform(-0.2, 0.2, 3)
        mesh.apply_transform(t)
        if i == 1:
            mesh.apply_scale(1000.0)  # exported in millimetres
        out.append((f"mug_{i}.ply", _ply(mesh)))
    return out


@pytest.fixture
def client(tmp_path: Path):
    (tmp_path / "models").mkdir()
    app = create_app(tmp_path / "models", fit_timeout_s=60, queue_timeout_s=60)
    with TestClient(app) as c:
        yield c


def _files(items):
    return [("files", (n, b, "application/octet-stream")) for n, b in items]


FORM = {"name": "mugs", "category": "mug", "points": "100", "max_iterations": "30"}


def test_training_with_align_reports_and_serves_the_contact_sheet(client, scrambled, tmp_path):
    r = client.post("/models", files=_files(scrambled), data={**FORM, "align": "true"})
    assert r.status_code == 202, r.text
    job = r.json()
    deadline = time.monotonic() + 240
    while job["state"] not in ("done", "failed"):
        assert time.monotonic() < deadline, job
        time.sleep(0.3)
        job = client.get(f"/jobs/{job['id']}").json()
    assert job["state"] == "done", job
    al = job["result"]["alignment"]
    assert al["mixed_units"] is True and al["outliers"] == [] and al["dropped"] == []
    assert len(al["lines"]) == 3
    assert al["lines"][1].startswith("mug_1: mm (×0.001)")
    assert al["meshes"]["mug_0"]["unit"] == "m"
    assert job["result"]["canonical"] in ("mug_0", "mug_1", "mug_2")
    sheet = client.get(al["contact_sheet"])
    assert sheet.status_code == 200 and sheet.headers["content-type"] == "image/png"
    assert sheet.content[:4] == b"\x89PNG"
    report = client.get(al["report"])
    assert report.status_code == 200 and "| mug_1 | mm |" in report.text
    record = client.get("/models/mugs/alignment/alignment.json").json()
    assert record["meshes"]["mug_1"]["scale"] == pytest.approx(0.001)
    # the model learnt the aligned meshes: upright on the floor, in metres
    shape = np.asarray(client.get("/models/mugs/canonical").json()["points"])
    assert shape[:, 2].min() == pytest.approx(0.0, abs=5e-3)
    assert 0.05 < float(np.ptp(shape[:, 2])) < 0.2
    assert_surface_on_points(load_model(tmp_path / "models" / "mugs"))  # mesh aligned too
    for bad in ("/models/mugs/alignment/arrays.npz", "/models/mugs/alignment/..%2Fmodel.json",
                "/models/nothere/alignment/contact_sheet.png"):
        assert client.get(bad).status_code == 404, bad


def test_alignment_options_are_checked_before_any_work(client, scrambled):
    files = _files(scrambled)
    cases = [
        {"units": "mm"},  # without align
        {"align": "true", "units": "furlong"},
        {"align": "true", "up": "[0, 0]"},
        {"align": "true", "up": "not json"},
        {"align": "true", "overrides": json.dumps({"mug_9": {"skip": True}})},
        {"align": "true", "overrides": json.dumps({"mug_0": {"spin": 1}})},
        {"align": "true", "overrides": "[1, 2]"},
        {"align": "true", "overrides": "x" * 70000},
    ]
    for extra in cases:
        r = client.post("/models", files=files, data={**FORM, **extra})
        assert r.status_code == 422, (extra, r.text)
        assert r.json()["detail"], extra
    assert "mugs" not in [m["name"] for m in client.get("/models").json()]

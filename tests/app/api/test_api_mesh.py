"""``output=mesh`` of ``POST /models/{name}/complete`` through the real app: the completed
mesh as PLY or GLB, its summary header, closed, and where the fitted field puts it (checked
against the model's own field evaluated directly); a points-only model answers 422 (and to
``refine=true``, before the fit)."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from fastapi.testclient import TestClient
from shapespace.app.api import create_app
from shapespace.core import space as ss
from shapespace.core.transforms import quaternion_to_matrix

from tests._service_models import blob_meshes, rotation_z, train_blob


@pytest.fixture(scope="module")
def mesh_models(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("mesh-models")
    meshes = blob_meshes(2)
    clouds = {k: np.asarray(m.vertices, dtype=float) for k, m in meshes.items()}
    model = ss.train(clouds, ss.TrainParams(points=60, canonical="blob_000", workers=1,
                                            max_iterations=40),
                     name="solid", category="blob", progress=False, meshes=meshes)
    ss.save_model(model, root / "solid")
    train_blob(root, name="dots")  # from clouds: points only
    return root


@pytest.fixture(scope="module")
def client(mesh_models: Path):
    app = create_app(mesh_models, fit_timeout_s=60, queue_timeout_s=60)
    with TestClient(app) as c:
        yield c


@pytest.mark.parametrize("fmt", ["ply", "glb"])
def test_complete_answers_the_completed_mesh(client: TestClient, mesh_models: Path, fmt):
    model = ss.load_model(mesh_models / "solid")
    obs = ss.deform(model, model.training_latents[2]) @ rotation_z(30.0).T + [0.1, 0.0, 0.2]
    r = client.post(f"/models/solid/complete?output=mesh&mesh_format={fmt}&starts=8",
                    json={"points": obs.tolist()})
    assert r.status_code == 200, r.text
    assert f'filename="solid-completed-mesh.{fmt}"' in r.headers["content-disposition"]
    summary = json.loads(r.headers["x-shapespace-fit"])
    assert summary["mesh"]["faces"] == len(model.surface.faces)
    assert summary["mesh"]["folded"] is False
    got = trimesh.load(io.BytesIO(r.content), file_type=fmt, force="mesh", process=True)
    assert got.is_watertight and len(got.faces) == len(model.surface.faces)
    # the vertices are the canonical surface through the fitted field and pose
    V = model.center + model.scale * model.surface.vertices
    x = np.asarray(summary["latent"])
    R = quaternion_to_matrix(np.asarray(summary["rotation"]))
    expected = summary["scale"] * (V + ss.displacement(model, x, V)) @ R.T + summary[
        "translation"]
    dist, _ = trimesh.proximity.ProximityQuery(got).vertex(expected)
    assert dist.max() < 1e-5  # float32 in the file
    # and the fit found the instance: the mesh sits on the observed points
    assert np.abs(got.bounds - np.array([obs.min(0), obs.max(0)])).max() < 0.01


def test_points_only_model_and_bad_format_are_422(client: TestClient):
    r = client.post("/models/dots/complete?output=mesh",
                    json={"points": np.random.default_rng(0).normal(size=(50, 3)).tolist()})
    assert r.status_code == 422 and "points only" in r.json()["detail"]
    r = client.post("/models/dots/complete?refine=true",
                    json={"points": np.random.default_rng(0).normal(size=(50, 3)).tolist()})
    assert r.status_code == 422 and "points only" in r.json()["detail"]
    r = client.post("/models/solid/complete?output=mesh&mesh_format=dae",
                    json={"points": [[0, 0, 0]] * 20})
    assert r.status_code == 422

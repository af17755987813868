"""A tiny trained model for the service/API tests: ellipsoids ("blob"), trained in seconds;
and the shared helpers of the ``tests/test_service_*.py`` files (independent references from
the stored arrays, grasps, slow clouds, job polling)."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import trimesh

if TYPE_CHECKING:
    from shapespace.app.service import Service

# (a, b, c) semi-axes in metres; instance 0 is the canonical
AXES = (
    (0.05, 0.04, 0.06),
    (0.06, 0.04, 0.05),
    (0.045, 0.05, 0.07),
    (0.055, 0.035, 0.06),
    (0.05, 0.05, 0.05),
)


def blob_meshes(subdivisions: int = 3) -> dict[str, trimesh.Trimesh]:
    """Ellipsoid meshes ``blob_000`` ... standing on z = 0."""
    out = {}
    for i, (a, b, c) in enumerate(AXES):
        m = trimesh.creation.icosphere(subdivisions=subdivisions)
        m.apply_scale((a, b, c))
        m.apply_translation((0.0, 0.0, c))
        out[f"blob_{i:03d}"] = m
    return out


def train_blob(folder: Path, name: str = "blob", points: int = 60) -> Path:
    """Train the blob model into ``folder/name`` (a few seconds) and return its folder."""
    from shapespace.core.space import TrainParams, save_model, train

    # the vertices of an icosphere are an even surface sampling already (no ray casting)
    clouds = {k: np.asarray(m.vertices, dtype=float) for k, m in blob_meshes(2).items()}
    model = train(
        clouds,
        TrainParams(points=points, canonical="blob_000", workers=1, max_iterations=40),
        name=name,
        category="blob",
        progress=False,
    )
    return save_model(model, folder / name)


def mesh_bytes(mesh: trimesh.Trimesh, fmt: str = "ply") -> bytes:
    return mesh.export(file_type=fmt)


def rotation_z(deg: float) -> np.ndarray:
    t = np.deg2rad(deg)
    return np.array([[np.cos(t), -np.sin(t), 0.0], [np.sin(t), np.cos(t), 0.0], [0.0, 0.0, 1.0]])


# ----------------------------------------------------------------------------- service tests

GRASPS = [
    {
        "name": "side",
        "poses": [
            {"name": "pre", "position": [0.09, 0.0, 0.06], "quaternion": [1, 0, 0, 0]},
            {
                "name": "grasp",
                "position": [0.06, 0.0, 0.06],
                "quaternion": [0.0, 0.0, 0.7071067811865476, 0.7071067811865476],
                "params": {"opening": 0.08},
            },
        ],
    }
]



def copy_models(trained_dir: Path, tmp_path: Path) -> Path:
    """A private copy of ``trained_dir`` (tests write grasps and new models) plus two broken
    folders (one unreadable, one with an invalid name)."""
    d = tmp_path / "models"
    shutil.copytree(trained_dir, d)
    (d / "broken").mkdir()
    (d / "broken" / "model.json").write_text("{not json")
    (d / "Bad.Name").mkdir()
    return d


def arrays(models_dir: Path, name: str = "blob") -> dict[str, np.ndarray]:
    with np.load(models_dir / name / "arrays.npz", allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def card(models_dir: Path, name: str = "blob") -> dict:
    return json.loads((models_dir / name / "model.json").read_text())


def reference_weights(a: dict[str, np.ndarray], x: np.ndarray) -> np.ndarray:
    """W(x) = reshape(μ + s ⊙ (L x)) (normalised frame), METHOD.md §2."""
    return a["weights_mean"] + a["weights_std"] * np.tensordot(x, a["components"], axes=1)


def reference_field(a: dict[str, np.ndarray], beta: float, x: np.ndarray, p_m: np.ndarray):
    """p + v(p) in metres for query points ``p_m`` (K, 3), from the stored arrays."""
    c, s = a["center"], float(a["scale"])
    p = (p_m - c) / s
    d2 = ((p[:, None, :] - a["canonical"][None]) ** 2).sum(-1)
    g = np.exp(-d2 / (2 * beta**2))
    return c + s * (p + g @ reference_weights(a, x))


def exact_observation(svc: Service, x: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    shape = np.asarray(svc.shape("blob", x.tolist())["points"])
    return shape @ R.T + t



def slow_cloud() -> np.ndarray:
    rng = np.random.default_rng(1)
    return rng.normal(size=(20000, 3)) * np.array([0.05, 0.04, 0.06])


# a legitimately long fit (a few seconds here): 64 yaw angles x 6 tilts of starting rotations
SLOW = {"starts": 64, "max_iterations": 1000, "rotations": "full"}


def wait_job(svc: Service, job_id: str, timeout: float = 120.0) -> dict:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        j = svc.job(job_id)
        if j["state"] in ("done", "failed"):
            return j
        time.sleep(0.1)
    raise AssertionError(f"job {job_id} did not finish: {svc.job(job_id)}")


def assert_surface_on_points(model) -> None:
    """The model's closed canonical surface lies where its canonical points are (both in
    metres): the surface must come from the canonical mesh in the aligned frame."""
    import trimesh
    from shapespace.core.metrics import point_to_mesh
    from shapespace.core.space import canonical_shape

    assert model.surface is not None
    mesh = trimesh.Trimesh(model.center + model.scale * np.asarray(model.surface.vertices),
                           np.asarray(model.surface.faces), process=False)
    d = point_to_mesh(canonical_shape(model), mesh)
    assert float(np.median(d)) < 0.003, f"surface {np.median(d) * 1000:.1f} mm off its points"

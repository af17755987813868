"""A tiny trained model for the service/API tests: ellipsoids ("blob"), trained in seconds."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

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
    from shapespace.core.shape_space import TrainParams, save_model, train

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

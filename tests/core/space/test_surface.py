"""``core.space.surface``: the closed canonical surface kept at training, stored (format 2,
version-1 folders points-only), and carried through the field with the fit's pose, checked
against ``space.displacement`` (the field evaluated directly) and known rigid transforms."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from shapespace.core import space as ss
from shapespace.core.errors import InvalidInputError
from shapespace.core.metrics import point_to_mesh
from shapespace.core.space.surface import (
    completed_mesh,
    mesh_bytes,
    warp_surface,
)
from shapespace.core.transforms import quaternion_to_matrix


@pytest.fixture(scope="module")
def tiny():
    """A tiny mug model (5 generated mugs, M = 150) trained with the canonical mesh."""
    from shapespace.core.data.categories import CATEGORIES, instance_params
    from shapespace.core.data.sampling import full_view

    mug = CATEGORIES["mug"]
    meshes = {f"mug_{i:03d}": mug.make_mesh(instance_params("mug", i, 0)) for i in range(5)}
    clouds = {k: full_view(m, n_points=300, subdivisions=1) for k, m in meshes.items()}
    params = ss.TrainParams(points=150, canonical="mug_000", max_iterations=40, workers=1,
                            beta=1.0, components=3)
    model = ss.train(clouds, params, name="tiny", category="mug", progress=False,
                     meshes={"mug_000": meshes["mug_000"]})
    return model, meshes["mug_000"]


def test_training_keeps_the_canonical_mesh_closed_in_the_normalised_frame(tiny):
    model, mesh = tiny
    s = model.surface
    assert s is not None and s.source == "mesh of mug_000"
    metres = model.center + model.scale * s.vertices
    tm = trimesh.Trimesh(metres, s.faces, process=False)
    assert tm.is_watertight and tm.volume > 0
    # the body and handle of the generated mug unioned: on the input surface, same volume
    assert point_to_mesh(metres, mesh).max() < 1e-5
    assert tm.volume == pytest.approx(mesh.volume, rel=0.01)


def test_warp_is_the_field_at_the_vertices_then_the_pose(tiny, rng):
    model, _ = tiny
    V = model.center + model.scale * model.surface.vertices
    x = rng.normal(size=model.q) * model.latent_std
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    t, s = np.array([0.3, -0.1, 0.7]), 1.3
    out = warp_surface(model, x, q, t, s)
    expected = s * (V + ss.displacement(model, x, V)) @ quaternion_to_matrix(q).T + t
    np.testing.assert_allclose(out.vertices, expected, atol=1e-12)
    np.testing.assert_array_equal(out.faces, model.surface.faces)
    assert not out.folded and out.notes == () and out.suspect_reason is None
    assert out.to_trimesh().is_watertight  # closed in, closed out
    # a fit result's fields give the same mesh
    from types import SimpleNamespace

    r = SimpleNamespace(latent=x, rotation=q, translation=t, scale=s)
    np.testing.assert_array_equal(completed_mesh(model, r).vertices, out.vertices)


def test_a_folding_field_is_detected_and_reported(tiny):
    model, _ = tiny
    wild = 60.0 * model.latent_std * np.array([1.0, -1.0, 1.0])
    out = warp_surface(model, wild)
    assert out.folded
    assert out.inverted_faces > 0 or out.folded_vertices > 0
    assert "folds" in out.notes[0] and "folds" in out.suspect_reason


@pytest.mark.parametrize("fmt", ["ply", "obj", "stl", "glb"])
def test_mesh_files_read_back(tiny, fmt):
    import io

    model, _ = tiny
    out = warp_surface(model, np.zeros(model.q))
    data = mesh_bytes(out, fmt)
    back = trimesh.load(io.BytesIO(data), file_type=fmt, force="mesh", process=True)
    assert len(back.faces) == len(out.faces)
    assert back.volume == pytest.approx(out.to_trimesh().volume, rel=1e-4)


def test_unknown_mesh_format_and_bad_pose_are_clear_errors(tiny):
    model, _ = tiny
    out = warp_surface(model, np.zeros(model.q))
    with pytest.raises(InvalidInputError):
        mesh_bytes(out, "dae")
    with pytest.raises(InvalidInputError):
        warp_surface(model, np.zeros(model.q), scale=-1.0)
    with pytest.raises(InvalidInputError):
        warp_surface(model, np.zeros(model.q + 1))


def test_format_2_round_trip_and_version_1_loads_points_only(tiny, tmp_path):
    model, _ = tiny
    folder = ss.save_model(model, tmp_path / "tiny")
    card = json.loads((folder / "model.json").read_text())
    assert card["format_version"] == 2 == ss.FORMAT_VERSION
    assert card["surface"]["faces"] == len(model.surface.faces)
    back = ss.load_model(folder)
    np.testing.assert_array_equal(back.surface.vertices, model.surface.vertices)
    np.testing.assert_array_equal(back.surface.faces, model.surface.faces)
    x = 0.5 * model.latent_std
    np.testing.assert_array_equal(warp_surface(back, x).vertices, warp_surface(model, x).vertices)

    # a version-1 folder (written before the surface): loads, points only, says so
    card["format_version"] = 1
    del card["surface"]
    (folder / "model.json").write_text(json.dumps(card))
    with np.load(folder / "arrays.npz") as npz:
        arrays = {k: npz[k] for k in npz.files if not k.startswith("surface_")}
    np.savez(folder / "arrays.npz", **arrays)
    old = ss.load_model(folder)
    assert old.surface is None
    np.testing.assert_array_equal(ss.deform(old, x), ss.deform(model, x))
    with pytest.raises(InvalidInputError, match="points only"):
        warp_surface(old, x)


def test_broken_surface_arrays_are_refused(tiny, tmp_path):
    model, _ = tiny
    folder = ss.save_model(model, tmp_path / "tiny")
    with np.load(folder / "arrays.npz") as npz:
        arrays = {k: npz[k] for k in npz.files}
    arrays["surface_faces"] = arrays["surface_faces"] + len(arrays["surface_vertices"])
    np.savez(folder / "arrays.npz", **arrays)
    from shapespace.core.errors import ModelFormatError

    with pytest.raises(ModelFormatError, match="surface_faces"):
        ss.load_model(folder)


def test_model_trained_from_clouds_is_points_only():
    rng = np.random.default_rng(1)
    base = rng.normal(size=(120, 3)) * 0.03
    clouds = {f"b{i}": base * (1 + 0.1 * i) for i in range(3)}
    model = ss.train(clouds, ss.TrainParams(points=60, workers=1, canonical="b0",
                                            max_iterations=10, components=1),
                     name="b", category="blob", progress=False)
    assert model.surface is None

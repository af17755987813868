"""core.grasping.physics.collision: mesh validation, convex decomposition, the on-disk cache."""

from __future__ import annotations

import time

import numpy as np
import pytest
import trimesh
from shapespace.core.data.categories import mug
from shapespace.core.errors import InvalidInputError
from shapespace.core.grasping.physics.collision import (
    DecompositionParams,
    collision_hulls,
    mesh_key,
    prepare_mesh,
)

from tests.conftest import shared_path


def inside_hulls(hulls: list[trimesh.Trimesh], points: np.ndarray) -> np.ndarray:
    """``(N,)`` whether each of ``points`` ``(N, 3)`` lies inside some convex hull (half-space
    test on the hull's face planes, independent of the decomposition code)."""
    out = np.zeros(len(points), bool)
    for h in hulls:
        n = h.face_normals  # (F, 3) outward
        d = np.einsum("fi,fi->f", n, h.triangles[:, 0])
        out |= np.all(points @ n.T - d[None] <= 1e-9, axis=1)
    return out


def box(size, center=(0.0, 0.0, 0.0)) -> trimesh.Trimesh:
    b = trimesh.creation.box(size)
    b.apply_translation(center)
    return b


# --- validation ---------------------------------------------------------------------------


def test_empty_and_non_mesh_rejected():
    with pytest.raises(InvalidInputError, match="empty"):
        prepare_mesh(trimesh.Trimesh())
    with pytest.raises(InvalidInputError, match="triangle mesh"):
        prepare_mesh(np.zeros((10, 3)))


def test_non_watertight_rejected():
    b = box([0.05, 0.05, 0.05])
    open_box = trimesh.Trimesh(b.vertices, b.faces[:-2], process=False)
    with pytest.raises(InvalidInputError, match="watertight"):
        prepare_mesh(open_box)


def test_huge_tiny_and_nan_rejected():
    with pytest.raises(InvalidInputError, match="metres"):
        prepare_mesh(box([10.0, 10.0, 10.0]))  # millimetres given as metres, say
    with pytest.raises(InvalidInputError, match="metres"):
        prepare_mesh(box([0.001, 0.001, 0.001]))
    b = box([0.05, 0.05, 0.05])
    v = b.vertices.copy()
    v[0, 0] = np.nan
    with pytest.raises(InvalidInputError, match="finite"):
        prepare_mesh(trimesh.Trimesh(v, b.faces, process=False))


def test_overlapping_parts_are_unioned():
    # two 4 cm cubes overlapping by 2 cm along x: union volume 6 x 4 x 4 cm
    parts = trimesh.util.concatenate([box([0.04] * 3), box([0.04] * 3, (0.02, 0, 0))])
    assert parts.volume == pytest.approx(2 * 0.04**3)  # the raw sum double counts
    solid = prepare_mesh(parts)
    assert solid.is_watertight
    assert solid.volume == pytest.approx(0.06 * 0.04 * 0.04, rel=1e-5)


def test_zero_volume_slivers_dropped():
    # a scan's double-sided flap: two triangles with opposite winding on the same vertices
    b = box([0.05, 0.05, 0.05])
    flap_v = np.array([[0.1, 0, 0], [0.11, 0, 0], [0.1, 0.01, 0]])
    mesh = trimesh.Trimesh(
        np.vstack([b.vertices, flap_v]),
        np.vstack([b.faces, [[8, 9, 10], [8, 10, 9]]]),
        process=False,
    )
    solid = prepare_mesh(mesh)
    assert solid.volume == pytest.approx(0.05**3, rel=1e-6)
    np.testing.assert_allclose(solid.bounds, b.bounds, atol=1e-7)  # the flap is gone


def test_inverted_mesh_is_turned_outwards():
    b = box([0.05, 0.05, 0.05])
    b.invert()
    assert b.volume < 0
    assert prepare_mesh(b).volume == pytest.approx(0.05**3, rel=1e-6)


# --- decomposition and cache --------------------------------------------------------------


def test_box_is_one_hull_of_its_volume(tmp_path):
    b = box([0.05, 0.06, 0.1], (0, 0, 0.05))
    hulls = collision_hulls(b, tmp_path)
    assert sum(h.volume for h in hulls) == pytest.approx(b.volume, rel=0.02)
    lo, hi = np.min([h.bounds[0] for h in hulls], 0), np.max([h.bounds[1] for h in hulls], 0)
    np.testing.assert_allclose(lo, b.bounds[0], atol=1e-4)
    np.testing.assert_allclose(hi, b.bounds[1], atol=1e-4)


def test_cache_hit_is_identical_and_keyed_by_content(tmp_path):
    b = box([0.05, 0.06, 0.1])
    first = collision_hulls(b, tmp_path)
    files = list(tmp_path.glob("hulls-*.npz"))
    assert len(files) == 1 and mesh_key(b)[:40] in files[0].name
    stamp = files[0].stat().st_mtime_ns
    again = collision_hulls(b.copy(), tmp_path)  # same content, another object
    assert files[0].stat().st_mtime_ns == stamp  # read, not rewritten
    assert len(again) == len(first)
    for h1, h2 in zip(first, again, strict=True):
        np.testing.assert_array_equal(h1.vertices, h2.vertices)
        np.testing.assert_array_equal(h1.faces, h2.faces)
    moved = b.copy()
    moved.apply_translation([0.001, 0, 0])
    assert mesh_key(moved) != mesh_key(b)
    assert mesh_key(b, DecompositionParams(threshold=0.1)) != mesh_key(b)
    collision_hulls(moved, tmp_path)
    assert len(list(tmp_path.glob("hulls-*.npz"))) == 2


def test_broken_cache_entry_is_recomputed(tmp_path):
    b = box([0.05, 0.06, 0.1])
    collision_hulls(b, tmp_path)
    (path,) = tmp_path.glob("hulls-*.npz")
    path.write_bytes(b"not an npz")
    hulls = collision_hulls(b, tmp_path)
    assert sum(h.volume for h in hulls) == pytest.approx(b.volume, rel=0.02)
    assert path.read_bytes()[:2] == b"PK"  # rewritten as a zip (npz)


@pytest.mark.slow
def test_mug_handle_and_cavity_stay_open(tmp_path):
    p = mug.canonical_params()
    mesh = mug.make_mesh(p)
    t = time.process_time()  # CPU time (all threads): independent of other load
    hulls = collision_hulls(mesh, tmp_path)
    assert time.process_time() - t < 20.0
    _, x0, a = mug._handle_geometry(p)
    zc = 0.5 * (p.handle_top + p.handle_bottom) * p.height
    hole = np.array([[x0 + 0.5 * a, 0.0, zc]])  # between the handle and the body
    cavity = np.array([[0.0, 0.0, z] for z in (0.03, 0.06, 0.09)])  # inside the cup
    handle = np.array([[x0 + a, 0.0, zc]])  # on the handle's centreline
    wall = np.array([[p.outer_radius(0.05) - 0.5 * p.wall, 0.0, 0.05]])
    assert not inside_hulls(hulls, hole).any()
    assert not inside_hulls(hulls, cavity).any()
    assert inside_hulls(hulls, handle).all() and inside_hulls(hulls, wall).all()
    # the hulls cover the mesh: 98% of surface samples lie within 2 mm of a hull
    solid = prepare_mesh(mesh)
    pts = trimesh.sample.sample_surface(solid, 500, seed=0)[0]
    d = np.min([np.abs(trimesh.proximity.signed_distance(h, pts)) for h in hulls], axis=0)
    covered = inside_hulls(hulls, pts) | (d < 2e-3)
    assert covered.mean() > 0.98


@pytest.mark.slow
def test_ycb_mug_decomposition_within_20_s_keeps_the_handle_open(tmp_path):
    mesh = trimesh.load(shared_path("data", "ycb", "mug_025.ply"), force="mesh")
    t = time.process_time()  # CPU time (all threads): independent of other load
    hulls = collision_hulls(mesh, tmp_path)
    seconds = time.process_time() - t
    assert seconds < 20.0, f"decomposition took {seconds:.1f} s of CPU"
    # the scan's handle (towards +x) spans x 0.061-0.070 at mid height; the hole lies
    # between it and the wall (x ~ 0.043), the cavity around the axis
    assert not inside_hulls(hulls, np.array([[0.053, -0.003, 0.045]])).any()
    assert not inside_hulls(hulls, np.array([[0.0, 0.0, 0.05]])).any()
    assert inside_hulls(hulls, np.array([[0.066, -0.003, 0.045]])).all()

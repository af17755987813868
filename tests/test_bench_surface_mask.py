"""benchmarks/bench_surface.py's masked surface RMS (the YCB scan's filled cavity left out):
closed forms on parallel plates, and the mask drops both surfaces' samples in the cylinder."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from shapespace.core.metrics import point_to_mesh, surface_distances

from tests._benchmarks import load_benchmark


def _plate(x0, x1, y0, y1, z):
    v = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], float)
    return trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], process=False)


def test_masked_rms_leaves_out_the_cylinder_on_both_sides():
    b = load_benchmark("bench_surface")
    box = (0.02, 0.01, 0.03)  # r < 20 mm, 10 < z < 30 mm
    inside, far = _plate(-0.01, 0.01, -0.01, 0.01, 0.02), _plate(0.1, 0.12, 0.1, 0.12, 0.0)
    true = trimesh.util.concatenate([inside, far])
    # far plate 1 mm off; the plate inside the cylinder 5 mm off (and still inside it)
    moved = trimesh.util.concatenate([_plate(-0.01, 0.01, -0.01, 0.01, 0.025),
                                      _plate(0.1, 0.12, 0.1, 0.12, 0.001)])
    assert b.masked_rms(true, moved, box) == pytest.approx(0.001, rel=1e-4)
    # without the mask (a cylinder that holds nothing) the inner plate's 5 mm count
    plain = b.masked_rms(true, moved, (0.0, 1.0, 2.0))
    assert plain > 0.003  # about sqrt((5² + 1²) / 2) mm: half the area is inside
    d = surface_distances(true, moved, samples=4000)
    assert plain == pytest.approx(d.rms, rel=1e-9)  # the same samples as surface_distances


def test_the_ycb_mask_holds_the_scans_fill_where_it_has_no_inner_wall():
    """The premise of ``YCB_FILLED``, read off the scan: above 45 mm it has its inner wall
    (r 38-40 mm), below 35 mm none, only a surface 19-33 mm from the axis (the fill); the
    cylinder holds all of that fill and none of the wall."""
    b = load_benchmark("bench_surface")
    if not b.YCB.exists():
        pytest.skip("no ../shared/data/ycb/mug_025.ply")
    mesh = trimesh.load(b.YCB, process=False)
    pts, _ = trimesh.sample.sample_surface(mesh, 40000, seed=0)
    r, z = np.hypot(pts[:, 0], pts[:, 1]), pts[:, 2]
    inside = ~b._outside(pts, b.YCB_FILLED)
    low, high = (z > 0.010) & (z < 0.035), (z > 0.045) & (z < 0.075)
    wall = (r >= 0.038) & (r < 0.040)
    assert (high & wall).sum() > 1000 and not (high & inside).any()
    assert not (low & wall).any()
    fill = low & (r < 0.033)
    assert fill.sum() > 0.05 * len(pts) and inside[fill].all()


def test_scan_without_fill_drops_the_faces_centred_in_the_cylinder_alone():
    """Closed form: a plate inside ``YCB_FILLED`` goes, a plate outside stays, and a face that
    reaches into the cylinder with its centre outside it stays whole."""
    b = load_benchmark("bench_surface")
    r_max, z_lo, z_hi = b.YCB_FILLED
    z = 0.5 * (z_lo + z_hi)
    inside = _plate(-0.01, 0.01, -0.01, 0.01, z)  # r <= 14 mm, mid-height
    outside = _plate(0.1, 0.12, 0.1, 0.12, z)
    reach = trimesh.Trimesh([[r_max - 0.002, 0, z], [r_max + 0.02, -0.01, z],
                             [r_max + 0.02, 0.01, z]], [[0, 1, 2]], process=False)
    mesh = trimesh.util.concatenate([inside, outside, reach])
    kept = b.scan_without_fill(mesh)
    assert np.array_equal(kept.triangles, np.concatenate([outside.triangles, reach.triangles]))
    assert len(kept.vertices) == 7  # the inside plate's 4 vertices dropped with its faces


def test_scan_without_fill_removes_the_scans_fill_and_keeps_its_walls():
    """On the scan: the faces kept are exactly those centred outside the cylinder (by the
    cylinder's own closed form), in order; the area removed is the scan's area inside it;
    the fill (below 35 mm, 19-33 mm from the axis) is gone and the inner wall above 45 mm
    stays (samples of the scan: off / on the kept surface)."""
    b = load_benchmark("bench_surface")
    if not b.YCB.exists():
        pytest.skip("no ../shared/data/ycb/mug_025.ply")
    mesh = trimesh.load(b.YCB, process=False)
    kept = b.scan_without_fill(mesh)
    c = mesh.triangles_center
    r_max, z_lo, z_hi = b.YCB_FILLED
    centred_in = (np.hypot(c[:, 0], c[:, 1]) < r_max) & (c[:, 2] > z_lo) & (c[:, 2] < z_hi)
    assert 0 < centred_in.sum() < len(c)
    assert np.array_equal(kept.triangles, mesh.triangles[~centred_in])
    pts, _ = trimesh.sample.sample_surface(mesh, 20000, seed=0)
    r, z = np.hypot(pts[:, 0], pts[:, 1]), pts[:, 2]
    in_cyl = (r < r_max) & (z > z_lo) & (z < z_hi)
    removed = mesh.area - kept.area
    assert removed == pytest.approx(mesh.area * in_cyl.mean(), rel=0.05)
    assert removed > 0.1 * mesh.area  # the fill is a large part of the scan
    fill = (z > 0.010) & (z < 0.035) & (r < 0.033)
    wall = (z > 0.045) & (z < 0.075) & (r >= 0.038) & (r < 0.040)
    assert fill.sum() > 1000 and wall.sum() > 500
    assert np.all(point_to_mesh(pts[fill], kept) > 1e-4)
    assert np.all(point_to_mesh(pts[wall], kept) < 1e-9)

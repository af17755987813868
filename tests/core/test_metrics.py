"""Tests of core/metrics.py: the completion error, Chamfer, grasp errors, the fit-quality
fraction and the RMS radius on closed forms."""

from __future__ import annotations

import math

import numpy as np
import pytest
from shapespace.core.errors import InvalidInputError
from shapespace.core.metrics import (
    chamfer,
    completion_error,
    fraction_within,
    grasp_errors,
    rms_radius,
)
from shapespace.core.transforms import axis_angle_to_matrix, random_rotation

from tests._eval_helpers import make_grasp


def _grid(n: int = 5, spacing: float = 1.0) -> np.ndarray:
    g = np.arange(n) * spacing
    return np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)



def test_completion_error_identical_is_zero():
    p = _grid()
    assert completion_error(p, p) == 0.0
    assert chamfer(p, p) == 0.0


def test_completion_error_constant_offset_is_its_square():
    p = _grid(spacing=1.0)
    offset = np.array([0.1, -0.2, 0.05])  # far below half the spacing: NN = own point
    assert completion_error(p, p + offset) == pytest.approx(float(offset @ offset), rel=1e-12)


def test_completion_error_is_directed_gt_to_prediction():
    gt = np.zeros((1, 3))
    pred = np.array([[1.0, 0, 0], [10.0, 0, 0]])  # a far extra predicted point costs nothing
    assert completion_error(gt, pred) == pytest.approx(1.0)
    # the other direction averages over both predicted points: (1 + 100) / 2
    assert completion_error(pred, gt) == pytest.approx(50.5)


def test_chamfer_closed_form_and_symmetry():
    a = np.zeros((1, 3))
    b = np.array([[1.0, 0, 0], [3.0, 0, 0]])
    # a->b: 1; b->a: (1 + 9) / 2 = 5
    assert chamfer(a, b) == pytest.approx(6.0)
    assert chamfer(b, a) == pytest.approx(6.0)


def test_metrics_reject_bad_clouds():
    with pytest.raises(InvalidInputError):
        completion_error(np.zeros((0, 3)), np.zeros((2, 3)))
    with pytest.raises(InvalidInputError):
        chamfer(np.full((2, 3), np.nan), np.zeros((2, 3)))
    with pytest.raises(InvalidInputError):
        completion_error(np.zeros((3, 2)), np.zeros((2, 3)))



def test_grasp_errors_known_offset_and_angle(rng):
    R0 = [random_rotation(rng) for _ in range(2)]
    P0 = rng.normal(size=(2, 3)) * 0.05
    truth = (make_grasp("handle", P0, R0),)
    dR = axis_angle_to_matrix(np.array([0.3, -1.0, 0.2]), math.radians(10.0))
    dp = np.array([0.003, 0.0, 0.0])  # 3 mm
    pred = (make_grasp("handle", P0 + dp, [R @ dR for R in R0]), make_grasp("other", P0, R0))
    mm, deg = grasp_errors(pred, truth)
    assert mm == pytest.approx(3.0, rel=1e-9)
    assert deg == pytest.approx(10.0, rel=1e-6)
    mm2, deg2 = grasp_errors(pred, truth, orientation=False)
    assert mm2 == pytest.approx(3.0) and math.isnan(deg2)
    with pytest.raises(InvalidInputError):
        grasp_errors((make_grasp("rim", P0, R0),), truth)
    # only the last pose off by 8 mm: 4 mm over both poses, 8 mm for the final pose alone
    shifted = (make_grasp("handle", P0 + np.array([[0, 0, 0], [0, 0.008, 0]]), R0),)
    assert grasp_errors(shifted, truth)[0] == pytest.approx(4.0)
    assert grasp_errors(shifted, truth, last_only=True) == pytest.approx((8.0, 0.0), abs=1e-9)


def test_fraction_within_counts_points_near_the_reference():
    ref = np.zeros((1, 3))
    pts = np.array([[0.5, 0, 0], [1.0, 0, 0], [0, 2.0, 0], [0, 0, -0.99]])
    assert fraction_within(pts, ref, 1.0) == pytest.approx(0.75)  # the boundary counts
    assert fraction_within(pts, ref, 0.1) == 0.0
    assert fraction_within(pts, np.vstack([ref, [[0, 2.0, 0]]]), 1.0) == 1.0


def test_rms_radius_closed_form(rng):
    # the 8 corners of a cube of side 2 centred anywhere: every corner at distance √3
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    assert rms_radius(corners + rng.normal(size=3)) == pytest.approx(math.sqrt(3.0), rel=1e-12)
    p = rng.normal(size=(500, 3))
    ref = math.sqrt(np.mean(np.linalg.norm(p - p.mean(0), axis=1) ** 2))
    assert rms_radius(p) == pytest.approx(ref, rel=1e-12)


# ---------------------------------------------------------------------------------------------
# surface distances (closed forms: concentric spheres, points off a box's face)


def test_surface_distances_of_concentric_spheres_are_the_radius_gap():
    import trimesh
    from shapespace.core.metrics import surface_distances

    a = trimesh.creation.icosphere(5, radius=0.05)
    b = trimesh.creation.icosphere(5, radius=0.053)
    d = surface_distances(a, b, samples=2000)
    for v in (d.true_to_completed_rms, d.true_to_completed_p95,
              d.completed_to_true_rms, d.completed_to_true_p95):
        assert v == pytest.approx(0.003, abs=5e-5)  # icosphere facets: ~1e-5 off the sphere
    assert d.rms == pytest.approx(0.003, abs=5e-5)


def test_point_to_mesh_is_exact_to_triangles_not_vertices():
    import trimesh
    from shapespace.core.metrics import point_to_mesh

    box = trimesh.creation.box((0.2, 0.2, 0.2))  # 12 triangles: vertices only at the corners
    pts = np.array([[0.0, 0.0, 0.13], [0.01, -0.02, 0.1], [0.0, 0.0, 0.0], [0.15, 0.15, 0.0]])
    expected = [0.03, 0.0, 0.1, np.hypot(0.05, 0.05)]
    np.testing.assert_allclose(point_to_mesh(pts, box), expected, atol=1e-12)


def _two_boxes_and_one():
    """Two 10 cm boxes 0.5 m apart, and the first of them alone."""
    import trimesh

    one = trimesh.creation.box((0.1, 0.1, 0.1))
    return trimesh.util.concatenate([one, one.copy().apply_translation((0.5, 0, 0))]), one


def test_surface_distances_are_one_sided_where_a_part_is_missing():
    from shapespace.core.metrics import surface_distances

    two, one = _two_boxes_and_one()
    d = surface_distances(two, one, samples=1000)
    assert d.completed_to_true_rms == pytest.approx(0.0, abs=1e-12)  # nothing invented
    assert d.true_to_completed_p95 > 0.3  # the missing box is missed


def test_surface_samples_are_each_points_distance_to_the_other_box():
    """Every sample's distance to an axis-aligned box is ``|max(|p| - h, 0)|`` (closed form)."""
    from shapespace.core.metrics import surface_samples

    two, one = _two_boxes_and_one()
    s = surface_samples(two, one, samples=500)
    assert s.true_points.shape == s.completed_points.shape == (500, 3)

    def to_box(p):
        return np.linalg.norm(np.maximum(np.abs(p) - 0.05, 0.0), axis=1)

    np.testing.assert_allclose(s.true_to_completed, to_box(s.true_points), atol=1e-12)
    np.testing.assert_allclose(s.completed_to_true, 0.0, atol=1e-12)  # all on ``one``
    assert (s.true_points[:, 0] > 0.4).sum() > 100  # the missing box was sampled


def test_surface_distances_refuse_bad_input():
    import trimesh
    from shapespace.core.metrics import surface_distances

    with pytest.raises(InvalidInputError):
        surface_distances("mesh", trimesh.creation.box())
    with pytest.raises(InvalidInputError):
        surface_distances(trimesh.creation.box(), trimesh.creation.box(), samples=3)

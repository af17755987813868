"""Viewer helpers without a browser: frames, visibility, gripper outlines, display sampling."""

from __future__ import annotations

import numpy as np
import pytest
from shapespace.app.viewer import drawing
from shapespace.app.viewer.frames import Rigid, visible_points
from shapespace.core.errors import InvalidInputError
from shapespace.core.grasps import Grasp, Pose
from shapespace.core.transforms import (
    apply_rigid,
    matrix_to_quaternion,
    quaternion_angle,
    quaternion_to_matrix,
    random_rotation,
)


def test_rigid_matches_apply_rigid_and_inverts_poses(rng):
    R = random_rotation(rng)
    t = rng.normal(size=3)
    s = 1.3
    frame = Rigid(R, t, s)
    pts = rng.normal(size=(20, 3))
    np.testing.assert_allclose(frame.apply(pts), apply_rigid(pts, R, t, s), atol=1e-12)
    q = matrix_to_quaternion(random_rotation(rng))
    p = rng.normal(size=3)
    wp, wq = frame.apply_pose(p, q)
    np.testing.assert_allclose(wp, apply_rigid(p[None], R, t, s)[0], atol=1e-12)
    np.testing.assert_allclose(quaternion_to_matrix(wq), R @ quaternion_to_matrix(q), atol=1e-12)
    bp, bq = frame.invert_pose(wp, wq)
    np.testing.assert_allclose(bp, p, atol=1e-12)
    assert quaternion_angle(bq, q) < 1e-7
    assert Rigid().is_identity and not frame.is_identity


def test_rigid_from_fit_uses_wxyz(rng):
    R = random_rotation(rng)
    frame = Rigid.from_fit(matrix_to_quaternion(R), [1.0, 2.0, 3.0], 0.5)
    np.testing.assert_allclose(frame.rotation, R, atol=1e-12)
    np.testing.assert_allclose(frame.apply(np.zeros((1, 3))), [[1.0, 2.0, 3.0]])


def test_visible_points_of_a_sphere_are_the_facing_cap(rng):
    # Closed form: on a unit sphere seen from (d, 0, 0) a point is visible iff x > 1/d.
    v = rng.normal(size=(3000, 3))
    sphere = v / np.linalg.norm(v, axis=1, keepdims=True)
    seen = visible_points(sphere, np.array([5.0, 0.0, 0.0]))
    assert np.all(seen[:, 0] > 0.1)  # nothing from the far side (limb at x = 0.2)
    clear = sphere[:, 0] > 0.3
    assert np.sum(seen[:, 0] > 0.3) >= 0.95 * clear.sum()


def test_visible_points_rejects_bad_input():
    with pytest.raises(InvalidInputError):
        visible_points(np.zeros((3, 3)), np.ones(3))
    with pytest.raises(InvalidInputError):
        visible_points(np.eye(4, 3), np.zeros(3))  # the eye is one of the points


def test_gripper_outline_follows_pose_and_opening():
    q = matrix_to_quaternion(np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]))  # 90° about z
    pose = Pose("grasp", np.array([1.0, 2.0, 3.0]), q, {"opening": 0.1})
    segs = drawing.gripper_segments((Grasp("g", (pose,)),), finger=0.03)
    assert segs.shape == (5, 2, 3)
    # fingers: at the tool centre point +- opening/2 along the pose's x axis (world +y here)
    tips = {tuple(np.round(segs[i, 0], 9)) for i in (0, 1)}
    assert tips == {(1.0, 1.95, 3.0), (1.0, 2.05, 3.0)}
    # the fingers run back against the approach (+z) by the finger length
    np.testing.assert_allclose(segs[0, 1] - segs[0, 0], [0, 0, -0.03], atol=1e-12)
    assert drawing.gripper_segments(()).shape == (0, 2, 3)


def test_pose_arrays_flatten_all_poses():
    p = Pose("a", np.zeros(3), np.array([1.0, 0, 0, 0]))
    wxyz, pos = drawing.pose_arrays((Grasp("g", (p, p)), Grasp("h", (p,))))
    assert wxyz.shape == (3, 4) and pos.shape == (3, 3)
    w0, p0 = drawing.pose_arrays(())
    assert w0.shape == (0, 4) and p0.shape == (0, 3)


def test_display_subsampling_is_fixed_and_capped(rng):
    assert drawing.display_indices(100, 200) is None
    a = drawing.display_indices(100_000, 50_000)
    b = drawing.display_indices(100_000, 50_000)
    assert len(a) == 50_000 and len(np.unique(a)) == 50_000
    np.testing.assert_array_equal(a, b)  # the same subset on every frame
    pts = rng.normal(size=(60_000, 3))
    assert len(drawing.subsample(pts, 50_000)) == 50_000


def test_rpy_round_trip(rng):
    for _ in range(20):
        rpy = rng.uniform([-180, -89, -180], [180, 89, 180])
        q = drawing.rpy_to_quaternion(rpy)
        np.testing.assert_allclose(drawing.quaternion_to_rpy(q), rpy, atol=1e-6)
    # R = Rz Ry Rx: a pure yaw of 90° turns x into y
    R = quaternion_to_matrix(drawing.rpy_to_quaternion([0, 0, 90]))
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def test_framing_contains_the_cloud(rng):
    pts = rng.normal(size=(500, 3)) * [0.05, 0.03, 0.08] + [1.0, 2.0, 0.5]
    f = drawing.framing(pts)
    np.testing.assert_allclose(f.center, (pts.min(0) + pts.max(0)) / 2)
    dist = np.linalg.norm(f.position - f.center)
    assert dist > 2 * f.radius and f.position[2] > f.center[2]  # outside, looking down
    assert 0 < drawing.point_size(f.radius, 1000) < f.radius / 10


def test_direction_from_angles_is_unit():
    d = drawing.direction_from_angles(90.0, 0.0)
    np.testing.assert_allclose(d, [0.0, 1.0, 0.0], atol=1e-12)
    assert np.linalg.norm(drawing.direction_from_angles(33.0, 47.0)) == pytest.approx(1.0)


def test_slider_range_is_three_sigma_in_whole_steps():
    from shapespace.app.viewer.explore import SLIDER_STEPS, slider_range

    for std in (0.0123, 1.0, 14.7, 3e-7):
        lim, step = slider_range(std)
        assert lim / step == pytest.approx(SLIDER_STEPS / 2, rel=1e-9)  # whole steps
        assert lim == pytest.approx(3 * std, rel=0.03)  # ±3σ up to the step's rounding
    assert slider_range(0.0)[1] > 0  # a dead component still gets a usable slider


def test_unique_name_and_approach_axis():
    from shapespace.app.viewer.annotate import approach_axis, unique_name

    assert unique_name("pose", []) == "pose 1"
    assert unique_name("pose", ["pose 1", "pose 2", "pose 4"]) == "pose 3"
    # 180° about x: the gripper's +z (approach) points down
    np.testing.assert_allclose(approach_axis([0.0, 1.0, 0.0, 0.0]), [0, 0, -1], atol=1e-12)


def test_result_markdown_names_quality_and_notes():
    from shapespace.app.viewer.complete import result_markdown

    out = {
        "seconds": 1.234, "fit_quality": 0.987, "energy": 1.5e-3, "sigma2": 2e-5,
        "iterations": 42, "start": "yaw=90deg", "scale": 1.01, "notes": ["a note", "b"],
    }
    md = result_markdown(out)
    assert "1.23 s" in md and "fit quality 0.987" in md and "42 iterations" in md
    assert md.endswith("\n- a note\n- b")

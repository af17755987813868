"""core.perception: depth frame → observation (viewpoint, up) → a fit in the camera frame,
checked against the renderer's known object pose."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from shapespace.core import depth_sim, perception
from shapespace.core.camera import back_project, look_at
from shapespace.core.categories import CATEGORIES
from shapespace.core.errors import InvalidInputError
from shapespace.core.transforms import quaternion_to_matrix, rotation_angle

MODELS = Path(__file__).resolve().parents[1] / "models"


@pytest.fixture(scope="module")
def mug_model():
    from shapespace.core.shape_space import load_model

    return load_model(MODELS / "mug")


def _scene(eye, seed=1001):
    mug = CATEGORIES["mug"]
    mesh = mug.make_mesh(mug.sample_params(np.random.default_rng(seed)))  # never trained on
    placed, obj_to_world = depth_sim.place_on_table(mesh, xy=(0.01, -0.02))
    pose = look_at(eye, (0.0, 0.0, 0.05))
    frame = depth_sim.render_frame(placed, pose, rng=np.random.default_rng(seed))
    return frame, np.linalg.inv(pose) @ obj_to_world


def test_upright_rotation_takes_up_to_z():
    rng = np.random.default_rng(0)
    for up in [*rng.normal(size=(20, 3)), np.array([0, 0, -1.0]), np.array([0, 0, 1.0])]:
        G = perception.upright_rotation(up)
        np.testing.assert_allclose(G @ (up / np.linalg.norm(up)), [0, 0, 1], atol=1e-12)
        np.testing.assert_allclose(G @ G.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(G) > 0
    with pytest.raises(InvalidInputError):
        perception.upright_rotation([0, 0, 0])


def test_up_comes_from_the_pose_then_the_plane():
    frame, _ = _scene((0.6, 0.2, 0.35))
    true_up = frame.camera_pose[:3, :3].T @ [0, 0, 1]
    with_pose = perception.observe_depth(frame.depth, frame.intrinsics,
                                         camera_pose=frame.camera_pose)
    assert with_pose.up_source == "camera pose"
    np.testing.assert_allclose(with_pose.up, true_up, atol=1e-12)
    np.testing.assert_allclose(with_pose.viewpoint, 0.0)
    from_plane = perception.observe_depth(frame.depth, frame.intrinsics)
    assert from_plane.up_source == "support plane"
    assert from_plane.up @ true_up > np.cos(np.radians(1.0))
    given = perception.observe_depth(frame.depth, frame.intrinsics, up=[0, -1, 0])
    assert given.up_source == "given"
    np.testing.assert_allclose(given.up, [0, -1, 0])


def test_a_mask_gives_the_back_projected_pixels():
    frame, _ = _scene((0.6, 0.2, 0.35))
    truth = frame.object_mask & np.isfinite(frame.depth) & ~frame.flying
    obs = perception.observe_depth(frame.depth, frame.intrinsics, mask=truth)
    ref, _ = back_project(frame.depth, frame.intrinsics, truth)
    assert len(obs.points) >= 0.99 * len(ref)  # all but specks cut off from the object
    assert np.isin(obs.points.view("f8,f8,f8"), ref.view("f8,f8,f8")).all()


@pytest.mark.parametrize(("eye", "known"), [((0.02, 0.0, 0.65), "pose"),
                                            ((0.02, 0.0, 0.65), "plane"),
                                            ((0.4, -0.4, 0.5), "pose")])
def test_top_down_and_oblique_views_fit_the_true_pose(mug_model, eye, known):
    """Looking into the opening from above: with the up direction known (camera pose or
    support plane) the fit is upright and within a few degrees of the true pose."""
    frame, obj_to_cam = _scene(eye)
    obs = perception.observe_depth(frame.depth, frame.intrinsics,
                                   camera_pose=frame.camera_pose if known == "pose" else None)
    res = perception.infer_upright(mug_model, obs.points, obs.up, viewpoint=obs.viewpoint)
    err = np.degrees(rotation_angle(quaternion_to_matrix(res.rotation).T @ obj_to_cam[:3, :3]))
    assert err < 15.0
    assert res.fit_quality > 0.9
    # the completed shape is in the camera frame, around the observed points
    assert np.linalg.norm(res.completed.mean(0) - obs.points.mean(0)) < 0.05


def test_an_ambiguous_view_lists_its_alternatives(mug_model):
    """Seen from the side away from the handle the pose is open: the result says so, is
    flagged, and offers the other pose (far from the first) as an alternative."""
    frame, obj_to_cam = _scene((-0.6, 0.0, 0.3))  # the handle is on +x: hidden
    done = perception.complete_depth(mug_model, frame.depth, frame.intrinsics,
                                     camera_pose=frame.camera_pose)
    res = done.result
    assert res.ambiguous and res.alternatives
    assert done.assessment.suspect
    alt = res.alternatives[0]
    apart = rotation_angle(quaternion_to_matrix(alt.rotation).T
                           @ quaternion_to_matrix(res.rotation))
    assert np.degrees(apart) > 30
    assert abs(alt.energy_gap) < 0.15  # < 0: the frame preferred a higher-energy pose
    assert alt.completed.shape == res.completed.shape
    # the alternatives are in the camera frame like the result (around the observed points)
    assert np.linalg.norm(alt.completed.mean(0) - done.observation.points.mean(0)) < 0.05
    # one of the two is the true pose: here the result, which the frame chose (the lowest-
    # energy pose put the handle where the camera saw the table)
    errs = [np.degrees(rotation_angle(quaternion_to_matrix(h.rotation).T @ obj_to_cam[:3, :3]))
            for h in (res, *res.alternatives)]
    assert errs[0] < 20 < errs[1]
    assert "rules out" in res.notes[-1]


def test_a_clear_view_is_not_suspect(mug_model):
    frame, _ = _scene((0.6, 0.2, 0.35))  # handle in view
    done = perception.complete_depth(mug_model, frame.depth, frame.intrinsics,
                                     camera_pose=frame.camera_pose)
    assert not done.assessment.suspect, done.assessment.reasons
    assert done.result.alternatives == ()


def _result(completed: np.ndarray, alternatives=()):
    from shapespace.core.inference_params import InferenceResult

    return InferenceResult(
        latent=np.zeros(2), rotation=np.array([1.0, 0, 0, 0]), translation=np.zeros(3),
        scale=1.0, energy=1.0, sigma2=1e-5, fit_quality=0.99, iterations=10, seconds=0.0,
        start="yaw=0deg", completed=completed, energy_gap=0.05, ambiguous=True,
        alternatives=tuple(alternatives))


def test_the_depth_frame_chooses_among_ambiguous_hypotheses():
    """The lowest-energy pose puts its shape in front of a wall the camera saw (seen
    through); the alternative puts it behind (occluded): the alternative becomes the result
    and the former result an alternative with a negative gap, so the choice stays ambiguous
    (and flagged: the frame says where the shape is not, not exactly where it is)."""
    from shapespace.core.camera import make_intrinsics
    from shapespace.core.inference_params import Hypothesis

    K = make_intrinsics(500.0, 500.0, 320.0, 240.0, 640, 480)
    depth = np.full((480, 640), 1.0)
    blob = np.random.default_rng(0).normal(0, 0.03, (300, 3))
    seen_through, hidden = blob + [0, 0, 0.8], blob + [0, 0, 1.3]
    alt = Hypothesis(latent=np.ones(2), rotation=np.array([0.0, 0, 0, 1]),
                     translation=np.ones(3), scale=1.1, energy_gap=0.05, fit_quality=0.97,
                     start="yaw=180deg", completed=hidden)
    out = perception.prefer_free_space(_result(seen_through, [alt]), depth, K)
    assert out.start == "yaw=180deg" and out.scale == 1.1
    np.testing.assert_array_equal(out.completed, hidden)
    assert out.ambiguous and out.energy_gap == pytest.approx(-0.05)
    (former,) = out.alternatives
    assert former.start == "yaw=0deg" and former.energy_gap == pytest.approx(-0.05)
    assert "rules out" in out.notes[-1] and "prefers yaw=180deg" in out.notes[-1]
    # a third pose: its gap is now relative to the chosen one
    third = replace(alt, start="yaw=90deg", energy_gap=0.08, completed=hidden + 0.02)
    out3 = perception.prefer_free_space(_result(seen_through, [alt, third]), depth, K)
    assert [h.energy_gap for h in out3.alternatives] == pytest.approx([-0.05, 0.03])
    # the result is the consistent one, or both are: the energy's choice stands
    for kept in (_result(hidden, [replace(alt, completed=seen_through)]),
                 _result(hidden + 0.01, [alt]), _result(seen_through)):
        assert perception.prefer_free_space(kept, depth, K) is kept

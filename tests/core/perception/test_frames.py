"""core.perception.frames: several depth frames fused and fitted as one observation, checked
against the renderer's known object pose and the instance's own handle grasp."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from shapespace.core.errors import InvalidInputError
from shapespace.core.evaluation.grasp_cases import grasp_pose_error, procedural_instances
from shapespace.core.fit.inference import InferenceParams, infer
from shapespace.core.perception import depth_sim
from shapespace.core.perception.camera import look_at, make_intrinsics
from shapespace.core.perception.depth import grasps_to_frame
from shapespace.core.perception.frames import (
    Frame,
    complete_frames,
    frames_free_space,
    fuse_frames,
    same_pose,
)

MODELS = Path(__file__).resolve().parents[3] / "models"
INTR = make_intrinsics(100.0, 100.0, 3.5, 2.5, 8, 6)


@pytest.fixture(scope="module")
def mug_model():
    from shapespace.core.space import load_model

    return load_model(MODELS / "mug")


def _pose(x=0.0, yaw_deg=0.0):
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[0, 3] = x
    return T


def test_same_pose_tolerances():
    assert same_pose(_pose(), _pose(0.001, 0.3))
    assert not same_pose(_pose(), _pose(0.003))
    assert not same_pose(_pose(), _pose(0.0, 1.0))


def test_fuse_frames_takes_the_per_pixel_median_of_one_pose():
    rng = np.random.default_rng(0)
    d = rng.uniform(0.5, 1.0, size=(3, 6, 8))
    d[0, 0, 0] = np.nan  # one missing of three: the median of the other two
    d[1:, 1, 1] = 0.0  # two missing of three: no reading
    frames = [Frame(d[i], INTR, _pose(0.0005 * i)) for i in range(3)]
    frames.append(Frame(d[0], INTR, _pose(0.5)))  # another pose: its own group
    fused = fuse_frames(frames)
    assert [f.members for f in fused] == [(0, 1, 2), (3,)]
    out = fused[0].frame.depth
    ref = np.median(d, axis=0)
    ref[0, 0] = (d[1, 0, 0] + d[2, 0, 0]) / 2
    ref[1, 1] = np.nan
    np.testing.assert_allclose(out, ref, equal_nan=True)
    np.testing.assert_array_equal(fused[1].frame.depth, d[0])


def test_frames_need_poses_and_at_least_one():
    with pytest.raises(InvalidInputError, match="no depth frames"):
        fuse_frames([])
    with pytest.raises(InvalidInputError, match="camera pose"):
        fuse_frames([Frame(np.ones((6, 8)), INTR, None)])
    with pytest.raises(InvalidInputError, match="orthonormal"):
        fuse_frames([Frame(np.ones((6, 8)), INTR, np.diag([2.0, 1, 1, 1]))])


def test_free_space_of_frames_sums_each_frames_own_check():
    # a camera at the origin looking along +z, a wall at 1 m: a point at 0.5 m on the axis is
    # in front of the wall (seen through), one at 1.5 m behind it (hidden)
    depth = np.ones((6, 8))
    pose = np.eye(4)
    check = frames_free_space(fuse_frames([Frame(depth, INTR, pose)]))
    pts = np.array([[0.0, 0.0, 0.5], [0.0, 0.0, 1.5]])
    assert check(pts) == pytest.approx(0.5)
    away = _pose(0.3)  # 0.3 m along x: both points are outside its image
    pair = fuse_frames([Frame(depth, INTR, pose), Frame(depth, INTR, away)])
    assert frames_free_space(pair)(pts) == pytest.approx(0.5)
    near = _pose(0.01)  # 1 cm along x: the near point is in its image too, and seen through
    pair = fuse_frames([Frame(depth, INTR, pose), Frame(depth, INTR, near)])
    assert frames_free_space(pair)(pts) == pytest.approx(1.0)


def test_infer_checks_point_views():
    pts = np.random.default_rng(0).normal(size=(50, 3)) * 0.05
    with pytest.raises(InvalidInputError, match="point_views needs"):
        infer(None, pts, InferenceParams(), point_views=np.zeros(50, int))
    p2 = InferenceParams(viewpoints=((0, 0, 1.0), (1.0, 0, 0)))
    with pytest.raises(InvalidInputError, match="need point_views"):
        infer(None, pts, p2)
    with pytest.raises(InvalidInputError, match="index"):
        infer(None, pts, p2, point_views=np.full(50, 2))
    with pytest.raises(InvalidInputError, match="not both"):
        infer(None, pts, InferenceParams(viewpoint=(0, 0, 1.0), viewpoints=((0, 0, 1.0),)))


def _mug_scene(start=2):
    (inst,) = procedural_instances("mug", 1, start=start)  # held out: never trained on
    placed, obj_to_world = depth_sim.place_on_table(inst.mesh)
    center = placed.bounds.mean(axis=0)
    (truth,) = [g for g in inst.grasps if g.name == "handle"]
    h = obj_to_world[:3, :3] @ np.asarray(truth.poses[-1].position) + obj_to_world[:3, 3]
    handle_az = np.arctan2(h[1] - center[1], h[0] - center[0])

    def frame(rel_az_deg, elev_deg=30.0, seed=0):  # azimuth from the handle's side
        a, e = handle_az + np.radians(rel_az_deg), np.radians(elev_deg)
        eye = center + 0.7 * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
        f = depth_sim.render_frame(placed, look_at(eye, center), rng=np.random.default_rng(seed))
        return Frame(f.depth, f.intrinsics, f.camera_pose)

    def error(done):
        (g,) = [g for g in grasps_to_frame(done.grasps, np.linalg.inv(obj_to_world))
                if g.name == "handle"]
        return grasp_pose_error(g, truth)

    return frame, error


def test_a_second_view_of_the_hidden_handle_settles_the_fit(mug_model):
    frame, error = _mug_scene()
    behind = frame(180.0)
    one = complete_frames(mug_model, [behind])
    assert one.result.ambiguous and one.next_view is not None  # the body hides the handle
    side = frame(90.0, seed=1)  # a side view sees the handle
    two = complete_frames(mug_model, [behind, side])
    mm, deg = error(two)
    assert mm <= 10.0 and deg <= 15.0, (mm, deg)
    assert not two.result.ambiguous
    assert two.observation.viewpoints.shape == (2, 3)
    np.testing.assert_allclose(two.observation.viewpoints[1], side.camera_pose[:3, 3])
    assert set(np.unique(two.observation.point_views)) == {0, 1}
    # the fit is in the base frame: its completed shape lies on the table (z >= 0, ~0 low)
    assert abs(float(two.completed[:, 2].min())) < 0.01


def test_frames_of_one_pose_are_fused_before_the_fit(mug_model):
    frame, _ = _mug_scene()
    side = [frame(90.0, seed=s) for s in range(3)]  # one pose, three noisy frames
    done = complete_frames(mug_model, side, next_view=False)
    assert [f.members for f in done.observation.fused] == [(0, 1, 2)]
    assert any("per-pixel median" in n for n in done.result.notes)
    # the median of three frames is less noisy than one: the fused frame's noise is lower
    one = complete_frames(mug_model, side[:1], next_view=False)
    assert done.observation.noise[0] < one.observation.noise[0]


def test_a_fit_that_leaves_its_handle_in_doubt_looks_again(mug_model):
    # a short, tapered mug from 45° above and behind: the handle's top shows over the rim, so
    # the pose is not ambiguous, but the turns that hide the rest of the handle explain the
    # points about as well: its grasp is in doubt and the fit proposes a view all the same
    from shapespace.core.perception.next_view import LOOK_DOUBT

    frame, error = _mug_scene(start=3)
    above = complete_frames(mug_model, [frame(160.0, 45.0)])
    assert not (above.result.ambiguous or above.assessment.suspect)
    assert above.next_view is not None and above.next_view.doubt >= LOOK_DOUBT
    # from the handle's side the grasp is seen: no doubt, no view proposed
    side = complete_frames(mug_model, [frame(45.0, 25.0)])
    assert not (side.result.ambiguous or side.assessment.suspect)
    assert side.next_view is None
    assert complete_frames(mug_model, [frame(45.0, 25.0)], next_view=True).next_view.doubt \
        < LOOK_DOUBT
    mm, deg = error(side)
    assert mm <= 10.0 and deg <= 15.0, (mm, deg)

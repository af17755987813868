"""core.perception.depth: depth frame → observation (viewpoint, up) → a fit in the camera frame,
checked against the renderer's known object pose."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from shapespace.core.data.categories import CATEGORIES
from shapespace.core.errors import InvalidInputError
from shapespace.core.perception import depth as perception
from shapespace.core.perception import depth_sim
from shapespace.core.perception.camera import back_project, look_at
from shapespace.core.transforms import quaternion_to_matrix, rotation_angle

MODELS = Path(__file__).resolve().parents[3] / "models"


@pytest.fixture(scope="module")
def mug_model():
    from shapespace.core.space import load_model

    return load_model(MODELS / "mug")


def _scene(eye, seed=1001):
    mug = CATEGORIES["mug"]
    mesh = mug.make_mesh(mug.sample_params(np.random.default_rng(seed)))  # never trained on
    placed, obj_to_world = depth_sim.place_on_table(mesh, xy=(0.01, -0.02))
    pose = look_at(eye, (0.0, 0.0, 0.05))
    frame = depth_sim.render_frame(placed, pose, rng=np.random.default_rng(seed))
    return frame, np.linalg.inv(pose) @ obj_to_world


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
    assert abs(alt.energy_gap) < 0.25  # < 0: the frame preferred a higher-energy pose
    assert alt.completed.shape == res.completed.shape
    # the alternatives are in the camera frame like the result (around the observed points)
    assert np.linalg.norm(alt.completed.mean(0) - done.observation.points.mean(0)) < 0.05
    # the result is the true pose, which the frame chose: the handle straight behind the
    # body, the middle of the arc the view leaves open (the lowest-energy pose put it where
    # the camera saw the table)
    errs = [np.degrees(rotation_angle(quaternion_to_matrix(h.rotation).T @ obj_to_cam[:3, :3]))
            for h in (res, *res.alternatives)]
    assert errs[0] < 20 < max(errs[1:])
    assert any(n.startswith("free space:") for n in res.notes)
    assert done.assessment.free_space < 0.01


def test_a_clear_view_is_not_suspect(mug_model):
    frame, _ = _scene((0.6, 0.2, 0.35))  # handle in view
    done = perception.complete_depth(mug_model, frame.depth, frame.intrinsics,
                                     camera_pose=frame.camera_pose)
    assert not done.assessment.suspect, done.assessment.reasons
    assert done.result.alternatives == ()


def test_a_depth_frame_is_fitted_with_depth_params_unless_told_otherwise(mug_model):
    """The default of a depth frame's fit is ``DEPTH_PARAMS`` (350 points on the fine
    level), a cloud's is ``InferenceParams()`` (400); the fit says which subsets it used."""
    from shapespace.core.fit.params import InferenceParams

    frame, _ = _scene((0.6, 0.2, 0.35))

    def subsets(**kw) -> str:
        done = perception.complete_depth(mug_model, frame.depth, frame.intrinsics,
                                         camera_pose=frame.camera_pose, **kw)
        return next(n for n in done.result.notes if n.startswith("EM on farthest-point"))

    assert perception.DEPTH_PARAMS.fit_points == perception.DEPTH_PARAMS.model_points == 350
    assert "350 of 1000 canonical" in subsets()
    assert "400 of 1000 canonical" in subsets(params=InferenceParams())


def test_a_rotation_prior_on_a_depth_frame_prefers_the_base_frames_orientation(mug_model):
    """A held-out mug on the table, its handle along the base's +x, seen from 154° round
    (the body hides the handle). With the camera pose and ``rotation_prior``, the fit
    prefers the canonical orientation in the base frame: the handle grasp lands on the true
    handle's side in the base frame; without the prior in the hidden arc's middle. Without
    a camera pose the prior is refused: the camera's frame says nothing of how it stands."""
    import math

    from shapespace.core.data.categories import instance_params
    from shapespace.core.fit.inference import InferenceParams

    mesh = CATEGORIES["mug"].make_mesh(instance_params("mug", 1, 1000))  # handle at +x
    placed, obj_to_world = depth_sim.place_on_table(mesh, xy=(0.01, -0.02))
    a, e = math.radians(-153.7), math.radians(25.0)
    eye = obj_to_world[:3, 3] + 0.6 * np.array([math.cos(e) * math.cos(a),
                                                math.cos(e) * math.sin(a), math.sin(e)])
    pose = look_at(eye, obj_to_world[:3, 3] + [0.0, 0.0, 0.05])
    frame = depth_sim.render_frame(placed, pose, rng=np.random.default_rng(4))

    def handle_azimuth(done) -> float:  # degrees about the body's axis, base frame
        (g,) = [g for g in done.grasps_base if g.name == "handle"]
        p = np.linalg.solve(obj_to_world, [*np.asarray(g.poses[-1].position), 1.0])[:2]
        p = p - [mesh.bounds[0][0] + 0.046, 0.0]  # the body's axis, the mug's own frame
        return abs(math.degrees(math.atan2(p[1], p[0])))

    plain = perception.complete_depth(mug_model, frame.depth, frame.intrinsics,
                                      camera_pose=pose)
    prior = perception.complete_depth(mug_model, frame.depth, frame.intrinsics,
                                      camera_pose=pose,
                                      params=InferenceParams(rotation_prior=20.0))
    print(f"handle azimuth: {handle_azimuth(plain):.1f} deg plain, "
          f"{handle_azimuth(prior):.1f} deg with the prior")
    assert handle_azimuth(plain) > 20.0
    assert handle_azimuth(prior) < 15.0
    with pytest.raises(InvalidInputError, match="camera_pose"):
        perception.complete_depth(mug_model, frame.depth, frame.intrinsics,
                                  params=InferenceParams(rotation_prior=20.0))


def test_resting_poses_start_upright_and_include_lying_on_a_side():
    from shapespace.core.space import load_model

    drill = load_model(MODELS / "drill")
    poses = perception.resting_poses(drill)
    np.testing.assert_allclose(poses[0][1], np.eye(3))
    ups = np.array([R.T @ [0.0, 0.0, 1.0] for _, R in poses])  # the canonical axis put up
    assert np.any(np.abs(ups[:, 0]) > 0.9)  # on a flank (±x up): the drill lying on its side
    for _, R in poses:
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)


def test_a_drill_lying_on_its_side_is_found():
    """A held-out drill on its flank (a quarter turn about its chuck axis), stereo frame, no
    camera pose: the fit's rotation is within 15 degrees of the true one."""
    from shapespace.core.space import load_model
    from shapespace.core.transforms import axis_angle_to_matrix

    drill = CATEGORIES["drill"]
    mesh = drill.make_mesh(drill.sample_params(np.random.default_rng([1000, 2])))
    R = axis_angle_to_matrix(np.array([0.0, 0.0, 1.0]), 0.6) @ axis_angle_to_matrix(
        np.array([0.0, 1.0, 0.0]), np.pi / 2)
    placed, obj_to_world = depth_sim.place_on_table(mesh, R)
    centre = placed.bounds.mean(axis=0)
    pose = look_at(centre + [0.35, -0.2, 0.35], centre)
    frame = depth_sim.render_stereo_frame([placed], pose, rng=np.random.default_rng(5))
    seen = frame.object_mask & np.isfinite(frame.depth)
    done = perception.complete_depth(load_model(MODELS / "drill"), frame.depth,
                                     frame.intrinsics, mask=seen)
    truth = (np.linalg.inv(pose) @ obj_to_world)[:3, :3]
    err = rotation_angle(quaternion_to_matrix(done.result.rotation).T @ truth)
    assert np.degrees(err) < 15.0, done.result.notes


@pytest.mark.parametrize("yaw", [1.0, 0.0])
def test_a_pose_kept_only_because_it_stands_is_flagged(yaw):
    """A held-out upright drill (seed 2000, no clutter, stereo frame, its mask). At yaw 1.0
    the fit kept is back to front: the best fit tried sinks into the table, and the resting
    pose kept for standing explains the view more than 1 per point worse: suspect, saying
    so (and for nothing else). At yaw 0.0 the fit is right and nothing is said."""
    from shapespace.core.space import load_model
    from shapespace.core.transforms import axis_angle_to_matrix

    drill = CATEGORIES["drill"]
    mesh = drill.make_mesh(drill.sample_params(np.random.default_rng([2000, 5])))
    placed, obj_to_world = depth_sim.place_on_table(
        mesh, axis_angle_to_matrix(np.array([0.0, 0.0, 1.0]), yaw))
    c = placed.bounds.mean(axis=0)
    az, el = np.radians(20.0), np.radians(35.0)
    eye = c + 0.45 * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    frame = depth_sim.render_stereo_frame([placed], look_at(eye, c),
                                          rng=np.random.default_rng(1))
    seen = frame.object_mask & np.isfinite(frame.depth)
    done = perception.complete_depth(load_model(MODELS / "drill"), frame.depth,
                                     frame.intrinsics, mask=seen)
    truth = (np.linalg.inv(frame.camera_pose) @ obj_to_world)[:3, :3]
    err = np.degrees(rotation_angle(quaternion_to_matrix(done.result.rotation).T @ truth))
    stood = [r for r in done.assessment.reasons if "explains the view clearly better" in r]
    if yaw == 1.0:
        assert err > 90.0, done.result.notes  # the case: a wrong fit
        assert done.assessment.suspect and stood, done.assessment.reasons
        assert done.assessment.reasons == tuple(stood)  # nothing else flags it
    else:
        assert err < 15.0 and not stood, done.assessment.reasons


@pytest.mark.parametrize("view", [(20, 35, 0.45)])
def test_a_lying_mug_fitted_tilted_is_checked_against_its_resting_poses(mug_model, view):
    """A held-out mug tipped over and rolled to rest (stereo frame, its mask, no camera
    pose): the tilted retry explains it well but the wrong way up (found so on these views
    before); a tilted fit is one resting pose among the others, and the lowest energy among
    them is the true pose, within 15 degrees."""
    from shapespace.core.transforms import axis_angle_to_matrix

    mug = CATEGORIES["mug"]
    mesh = mug.make_mesh(mug.sample_params(np.random.default_rng([2000, 2])))
    v = np.asarray(mesh.vertices) - np.asarray(mesh.vertices).mean(axis=0)
    tip = axis_angle_to_matrix(np.array([1.0, 0.0, 0.0]), np.pi / 2)
    R = min((tip @ axis_angle_to_matrix(np.array([0.0, 0.0, 1.0]), np.radians(a))
             for a in range(0, 360, 5)), key=lambda R: float(-(v @ R.T)[:, 2].min()))
    placed, obj_to_world = depth_sim.place_on_table(mesh, R)
    c = placed.bounds.mean(axis=0)
    az, el, dist = np.radians(view[0]), np.radians(view[1]), view[2]
    eye = c + dist * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    frame = depth_sim.render_stereo_frame([placed], look_at(eye, c),
                                          rng=np.random.default_rng(1))
    seen = frame.object_mask & np.isfinite(frame.depth)
    done = perception.complete_depth(mug_model, frame.depth, frame.intrinsics, mask=seen)
    truth = (np.linalg.inv(frame.camera_pose) @ obj_to_world)[:3, :3]
    err = np.degrees(rotation_angle(quaternion_to_matrix(done.result.rotation).T @ truth))
    assert any("resting poses:" in n for n in done.result.notes)
    assert err < 15.0, done.result.notes


def test_a_real_mug_fitted_by_an_extreme_shape_is_noted_not_flagged():
    """The YCB mug scan seen from above (Kinect-class): the fit is right (checked here against
    the scan's own surface) with a shape coordinate beyond the training span; the completion
    says so in a note and is not made suspect for it (right fits of real mugs need it)."""
    import trimesh
    from scipy.spatial import cKDTree
    from shapespace.core.fit.confidence import LATENT_SUSPECT
    from shapespace.core.space import load_model

    from tests.conftest import shared_path

    mesh = trimesh.load(shared_path("data", "ycb", "mug_025.ply"), force="mesh")
    model = load_model(Path(__file__).resolve().parents[3] / "models" / "mug")
    placed, obj_to_world = depth_sim.place_on_table(mesh, np.eye(3))
    c = placed.bounds.mean(axis=0)
    a, e = 0.0, np.radians(80.0)  # from straight above, into the opening
    eye = c + 0.7 * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
    frame = depth_sim.render_frame(placed, look_at(eye, c), rng=np.random.default_rng(0))
    done = perception.complete_depth(model, frame.depth, frame.intrinsics,
                                     camera_pose=frame.camera_pose)
    z = np.abs(np.asarray(done.result.latent) / np.asarray(model.latent_std))
    truth = placed.sample(5000)
    rms = float(np.sqrt(np.mean(cKDTree(done.completed_base).query(truth)[0] ** 2)))
    assert rms < 0.010  # a right fit
    assert z.max() > LATENT_SUSPECT  # with the extreme shape this view asks for
    assert any("outside the shapes the model was trained on" in n for n in done.result.notes)
    assert not any("outside the shapes" in r for r in done.result.reasons)


def test_a_right_top_down_drill_view_is_not_flagged_for_its_coverage_alone():
    """A held-out drill (seed 1000) seen from 80° above (Kinect-class frame, camera pose):
    the view shows under a third of the shape, yet the fit is right (within 15°), stands on
    the table and keeps out of the free space. The frame checked the unseen part, so the low
    coverage is a note, not a reason; the cloud's threshold alone would have flagged it. The
    same frame through ``complete_frames`` follows the same rule, and its result carries the
    frames' verdict."""
    from shapespace.core.fit.confidence import (
        CONTACT_SUSPECT,
        COVERAGE_SUSPECT,
        DEPTH_COVERAGE_SUSPECT,
        FREE_SPACE_SUSPECT,
        assess,
    )
    from shapespace.core.space import load_model

    drill = CATEGORIES["drill"]
    mesh = drill.make_mesh(drill.sample_params(np.random.default_rng([1000, 2])))
    placed, obj_to_world = depth_sim.place_on_table(mesh)
    c = placed.bounds.mean(axis=0)
    el = np.radians(80.0)
    eye = c + 0.7 * np.array([0.0, np.cos(el), np.sin(el)])  # azimuth 90°
    frame = depth_sim.render_frame(placed, look_at(eye, c), rng=np.random.default_rng(90))
    model = load_model(MODELS / "drill")
    done = perception.complete_depth(model, frame.depth, frame.intrinsics,
                                     camera_pose=frame.camera_pose)
    truth = (np.linalg.inv(frame.camera_pose) @ obj_to_world)[:3, :3]
    err = np.degrees(rotation_angle(quaternion_to_matrix(done.result.rotation).T @ truth))
    a = done.assessment
    assert err < 15.0, done.result.notes
    assert DEPTH_COVERAGE_SUSPECT <= a.coverage < COVERAGE_SUSPECT
    assert not a.suspect and not done.result.suspect, a.reasons
    said = [n for n in done.result.notes if "shows only" in n]
    assert said == list(a.notes) and "stands on the support" in said[0]
    # the same frame as a one-frame sequence (the look-again path): the same rule, and its
    # result carries the frames' verdict, not a cloud's
    from shapespace.core.perception.frames import Frame, complete_frames

    seq = complete_frames(model, [Frame(frame.depth, frame.intrinsics, frame.camera_pose)],
                          next_view=False)
    v = seq.assessment
    assert (seq.result.suspect, seq.result.reasons, seq.result.coverage) == (
        v.suspect, v.reasons, v.coverage)
    assert DEPTH_COVERAGE_SUSPECT <= v.coverage < COVERAGE_SUSPECT
    # said once: as a note when both checks passed, else as a reason beside the failed one
    told = [r for r in v.reasons if "shows only" in r] + list(v.notes)
    assert len(told) == 1 and told[0] in seq.result.notes + seq.result.reasons
    passed = v.free_space <= FREE_SPACE_SUSPECT and abs(v.contact) <= CONTACT_SUSPECT
    assert bool(v.notes) == passed  # the frames' path gives no noise: the fixed tolerances
    old = assess(done.result, done.observation.points, float(model.scale),
                 min_coverage=COVERAGE_SUSPECT)
    assert old.suspect and old.reasons == (
        f"the view shows only {a.coverage:.0%} of the shape: the rest is the model's guess",)

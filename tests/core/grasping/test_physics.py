"""core.grasping.physics.trial: grasp trials in MuJoCo checked against plain physical truths."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import trimesh
from shapespace.core.data.categories import drill, mug
from shapespace.core.data.categories.geometry import approach_grasp
from shapespace.core.data.grasps import Grasp, Pose
from shapespace.core.errors import InvalidInputError
from shapespace.core.grasping.physics import (
    CAUSES,
    MAX_OPENING,
    TrialParams,
    collision_hulls,
    gripper_boxes,
    result_to_json,
    run_trial,
)
from shapespace.core.transforms import quaternion_to_matrix

from tests.conftest import shared_path

# a 5 x 6 x 10 cm box standing on z = 0: 0.3 kg at 1000 kg/m³
BOX = (0.05, 0.06, 0.10)
DOWN = np.array([0.0, 0.0, -1.0])
X = np.array([1.0, 0.0, 0.0])


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("hulls")


@pytest.fixture(scope="module")
def box_mesh() -> trimesh.Trimesh:
    b = trimesh.creation.box(BOX)
    b.apply_translation([0, 0, BOX[2] / 2])
    return b


def top_grasp(x=0.0, y=0.0, z=0.06, opening=BOX[0]) -> Grasp:
    """From above, fingers closing along x across the box's 5 cm width at height ``z``."""
    return approach_grasp("top", np.array([x, y, z]), DOWN, X, opening)


def test_box_grasped_across_is_lifted(box_mesh, cache):
    r = run_trial(box_mesh, top_grasp(), cache_dir=cache)
    assert r.cause == "success" and r.success, r.detail
    assert r.lifted >= 0.10 and r.lifted == pytest.approx(0.15, abs=0.01)
    assert r.contacts == (True, True)
    # the jaw stopped on the box: its width, less < 2 mm of soft-contact squeeze
    assert BOX[0] - 0.002 < r.grip_opening <= BOX[0] + 1e-4
    assert r.seconds < 2.0  # one trial within 2 s on one core


def test_same_grasp_5cm_beside_the_box_is_an_empty_closure(box_mesh, cache):
    # shifted along the fingers' width (y): the pads pass 9 mm clear of the box's side
    r = run_trial(box_mesh, top_grasp(y=BOX[1] / 2 + 0.05 - 0.03), cache_dir=cache)
    assert r.cause == "empty_closure" and not r.success
    assert r.grip_opening < 0.002  # closed on nothing
    r = run_trial(box_mesh, top_grasp(y=0.05), cache_dir=cache)  # 5 cm off the centre
    assert r.cause == "empty_closure"
    assert r.lifted == pytest.approx(0.0, abs=1e-3)


def test_approach_through_the_object_is_a_collision(box_mesh, cache):
    # a single grasp pose with the jaw at 3 (+1) cm over a 5 cm box: the fingertips come
    # down on its top
    (_, grasp) = top_grasp(opening=0.03).poses
    r = run_trial(box_mesh, Grasp("narrow", (grasp,)), cache_dir=cache)
    assert r.cause == "collision" and "object" in r.detail
    assert r.phases[-1][0] == "to grasp"
    # the same with the pre-grasp's wide jaw (3 cm + 3 cm clearance) for the way down: the
    # jaw then closes on the box
    assert run_trial(box_mesh, top_grasp(opening=0.03), cache_dir=cache).success
    # from the side, the grasp point behind the box: the palm must pass through it
    behind = approach_grasp("behind", np.array([0, 0.05, 0.05]), np.array([0, 1.0, 0]), X,
                            BOX[0])
    r = run_trial(box_mesh, behind, cache_dir=cache)
    assert r.cause == "collision" and "object" in r.detail
    assert r.phases[-1][0] in ("to pre-grasp", "to grasp")  # stopped before closing


def test_below_the_table_is_a_collision(box_mesh, cache):
    # beside the box, tips 7 mm below its base
    r = run_trial(box_mesh, top_grasp(y=0.05, z=0.005), cache_dir=cache)
    assert r.cause == "collision" and "table" in r.detail


def test_coulomb_friction_decides_the_lift(box_mesh, cache):
    """Two pads hold the box iff ``2 μ F > m g`` (m g = 2.94 N for the 0.3 kg box)."""
    weak = TrialParams(friction=0.5, grip_force=1.5)  # 2 μ F = 1.5 N < 2.94 N
    strong = TrialParams(friction=0.5, grip_force=6.0)  # 6 N > 2.94 N
    heavy = TrialParams(friction=0.5, grip_force=6.0, density=3000.0)  # m g = 8.8 N > 6 N
    assert run_trial(box_mesh, top_grasp(), weak, cache_dir=cache).cause == "slip"
    assert run_trial(box_mesh, top_grasp(), strong, cache_dir=cache).cause == "success"
    r = run_trial(box_mesh, top_grasp(), heavy, cache_dir=cache)
    assert r.cause == "slip" and "lift" in r.detail and r.lifted < 0.05


def test_same_seed_same_trajectory(box_mesh, cache):
    p = TrialParams(seed=3, position_noise=0.003, rotation_noise=3.0, shake=True)
    a = run_trial(box_mesh, top_grasp(), p, cache_dir=cache)
    b = run_trial(box_mesh, top_grasp(), p, cache_dir=cache)
    assert (a.cause, a.detail, a.lifted, a.contacts) == (b.cause, b.detail, b.lifted, b.contacts)
    for f in ("times", "hand_pos", "hand_quat", "fingers", "object_pos", "object_quat"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    c = run_trial(box_mesh, top_grasp(), dataclasses.replace(p, seed=4), cache_dir=cache)
    assert not np.array_equal(a.hand_pos, c.hand_pos)  # the seed drives the pose noise


def test_trajectory_records_the_motion(box_mesh, cache):
    g = top_grasp()
    p = TrialParams()
    r = run_trial(box_mesh, g, p, cache_dir=cache)
    T = len(r.times)
    assert r.hand_pos.shape == (T, 3) and r.hand_quat.shape == (T, 4)
    assert r.fingers.shape == (T, 2) and r.object_pos.shape == (T, 3)
    assert r.object_quat.shape == (T, 4) and np.all(np.diff(r.times) > 0)
    assert r.times[-1] == pytest.approx(r.sim_time)
    assert T == pytest.approx(r.sim_time * p.record_rate, abs=2)
    assert [name for name, _ in r.phases] == [
        "settle", "to pre-grasp", "to grasp", "close", "lift", "hold"]
    # at the start of closing the hand frame is the grasp pose (weld lag < 1 mm)
    t_close = dict(r.phases)["close"]
    i = int(np.searchsorted(r.times, t_close + p.dwell_time))
    grasp = g.poses[-1]
    np.testing.assert_allclose(r.hand_pos[i], grasp.position, atol=1e-3)
    R = quaternion_to_matrix(r.hand_quat[i])
    np.testing.assert_allclose(R, quaternion_to_matrix(grasp.quaternion), atol=1e-2)
    # the start: approach_distance back along the approach, jaw at opening + clearance
    pre = g.poses[0]
    np.testing.assert_allclose(
        r.hand_pos[0], pre.position - p.approach_distance * DOWN, atol=1e-6)
    assert r.fingers[0].sum() == pytest.approx(pre.params["opening"] + p.clearance)
    # the end: object and hand risen by the lift height together
    assert r.hand_pos[-1, 2] - grasp.position[2] == pytest.approx(p.lift_height, abs=2e-3)
    assert r.object_pos[-1, 2] == pytest.approx(p.lift_height, abs=0.01)
    # the JSON form round-trips through json and keeps the arrays
    obj = json.loads(json.dumps(result_to_json(r)))
    assert obj["cause"] == "success" and obj["phases"][0] == {"name": "settle", "time": 0.0}
    np.testing.assert_array_equal(np.array(obj["object_quat"]), r.object_quat)


@pytest.mark.slow
def test_mug_ground_truth_grasps_lift_procedural_mugs(cache):
    for params in (mug.canonical_params(), mug.sample_params(np.random.default_rng(7))):
        mesh = mug.make_mesh(params)
        hulls = collision_hulls(mesh, cache)
        for g in mug.ground_truth_grasps(params):
            r = run_trial(mesh, g, TrialParams(shake=True), hulls=hulls)
            assert r.success, (g.name, r.cause, r.detail)
            assert r.seconds < 2.0


def test_drill_handle_grasp_lifts_and_weak_grip_drops_it(cache):
    params = drill.canonical_params()
    mesh = drill.make_mesh(params)
    (g,) = drill.ground_truth_grasps(params)
    assert run_trial(mesh, g, cache_dir=cache).success
    # 1.18 kg (1.18 l at 1000 kg/m³, a cordless drill's weight) on two pads: 2 μ F = 2 N < 11.6 N
    r = run_trial(mesh, g, TrialParams(friction=0.2, grip_force=5.0), cache_dir=cache)
    assert r.cause == "slip"


@pytest.mark.slow
def test_handle_grasp_lifts_the_ycb_mug_scan(cache):
    mesh = trimesh.load(shared_path("data", "ycb", "mug_025.ply"), force="mesh")
    # the scan's handle (towards +x): centreline x = 0.066, y = -0.003, 13.5 mm wide in y
    g = approach_grasp("handle", np.array([0.066, -0.0032, 0.045]), np.array([-1.0, 0, 0]),
                       np.array([0, 1.0, 0]), 0.0135)
    r = run_trial(mesh, g, TrialParams(shake=True), cache_dir=cache)
    assert r.success, (r.cause, r.detail)
    assert r.seconds < 2.0
    # 2 cm off the handle along the approach (beside the tube, into the hole): nothing held
    off = approach_grasp("off", np.array([0.086, -0.0032, 0.045]), np.array([-1.0, 0, 0]),
                         np.array([0, 1.0, 0]), 0.0135)
    assert run_trial(mesh, off, cache_dir=cache).cause == "empty_closure"


# --- inputs ---------------------------------------------------------------------------------


def test_bad_inputs_are_invalid_input_errors(box_mesh, cache):
    g = top_grasp()
    with pytest.raises(InvalidInputError, match="watertight"):
        run_trial(trimesh.Trimesh(box_mesh.vertices, box_mesh.faces[:-1]), g, cache_dir=cache)
    with pytest.raises(InvalidInputError, match="empty"):
        run_trial(trimesh.Trimesh(), g, cache_dir=cache)
    with pytest.raises(InvalidInputError, match="friction"):
        run_trial(box_mesh, g, TrialParams(friction=-1.0), cache_dir=cache)
    with pytest.raises(InvalidInputError, match="timestep"):
        run_trial(box_mesh, g, TrialParams(timestep=0.5), cache_dir=cache)
    with pytest.raises(InvalidInputError, match="grasp"):
        run_trial(box_mesh, Grasp("none", ()), cache_dir=cache)
    bad = Pose("grasp", np.array([0.0, np.inf, 0.0]), np.array([1.0, 0, 0, 0]), {})
    with pytest.raises(InvalidInputError, match="finite"):
        run_trial(box_mesh, Grasp("inf", (bad,)), cache_dir=cache)
    neg = Pose("grasp", np.zeros(3), np.array([1.0, 0, 0, 0]), {"opening": -0.01})
    with pytest.raises(InvalidInputError, match="opening"):
        run_trial(box_mesh, Grasp("neg", (neg,)), cache_dir=cache)


def test_gripper_geometry_matches_the_convention():
    boxes = {b.name: b for b in gripper_boxes()}
    assert {"palm", "pad_left", "pad_right", "finger_left", "finger_right"} <= set(boxes)
    # pads' inner faces at x = 0 when closed, symmetric, tips beyond the tool centre point
    left, right = boxes["pad_left"], boxes["pad_right"]
    assert left.position[0] + left.half_size[0] == pytest.approx(0.0)
    assert right.position[0] - right.half_size[0] == pytest.approx(0.0)
    assert right.position[2] + right.half_size[2] > 0  # fingertips past the grasp point
    palm = boxes["palm"]
    assert palm.position[2] + palm.half_size[2] < -0.02  # palm well behind it (-z)
    assert palm.half_size[0] >= MAX_OPENING / 2
    assert set(CAUSES) == {"success", "collision", "empty_closure", "slip"}

"""core.evaluation.grasp_trials (and its write-up, core.evaluation.grasp_report): transferred
grasps in MuJoCo.

The experiment on a tiny set (one held-out mug, one partial view) writes every method's trials,
the ground truth lifts, the same seed gives the same CSV on another worker count; the frame
maps are checked against plain matrix algebra; a handle grasp warped from a completed partial
view of the YCB mug scan lifts the real scan.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from shapespace.core.data.grasps import Grasp, Pose
from shapespace.core.errors import InvalidInputError
from shapespace.core.evaluation.experiments import PI
from shapespace.core.evaluation.grasp_report import (
    CSV_COLUMNS,
    condition_label,
    goals,
    rows_from_csv,
)
from shapespace.core.evaluation.grasp_trials import (
    GRASP_METHODS,
    GraspTrialParams,
    grasp_pose_error,
    handle_in_view,
    homogeneous_inverse,
    make_grasp_cases,
    predict_grasps,
    procedural_instances,
    quick_grasp_params,
    rigid_grasps,
    run_grasp_trials,
    trial_for_view,
    validate_grasp_params,
    ycb_mug_instance,
)
from shapespace.core.grasping.physics import TrialParams
from shapespace.core.space import load_model
from shapespace.core.transforms import axis_angle_to_matrix, quaternion_to_matrix

from tests.conftest import ROOT, shared_path

TINY = dict(partial_views=1, conditions=(("none", 0.0),), workers=1, progress=False)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return str(tmp_path_factory.mktemp("hulls"))


@pytest.fixture(scope="module")
def mug_model():
    return load_model(ROOT / "models" / "mug")


@pytest.fixture(scope="module")
def one_mug():
    return procedural_instances("mug", 1)


@pytest.fixture(scope="module")
def tiny_run(mug_model, one_mug, cache, tmp_path_factory):
    out = tmp_path_factory.mktemp("trials")
    params = quick_grasp_params(**TINY, cache_dir=cache)
    return run_grasp_trials(mug_model, one_mug, params, out), params


@pytest.mark.slow
def test_tiny_run_writes_every_method_and_the_truth_lifts(tiny_run, mug_model):
    report, _ = tiny_run
    rows = rows_from_csv(report.csv_path.read_text())
    grasps = [g.name for g in mug_model.grasps]
    assert [(r["method"], r["grasp"]) for r in rows] == [
        (m, g) for m in GRASP_METHODS for g in grasps]
    assert set(rows[0]) <= set(CSV_COLUMNS)
    for r in rows:
        assert r["instance"] == "mug_001" and r["view"] == "partial_0"
        assert r["cause"] in ("success", "collision", "empty_closure", "slip")
        assert r["success"] == int(r["cause"] == "success")
        if r["success"]:  # lifted the 10 cm the outcome asks for, at most the 15 cm lift
            assert 0.10 <= r["lifted"] <= 0.16
    assert all(r["success"] for r in rows if r["method"] == "truth")
    # a clean view from the handle's side: CLS places the handle within a centimetre
    cls_handle = next(r for r in rows if r["method"] == "cls" and r["grasp"] == "handle")
    assert cls_handle["success"] == 1 and cls_handle["position_mm"] < 10.0
    assert report.summary_path.read_text().startswith("# Grasp trials: mug")
    assert report.figure_path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    timings = rows_from_csv((report.csv_path.parent / "timings.csv").read_text())
    assert all(0 < t["sim_seconds"] < 2.0 for t in timings)  # one trial within 2 s


@pytest.mark.slow
def test_same_seed_same_csv_on_any_worker_count(tiny_run, mug_model, one_mug, cache, tmp_path):
    report, params = tiny_run
    again = run_grasp_trials(mug_model, one_mug, dataclasses.replace(params, workers=2),
                             tmp_path / "again")
    assert again.csv_path.read_bytes() == report.csv_path.read_bytes()


def test_cases_are_deterministic_and_carry_the_perturbation(one_mug):
    p = quick_grasp_params(partial_views=2, conditions=(("none", 0.0), ("rotation", PI / 8),
                                                        ("translation", 0.03)))
    a, b = make_grasp_cases(one_mug, p), make_grasp_cases(one_mug, p)
    assert [(c.view, c.perturbation) for c in a] == [
        (v, k) for v in ("partial_0", "partial_1") for k in ("none", "rotation", "translation")]
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.observed, y.observed)
        np.testing.assert_array_equal(x.full, y.full)
    clean, rot, trans = a[:3]
    np.testing.assert_array_equal(clean.to_observation, np.eye(4))
    # the rotated case is the clean view under T: observed = R x + (T's translation)
    T = rot.to_observation
    np.testing.assert_allclose(rot.observed, clean.observed @ T[:3, :3].T + T[:3, 3], atol=1e-12)
    angle = np.degrees(np.arccos((np.trace(T[:3, :3]) - 1) / 2))
    assert angle == pytest.approx(22.5)
    assert np.linalg.norm(trans.to_observation[:3, 3]) == pytest.approx(0.03)
    assert len(clean.full) > len(clean.observed) / 2  # the full view is not the partial one
    other = make_grasp_cases(one_mug, dataclasses.replace(p, seed=1))
    assert not np.array_equal(other[1].to_observation, rot.to_observation)


def _grasp(pos, R, opening=0.02) -> Grasp:
    from shapespace.core.transforms import matrix_to_quaternion

    return Grasp("g", (Pose("grasp", np.asarray(pos, float), matrix_to_quaternion(R),
                            {"opening": opening, "force": 3.0}),))


def test_rigid_grasps_match_matrix_algebra_and_invert():
    rng = np.random.default_rng(5)
    R = axis_angle_to_matrix(np.array([1.0, 2.0, 3.0]) / np.sqrt(14), 0.7)
    t = rng.normal(size=3)
    F = axis_angle_to_matrix(np.array([0.0, 1.0, 0.0]), 0.3)
    g = _grasp([0.1, -0.02, 0.05], F)
    (h,) = rigid_grasps([g], R, t, scale=1.5)
    p = h.poses[0]
    np.testing.assert_allclose(p.position, 1.5 * R @ [0.1, -0.02, 0.05] + t, atol=1e-12)
    np.testing.assert_allclose(quaternion_to_matrix(p.quaternion), R @ F, atol=1e-12)
    assert p.params == {"opening": 0.03, "force": 3.0}  # lengths scale, other numbers don't
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    np.testing.assert_allclose(homogeneous_inverse(T) @ T, np.eye(4), atol=1e-12)
    inv = homogeneous_inverse(T)
    (back,) = rigid_grasps(rigid_grasps([g], R, t), inv[:3, :3], inv[:3, 3])
    assert grasp_pose_error(back, g) == pytest.approx((0.0, 0.0), abs=1e-5)


def test_grasp_pose_error_folds_the_jaw_symmetry():
    F = np.eye(3)
    g = _grasp([0, 0, 0], F)
    half_turn = _grasp([0.003, 0.004, 0], F @ np.diag([-1.0, -1.0, 1.0]))  # same jaw
    assert grasp_pose_error(half_turn, g) == pytest.approx((5.0, 0.0), abs=1e-6)
    tilted = _grasp([0, 0, 0], axis_angle_to_matrix(np.array([1.0, 0, 0]), np.radians(30)))
    assert grasp_pose_error(tilted, g)[1] == pytest.approx(30.0, abs=1e-6)


def test_bad_params_are_invalid_input_errors():
    for bad in (dict(methods=("cls", "magic")), dict(methods=()), dict(methods=("cls", "cls")),
                dict(partial_views=0), dict(partial_views=7), dict(conditions=()),
                dict(conditions=(("wobble", 1.0),)), dict(conditions=(("noise", -1.0),)),
                dict(conditions=(("occlusion", 2.0),)), dict(workers=0), dict(max_points=3)):
        with pytest.raises(InvalidInputError):
            validate_grasp_params(GraspTrialParams(**bad))
    with pytest.raises(InvalidInputError, match="canonical"):
        procedural_instances("mug", 1, start=0)


def test_trial_for_view_rejects_bad_requests(mug_model, one_mug):
    inst = one_mug[0]
    obs = np.asarray(inst.mesh.vertices[:200])
    with pytest.raises(InvalidInputError, match="method"):
        trial_for_view(mug_model, inst.mesh, obs, "handle", "magic")
    with pytest.raises(InvalidInputError, match="no grasp"):
        trial_for_view(mug_model, inst.mesh, obs, "spout")
    with pytest.raises(InvalidInputError, match="rigid"):
        trial_for_view(mug_model, inst.mesh, obs, "handle", to_observation=2 * np.eye(4))
    with pytest.raises(InvalidInputError, match="rigid"):  # a mirror is no pose
        trial_for_view(mug_model, inst.mesh, obs, "handle",
                       to_observation=np.diag([1.0, 1.0, -1.0, 1.0]))
    with pytest.raises(InvalidInputError, match="ground-truth"):
        trial_for_view(mug_model, inst.mesh, obs, "spout", "truth", truth=inst.grasps)


def test_handle_in_view_follows_the_camera(one_mug):
    from shapespace.core.data.sampling import view_directions

    p = quick_grasp_params(partial_views=6, conditions=(("none", 0.0),))
    cases = make_grasp_cases(one_mug, p)
    (handle,) = [g for g in one_mug[0].grasps if g.name == "handle"]
    seen = [handle_in_view(c, handle) for c in cases]
    x = view_directions(6)[:, 0]  # the handle points to +x
    assert seen[int(np.argmax(x))] == 1 and seen[int(np.argmin(x))] == 0
    assert handle_in_view(cases[0], None) is None


def test_refined_grasps_open_to_the_completed_width(mug_model, one_mug):
    """``cls-refined``: each grasp centred on the completed mesh between its fingers, its
    opening that width (measured here by trimesh's own ray casts) + the 2 mm margin."""
    from shapespace.core.fit.inference import infer
    from shapespace.core.fit.params import InferenceParams
    from shapespace.core.space.surface import warp_surface
    from shapespace.core.transforms import quaternion_to_matrix as q2m

    (case,) = make_grasp_cases(one_mug, quick_grasp_params(partial_views=1,
                                                            conditions=(("none", 0.0),)))
    vp = np.asarray(case.viewpoint)
    cls = predict_grasps("cls", mug_model, case.observed, viewpoint=vp).grasps
    ref = predict_grasps("cls-refined", mug_model, case.observed, viewpoint=vp).grasps
    r = infer(mug_model, case.observed, InferenceParams(viewpoint=tuple(vp)))
    mesh = warp_surface(mug_model, r.latent, r.rotation, r.translation, r.scale).to_trimesh()
    for a, b in zip(cls, ref, strict=True):
        pa, pb = a.poses[-1], b.poses[-1]
        assert np.linalg.norm(pb.position - pa.position) < 0.005
        x = q2m(pb.quaternion)[:, 0]
        hits, _, _ = mesh.ray.intersects_location([pb.position - 0.05 * x,
                                                   pb.position + 0.05 * x], [x, -x])
        s = (hits - pb.position) @ x
        width = s[s > 0].min() - s[s < 0].max()  # the first surface on each side
        assert pb.params["opening"] == pytest.approx(width + 0.002, abs=1e-6)
        assert abs(s[s > 0].min() + s[s < 0].max()) < 1e-6  # centred between them
    with pytest.raises(InvalidInputError, match="points only"):
        predict_grasps("cls-refined", dataclasses.replace(mug_model, surface=None),
                       case.observed)


def test_report_labels_and_goals():
    assert condition_label("none", 0.0) == "clean"
    assert condition_label("noise", 0.004) == "noise 4 mm"
    assert condition_label("rotation", PI / 8) == "rotation 22.5°"
    rows = [{"model": "m", "instance": "a", "view": "v", "perturbation": "none", "level": 0.0,
             "method": meth, "grasp": "handle", "success": s}
            for meth, s in (("cls", 1), ("cls", 1), ("cpd", 0), ("cpd", 1), ("truth", 1),
                            ("truth", 1))]
    got = {g: (v, ok) for g, v, ok in goals(rows)}
    assert got["m handle: CLS success on partial views ≥ 0.9"] == ("1.00", True)
    assert got["m: CLS ≥ CPD + 0.3 (all grasps)"][1] is True  # 1.0 vs 0.5
    assert got["m: ground truth − CLS ≤ 0.05"][1] is True


@pytest.mark.slow
def test_handle_grasp_from_a_partial_view_lifts_the_ycb_scan(mug_model, cache):
    inst = ycb_mug_instance(shared_path("data", "ycb", "mug_025.ply"))
    from shapespace.core.data.sampling import partial_view, voxel_downsample

    # a high view from the handle's side (+x): the handle is in sight
    view = voxel_downsample(partial_view(inst.mesh, np.array([0.8, 0.3, 0.5])), 1000)
    assert len(view) < 0.7 * len(inst.mesh.vertices)  # one side only
    r = trial_for_view(mug_model, inst.mesh, view, "handle", "cls",
                       params=TrialParams(shake=True), cache_dir=cache)
    assert r.success, (r.cause, r.detail)
    assert r.lifted >= 0.10 and r.seconds < 2.0
    # a wrong frame map (the observation said to lie 3 cm off) moves the grasp off the
    # handle, outwards along its approach: it closes on nothing (the physics can say no)
    T = np.eye(4)
    T[:3, 3] = [-0.03, 0.0, 0.0]
    r = trial_for_view(mug_model, inst.mesh, view, "handle", "cls", to_observation=T,
                       params=TrialParams(), cache_dir=cache)
    assert not r.success


def test_a_top_heavy_object_does_not_stand(cache):
    import trimesh
    from shapespace.core.evaluation.grasp_trials import STAND_DEGREES, stands

    foot = trimesh.creation.box((0.02, 0.02, 0.08))
    foot.apply_translation([0, 0, 0.04])
    ok, tilt = stands(foot, TrialParams(), cache_dir=cache)
    assert ok and tilt < 1.0
    # an arm on top overhangs the 2 cm foot by 10 cm: the centre of mass is 3.5 cm beyond
    # the foot's edge, so it topples until the arm's end meets the table (~35°)
    arm = trimesh.creation.box((0.12, 0.02, 0.02))
    arm.apply_translation([0.05, 0, 0.07])
    ok, tilt = stands(trimesh.util.concatenate([foot, arm]), TrialParams(), cache_dir=cache)
    assert not ok and tilt > 2 * STAND_DEGREES


@pytest.mark.slow
def test_the_top_heavy_held_out_drill_is_found(cache):
    # drill_003 at the held-out seed falls over by itself (uniform density), drill_001 stands
    from shapespace.core.evaluation.grasp_trials import stands

    one, _, three = procedural_instances("drill", 3)
    assert stands(one.mesh, TrialParams(), cache_dir=cache)[0]
    ok, tilt = stands(three.mesh, TrialParams(), cache_dir=cache)
    assert not ok and tilt > 30.0

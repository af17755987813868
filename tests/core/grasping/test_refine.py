"""Grasp refinement on a closed surface, checked against closed forms: boxes and cylinders of
known width, where the back-off is the known distance from a gripper face to the surface and
the opening is the known width plus the margin."""

import math

import numpy as np
import pytest
import trimesh
from shapespace.core.data.categories.geometry import approach_grasp
from shapespace.core.errors import InvalidInputError
from shapespace.core.grasping import RefineParams, refine_grasps
from shapespace.core.grasping.physics import gripper_boxes
from shapespace.core.grasping.refine import line_intervals, mesh_arrays

DOWN = np.array([0.0, 0.0, -1.0])
X = np.array([1.0, 0.0, 0.0])


def _box(size, centre):
    b = trimesh.creation.box(size)
    b.apply_translation(centre)
    return b


def _geometry():
    """The palm's front face and the pads' tips along the approach (hand frame z), read from
    the MJCF itself."""
    boxes = {b.name: b for b in gripper_boxes()}
    palm = boxes["palm"].position[2] + boxes["palm"].half_size[2]
    tip = max(b.position[2] + b.half_size[2] for b in boxes.values())
    return palm, tip


def test_narrow_box_backs_off_to_the_palm_face_and_opens_to_its_width():
    palm, _ = _geometry()  # -0.043: the palm's face 43 mm behind the tool centre point
    width, depth, margin = 0.03, 0.06, 0.002
    box = _box([width, 0.06, 0.15], [0, 0, 0.075])  # top face at z = 0.15
    g = approach_grasp("g", np.array([0.004, 0.0, 0.15 - depth]), DOWN, X, 0.02)
    r = refine_grasps(box, [g], RefineParams(margin=margin)).reports[0]
    assert r.feasible and r.reason == ""
    assert r.backoff == pytest.approx(depth + palm, abs=1e-9)  # 60 - 43 = 17 mm
    assert r.shift == pytest.approx(-0.004, abs=1e-9)  # centred on the box
    assert r.width == pytest.approx(width, abs=1e-9)
    assert r.opening_before == pytest.approx(0.02)
    assert r.opening_after == pytest.approx(width + margin, abs=1e-9)
    pose = r.grasp.poses[-1]
    # the pads no longer reach the first contact line: the contacts are found again at the
    # backed-off tool centre point, on the box's faces
    z = 0.15 - depth + r.backoff
    np.testing.assert_allclose(r.contacts, [[-0.015, 0, z], [0.015, 0, z]], atol=1e-9)
    np.testing.assert_allclose(pose.position, [0.0, 0.0, 0.15 - depth + r.backoff], atol=1e-9)
    # the pre-grasp moved with it and kept its extra opening
    pre = r.grasp.poses[0]
    np.testing.assert_allclose(pre.position - g.poses[0].position,
                               pose.position - g.poses[-1].position, atol=1e-12)
    assert pre.params["opening"] - pose.params["opening"] == pytest.approx(0.03)


def test_cylinder_width_is_its_apothem_diameter_and_contacts_lie_on_it():
    r_, n, margin = 0.02, 64, 0.004
    cyl = trimesh.creation.cylinder(radius=r_, height=0.15, sections=n)
    cyl.apply_translation([0, 0, 0.075])
    ang = math.pi / n  # across two faces' middles: the polygon's width is 2 r cos(pi / n)
    xdir = np.array([math.cos(ang), math.sin(ang), 0.0])
    g = approach_grasp("c", 0.005 * xdir + [0, 0, 0.10], DOWN, xdir, 0.03)
    rep = refine_grasps(cyl, [g], RefineParams(margin=margin)).reports[0]
    width = 2 * r_ * math.cos(math.pi / n)
    assert rep.feasible
    assert rep.width == pytest.approx(width, abs=1e-9)
    assert rep.opening_after == pytest.approx(width + margin, abs=1e-9)
    assert rep.shift == pytest.approx(-0.005, abs=1e-9)
    assert rep.backoff == pytest.approx(0.05 + _geometry()[0], abs=1e-9)
    _, dist, _ = trimesh.proximity.closest_point(cyl, rep.contacts)
    np.testing.assert_allclose(dist, 0.0, atol=1e-9)


def test_fingertips_back_off_to_a_wide_base_under_a_narrow_stem():
    _, tip = _geometry()  # the pads reach 12 mm beyond the tool centre point
    stem = _box([0.02, 0.05, 0.04], [0, 0, 0.12])  # z 0.10 .. 0.14, on the base
    base = _box([0.3, 0.3, 0.1], [0, 0, 0.05])  # top at z = 0.10
    solid = trimesh.util.concatenate([stem, base])
    above = 0.005  # the tool centre point 5 mm above the base: the tips 7 mm into it
    g = approach_grasp("t", np.array([0.0, 0.0, 0.10 + above]), DOWN, X, 0.02)
    r = refine_grasps(solid, [g]).reports[0]
    assert r.feasible
    assert r.backoff == pytest.approx(tip - above, abs=1e-9)
    assert r.width == pytest.approx(0.02, abs=1e-9)


def test_a_free_grasp_is_kept_and_a_part_wider_than_the_jaw_is_refused():
    box = _box([0.03, 0.06, 0.15], [0, 0, 0.075])
    g = approach_grasp("free", np.array([0.0, 0.0, 0.14]), DOWN, X, 0.03)  # 10 mm deep
    r = refine_grasps(box, [g]).reports[0]
    assert r.feasible and r.backoff == 0.0 and r.shift == pytest.approx(0.0, abs=1e-12)
    slab = _box([0.3, 0.3, 0.1], [0, 0, 0.05])
    wide = approach_grasp("wide", np.array([0.0, 0.0, 0.08]), DOWN, X, 0.02)
    out = refine_grasps(slab, [wide])
    (rep,) = out.reports
    assert not rep.feasible and "wide" in rep.reason and rep.width == pytest.approx(0.3)
    assert out.grasps[0] is wide  # unchanged


def test_a_lid_over_the_approach_makes_the_grasp_infeasible():
    box = _box([0.03, 0.06, 0.15], [0, 0, 0.075])
    lid = _box([0.3, 0.3, 0.01], [0, 0, 0.25])  # 10 cm above the top: in the travel sweep
    g = approach_grasp("g", np.array([0.0, 0.0, 0.14]), DOWN, X, 0.03)
    r = refine_grasps(trimesh.util.concatenate([box, lid]), [g]).reports[0]
    assert not r.feasible and "free only" in r.reason
    # free only once the fingertips are above the lid: 255 - 140 + 12 mm
    assert r.backoff == pytest.approx(0.255 - 0.14 + _geometry()[1], abs=1e-9)
    # without the sweep over the lid the same grasp is free
    ok = refine_grasps(trimesh.util.concatenate([box, lid]), [g], RefineParams(sweep=0.02))
    assert ok.reports[0].feasible


def test_line_intervals_of_a_box_and_an_inward_mesh():
    box = _box([0.1, 0.2, 0.3], [0, 0, 0])
    V, F = mesh_arrays(box)
    iv = line_intervals(V, F, np.array([0.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    np.testing.assert_allclose(iv, [[-0.1, 0.1]], atol=1e-12)
    flipped = trimesh.Trimesh(box.vertices, box.faces[:, ::-1], process=False)
    V2, F2 = mesh_arrays(flipped)  # turned outward again
    np.testing.assert_allclose(line_intervals(V2, F2, np.zeros(3), X), [[-0.05, 0.05]],
                               atol=1e-12)


def test_bad_input_is_refused():
    box = _box([0.03, 0.06, 0.15], [0, 0, 0.075])
    g = approach_grasp("g", np.array([0.0, 0.0, 0.14]), DOWN, X, 0.03)
    with pytest.raises(InvalidInputError):
        refine_grasps(box, [g], RefineParams(margin=-1.0))
    with pytest.raises(InvalidInputError):
        refine_grasps(box, [g], RefineParams(levels=(0.5,)))
    with pytest.raises(InvalidInputError):
        refine_grasps("not a mesh", [g])
    with pytest.raises(InvalidInputError):
        refine_grasps(box, ["not a grasp"])


def test_refine_answer_refines_the_grasps_and_carries_them_to_the_base_frame():
    import dataclasses

    from shapespace.core.data.grasps import grasps_to_json
    from shapespace.core.grasping import refine_answer, warp_poses
    from shapespace.core.space import load_model
    from shapespace.core.transforms import axis_angle_to_matrix, quaternion_to_matrix

    from tests.conftest import ROOT

    model = load_model(ROOT / "models" / "mug")
    x = np.asarray(model.training_latents[1], float)
    fit = {"latent": x.tolist(), "rotation": [1.0, 0.0, 0.0, 0.0],
           "translation": [0.0, 0.0, 0.5], "scale": 1.0}
    warped = warp_poses(model, x, model.grasps, translation=fit["translation"])
    T = np.eye(4)
    T[:3, :3] = axis_angle_to_matrix(np.array([1.0, 0.0, 0.0]), 2.0)
    T[:3, 3] = [0.3, -0.1, 0.8]
    answer = {**fit, "grasps": grasps_to_json(warped), "base": {"frame": "base", "grasps": []}}
    out = refine_answer(model, answer, camera_pose=T)
    assert [r["name"] for r in out["refinement"]] == [g.name for g in model.grasps]
    assert all(r["feasible"] for r in out["refinement"]), out["refinement"]
    for g, gb, rep in zip(out["grasps"], out["base"]["grasps"], out["refinement"], strict=True):
        assert g["poses"][-1]["params"]["opening"] == pytest.approx(rep["opening_after"])
        for p, pb in zip(g["poses"], gb["poses"], strict=True):  # base = T (camera)
            np.testing.assert_allclose(pb["position"], T[:3, :3] @ p["position"] + T[:3, 3],
                                       atol=1e-12)
            np.testing.assert_allclose(quaternion_to_matrix(np.asarray(pb["quaternion"])),
                                       T[:3, :3] @ quaternion_to_matrix(
                                           np.asarray(p["quaternion"])), atol=1e-9)
    with pytest.raises(InvalidInputError, match="points only"):
        refine_answer(dataclasses.replace(model, surface=None), answer)

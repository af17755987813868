"""The Complete tab's depth frame and grasp trial helpers, without a browser: the depth
preview and its mask tint, the frustum's field of view, the mask round trip, the
misalignment as a 4×4, the convex hull's and the completed mesh's upright frame, the
trajectory and the outcome."""

from __future__ import annotations

import base64

import numpy as np
import pytest
from shapespace.app.viewer.depth_upload import depth_preview, frustum_fov, mask_from_json, shrink
from shapespace.app.viewer.playback import (
    CAUSE_WORDS,
    Trajectory,
    matrix_pose,
    outcome_markdown,
    phase_at,
)
from shapespace.app.viewer.try_grasp import (
    HULL,
    SURFACE,
    hull_object,
    surface_object,
    upright_transform,
    view_transform,
)
from shapespace.core.data.sampling import misalign, random_axis_rotation
from shapespace.core.errors import InvalidInputError
from shapespace.core.transforms import quaternion_to_matrix


def test_depth_preview_near_is_bright_invalid_dark_mask_red():
    d = np.full((4, 6), 1.0)
    d[0, 0] = 0.5  # near
    d[3, 5] = 2.0  # far
    d[1, 1] = np.nan
    d[2, 2] = 0.0
    img = depth_preview(d)
    assert img.shape == (4, 6, 3) and img.dtype == np.uint8
    assert img[0, 0, 0] > img[1, 3, 0] > img[3, 5, 0]  # brighter when nearer
    assert tuple(img[1, 1]) == tuple(img[2, 2]) == (30, 40, 70)  # invalid pixels
    mask = np.zeros((4, 6), bool)
    mask[1, 3] = True
    tinted = depth_preview(d, mask)
    r, g, b = (int(c) for c in tinted[1, 3])
    assert r > g + 60 and r > b + 60  # red
    np.testing.assert_array_equal(tinted[~mask], img[~mask])  # nothing else changes
    with pytest.raises(InvalidInputError):
        depth_preview(d, np.zeros((3, 3), bool))


def test_shrink_keeps_small_images_and_halves_wide_ones():
    img = np.zeros((480, 1280, 3), np.uint8)
    assert shrink(img, 640).shape == (240, 640, 3)
    small = np.zeros((10, 20, 3), np.uint8)
    assert shrink(small, 640) is small


def test_frustum_fov_of_a_kinect():
    from shapespace.core.perception.depth_sim import KINECT

    fov, aspect = frustum_fov(KINECT.fy, KINECT.width, KINECT.height)
    # the half-height over the focal length is the tangent of half the field of view
    assert np.tan(fov / 2) == pytest.approx(KINECT.height / 2 / KINECT.fy)
    assert aspect == pytest.approx(KINECT.width / KINECT.height)


def test_mask_from_json_reads_the_png():
    from shapespace.core.perception.depth_sim import mask_png

    m = np.zeros((5, 7), bool)
    m[1:3, 2:6] = True
    doc = {"width": 7, "height": 5, "png": base64.b64encode(mask_png(m)).decode()}
    np.testing.assert_array_equal(mask_from_json(doc), m)
    with pytest.raises(InvalidInputError):
        mask_from_json({**doc, "width": 8})


def test_view_transform_is_misalign(rng):
    pts = rng.normal(size=(50, 3))
    R = random_axis_rotation(0.3, rng)
    shift = rng.normal(size=3) * 0.01
    T = view_transform(R, pts.mean(axis=0), shift)
    np.testing.assert_allclose(pts @ T[:3, :3].T + T[:3, 3], misalign(pts, R, shift),
                               atol=1e-12)


def test_hull_object_is_upright_and_maps_back(rng):
    # a box 2 x 4 x 10 cm standing along `up` in the observation frame
    up = np.array([0.0, -1.0, 0.2])
    up /= np.linalg.norm(up)
    corners = np.array([[x, y, z] for x in (-0.01, 0.01) for y in (-0.02, 0.02)
                        for z in (0.0, 0.1)])
    Rup = np.linalg.inv(upright_transform(up)[:3, :3])  # +z -> up
    pts = corners @ Rup.T + [0.1, 0.2, 0.6]
    obj = hull_object(np.vstack([pts, pts.mean(axis=0)]), up)
    assert obj.label == HULL
    # in the object's frame the box stands along +z: 10 cm tall
    ext = obj.vertices.max(axis=0) - obj.vertices.min(axis=0)
    assert ext[2] == pytest.approx(0.1, abs=1e-9)
    # to_observation takes its vertices back onto the observed corners
    back = obj.vertices @ obj.to_observation[:3, :3].T + obj.to_observation[:3, 3]
    d = np.linalg.norm(back[:, None] - pts[None], axis=2).min(axis=1)
    assert d.max() < 1e-9 and len(obj.vertices) == 8
    with pytest.raises(InvalidInputError):
        hull_object(np.zeros((2, 3)))


def test_surface_object_is_the_completed_mesh_upright_and_maps_back():
    import trimesh
    from shapespace.core.space import deform, load_model

    from tests.conftest import ROOT

    model = load_model(ROOT / "models" / "mug")
    x = np.asarray(model.training_latents[3], float)
    q = np.array([np.cos(0.3), 0.0, 0.0, np.sin(0.3)])  # 34° about z
    fit = {"latent": x.tolist(), "rotation": q.tolist(), "translation": [0.1, -0.2, 0.5],
           "scale": 1.1}
    up = np.array([0.0, 0.0, 1.0])
    obj = surface_object(model, fit, up)
    assert obj.label == SURFACE and len(obj.faces) == len(model.surface.faces)
    mesh = trimesh.Trimesh(obj.vertices, obj.faces, process=False)
    assert mesh.is_watertight and mesh.volume > 0
    # mapped back it lies on the instance's completed points (the same field and pose)
    back = obj.vertices @ obj.to_observation[:3, :3].T + obj.to_observation[:3, 3]
    pts = 1.1 * deform(model, x) @ quaternion_to_matrix(q).T + [0.1, -0.2, 0.5]
    _, d, _ = trimesh.proximity.closest_point(
        trimesh.Trimesh(back, obj.faces, process=False), pts)
    assert np.median(d) < 0.003


def test_hull_object_ply_is_a_watertight_mesh():
    import trimesh

    pts = np.random.default_rng(0).normal(size=(200, 3)) * 0.03
    obj = hull_object(pts)
    mesh = trimesh.load(trimesh.util.wrap_as_stream(obj.ply_bytes()), file_type="ply")
    assert mesh.is_watertight and len(mesh.faces) == len(obj.faces)


def _trajectory(n: int = 5) -> dict:
    return {"times": np.linspace(0, 1, n).tolist(), "hand_pos": np.zeros((n, 3)).tolist(),
            "hand_quat": np.tile([1.0, 0, 0, 0], (n, 1)).tolist(),
            "fingers": np.zeros((n, 2)).tolist(), "object_pos": np.zeros((n, 3)).tolist(),
            "object_quat": np.tile([1.0, 0, 0, 0], (n, 1)).tolist()}


def test_trajectory_index_and_validation():
    traj = Trajectory.from_json(_trajectory())
    assert traj.duration == 1.0
    assert [traj.index_at(t) for t in (-1.0, 0.0, 0.3, 0.5, 0.99, 5.0)] == [0, 0, 1, 2, 3, 4]
    bad = _trajectory()
    bad["fingers"] = bad["fingers"][:-1]
    with pytest.raises(InvalidInputError):
        Trajectory.from_json(bad)
    bad = _trajectory()
    bad["hand_pos"][2][0] = float("nan")
    with pytest.raises(InvalidInputError):
        Trajectory.from_json(bad)
    with pytest.raises(InvalidInputError):
        Trajectory.from_json({"times": []})


def test_matrix_pose_and_phase():
    T = np.eye(4)
    T[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    T[:3, 3] = [1, 2, 3]
    q, p = matrix_pose(T)
    np.testing.assert_allclose(quaternion_to_matrix(q), T[:3, :3], atol=1e-12)
    np.testing.assert_allclose(p, [1, 2, 3])
    phases = [{"name": "settle", "time": 0.0}, {"name": "close", "time": 1.0},
              {"name": "lift", "time": 1.5}]
    assert [phase_at(phases, t) for t in (0.5, 1.0, 1.2, 9.0)] == [
        "settle", "close", "close", "lift"]


def test_outcome_in_plain_words():
    ok = outcome_markdown({"outcome": "success", "cause": "success", "grasp": "handle",
                           "lifted": 0.148, "sim_time": 5.3}, "the true mesh")
    assert ok.startswith("**Success**") and CAUSE_WORDS["success"] in ok
    assert "14.8 cm" in ok and "the true mesh" in ok
    bad = outcome_markdown({"outcome": "failure", "cause": "slip", "detail": "slipped in lift",
                            "grasp": "rim", "lifted": 0.0, "sim_time": 2.0}, "a hull")
    assert bad.startswith("**Failure**") and CAUSE_WORDS["slip"] in bad
    assert "slipped in lift" in bad


def test_result_card_shows_suspect_reasons_and_frame():
    from shapespace.app.viewer.results import result_card_html

    out = {"fit_quality": 0.97, "sigma2": 1e-6, "seconds": 0.1, "iterations": 20,
           "observed_points": 500, "scale": 1.0, "energy": -3.0, "start": "yaw 0",
           "notes": [], "ambiguous": False}
    good = result_card_html(out)
    assert 'data-verdict="good"' in good and "Suspect" not in good
    card = result_card_html({**out, "suspect": True, "frame": "camera", "base": {},
                             "reasons": ["the view shows only 20% of the shape"]})
    assert 'data-verdict="doubtful"' in card
    assert "the view shows only 20% of the shape" in card and "camera" in card

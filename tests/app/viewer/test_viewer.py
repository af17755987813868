"""Viewer helpers without a browser: frames, visibility, gripper outlines, display sampling."""

from __future__ import annotations

import numpy as np
import pytest
from shapespace.app.viewer import drawing
from shapespace.app.viewer.frames import Rigid, visible_points
from shapespace.core.data.grasps import Grasp, Pose
from shapespace.core.errors import InvalidInputError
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
    from shapespace.app.viewer.explore import slider_range

    SLIDER_STEPS = 300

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


def _result(**kw):
    out = {
        "seconds": 0.1234, "fit_quality": 0.97, "energy": 1.5e-3, "sigma2": 4e-6,
        "iterations": 42, "start": "yaw=90deg", "scale": 1.01, "ambiguous": False,
        "notes": ["downsampled 5000 observed points to 1500 (voxel filter)", "a <b> note"],
        "observed_points": 5000, "latent": [0.1, -0.2], "rotation": [1.0, 0, 0, 0],
        "translation": [0.0, 0.0, 0.0],
    }
    out.update(kw)
    return out


def test_result_card_speaks_in_units_and_folds_the_notes():
    from shapespace.app.viewer.results import result_card_html

    html = result_card_html(_result())
    assert 'data-verdict="good"' in html
    assert "2.0 mm" in html  # σ = sqrt(4e-6 m²)
    assert "123 ms" in html and "42 iterations" in html
    assert "1500 of 5000 observed" in html
    assert "<details>" in html and html.index("energy") > html.index("<details>")
    assert "a &lt;b&gt; note" in html  # notes are escaped


def test_verdict_thresholds():
    from shapespace.app.viewer.results import GOOD_QUALITY, WRONG_QUALITY, verdict
    from shapespace.core.fit.params import InferenceParams

    assert WRONG_QUALITY == InferenceParams().retry_quality  # the engine's own failure line
    assert verdict(0.97, False).label == "good"
    assert verdict(GOOD_QUALITY, False).label == "good"
    assert verdict(0.97, True).label == "doubtful"  # ambiguous pose
    assert verdict(0.85, False).label == "doubtful"
    assert verdict(0.79, False).label == "wrong-looking"
    assert verdict(0.79, True).label == "wrong-looking"
    assert verdict(float("nan"), False).label == "wrong-looking"


def test_points_used_prefers_the_service_field():
    from shapespace.app.viewer.results import points_used

    assert points_used(_result()) == (1500, 5000)
    assert points_used(_result(points_used=1200)) == (1200, 5000)
    assert points_used(_result(notes=[])) == (5000, 5000)


def test_hypotheses_list_the_result_then_valid_alternatives():
    from shapespace.app.viewer.results import hypotheses, hypothesis_option

    assert len(hypotheses(_result())) == 1  # no field: the result alone
    alt = {"latent": [0.0, 0.3], "rotation": [0.0, 0, 0, 1], "translation": [0.1, 0, 0],
           "scale": 0.9, "energy": 0.5, "label": "yaw=270deg"}
    bad = [{"latent": [0.0]}, {"rotation": [1, 0, 0, 0]}, {**alt, "latent": [np.nan, 0]}]
    hs = hypotheses(_result(hypotheses=[alt, *bad]))
    assert [h.label for h in hs] == ["best fit", "yaw=270deg"]
    np.testing.assert_allclose(hs[1].translation, [0.1, 0, 0])
    assert hypothesis_option(1, hs[1]) == "2: yaw=270deg · E 0.5"
    # the service's field for an ambiguous view
    svc = {"latent": [0.0, 0.1], "rotation": [0.0, 0, 0, 1], "translation": [0.0, 0, 0],
           "scale": 1.0, "energy_gap": 0.05, "fit_quality": 0.91, "start": "yaw=180deg",
           "grasps": []}
    hs = hypotheses(_result(alternatives=[svc]))
    assert hypothesis_option(1, hs[1]) == "2: yaw=180deg · 91% on shape · energy +0.05"


def test_overlay_distances_and_colours(rng):
    from shapespace.app.viewer.overlay import (
        Reference,
        colorbar_html,
        distance_colors,
        nice_ceil,
        scale_max_mm,
    )

    ref_pts = rng.normal(size=(300, 3))
    q = rng.normal(size=(50, 3))
    d = Reference.of(ref_pts, "observed").distances(q)
    brute = np.linalg.norm(q[:, None] - ref_pts[None], axis=2).min(axis=1)
    np.testing.assert_allclose(d, brute, atol=1e-12)
    c = distance_colors(np.array([0.0, 0.005, 0.010, 0.5]), 10.0)
    assert c.dtype == np.uint8 and c.shape == (4, 3)
    assert tuple(c[0]) == (255, 245, 170) and tuple(c[2]) == tuple(c[3])  # clipped at the top
    assert c[0, 1] > c[1, 1] > c[2, 1]  # green falls along the bar
    assert [nice_ceil(v) for v in (0.7, 1.0, 3.2, 7.0, 12.0)] == [1.0, 1.0, 5.0, 10.0, 20.0]
    assert scale_max_mm(0.07) == 10.0
    assert "10" in colorbar_html(10.0, "true shape", 2.5) and "median 2.5 mm" in colorbar_html(
        10.0, "true shape", 2.5)


def test_latent_map_series():
    from shapespace.app.viewer.latent_map import (
        MapData,
        nearest_instance,
        parse_pick,
        series_arrays,
        series_specs,
        to_sigma,
    )

    lat = np.array([[2.0, 1.0, 9.0], [-4.0, 0.5, 0.0]])
    np.testing.assert_allclose(to_sigma(lat, np.array([2.0, 0.5, 1.0]), (0, 1)),
                               [[1.0, 2.0], [-2.0, 1.0]])
    path = np.array([[-1.0, -1.0], [0.0, 0.5], [1.0, 2.0]])
    data = MapData(("a", "b"), np.array([[1.0, 2.0], [-2.0, 1.0]]), np.array([0.5, -0.5]), path)
    arrays = series_arrays(data)
    assert len(arrays) == len(series_specs("x"))
    xs = arrays[0]
    assert np.all(np.diff(xs) > 0)
    for k, r in enumerate((1.0, 2.0, 3.0)):  # the rings are circles of radius r (σ units)
        for y in arrays[1 + 2 * k: 3 + 2 * k]:
            ok = np.isfinite(y)
            np.testing.assert_allclose(xs[ok] ** 2 + y[ok] ** 2, r * r, atol=1e-9)
            assert np.all(np.abs(xs[ok]) <= r + 1e-9)
    p = arrays[7]
    ok = np.isfinite(p)
    np.testing.assert_allclose(p[ok], -1.0 + 1.5 * (xs[ok] + 1.0), atol=1e-9)  # on the line
    inst, marker = arrays[8], arrays[9]
    assert np.isfinite(inst).sum() == 2 and np.isfinite(marker).sum() == 1
    assert marker[np.isfinite(marker)][0] == -0.5
    assert nearest_instance(data, np.array([0.9, 1.9])) == "a"
    assert nearest_instance(data, np.array([0.0, 0.0])) is None
    np.testing.assert_allclose(parse_pick("1.5,-0.25,1712"), [1.5, -0.25])
    assert parse_pick("mug_001") is None and parse_pick("nan,1") is None


def test_fade_grid_and_placement(rng):
    from shapespace.app.viewer.complete import placed_at
    from shapespace.app.viewer.layers import faded, grid_spec

    np.testing.assert_array_equal(faded(np.array([0, 100, 255]), 0.5), [128, 178, 255])
    size, cell, pos = grid_spec(np.array([[0.0, 0.0, 0.1], [0.1, 0.08, 0.2]]))
    # 4 × the 8 cm radius, in whole 10 cm sections
    assert cell == 0.01 and size == pytest.approx(0.4) and pos[2] == pytest.approx(0.1)
    assert grid_spec(np.array([[0.0, 0, 0], [1.0, 1, 1]]))[1] == 0.1
    canonical = rng.normal(size=(100, 3)) * 0.05
    cloud = rng.normal(size=(80, 3)) * 0.03 + [0.6, 0.2, 0.0]
    moved = placed_at(cloud, canonical).apply(canonical)
    np.testing.assert_allclose((moved.min(0) + moved.max(0)) / 2,
                               (cloud.min(0) + cloud.max(0)) / 2, atol=1e-12)


def test_effect_words_name_the_dominant_dimension():
    from shapespace.app.viewer.explore import effect_words

    dim, hint = effect_words(np.array([0.001, -0.002, 0.008]))
    assert dim == "height" and "height +8.0 mm" in hint and "depth -2.0 mm" in hint


def test_the_model_summary_says_which_copy_is_shown():
    from shapespace.app.viewer.explore import _copy_line

    assert "shipped" in _copy_line({"source": "shipped", "folder": "/m/mug"})
    assert "your** copy" in _copy_line({"source": "user", "folder": "/u/mug"})
    assert _copy_line({}) == ""


def test_sensor_position_reads_three_numbers_or_nothing():
    from shapespace.app.viewer.complete import sensor_position
    from shapespace.core.errors import InvalidInputError

    assert sensor_position("") is None and sensor_position("   ") is None
    assert sensor_position("0 0 0") == [0.0, 0.0, 0.0]
    assert sensor_position("[0.1, -0.2; 3e-1]") == [0.1, -0.2, 0.3]
    for bad in ("1 2", "1 2 3 4", "x y z", "1 nan 2", "1 inf 2"):
        with pytest.raises(InvalidInputError, match="three numbers"):
            sensor_position(bad)


def test_slider_labels_show_one_decimal_below_one_percent():
    from shapespace.app.viewer.explore import variance_label

    assert variance_label(0.004) == "0.4%" and variance_label(0.003) == "0.3%"
    assert variance_label(0.0049) == "0.5%" and variance_label(0.012) == "1%"
    assert variance_label(0.5) == "50%"
    assert "models reset mug" in _copy_line_user()


def _copy_line_user() -> str:
    from shapespace.app.viewer.explore import _copy_line

    return _copy_line({"source": "user", "folder": "/u/mug", "name": "mug"})


def test_live_status_text_says_what_the_feed_did():
    from shapespace.app.service.live import LiveStats
    from shapespace.app.viewer.live import status_text, verdict_line
    from shapespace.core.robot import FrameResult

    failed = LiveStats(state="failed", message="live capture needs pyrealsense2")
    assert status_text(failed).startswith("**Error:** live capture needs pyrealsense2")
    r = FrameResult(7, 0, "base_link", "cam", np.eye(4), (), np.zeros((3, 3)), True,
                    ("free space violated",), 0.71, 0.25)
    running = LiveStats(received=12, taken=12, dropped=5, fitted=6, skipped=1, fps=1.5,
                        last_skip=(3, "no transform at its stamp"), state="running")
    text = status_text(running, r)
    assert "**Frame 7**: **suspect**: free space violated" in text
    assert "1.5 frames/s" in text and "dropped 5" in text
    assert "skipped 1 (last: frame 3: no transform at its stamp)" in text
    assert verdict_line(r) == "frame 7: suspect (free space violated), fit quality 0.71"

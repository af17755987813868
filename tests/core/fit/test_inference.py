"""Tests of core/fit/inference.py (shape + pose inference) and the ``shapespace complete`` CLI."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
from shapespace.core import space as ss
from shapespace.core.errors import InvalidInputError
from shapespace.core.fit.inference import InferenceParams, infer
from shapespace.core.transforms import (
    axis_angle_to_matrix,
    quaternion_to_matrix,
    rotation_angle,
)

from tests._tiny_mug import partial, rms, synthetic_view, train_tiny_mug
from tests.conftest import shared_path


@pytest.fixture(scope="module")
def mug_model():
    return train_tiny_mug()


# ---------------------------------------------------------------------------------------------
# recovery


def test_recovers_known_latent_and_pose_from_partial_view(mug_model, rng):
    model = mug_model
    x = model.latent_std * np.clip(rng.standard_normal(model.q), -1.5, 1.5)
    R = axis_angle_to_matrix([0, 0, 1], math.radians(60)) @ axis_angle_to_matrix([1, 0, 0], 0.1)
    t = np.array([0.2, -0.1, 0.4])
    obs, full = synthetic_view(model, x, R, t)
    res = infer(model, obs, InferenceParams(estimate_scale=False, prior=0.0))
    R_hat = quaternion_to_matrix(res.rotation)
    assert math.degrees(rotation_angle(R_hat.T @ R)) < 2.0
    assert rms(res.completed, full) < 0.002  # 2 mm on a ~10 cm mug
    np.testing.assert_allclose(res.translation, t, atol=0.003)
    assert np.abs((res.latent - x) / model.latent_std).max() < 0.35
    assert res.scale == 1.0 and res.fit_quality > 0.95
    assert res.completed.shape == (model.points, 3)
    # the transform maps the deformed canonical onto the completed shape, as documented
    np.testing.assert_allclose(
        res.scale * ss.deform(model, res.latent) @ R_hat.T + res.translation, res.completed,
        atol=1e-9,
    )


def test_recovers_scale(mug_model, rng):
    model = mug_model
    x = 0.5 * model.latent_std * rng.standard_normal(model.q)
    R = axis_angle_to_matrix([0, 0, 1], math.radians(-30))
    obs, full = synthetic_view(model, x, R, np.zeros(3), s=1.25, direction=(1, -1, 0.5))
    res = infer(model, obs)
    assert rms(res.completed, full) < 0.003
    assert 1.1 < res.scale < 1.4


@pytest.mark.parametrize("yaw", [180.0, -135.0])
def test_far_yaw_is_recovered_by_the_multistart(mug_model, rng, yaw):
    model = mug_model
    x = model.latent_std * rng.standard_normal(model.q) * 0.5
    R = axis_angle_to_matrix([0, 0, 1], math.radians(yaw))
    obs, full = synthetic_view(model, x, R, np.array([0.05, 0.0, 0.0]), direction=(1, 0.5, 0.6))
    obs = obs + rng.normal(0, 0.001, obs.shape)
    res = infer(model, obs)
    assert math.degrees(rotation_angle(quaternion_to_matrix(res.rotation).T @ R)) < 8.0
    assert rms(res.completed, full) < 0.004
    assert res.start.startswith("yaw=")
    # a single start from identity cannot get there: the multi-start is what does it
    single = infer(model, obs, InferenceParams(starts=1))
    assert rms(single.completed, full) > rms(res.completed, full)


def test_full_rotation_starts_recover_a_tipped_over_cloud(mug_model, rng):
    model = mug_model
    R = axis_angle_to_matrix([1, 0, 0], math.radians(90)) @ axis_angle_to_matrix([0, 0, 1], 0.7)
    obs, full = synthetic_view(model, np.zeros(model.q), R, np.zeros(3), direction=(1, 0.4, 0.3))
    res = infer(model, obs, InferenceParams(rotations="full", starts=8))
    assert math.degrees(rotation_angle(quaternion_to_matrix(res.rotation).T @ R)) < 5.0
    assert "tilt" in res.start and rms(res.completed, full) < 0.003


def test_noise_estimate_reads_the_noise_of_a_plane(rng):
    from shapespace.core.fit.inference import noise_estimate

    xy = rng.uniform(-0.5, 0.5, (3000, 2))
    plane = np.column_stack([xy, 0.2 * xy[:, 0]])  # tilted: the estimate must not care
    normal = np.array([-0.2, 0.0, 1.0]) / math.hypot(0.2, 1.0)
    assert noise_estimate(plane) < 1e-9
    for sigma in (0.001, 0.004):
        noisy = plane + rng.normal(0, sigma, (len(plane), 1)) * normal
        assert noise_estimate(noisy) == pytest.approx(sigma, rel=0.15)


def test_a_poor_yaw_fit_is_retried_with_tilted_starts(mug_model, rng):
    """The default (yaw starts) cannot reach a tipped-over mug; the retry on low fit quality
    can, and says so. Without the retry the same cloud is fitted wrongly."""
    model = mug_model
    R = axis_angle_to_matrix([1, 0, 0], math.radians(90)) @ axis_angle_to_matrix([0, 0, 1], 0.7)
    obs, full = synthetic_view(model, np.zeros(model.q), R, np.zeros(3), direction=(1, 0.4, 0.3))
    plain = infer(model, obs, InferenceParams(retry_quality=None))
    assert plain.fit_quality < 0.8 and rms(plain.completed, full) > 0.01
    res = infer(model, obs)
    assert math.degrees(rotation_angle(quaternion_to_matrix(res.rotation).T @ R)) < 5.0
    assert "tilt" in res.start and rms(res.completed, full) < 0.003
    assert any("retried with tilted starts" in n for n in res.notes)
    # a good upright fit is not retried
    upright = infer(model, synthetic_view(model, np.zeros(model.q), np.eye(3), np.zeros(3))[0])
    assert not any("retried" in n for n in upright.notes) and upright.start.startswith("yaw=")


def test_cli_no_retry_switches_the_retry_off(mug_model, tmp_path, capsys):
    from shapespace.app.cli import main
    from shapespace.core.data.io import write_cloud

    folder = tmp_path / "tiny"
    ss.save_model(mug_model, folder)
    R = axis_angle_to_matrix([1, 0, 0], math.radians(90)) @ axis_angle_to_matrix([0, 0, 1], 0.7)
    obs, _ = synthetic_view(mug_model, np.zeros(mug_model.q), R, np.zeros(3),
                            direction=(1, 0.4, 0.3))
    write_cloud(tmp_path / "tipped.ply", obs)
    notes = {}
    for flags in ([], ["--no-retry"]):
        assert main(["complete", str(folder), str(tmp_path / "tipped.ply"), "--json", *flags]) == 0
        notes[bool(flags)] = json.loads(capsys.readouterr().out)["notes"]
    assert any("retried" in n for n in notes[False])
    assert not any("retried" in n for n in notes[True])


def test_paper_energy_order_runs_on_a_full_view(mug_model, rng):
    model = mug_model
    x = 0.5 * model.latent_std * rng.standard_normal(model.q)
    # a small misalignment: the paper's order has a narrow basin in yaw (a thin handle that is
    # off by more than ~15° between starts is not pulled back), unlike the "cpd" order
    R = axis_angle_to_matrix([0.2, 0, 1], 0.1)
    full = ss.deform(model, x) @ R.T
    res = infer(model, full + rng.normal(0, 0.0005, full.shape), InferenceParams(energy="paper"))
    assert rms(res.completed, full) < 0.002
    assert math.isfinite(res.energy) and res.iterations > 0


def test_fit_quality_tells_good_from_bad(mug_model, rng):
    model = mug_model
    obs, _ = synthetic_view(model, np.zeros(model.q), np.eye(3), np.zeros(3))
    good = infer(model, obs)
    # a flat plate of the same size is not a mug
    plate = np.c_[rng.uniform(-0.05, 0.05, (400, 2)), np.zeros(400)]
    bad = infer(model, plate)
    assert good.fit_quality > 0.9
    assert bad.fit_quality < good.fit_quality - 0.3


# ---------------------------------------------------------------------------------------------
# bad input and big input


@pytest.mark.parametrize(
    "cloud, message",
    [
        (np.zeros((0, 3)), "empty"),
        (np.ones((5, 3)), "at least"),
        (np.full((50, 3), np.nan), "NaN"),
        (np.r_[np.zeros((49, 3)), [[np.inf, 0, 0]]], "NaN or infinite"),
        (np.ones((50, 3)), "zero extent"),
        (np.ones((50, 2)), "(N, 3)"),
        ([["a", "b", "c"]] * 20, "numeric"),
    ],
)
def test_bad_clouds_are_refused(mug_model, cloud, message):
    with pytest.raises(InvalidInputError, match=message.replace("(", r"\(").replace(")", r"\)")):
        infer(mug_model, cloud)


def test_bad_params_are_refused(mug_model, rng):
    obs = rng.normal(size=(100, 3))
    for params in (InferenceParams(energy="x"), InferenceParams(w=1.0),
                   InferenceParams(starts=0), InferenceParams(scale_bounds=(2.0, 3.0))):
        with pytest.raises(InvalidInputError):
            infer(mug_model, obs, params)


def test_huge_cloud_is_downsampled_with_a_note(mug_model, rng):
    model = mug_model
    D = ss.deform(model, np.zeros(model.q))
    obs = partial(D, (1, 0.2, 0.3))
    big = np.repeat(obs, 2_000_000 // len(obs) + 1, axis=0)[:2_000_000]
    big = big + rng.normal(0, 0.0005, big.shape)
    res = infer(model, big, InferenceParams(max_points=1000))
    assert any("downsampled 2000000" in n for n in res.notes)
    assert res.fit_quality > 0.9 and rms(res.completed, D) < 0.004


# ---------------------------------------------------------------------------------------------
# CLI


def test_cli_complete_json(mug_model, tmp_path, capsys, rng):
    from shapespace.app.cli import main
    from shapespace.core.data.io import read_cloud, write_cloud

    folder = tmp_path / "tiny"
    ss.save_model(mug_model, folder)
    R = axis_angle_to_matrix([0, 0, 1], 1.0)
    obs, full = synthetic_view(mug_model, np.zeros(mug_model.q), R, np.array([0.1, 0, 0]))
    write_cloud(tmp_path / "view.ply", obs)
    out = tmp_path / "completed.ply"
    assert main(["complete", str(folder), str(tmp_path / "view.ply"), "--json",
                 "--out", str(out), "--starts", "6"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert {"latent", "rotation", "translation", "scale", "energy", "sigma2", "fit_quality",
            "iterations", "seconds", "start", "grasps", "notes"} <= set(result)
    assert len(result["latent"]) == mug_model.q and len(result["rotation"]) == 4
    assert [g["name"] for g in result["grasps"]] == ["handle", "rim"]
    pose = result["grasps"][0]["poses"][-1]
    assert {"name", "position", "quaternion", "params"} <= set(pose)
    # the handle grasp moved with the cup: canonical handle position rotated by R, shifted
    canonical = mug_model.grasps[0].poses[-1].position
    np.testing.assert_allclose(pose["position"], R @ canonical + [0.1, 0, 0], atol=0.006)
    assert rms(read_cloud(out), full) < 0.003
    # human summary and errors
    assert main(["complete", str(folder), str(tmp_path / "view.ply"), "--no-scale"]) == 0
    assert "fit quality" in capsys.readouterr().out
    assert main(["complete", "no-such-model", str(tmp_path / "view.ply")]) == 2
    assert "no user or shipped model" in capsys.readouterr().err
    write_cloud(tmp_path / "tiny.xyz", np.zeros((3, 3)) + [[0, 0, 0], [1, 0, 0], [0, 1, 0]])
    assert main(["complete", str(folder), str(tmp_path / "tiny.xyz")]) == 2
    capsys.readouterr()


def test_cli_complete_shipped_model_by_name(tmp_path, capsys):
    from shapespace.app.cli import SHIPPED_MODELS, main
    from shapespace.core.data.io import write_cloud

    if not (SHIPPED_MODELS / "mug" / "model.json").exists():
        pytest.skip("shipped mug model not built yet")
    model = ss.load_model(SHIPPED_MODELS / "mug")
    obs, _ = synthetic_view(model, np.zeros(model.q), np.eye(3), np.zeros(3))
    write_cloud(tmp_path / "view.npy", obs)
    assert main(["complete", "mug", str(tmp_path / "view.npy"), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert len(result["latent"]) == model.q and result["fit_quality"] > 0.9
    assert main(["complete", "no such/model!", str(tmp_path / "view.npy")]) == 2


# ---------------------------------------------------------------------------------------------
# a real scan with the shipped model


def _shipped_mug():
    from pathlib import Path

    folder = Path(__file__).resolve().parents[3] / "models" / "mug"
    if not (folder / "model.json").exists():
        pytest.skip("shipped mug model not built yet")
    return ss.load_model(folder)


def test_ycb_mug_partial_view_handle_grasp_lands_on_the_handle():
    from shapespace.core.data.io import load_mesh
    from shapespace.core.data.sampling import partial_view
    from shapespace.core.grasping.warp import warp_poses

    mesh_path = shared_path("data", "ycb", "mug_025.ply")
    model = _shipped_mug()
    mesh = load_mesh(mesh_path)
    view = partial_view(mesh, np.array([1.0, -0.6, 0.5]))
    res = infer(model, view)
    handle = [g for g in model.grasps if g.name == "handle"][0]
    (warped,) = warp_poses(model, res.latent, [handle], res.rotation, res.translation, res.scale)
    grasp = warped.poses[-1].position
    # on the handle: near the scan's surface and outside the body (Ø 93 mm -> r 46.5 mm)
    _, dist, _ = mesh.nearest.on_surface(grasp[None])
    assert dist[0] < 0.01, (grasp, dist)
    assert grasp[0] > 0.0465
    assert res.fit_quality > 0.8
    assert not res.ambiguous


@pytest.mark.parametrize("handle_side", [True, False])
def test_a_view_hiding_the_handle_is_flagged_ambiguous(handle_side):
    """A mug seen from the side away from its handle is a rotationally symmetric body: its yaw
    is undetermined, and the fit must say so; seen from the handle's side it is determined."""

    from shapespace.core.data.categories import CATEGORIES, instance_params
    from shapespace.core.data.sampling import partial_view

    model = _shipped_mug()
    mesh = CATEGORIES["mug"].make_mesh(instance_params("mug", 2, 1000))  # held out
    d = np.array([0.9, 0.44, 0.3])  # the handle points to +x
    view = partial_view(mesh, d if handle_side else -d * [1, 1, -1])
    res = infer(model, view)
    assert res.energy_gap is not None
    assert res.ambiguous is (not handle_side)
    assert any(n.startswith("pose ambiguous") for n in res.notes) is (not handle_side)


def test_a_known_viewpoint_puts_a_hidden_handle_behind_the_body():
    """Seen from straight behind its handle (held-out mug), the energy leaves the yaw open and
    its best pose puts the handle beside the body, where the camera would have seen it. Given
    where the camera was, the fit sweeps the yaw and keeps the middle of the arc that the
    silhouette leaves open: the handle straight behind the body, as it truly is."""
    from shapespace.core.data.categories import CATEGORIES, instance_params
    from shapespace.core.data.sampling import partial_view, silhouette_violation, view_eye
    from shapespace.core.grasping.warp import warp_poses

    model = _shipped_mug()
    mesh = CATEGORIES["mug"].make_mesh(instance_params("mug", 2, 1000))  # handle at +x
    d = np.array([-1.0, 0.0, 0.1])  # the camera looks at the body from the far side
    view, eye = partial_view(mesh, d), view_eye(mesh, d)
    handle = [g for g in model.grasps if g.name == "handle"]
    axis = np.asarray(mesh.bounding_box.centroid)[:2] * [0, 1] + [mesh.bounds[0][0] + 0.046, 0]

    def handle_azimuth(res) -> float:  # degrees about the body's axis, 0 = straight behind
        (w,) = warp_poses(model, res.latent, handle, res.rotation, res.translation, res.scale)
        p = np.asarray(w.poses[-1].position)[:2] - axis
        return abs(math.degrees(math.atan2(p[1], p[0])))

    blind = infer(model, view, InferenceParams(viewpoint=tuple(eye), free_space=False))
    seen = infer(model, view, InferenceParams(viewpoint=tuple(eye)))
    assert blind.ambiguous and seen.ambiguous  # the view still does not show the handle
    assert silhouette_violation(blind.completed, view, eye) > 0.01
    assert handle_azimuth(blind) > 45.0
    assert silhouette_violation(seen.completed, view, eye) < 0.005
    assert handle_azimuth(seen) < 20.0
    assert any(n.startswith("free space:") for n in seen.notes)
    # with no viewpoint there is nothing to sweep against
    assert not any(n.startswith("free space:") for n in infer(model, view).notes + blind.notes)


def test_an_orientation_prior_picks_the_free_yaw_nearest_the_canonical_one():
    """Seen 26° off straight behind its handle (the grasp trials' ``partial_1``), a held-out
    mug's body hides the handle anywhere in an arc of ~70° whose edge is the truth: the
    sweep's middle of that arc is ~30° off. Told that the mug stands roughly in the canonical
    orientation (the paper's setting; here exactly), the fit keeps the free yaw nearest to
    it, and the handle lands on its true side."""
    from shapespace.core.data.categories import CATEGORIES, instance_params
    from shapespace.core.data.sampling import partial_view, silhouette_violation, view_eye
    from shapespace.core.grasping.warp import warp_poses

    model = _shipped_mug()
    mesh = CATEGORIES["mug"].make_mesh(instance_params("mug", 1, 1000))  # handle at +x
    a = math.radians(-153.7)
    d = np.array([math.cos(a), math.sin(a), 0.05])
    view, eye = partial_view(mesh, d), view_eye(mesh, d)
    handle = [g for g in model.grasps if g.name == "handle"]
    centre = np.asarray(mesh.bounding_box.centroid)[:2] * [0, 1] + [mesh.bounds[0][0] + 0.046, 0]

    def handle_azimuth(res) -> float:  # degrees about the body's axis, 0 = the true handle
        (w,) = warp_poses(model, res.latent, handle, res.rotation, res.translation, res.scale)
        p = np.asarray(w.poses[-1].position)[:2] - centre
        return abs(math.degrees(math.atan2(p[1], p[0])))

    middle = infer(model, view, InferenceParams(viewpoint=tuple(eye)))
    prior = infer(model, view, InferenceParams(viewpoint=tuple(eye), rotation_prior=20.0))
    assert middle.ambiguous and prior.ambiguous  # the prior decides, the view still does not
    assert handle_azimuth(middle) > 20.0
    assert handle_azimuth(prior) < 10.0
    assert silhouette_violation(prior.completed, view, eye) < 0.005  # still where it is free
    assert any("nearest to the canonical orientation" in n for n in prior.notes)
    # with no sensor the energy alone bounds the arc: the handle still goes to its true side
    blind = infer(model, view)
    blind_prior = infer(model, view, InferenceParams(rotation_prior=20.0))
    assert handle_azimuth(blind) > 45.0
    assert handle_azimuth(blind_prior) < 20.0  # measured 16°; the energy lets it drift
    assert any(n.startswith("orientation prior:") for n in blind_prior.notes)


def test_the_prior_prefers_the_given_orientation():
    """The same hidden-handle view turned by a known rotation Q (110° about z) and shifted:
    told that the canonical frame stands as Q in the cloud (``prior_rotation``), the fit
    puts the handle where Q puts the true one; preferring the identity instead, it puts it
    ~110° away. Measured in the mug's own frame (Q undone)."""
    from shapespace.core.data.categories import CATEGORIES, instance_params
    from shapespace.core.data.sampling import partial_view, view_eye
    from shapespace.core.grasping.warp import warp_poses
    from shapespace.core.transforms import axis_angle_to_matrix, matrix_to_quaternion

    model = _shipped_mug()
    mesh = CATEGORIES["mug"].make_mesh(instance_params("mug", 1, 1000))  # handle at +x
    a = math.radians(-153.7)
    d = np.array([math.cos(a), math.sin(a), 0.05])
    Q = axis_angle_to_matrix(np.array([0.0, 0.0, 1.0]), math.radians(110.0))
    t = np.array([0.3, -0.1, 0.02])
    view = partial_view(mesh, d) @ Q.T + t
    eye = Q @ view_eye(mesh, d) + t
    handle = [g for g in model.grasps if g.name == "handle"]
    centre = np.asarray(mesh.bounding_box.centroid)[:2] * [0, 1] + [mesh.bounds[0][0] + 0.046, 0]

    def handle_azimuth(res) -> float:  # degrees about the body's axis in the mug's frame
        (w,) = warp_poses(model, res.latent, handle, res.rotation, res.translation, res.scale)
        p = (Q.T @ (np.asarray(w.poses[-1].position) - t))[:2] - centre
        return abs(math.degrees(math.atan2(p[1], p[0])))

    base = InferenceParams(viewpoint=tuple(eye), rotation_prior=20.0)
    given = infer(model, view, replace(base, prior_rotation=tuple(matrix_to_quaternion(Q))))
    identity = infer(model, view, base)
    assert handle_azimuth(given) < 10.0
    assert handle_azimuth(identity) > 45.0
    with pytest.raises(InvalidInputError, match="unit quaternion"):
        infer(model, view, replace(base, prior_rotation=(1.0, 1.0, 0.0, 0.0)))


def test_stray_points_around_a_view_do_not_move_the_fit():
    """A held-out mug's view with 10 % of its points scattered in a 30 cm box around it (flying
    pixels, leftovers of a segmentation): the farthest-point subsets would take them first
    and the fit would miss the mug entirely; left out (noted), the completion is as good as
    on the clean view. Checked against the true surface."""
    from scipy.spatial import cKDTree
    from shapespace.core.data.categories import CATEGORIES, instance_params
    from shapespace.core.data.sampling import partial_view

    model = _shipped_mug()
    mesh = CATEGORIES["mug"].make_mesh(instance_params("mug", 1, 1000))
    view = partial_view(mesh, np.array([0.8, 0.3, 0.5]))
    rng = np.random.default_rng(0)
    strays = view.mean(0) + rng.uniform(-0.15, 0.15, (len(view) // 10, 3))
    observed = np.vstack([view, strays])
    truth = cKDTree(mesh.sample(5000, seed=0))

    def error_mm(res) -> float:
        return 1000.0 * float(truth.query(res.completed)[0].mean())

    clean, kept, left_out = (infer(model, view), infer(model, observed, InferenceParams(
        strays=False)), infer(model, observed))
    assert error_mm(left_out) < error_mm(clean) + 1.0
    assert error_mm(kept) > 20.0  # what the strays do when they stay
    assert any(n.startswith("left out") and "stray" in n for n in left_out.notes)
    assert not any("stray" in n for n in clean.notes)


def test_occlusion_removes_the_drift_towards_the_camera():
    """A partial view pulls on the shape's hidden back (inner wall, far side at the silhouette)
    unless those points are left out: the fitted shape then sits millimetres too close to the
    camera. Truth: the mesh the views were ray-cast from (held-out mugs, seed 1000)."""
    from shapespace.core.data.categories import CATEGORIES, instance_params
    from shapespace.core.data.sampling import full_view, partial_view

    model = _shipped_mug()
    drift = {True: [], False: []}
    for i, d in [(1, (0.36, 0.93, -0.12)), (2, (0.94, -0.27, 0.22)), (3, (-0.48, 0.79, 0.38))]:
        mesh = CATEGORIES["mug"].make_mesh(instance_params("mug", i, 1000))
        d = np.asarray(d) / np.linalg.norm(d)
        view = partial_view(mesh, d)
        centre = full_view(mesh, n_points=1000).mean(0)
        for occlusion in (True, False):
            res = infer(model, view, InferenceParams(occlusion=occlusion))
            drift[occlusion].append(float((res.completed.mean(0) - centre) @ d))
            noted = any("not hidden behind it" in n for n in res.notes)
            assert noted is occlusion
    # the bias is real (4.5-8.6 mm towards the camera on these noiseless views) and the
    # occlusion step removes most of it, on every view (measured 1.5-3.3 mm left)
    assert np.mean(drift[False]) > 0.004
    assert all(a < b - 0.0015 for a, b in zip(drift[True], drift[False], strict=True))
    assert np.mean(drift[False]) - np.mean(drift[True]) > 0.002


def test_occlusion_uses_a_given_viewpoint_and_skips_full_views():
    from shapespace.core.data.categories import CATEGORIES, instance_params
    from shapespace.core.data.sampling import full_view, partial_view

    model = _shipped_mug()
    mesh = CATEGORIES["mug"].make_mesh(instance_params("mug", 1, 1000))
    d = np.array([0.94, -0.27, 0.22])
    eye = mesh.centroid + 0.4 * d / np.linalg.norm(d)
    view = partial_view(mesh, d, distance=0.4)
    res = infer(model, view, InferenceParams(viewpoint=tuple(eye)))
    assert any("given viewpoint)" in n for n in res.notes)
    # the same view in camera coordinates (eye at the origin) gives the same fit
    shifted = infer(model, view - eye, InferenceParams(viewpoint=(0.0, 0.0, 0.0)))
    np.testing.assert_allclose(shifted.completed + eye, res.completed, atol=1e-6)
    # a full view covers the shape: nothing is left out, the fit is the one without occlusion
    full = full_view(mesh, n_points=1500)
    a, b = infer(model, full), infer(model, full, InferenceParams(occlusion=False))
    assert not any("hidden" in n for n in a.notes)
    np.testing.assert_array_equal(a.completed, b.completed)
    # a viewpoint inside the object (a cloud in another frame than the viewpoint's) is ignored
    inside = infer(model, view, InferenceParams(viewpoint=tuple(mesh.centroid)))
    assert any(n.startswith("viewpoint ignored") for n in inside.notes)
    for bad in ((0.0, 1.0), (0.0, math.nan, 1.0)):
        with pytest.raises(InvalidInputError, match="viewpoint"):
            infer(model, view, InferenceParams(viewpoint=bad))
    with pytest.raises(InvalidInputError, match="occlusion_margin"):
        infer(model, view, InferenceParams(occlusion_margin=0.0))


def test_judge_false_leaves_the_verdict_to_the_caller(mug_model, rng):
    """``infer(judge=False)`` fits exactly as ``judge=True`` but sets no verdict (a depth
    frame judges its fit once, with the frame); ``judge=True`` gives the cloud's verdict,
    the one :func:`assess` gives the same result and cloud."""
    from shapespace.core.fit.confidence import assess

    x = np.zeros(mug_model.q)
    obs, _ = synthetic_view(mug_model, x, axis_angle_to_matrix([0, 0, 1], 0.7), np.zeros(3))
    judged = infer(mug_model, obs)
    bare = infer(mug_model, obs, judge=False)
    np.testing.assert_array_equal(judged.completed, bare.completed)
    assert bare.coverage is None and not bare.suspect and bare.reasons == ()
    verdict = assess(bare, obs, float(mug_model.scale))
    assert judged.coverage == verdict.coverage and judged.reasons == verdict.reasons

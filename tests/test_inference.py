"""Tests of core/inference.py (shape + pose inference) and the ``shapespace complete`` CLI."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.stats import multivariate_normal
from shapespace.core import shape_space as ss
from shapespace.core.errors import InvalidInputError
from shapespace.core.inference import (
    InferenceParams,
    _State,
    e_step,
    e_step_stats,
    infer,
    initial_sigma2,
    run_em,
    run_starts,
    solve_latent,
    update_sigma2,
    weighted_procrustes,
)
from shapespace.core.transforms import (
    axis_angle_to_matrix,
    quaternion_to_matrix,
    random_rotation,
    rotation_angle,
)

from tests.conftest import shared_path

# ---------------------------------------------------------------------------------------------
# a tiny real model: CPD + PCA-EM on a few generated mugs at small M


@pytest.fixture(scope="module")
def mug_model():
    from shapespace.core.categories import CATEGORIES, instance_params
    from shapespace.core.sampling import full_view

    mug = CATEGORIES["mug"]
    clouds = {}
    for i in range(6):
        mesh = mug.make_mesh(instance_params("mug", i, 0))
        clouds[f"mug_{i:03d}"] = full_view(mesh, n_points=400, subdivisions=1)
    # β = 1 and q = 4 of the 5 that 6 instances allow: in this tiny space a smoother field or
    # a full-rank latent holds a near-pure size change, which a fitted scale then trades
    # against point for point (the recovery tests compare points by index)
    params = ss.TrainParams(points=200, canonical="mug_000", max_iterations=60, workers=1,
                            beta=1.0, components=4)
    grasps = mug.ground_truth_grasps(instance_params("mug", 0, 0))
    return ss.train(clouds, params, name="tiny-mug", category="mug", progress=False,
                    grasps=grasps)


def partial(points: np.ndarray, direction, keep: float = 0.0) -> np.ndarray:
    """The points on the side of ``direction`` (a crude, noiseless visibility cut)."""
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    return points[(points - points.mean(0)) @ d > keep]


def synthetic_view(model, latent, R, t, s=1.0, direction=(1.0, 0.3, 0.5)):
    """Observation ``s R deform(x) + t`` of the visible side: exactly the model's family."""
    D = ss.deform(model, latent)
    return partial(s * D @ R.T + t, R @ np.asarray(direction)), s * D @ R.T + t


def rms(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(((a - b) ** 2).sum(1).mean()))


# ---------------------------------------------------------------------------------------------
# pure pieces against independent references


@pytest.mark.parametrize("energy", ["cpd", "paper"])
@pytest.mark.parametrize("w", [0.0, 0.2])
def test_e_step_matches_the_mixture_density(rng, energy, w):
    T = rng.normal(size=(30, 3))
    Y = rng.normal(size=(40, 3))
    sigma2 = 0.3
    P, nll = e_step(T, Y, sigma2, w, energy)
    comp, data = (T, Y) if energy == "cpd" else (Y, T)  # mixture centres, explained points
    K, L = len(comp), len(data)
    dens = np.stack(
        [multivariate_normal(c, sigma2 * np.eye(3)).pdf(data) for c in comp]
    )  # (K, L)
    mix = (1 - w) / K * dens.sum(0) + w / L
    assert nll == pytest.approx(-np.log(mix).sum(), rel=1e-10)
    post = (1 - w) / K * dens / mix  # (K, L) posterior of each centre
    np.testing.assert_allclose(P, post if energy == "cpd" else post.T, rtol=1e-9, atol=1e-14)


@pytest.mark.parametrize("energy", ["cpd", "paper"])
@pytest.mark.parametrize("w", [0.0, 0.2])
def test_e_step_stats_are_the_sums_of_the_mixture_posterior(rng, energy, w):
    T = rng.normal(size=(30, 3))
    Y = rng.normal(size=(40, 3))
    comp, data = (T, Y) if energy == "cpd" else (Y, T)
    dens = np.stack([multivariate_normal(c, 0.3 * np.eye(3)).pdf(data) for c in comp])
    mix = (1 - w) / len(comp) * dens.sum(0) + w / len(data)
    post = (1 - w) / len(comp) * dens / mix
    P = post if energy == "cpd" else post.T  # (30, 40): rows are T's points
    P1, Pt1, PY, nll = e_step_stats(T, Y, 0.3, w, energy)
    np.testing.assert_allclose(P1, P.sum(1), rtol=1e-9)
    np.testing.assert_allclose(Pt1, P.sum(0), rtol=1e-9)
    np.testing.assert_allclose(PY, P @ Y, rtol=1e-9, atol=1e-13)
    assert nll == pytest.approx(-np.log(mix).sum(), rel=1e-10)


def test_e_step_is_finite_for_far_points_and_tiny_sigma(rng):
    T = rng.normal(size=(20, 3))
    Y = np.vstack([T[:5] + 1e-4, [[1e3, 0, 0]]])
    for w in (0.0, 0.1):
        P, nll = e_step(T, Y, 1e-8, w)
        assert np.isfinite(P).all() and math.isfinite(nll)
    # with w = 0 the far point is still explained (by its nearest centre): log-sum-exp
    P, _ = e_step(T, Y, 1e-8, 0.0)
    assert P[:, -1].sum() == pytest.approx(1.0)


def test_weighted_procrustes_recovers_a_similarity(rng):
    D = rng.normal(size=(50, 3))
    R = random_rotation(rng)
    t = np.array([0.3, -1.0, 2.0])
    Y = 1.7 * D @ R.T + t
    P = np.diag(rng.uniform(0.5, 1.0, 50))  # weights on the true pairs only
    R1, t1, s1 = weighted_procrustes(D, P @ Y, P.sum(1))
    np.testing.assert_allclose(R1, R, atol=1e-10)
    np.testing.assert_allclose(t1, t, atol=1e-10)
    assert s1 == pytest.approx(1.7)
    _, _, s2 = weighted_procrustes(D, P @ Y, P.sum(1), scale_bounds=(0.5, 1.5))
    assert s2 == pytest.approx(1.5)  # clamped


def test_solve_latent_is_the_least_squares_solution(rng):
    M, q = 40, 3
    base = rng.normal(size=(M, 3))
    basis = rng.normal(size=(q, M, 3))
    x_true = rng.normal(size=q)
    R, t, s = random_rotation(rng), rng.normal(size=3), 0.9
    Y = s * (base + np.tensordot(x_true, basis, 1)) @ R.T + t
    P = np.eye(M)
    x = solve_latent(base, basis, P @ Y, P.sum(1), R, t, s, 0.01, np.zeros(q))
    np.testing.assert_allclose(x, x_true, atol=1e-10)
    # with a prior: the normal equations of an explicit stacked least-squares problem
    lam = np.array([5.0, 1.0, 0.1])
    Yn = Y + 0.05 * rng.normal(size=Y.shape)
    sigma2 = 0.02
    x = solve_latent(base, basis, P @ Yn, P.sum(1), R, t, s, sigma2, lam)
    A = np.stack([(s * basis[k] @ R.T).ravel() for k in range(q)], 1) / math.sqrt(sigma2)
    b = (Yn - s * base @ R.T - t).ravel() / math.sqrt(sigma2)
    A = np.vstack([A, np.diag(np.sqrt(lam))])
    b = np.concatenate([b, np.zeros(q)])
    np.testing.assert_allclose(x, np.linalg.lstsq(A, b, rcond=None)[0], atol=1e-10)


def test_update_sigma2_closed_form(rng):
    T, Y = rng.normal(size=(10, 3)), rng.normal(size=(12, 3))
    P = rng.uniform(size=(10, 12))
    ref = (P * ((T[:, None] - Y[None]) ** 2).sum(2)).sum() / (3 * P.sum())
    assert update_sigma2(Y, T, P, P @ Y, P.sum(1)) == pytest.approx(ref)
    assert initial_sigma2(T, Y) == pytest.approx(((T[:, None] - Y[None]) ** 2).sum() / (3 * 120))


# ---------------------------------------------------------------------------------------------
# EM energy


@pytest.mark.parametrize("energy", ["cpd", "paper"])
@pytest.mark.parametrize("scale", [True, False])
@pytest.mark.parametrize("accelerate", [False, True])
def test_em_energy_decreases_monotonically(mug_model, rng, energy, scale, accelerate):
    model = mug_model
    x = 1.5 * model.latent_std * rng.standard_normal(model.q)
    R = axis_angle_to_matrix([0.1, 0.2, 1.0], 0.5)
    obs, _ = synthetic_view(model, x, R, np.array([0.01, 0.02, -0.01]))
    obs = obs + rng.normal(0, 0.001, obs.shape)
    Yn = (obs - obs.mean(0)) / model.scale
    base = model.canonical + model.basis0
    params = InferenceParams(energy=energy, estimate_scale=scale)
    st = _State(np.zeros(model.q), np.eye(3), Yn.mean(0) - base.mean(0), 1.0,
                initial_sigma2(base, Yn))
    history: list[tuple[float, float]] = []
    prior = params.prior / model.latent_std**2
    run_em(Yn, base, model.basis, st, params, prior, 60, 0.0, history, accelerate=accelerate)
    E = np.array([e for e, _ in history])
    assert len(E) >= 40 if accelerate else len(E) == 61
    assert np.all(np.diff(E) <= 1e-9 * np.abs(E[:-1])), np.diff(E).max()
    assert E[-1] < E[0] - 100  # and it actually moved


@pytest.mark.parametrize("energy", ["cpd", "paper"])
@pytest.mark.parametrize("upright", [True, False])
@pytest.mark.parametrize("w", [0.1, 0.0])
def test_batched_starts_equal_sequential_em(mug_model, rng, energy, upright, w):
    """run_starts (all starts in one array) is the same algorithm as run_em, start by start.
    With w > 0 its (S, M, N) arrays are float32: equal to float32 rounding; w = 0 is float64
    on both sides: equal to float64 rounding."""
    model = mug_model
    x = model.latent_std * rng.standard_normal(model.q)
    obs, _ = synthetic_view(model, x, axis_angle_to_matrix([0, 0, 1], 2.0), np.zeros(3))
    Yn = (obs - obs.mean(0)) / model.scale
    base = model.canonical + model.basis0
    params = InferenceParams(energy=energy, w=w)
    k = 1.0 if w == 0 else 1e3  # float32 rounding, amplified by 12 iterations
    prior = params.prior / model.latent_std**2
    starts = [axis_angle_to_matrix([0, 0, 1], a) for a in (0.0, 1.5, 3.0)]
    R0 = np.stack(starts)
    t0 = Yn.mean(0)[None] - R0 @ base.mean(0)
    up = np.array([0.0, 0.0, 1.0])
    batched = run_starts(Yn, base, model.basis, R0, t0, 0.09, params, prior, 12,
                         axes=(R0 @ up) if upright else None)
    for i, R in enumerate(starts):
        st = _State(np.zeros(model.q), R, t0[i], 1.0, 0.09)
        ref = run_em(Yn, base, model.basis, st, params, prior, 12, 0.0, inner=1,
                     upright=(R, R @ up) if upright else None)
        np.testing.assert_allclose(batched[i].R, ref.R, atol=k * 1e-8)
        np.testing.assert_allclose(batched[i].t, ref.t, atol=k * 1e-8)
        tol = k * 1e-6 * model.latent_std.max()
        np.testing.assert_allclose(batched[i].x, ref.x, rtol=k * 1e-6, atol=tol)
        assert batched[i].sigma2 == pytest.approx(ref.sigma2, rel=k * 1e-8)
        assert batched[i].s == pytest.approx(ref.s, rel=k * 1e-10)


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
    from shapespace.core.inference import noise_estimate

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
    from shapespace.core.io import write_cloud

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
    from shapespace.core.io import read_cloud, write_cloud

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
    assert "no shipped model" in capsys.readouterr().err
    write_cloud(tmp_path / "tiny.xyz", np.zeros((3, 3)) + [[0, 0, 0], [1, 0, 0], [0, 1, 0]])
    assert main(["complete", str(folder), str(tmp_path / "tiny.xyz")]) == 2
    capsys.readouterr()


def test_cli_complete_shipped_model_by_name(tmp_path, capsys):
    from shapespace.app.cli import SHIPPED_MODELS, main
    from shapespace.core.io import write_cloud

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

    folder = Path(__file__).resolve().parents[1] / "models" / "mug"
    if not (folder / "model.json").exists():
        pytest.skip("shipped mug model not built yet")
    return ss.load_model(folder)


def test_ycb_mug_partial_view_handle_grasp_lands_on_the_handle():
    from shapespace.core.grasps import warp_poses
    from shapespace.core.io import load_mesh
    from shapespace.core.sampling import partial_view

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

    from shapespace.core.categories import CATEGORIES, instance_params
    from shapespace.core.sampling import partial_view

    model = _shipped_mug()
    mesh = CATEGORIES["mug"].make_mesh(instance_params("mug", 2, 1000))  # held out
    d = np.array([0.9, 0.44, 0.3])  # the handle points to +x
    view = partial_view(mesh, d if handle_side else -d * [1, 1, -1])
    res = infer(model, view)
    assert res.energy_gap is not None
    assert res.ambiguous is (not handle_side)
    assert any(n.startswith("pose ambiguous") for n in res.notes) is (not handle_side)


def test_occlusion_removes_the_drift_towards_the_camera():
    """A partial view pulls on the shape's hidden back (inner wall, far side at the silhouette)
    unless those points are left out: the fitted shape then sits millimetres too close to the
    camera. Truth: the mesh the views were ray-cast from (held-out mugs, seed 1000)."""
    from shapespace.core.categories import CATEGORIES, instance_params
    from shapespace.core.sampling import full_view, partial_view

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
    from shapespace.core.categories import CATEGORIES, instance_params
    from shapespace.core.sampling import full_view, partial_view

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

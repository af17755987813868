"""Tests of core/fit/em.py: the EM loop never raises the energy, the batched multi-start is the
same algorithm as the single-start loop, and the starting rotations."""

from __future__ import annotations

import math

import numpy as np
import pytest
from shapespace.core.fit.em import EMState, run_em, run_starts, start_rotations
from shapespace.core.fit.em_steps import initial_sigma2
from shapespace.core.fit.params import InferenceParams
from shapespace.core.transforms import axis_angle_to_matrix, random_unit_vector, rotation_angle

from tests._tiny_mug import synthetic_view, train_tiny_mug


@pytest.fixture(scope="module")
def mug_model():
    return train_tiny_mug()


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
    st = EMState(np.zeros(model.q), np.eye(3), Yn.mean(0) - base.mean(0), 1.0,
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
        st = EMState(np.zeros(model.q), R, t0[i], 1.0, 0.09)
        ref = run_em(Yn, base, model.basis, st, params, prior, 12, 0.0, inner=1,
                     upright=(R, R @ up) if upright else None)
        np.testing.assert_allclose(batched[i].R, ref.R, atol=k * 1e-8)
        np.testing.assert_allclose(batched[i].t, ref.t, atol=k * 1e-8)
        tol = k * 1e-6 * model.latent_std.max()
        np.testing.assert_allclose(batched[i].x, ref.x, rtol=k * 1e-6, atol=tol)
        assert batched[i].sigma2 == pytest.approx(ref.sigma2, rel=k * 1e-8)
        # float32 sums round differently by CPU (AVX2 vs AVX-512 widths): 2.7e-7 seen on an
        # AMD EPYC for w > 0, so s gets the same float32 allowance as the rest
        assert batched[i].s == pytest.approx(ref.s, rel=k * 1e-9)


def test_batched_axis_angle_is_the_looped_one(rng):
    """The batched rotations the upright starts use (unit axes, not re-normalised) are the
    single-axis ones (to rounding: those re-normalise the axis)."""
    k = random_unit_vector(rng, 50)
    theta = rng.uniform(-math.pi, math.pi, 50)
    R = axis_angle_to_matrix(k, theta, normalize=False)
    for i in range(50):
        np.testing.assert_allclose(R[i], axis_angle_to_matrix(k[i], theta[i]), atol=1e-14)


def test_start_rotations_yaw_and_full():
    up = (0.0, 0.0, 2.0)  # not unit: normalised
    yaw = start_rotations(8, "yaw", up)
    assert [lb for lb, _ in yaw][:2] == ["yaw=0deg", "yaw=45deg"] and len(yaw) == 8
    for i, (_, R) in enumerate(yaw):
        np.testing.assert_allclose(R @ [0, 0, 1], [0, 0, 1], atol=1e-12)  # spins about up
        assert rotation_angle(R) == pytest.approx(min(45.0 * i, 360 - 45.0 * i) * math.pi / 180)
    full = start_rotations(8, "full", up)
    assert len(full) == 80 and [lb for lb, _ in full[:8]] == [lb for lb, _ in yaw]
    assert all(np.array_equal(a, b) for (_, a), (_, b) in zip(full[:8], yaw, strict=True))
    tilts = sorted({round(math.degrees(math.acos(np.clip((R @ [0, 0, 1])[2], -1, 1))))
                    for _, R in full})
    assert tilts == [0, 45, 90, 180]
    for _, R in full:
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)

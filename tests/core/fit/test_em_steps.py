"""Tests of core/fit/em_steps.py: the fit's closed-form E- and M-steps against independent
references (scipy's Gaussian density, explicit least squares, brute-force sums)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import multivariate_normal
from shapespace.core.fit.em_steps import (
    basis_gram,
    e_step,
    e_step_stats,
    initial_sigma2,
    sigma2_from_stats,
    solve_latent,
    squared_distances,
    update_sigma2,
    weighted_procrustes,
)
from shapespace.core.transforms import axis_angle_to_matrix, random_rotation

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


def test_squared_distances_and_gram_against_brute_force(rng):
    a, b = rng.normal(size=(7, 3)), rng.normal(size=(9, 3))
    ref = ((a[:, None] - b[None]) ** 2).sum(2)
    np.testing.assert_allclose(squared_distances(a, b), ref, rtol=1e-12, atol=1e-12)
    assert (squared_distances(a, a) >= 0).all()  # rounding never gives negative distances
    basis = rng.normal(size=(3, 5, 3))
    gram = basis_gram(basis).reshape(5, 3, 3)
    for m in range(5):
        np.testing.assert_allclose(gram[m], basis[:, m, :] @ basis[:, m, :].T, rtol=1e-12)


def test_sigma2_from_stats_is_update_sigma2_without_p(rng):
    T, Y = rng.normal(size=(10, 3)), rng.normal(size=(12, 3))
    P = rng.uniform(size=(10, 12))
    assert sigma2_from_stats(Y, T, P.sum(0), P @ Y, P.sum(1)) == update_sigma2(
        Y, T, P, P @ Y, P.sum(1))


def test_procrustes_about_an_axis_keeps_the_axis(rng):
    """With ``about=(R0, k)`` the rotation is ``Rot(k, θ) R0`` with the best θ: such a rotation
    is recovered exactly, and any other target still gives one of that family."""
    D = rng.normal(size=(40, 3))
    k = np.array([0.0, 0.0, 1.0])
    R0 = axis_angle_to_matrix([1.0, 0.0, 0.0], 0.2)
    R = axis_angle_to_matrix(k, 1.1) @ R0
    Y = D @ R.T
    R1, t1, s1 = weighted_procrustes(D, Y, np.ones(40), about=(R0, k))
    np.testing.assert_allclose(R1, R, atol=1e-10)
    np.testing.assert_allclose(t1, 0.0, atol=1e-10)
    assert s1 == pytest.approx(1.0)
    # a rotation off that family: the result stays in it (R1 R0ᵀ maps k to k)
    R1, _, _ = weighted_procrustes(D, D @ random_rotation(rng).T, np.ones(40), about=(R0, k))
    np.testing.assert_allclose((R1 @ R0.T) @ k, k, atol=1e-12)

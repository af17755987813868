"""Tests of core/space/model.py: latent <-> shape and field (deform, displacement, Jacobian,
...)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import multivariate_normal
from shapespace.core.data.grasps import Grasp, Pose
from shapespace.core.errors import InvalidInputError, NotFoundError
from shapespace.core.space import model as space
from shapespace.core.space import training

# ---------------------------------------------------------------------------------------------
# Independent references


def kernel_reference(a: np.ndarray, b: np.ndarray, beta: float) -> np.ndarray:
    """Gaussian kernel written out element by element (no shared code with the module)."""
    diff = a[:, None, :] - b[None, :, :]
    return np.exp(-np.sum(diff**2, axis=2) / (2.0 * beta**2))




def sphere_points(m: int, rng: np.random.Generator) -> np.ndarray:
    v = rng.standard_normal((m, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def synthetic_model(
    rng: np.random.Generator,
    m: int = 60,
    n: int = 8,
    components: int | None = None,
    features: str = "displacement",
) -> tuple[space.ShapeModel, np.ndarray]:
    """A model from random smooth weights (no CPD): returns it and the weights ``(n, M, 3)``."""
    canonical = sphere_points(m, rng)
    # Weights from a few random smooth modes plus small noise: a realistic decaying spectrum.
    modes = rng.standard_normal((4, m, 3)) * np.array([1.0, 0.5, 0.25, 0.1])[:, None, None]
    coeffs = rng.standard_normal((n, 4))
    weights = 0.05 * (np.tensordot(coeffs, modes, axes=1) + 0.01 * rng.standard_normal((n, m, 3)))
    weights[:, 0, 0] = 0.02  # one constant feature: its std is guarded
    params = training.TrainParams(
        points=m, beta=0.8, lam=3.0, components=components, features=features
    )
    model = training.fit_shape_space(
        weights,
        canonical,
        center=np.array([0.1, -0.2, 0.05]),
        scale=0.04,
        params=params,
        name="synth",
        category="test",
        instances=[f"inst_{i:02d}" for i in range(n)],
        grasps=(
            Grasp(
                "handle",
                (Pose("grasp", np.array([0.1, -0.2, 0.09]), np.array([1.0, 0.0, 0.0, 0.0]),
                      {"opening": 0.05}),),
            ),
        ),
    )
    return model, weights



# ---------------------------------------------------------------------------------------------
# Latent API


def test_deform_equals_canonical_plus_kernel_times_weights(rng):
    model, _ = synthetic_model(rng)
    x = rng.standard_normal(model.q) * model.latent_std
    w = space.latent_to_weights(model, x)
    c = model.canonical
    expected_n = c + kernel_reference(c, c, model.beta) @ w
    expected = model.center + model.scale * expected_n
    np.testing.assert_allclose(space.deform(model, x), expected, atol=1e-12)
    np.testing.assert_allclose(
        space.canonical_shape(model), model.center + model.scale * c, atol=1e-15
    )
    np.testing.assert_allclose(
        space.deformation(model, x),
        space.deform(model, x) - space.canonical_shape(model),
        atol=1e-12,
    )
    # The same with the CPD module's kernel, the one the registration used.
    cpd = pytest.importorskip("shapespace.core.registration.cpd")
    g = cpd.gaussian_kernel(c, c, model.beta)
    np.testing.assert_allclose(space.deform(model, x), model.center + model.scale * (c + g @ w),
                               atol=1e-12)


def test_displacement_at_any_point(rng):
    model, _ = synthetic_model(rng)
    x = rng.standard_normal(model.q) * model.latent_std
    canon = space.canonical_shape(model)
    np.testing.assert_allclose(
        space.displacement(model, x, canon), space.deformation(model, x), atol=1e-12
    )
    query = model.center + model.scale * rng.uniform(-1.5, 1.5, (25, 3))
    w = space.latent_to_weights(model, x)
    qn = (query - model.center) / model.scale
    expected = model.scale * kernel_reference(qn, model.canonical, model.beta) @ w
    np.testing.assert_allclose(space.displacement(model, x, query), expected, atol=1e-13)
    # Far away, the field vanishes.
    far = model.center + np.array([[100.0, 0.0, 0.0]])
    assert np.abs(space.displacement(model, x, far)).max() < 1e-12


def test_field_jacobian_matches_finite_differences(rng):
    model, _ = synthetic_model(rng)
    x = 2.0 * rng.standard_normal(model.q) * model.latent_std
    query = model.center + model.scale * rng.uniform(-1.2, 1.2, (10, 3))
    jac = space.field_jacobian(model, x, query)
    assert jac.shape == (10, 3, 3)
    h = 1e-6 * model.scale
    fd = np.empty_like(jac)
    for j in range(3):
        step = np.zeros(3)
        step[j] = h
        plus = query + step + space.displacement(model, x, query + step)
        minus = query - step + space.displacement(model, x, query - step)
        fd[:, :, j] = (plus - minus) / (2 * h)
    np.testing.assert_allclose(jac, fd, atol=1e-6)
    # The field is not trivial here, so the test can fail.
    assert np.abs(jac - np.eye(3)).max() > 1e-3


def test_interpolation_and_extrapolation(rng):
    model, _ = synthetic_model(rng)
    a, b = model.instances[1], model.instances[4]
    xa, xb = space.instance_latent(model, a), space.instance_latent(model, b)
    np.testing.assert_allclose(space.interpolate(model, a, b, 0.0), xa, atol=1e-15)
    np.testing.assert_allclose(space.interpolate(model, a, b, 1.0), xb, atol=1e-15)
    np.testing.assert_allclose(space.interpolate(model, a, b, 0.25), 0.75 * xa + 0.25 * xb)
    np.testing.assert_allclose(space.interpolate(model, a, xb, 1.5), xb + 0.5 * (xb - xa))
    np.testing.assert_allclose(space.interpolate(model, xa, b, -0.5), xa - 0.5 * (xb - xa))
    # Shapes are linear in the latent: the midpoint shape is the mean of the end shapes.
    mid = space.deform(model, space.interpolate(model, a, b, 0.5))
    np.testing.assert_allclose(mid, 0.5 * (space.deform(model, xa) + space.deform(model, xb)),
                               atol=1e-12)
    with pytest.raises(NotFoundError):
        space.interpolate(model, "nope", b, 0.5)
    with pytest.raises(InvalidInputError):
        space.interpolate(model, a, b, float("nan"))


def test_latent_validation(rng):
    model, _ = synthetic_model(rng)
    for bad in (np.zeros(model.q + 1), [float("inf")] * model.q, "abc", [[0.0] * model.q]):
        with pytest.raises(InvalidInputError):
            space.deform(model, bad)
    with pytest.raises(InvalidInputError):
        space.displacement(model, np.zeros(model.q), np.zeros((3, 2)))
    with pytest.raises(InvalidInputError):
        space.project(model, np.zeros((model.points + 1, 3)))


def test_samples_follow_the_training_spread_and_stay_plausible(rng):
    model, _ = synthetic_model(rng)
    samples = space.sample_latents(model, np.random.default_rng(5), 20000)
    assert samples.shape == (20000, model.q)
    np.testing.assert_allclose(samples.std(axis=0), model.latent_std, rtol=0.05)
    canon = space.canonical_shape(model)
    extent = np.ptp(canon, axis=0).max()
    for k in range(model.q):
        for sign in (-3.0, 3.0):
            x = np.zeros(model.q)
            x[k] = sign * model.latent_std[k]
            shape = space.deform(model, x)
            assert np.all(np.isfinite(shape))
            assert np.ptp(shape, axis=0).max() < 3.0 * extent
            assert np.linalg.norm(shape.mean(axis=0) - canon.mean(axis=0)) < extent


def test_log_likelihood_is_the_gaussian_density(rng):
    model, _ = synthetic_model(rng)
    x = rng.standard_normal(model.q) * model.latent_std
    ref = multivariate_normal(mean=np.zeros(model.q), cov=np.diag(model.latent_std**2))
    assert space.log_likelihood(model, x) == pytest.approx(ref.logpdf(x), rel=1e-12)
    assert space.log_likelihood(model, np.zeros(model.q)) > space.log_likelihood(model, 3 * x)


def test_field_kernel_matches_the_reference_and_cpd(rng):
    a, b = rng.standard_normal((30, 3)), rng.standard_normal((20, 3))
    g = space.field_kernel(a, b, 0.7)
    assert g.shape == (30, 20)
    np.testing.assert_allclose(g, kernel_reference(a, b, 0.7), rtol=1e-13, atol=1e-15)
    cpd = pytest.importorskip("shapespace.core.registration.cpd")
    np.testing.assert_allclose(g, cpd.gaussian_kernel(a, b, 0.7), rtol=1e-13, atol=1e-15)
    # Coincident points: 1 up to rounding on the diagonal, never above (the clamp of d2 >= 0).
    gaa = space.field_kernel(a, a, 0.7)
    assert np.all(gaa <= 1.0)
    np.testing.assert_allclose(np.diag(gaa), 1.0, rtol=0, atol=1e-14)


def test_basis_is_the_kernel_times_the_scaled_components(rng):
    model, _ = synthetic_model(rng)
    g = kernel_reference(model.canonical, model.canonical, model.beta)
    np.testing.assert_allclose(model.basis0, g @ model.weights_mean, atol=1e-12)
    for k in range(model.q):
        np.testing.assert_allclose(
            model.basis[k], g @ (model.weights_std * model.components[k]), atol=1e-12
        )


def test_mahalanobis_is_the_scaled_norm(rng):
    model, _ = synthetic_model(rng)
    x = rng.standard_normal(model.q) * model.latent_std
    expected = math.sqrt(sum((xi / si) ** 2 for xi, si in zip(x, model.latent_std, strict=True)))
    assert space.mahalanobis(model, x) == pytest.approx(expected, rel=1e-12)
    assert space.mahalanobis(model, np.zeros(model.q)) == 0.0
    with pytest.raises(InvalidInputError):
        space.mahalanobis(model, np.zeros(model.q + 1))


def test_check_points_refuses_bad_arrays():
    assert space.check_points([[0, 1, 2]], "p").dtype == np.float64
    for bad in ([[0, 1]], [[0, 1, np.nan]], "abc", np.zeros((0, 3))):
        with pytest.raises(InvalidInputError):
            space.check_points(bad, "p")

"""Tests of core/evaluation/fits.py: CPD's grasps through its field (finite-difference Jacobian and
the nearest rotation) against closed forms. The trials end to end are in test_evaluation.py."""

from __future__ import annotations

import numpy as np
from shapespace.core.evaluation.fits import _warp_grasps, field_jacobian_fd
from shapespace.core.transforms import nearest_rotation, quaternion_to_matrix, random_rotation

from tests._eval_helpers import make_grasp


def test_cpd_grasp_warp_uses_the_field_jacobian(rng):
    """An affine field x -> A x + b: frames become nearest_rotation(A R_pre Q)."""
    A = np.eye(3) + 0.2 * rng.normal(size=(3, 3))
    b = np.array([0.01, 0.02, -0.03])
    R_pre, s, t = random_rotation(rng), 1.3, np.array([0.1, 0.0, -0.2])
    R0 = [random_rotation(rng) for _ in range(2)]
    P0 = rng.normal(size=(2, 3)) * 0.1
    (out,) = _warp_grasps((make_grasp("g", P0, R0),), lambda x: x @ A.T + b, R_pre, s, t, 1e-4)
    for pose, P, R in zip(out.poses, P0, R0, strict=True):
        np.testing.assert_allclose(pose.position, A @ (s * R_pre @ P + t) + b, atol=1e-12)
        want = nearest_rotation(A @ R_pre @ R)
        np.testing.assert_allclose(quaternion_to_matrix(pose.quaternion), want, atol=1e-7)


def test_field_jacobian_fd_of_a_quadratic_field(rng):
    """Central differences are exact on a quadratic field: J(x) = A + diag(2 c x)."""
    A, c = rng.normal(size=(3, 3)), rng.normal(size=3)
    p = rng.normal(size=(6, 3))
    J = field_jacobian_fd(lambda x: x @ A.T + c * x * x, p, 1e-3)
    assert J.shape == (6, 3, 3)
    for k in range(6):
        np.testing.assert_allclose(J[k], A + np.diag(2 * c * p[k]), atol=1e-9)

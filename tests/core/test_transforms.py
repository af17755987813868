"""core.transforms against closed forms, round trips and scipy's Rotation (an independent
implementation; scipy quaternions are [x, y, z, w], ours [w, x, y, z])."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from shapespace.core import transforms as T
from shapespace.core.errors import InvalidInputError


def _rz(t: float) -> np.ndarray:
    c, s = np.cos(t), np.sin(t)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _wxyz(R: np.ndarray) -> np.ndarray:
    return np.roll(Rotation.from_matrix(R).as_quat(), 1, axis=-1)


def test_known_rotations():
    s = np.sqrt(0.5)
    np.testing.assert_allclose(T.quaternion_to_matrix([s, 0, 0, s]), _rz(np.pi / 2), atol=1e-15)
    np.testing.assert_allclose(T.quaternion_to_matrix([0, 1, 0, 0]), np.diag([1, -1, -1]),
                               atol=1e-15)
    np.testing.assert_allclose(T.axis_angle_to_matrix([0, 0, 2], 0.3), _rz(0.3), atol=1e-15)
    np.testing.assert_allclose(T.axis_angle_to_matrix([0, 0, 0], 0.3), np.eye(3))
    np.testing.assert_allclose(T.matrix_to_quaternion(_rz(np.pi / 2)), [s, 0, 0, s], atol=1e-15)
    # 180 degrees about x, where trace-based formulas lose the axis
    np.testing.assert_allclose(np.abs(T.matrix_to_quaternion(np.diag([1.0, -1, -1]))),
                               [0, 1, 0, 0], atol=1e-15)
    assert T.rotation_angle(_rz(0.7)) == pytest.approx(0.7, abs=1e-12)
    assert T.rotation_angle(np.eye(3)) == 0.0
    assert T.quaternion_angle([1, 0, 0, 0], [s, 0, 0, s]) == pytest.approx(np.pi / 2, abs=1e-12)
    # q and -q are one rotation
    assert T.quaternion_angle([s, 0, s, 0], [-s, 0, -s, 0]) == pytest.approx(0.0, abs=1e-7)


def test_normalize_quaternion_and_errors():
    np.testing.assert_allclose(T.normalize_quaternion([-2.0, 0, 0, 0]), [1, 0, 0, 0])
    q = T.normalize_quaternion(np.array([[0, 3.0, 4, 0], [-1, 1, 1, 1]]))
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0)
    assert np.all(q[:, 0] >= 0)
    for bad in ([0, 0, 0, 0], [np.nan, 1, 0, 0], [np.inf, 0, 0, 0]):
        with pytest.raises(InvalidInputError):
            T.normalize_quaternion(bad)
    with pytest.raises(InvalidInputError):
        T.axis_angle_to_matrix(np.ones((4, 2)), 0.1)


def test_against_scipy(rng):
    q = T.normalize_quaternion(rng.normal(size=(500, 4)))
    R = T.quaternion_to_matrix(q)
    np.testing.assert_allclose(R, Rotation.from_quat(np.roll(q, -1, axis=1)).as_matrix(),
                               atol=1e-14)
    ref = _wxyz(R)
    ref *= np.where(ref[:, :1] < 0, -1, 1)
    np.testing.assert_allclose(T.matrix_to_quaternion(R), ref, atol=1e-14)
    axes, angles = rng.normal(size=(500, 3)), rng.uniform(-np.pi, np.pi, 500)
    unit = axes / np.linalg.norm(axes, axis=1, keepdims=True)
    np.testing.assert_allclose(T.axis_angle_to_matrix(axes, angles),
                               Rotation.from_rotvec(unit * angles[:, None]).as_matrix(),
                               atol=1e-14)
    # arccos of the trace: ~1e-8 accurate near 0, closer elsewhere
    np.testing.assert_allclose(T.rotation_angle(R), Rotation.from_matrix(R).magnitude(),
                               atol=1e-7)
    q2 = T.normalize_quaternion(rng.normal(size=(500, 4)))
    rel = Rotation.from_quat(np.roll(q, -1, axis=1)).inv() * Rotation.from_quat(
        np.roll(q2, -1, axis=1))
    np.testing.assert_allclose(T.quaternion_angle(q, q2), rel.magnitude(), atol=1e-7)


def test_round_trips_and_det(rng):
    R = T.quaternion_to_matrix(rng.normal(size=(300, 4)))
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-14)
    np.testing.assert_allclose(T.quaternion_to_matrix(T.matrix_to_quaternion(R)), R, atol=1e-14)
    # a slightly non-orthogonal matrix still gives the nearby rotation's quaternion
    q = T.matrix_to_quaternion(R[0] + 1e-9 * rng.normal(size=(3, 3)))
    assert T.quaternion_angle(q, T.matrix_to_quaternion(R[0])) < 1e-8


def test_axis_angle_batched_equals_looped(rng):
    axes, angles = rng.normal(size=(40, 3)), rng.uniform(-4, 4, 40)
    looped = np.array([T.axis_angle_to_matrix(a, t) for a, t in zip(axes, angles, strict=True)])
    np.testing.assert_allclose(T.axis_angle_to_matrix(axes, angles), looped, atol=1e-15)
    # broadcasting: one axis, many angles; many axes, one angle; (..., 3) x (...)
    one = T.axis_angle_to_matrix(axes[0], angles)
    assert one.shape == (40, 3, 3)
    np.testing.assert_allclose(one[5], T.axis_angle_to_matrix(axes[0], angles[5]), atol=1e-15)
    np.testing.assert_allclose(T.axis_angle_to_matrix(axes, 0.5)[7],
                               T.axis_angle_to_matrix(axes[7], 0.5), atol=1e-15)
    grid = T.axis_angle_to_matrix(axes.reshape(4, 10, 3), angles.reshape(4, 10))
    np.testing.assert_allclose(grid.reshape(40, 3, 3), looped, atol=1e-15)
    # zero axes give the identity inside a batch too
    axes[3] = 0.0
    np.testing.assert_array_equal(T.axis_angle_to_matrix(axes, angles)[3], np.eye(3))
    np.testing.assert_allclose(np.linalg.det(T.axis_angle_to_matrix(axes, angles)), 1.0,
                               atol=1e-14)


def test_axis_angle_normalize_false_leaves_unit_axes_unscaled(rng):
    k = rng.normal(size=(30, 3))
    k /= np.linalg.norm(k, axis=1, keepdims=True)
    theta = rng.uniform(-3, 3, 30)
    # independent formula: R = cos I + sin [k]x + (1 - cos) k kᵀ
    kx = np.zeros((30, 3, 3))
    kx[:, 0, 1], kx[:, 0, 2], kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    kx -= np.swapaxes(kx, 1, 2)
    c, s = np.cos(theta)[:, None, None], np.sin(theta)[:, None, None]
    ref = c * np.eye(3) + s * kx + (1 - c) * k[:, :, None] * k[:, None, :]
    np.testing.assert_allclose(T.axis_angle_to_matrix(k, theta, normalize=False), ref,
                               atol=1e-15)
    # without normalising, a non-unit axis is used as given (not a rotation)
    assert not np.allclose(T.axis_angle_to_matrix(2 * k[0], 1.0, normalize=False),
                           T.axis_angle_to_matrix(k[0], 1.0))


def test_nearest_rotation_batched(rng):
    R = T.quaternion_to_matrix(rng.normal(size=(20, 4)))
    np.testing.assert_allclose(T.nearest_rotation(R), R, atol=1e-14)
    np.testing.assert_allclose(T.nearest_rotation(3.0 * R[0]), R[0], atol=1e-14)
    # a reflection maps to a proper rotation: the closest one flips the smallest singular axis
    np.testing.assert_allclose(T.nearest_rotation(np.diag([3.0, 2, -1])), np.eye(3), atol=1e-15)
    A = rng.normal(size=(5, 4, 3, 3))
    P = T.nearest_rotation(A)
    assert P.shape == A.shape
    np.testing.assert_allclose(np.linalg.det(P), 1.0, atol=1e-13)
    looped = np.array([T.nearest_rotation(a) for a in A.reshape(20, 3, 3)])
    np.testing.assert_allclose(P.reshape(20, 3, 3), looped, atol=1e-13)
    # no rotation is closer in Frobenius norm than the projection
    for a, p in zip(A.reshape(20, 3, 3), looped, strict=True):
        others = T.quaternion_to_matrix(rng.normal(size=(200, 4)))
        assert np.linalg.norm(a - p) <= np.linalg.norm(a - others, axis=(1, 2)).min() + 1e-12


def test_random_draws_and_apply_rigid(rng):
    v = T.random_unit_vector(np.random.default_rng(3), size=2000)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0)
    assert np.abs(v.mean(axis=0)).max() < 0.05  # no preferred direction
    assert T.random_unit_vector(np.random.default_rng(3)).shape == (3,)
    R1 = T.random_rotation(np.random.default_rng(9))
    np.testing.assert_array_equal(R1, T.random_rotation(np.random.default_rng(9)))
    np.testing.assert_allclose(R1 @ R1.T, np.eye(3), atol=1e-14)
    # a uniform rotation is a normalised Gaussian 4-vector, here read as [w, x, y, z]
    ref = Rotation.from_quat(np.roll(np.random.default_rng(9).normal(size=4), -1)).as_matrix()
    np.testing.assert_allclose(R1, ref, atol=1e-14)
    pts = rng.normal(size=(10, 3))
    out = T.apply_rigid(pts, _rz(0.4), [1.0, 2.0, 3.0], scale=2.0)
    np.testing.assert_allclose(out, 2.0 * (_rz(0.4) @ pts.T).T + [1, 2, 3], atol=1e-14)


def test_upright_rotation_is_the_smallest_turn_onto_z(rng):
    """Against scipy's ``align_vectors`` with one pair (the smallest such rotation): up lands
    on +z, the angle is arccos(up · z); -z is half a turn; a zero or non-finite up is an
    error."""
    z = np.array([0.0, 0.0, 1.0])
    for up in [*rng.normal(size=(30, 3)), np.array([0.0, 0.0, 2.0]), np.array([1e-3, 0, -1])]:
        G = T.upright_rotation(up)
        u = up / np.linalg.norm(up)
        ref = Rotation.align_vectors([z], [u])[0].as_matrix()
        np.testing.assert_allclose(G, ref, atol=1e-9)
        np.testing.assert_allclose(G @ u, z, atol=1e-12)
        assert np.isclose(T.rotation_angle(G), np.arccos(np.clip(u @ z, -1, 1)), atol=1e-9)
    np.testing.assert_allclose(T.upright_rotation([0, 0, -3.0]) @ [0, 0, -1.0], z)
    assert np.isclose(T.rotation_angle(T.upright_rotation([0, 0, -1.0])), np.pi)
    for bad in ([0, 0, 0], [np.nan, 0, 1], [1, 2]):
        with pytest.raises(InvalidInputError):
            T.upright_rotation(bad)

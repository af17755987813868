"""Rotations and rigid transforms. Quaternions are always ``[w, x, y, z]`` (scalar first).

Conventions: a rigid transform with scale maps points as ``x' = s * R @ x + t``; arrays of
points are ``(N, 3)`` rows, so in code that is ``s * x @ R.T + t``.

Why not ``scipy.spatial.transform.Rotation`` (checked with scipy 1.17): every function here
feeds training, inference or evaluation, whose model files and fits must stay bit-identical,
and scipy's formulas differ in the last bits (quaternion -> matrix, matrix -> quaternion and
axis-angle -> matrix agree bit for bit on under 8 % of random inputs, up to 1e-15 apart); its
angle (``2 atan2``) is more accurate near 0 than the trace's ``arccos`` used here, so angles
differ by up to 1e-12 (1e-9 near 0); ``from_matrix`` rejects ``det < 0`` where
:func:`nearest_rotation` projects; and ``Rotation.random`` reads its normals in another order
(another rotation for the same seed).
``tests/core/test_transforms.py`` uses scipy as an independent reference instead.
"""

from __future__ import annotations

import numpy as np
from shapespace.core.errors import InvalidInputError


def normalize_quaternion(q: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(4,)`` or ``(K, 4)`` with ``w >= 0`` (one of the two equal signs)."""
    q = np.asarray(q, dtype=float)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if not np.all(np.isfinite(q)) or np.any(n < 1e-12):
        raise InvalidInputError("quaternion must be finite and non-zero")
    q = q / n
    return np.where(q[..., :1] < 0, -q, q)


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix ``(3, 3)`` (or ``(K, 3, 3)``) of quaternion(s) ``[w, x, y, z]``."""
    w, x, y, z = np.moveaxis(normalize_quaternion(q), -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Quaternion ``[w, x, y, z]`` (``w >= 0``) of rotation matrix/matrices ``(..., 3, 3)``.

    Uses the eigenvector of Bar-Itzhack's symmetric 4x4 matrix, which is stable for every angle
    (including 180 degrees) and tolerates slightly non-orthogonal input.
    """
    R = np.asarray(R, dtype=float)
    m = R.reshape(-1, 3, 3)
    r = lambda i, j: m[:, i, j]  # noqa: E731
    K = np.stack(
        [
            np.stack([r(0, 0) - r(1, 1) - r(2, 2), r(1, 0) + r(0, 1), r(2, 0) + r(0, 2),
                      r(2, 1) - r(1, 2)], -1),
            np.stack([r(1, 0) + r(0, 1), r(1, 1) - r(0, 0) - r(2, 2), r(2, 1) + r(1, 2),
                      r(0, 2) - r(2, 0)], -1),
            np.stack([r(2, 0) + r(0, 2), r(2, 1) + r(1, 2), r(2, 2) - r(0, 0) - r(1, 1),
                      r(1, 0) - r(0, 1)], -1),
            np.stack([r(2, 1) - r(1, 2), r(0, 2) - r(2, 0), r(1, 0) - r(0, 1),
                      r(0, 0) + r(1, 1) + r(2, 2)], -1),
        ],
        -2,
    ) / 3.0
    _, vecs = np.linalg.eigh(K)
    xyzw = vecs[:, :, -1]
    q = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=-1)
    q = normalize_quaternion(q)
    return q.reshape(R.shape[:-2] + (4,))


def axis_angle_to_matrix(
    axis: np.ndarray, angle: float | np.ndarray, *, normalize: bool = True
) -> np.ndarray:
    """Rotation(s) ``(..., 3, 3)`` by ``angle`` ``(...)`` radians about ``axis`` ``(..., 3)``.

    Rodrigues' formula; axes and angles broadcast (one axis ``(3,)`` with angles ``(S,)``, or
    axes ``(S, 3)`` with one angle or ``(S,)`` angles). Axes are scaled to unit length (a zero
    axis gives the identity); ``normalize=False`` takes them as unit already and leaves them
    unscaled, bit for bit (dividing by a norm of 1 ± ulp would change the last bits).
    """
    a = np.asarray(axis, dtype=float)
    if a.ndim == 1 and np.ndim(angle) == 0 and normalize:
        # The single-rotation path as it always was (bit-identical for existing callers).
        n = np.linalg.norm(a)
        if n < 1e-12:
            return np.eye(3)
        a = a / n
        K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
        return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * (K @ K)
    if a.shape[-1:] != (3,):
        raise InvalidInputError(f"axis must be (..., 3), got shape {a.shape}")
    zero = np.zeros(a.shape[:-1], dtype=bool)
    if normalize:
        n = np.linalg.norm(a, axis=-1, keepdims=True)
        zero = n[..., 0] < 1e-12
        a = a / np.where(zero[..., None], 1.0, n)
    K = np.zeros(a.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -a[..., 2], a[..., 1], -a[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = a[..., 2], -a[..., 1], a[..., 0]
    theta = np.asarray(angle, dtype=float)
    s, c = np.sin(theta)[..., None, None], np.cos(theta)[..., None, None]
    R = np.eye(3) + s * K + (1.0 - c) * (K @ K)
    if zero.any():
        R = np.where(zero[..., None, None], np.eye(3), R)
    return R


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Angle in radians of rotation(s) ``(..., 3, 3)``, in ``[0, pi]``."""
    tr = np.trace(np.asarray(R, dtype=float), axis1=-2, axis2=-1)
    return np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0))


def quaternion_angle(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Angle in radians between the rotations of two quaternions (sign-invariant)."""
    d = np.abs(np.sum(normalize_quaternion(q1) * normalize_quaternion(q2), axis=-1))
    return 2.0 * np.arccos(np.clip(d, -1.0, 1.0))


def nearest_rotation(A: np.ndarray) -> np.ndarray:
    """The rotation(s) ``(..., 3, 3)`` closest to ``A`` ``(..., 3, 3)`` in Frobenius norm.

    SVD projection onto SO(3) (``U diag(1, 1, d) Vᵀ``, ``d = sign det(U Vᵀ)``), batched over the
    leading axes; ``det = +1`` is enforced, so a reflecting ``A`` maps to the nearest proper
    rotation.
    """
    U, _, Vt = np.linalg.svd(np.asarray(A, dtype=float))
    d = np.sign(np.linalg.det(U @ Vt))
    d = np.where(d == 0, 1.0, d)
    D = np.zeros(U.shape)
    D[..., 0, 0] = 1.0
    D[..., 1, 1] = 1.0
    D[..., 2, 2] = d
    return U @ D @ Vt


def upright_rotation(up: object) -> np.ndarray:
    """The smallest rotation ``(3, 3)`` taking the direction ``up`` ``(3,)`` (any non-zero
    length) onto +z: Rodrigues' formula about ``up × z``; half a turn about x when ``up``
    is -z. ``InvalidInputError`` for anything but 3 finite numbers of non-zero length."""
    try:
        u = np.asarray(up, dtype=float).reshape(3)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError("up must be 3 numbers") from exc
    n = float(np.linalg.norm(u))
    if not np.isfinite(n) or n < 1e-9:
        raise InvalidInputError("up must be a finite non-zero vector")
    u = u / n
    z = np.array([0.0, 0.0, 1.0])
    c = float(u @ z)
    if c < -1.0 + 1e-12:  # upside down: half a turn about x
        return np.diag([1.0, -1.0, -1.0])
    k = np.cross(u, z)
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + K + K @ K / (1.0 + c)


def random_unit_vector(rng: np.random.Generator, size: int | None = None) -> np.ndarray:
    """Uniformly distributed unit vector(s) on the sphere: ``(3,)`` or ``(size, 3)``."""
    v = rng.normal(size=(1 if size is None else size, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return v[0] if size is None else v


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly distributed random rotation ``(3, 3)``."""
    q = rng.normal(size=4)
    return quaternion_to_matrix(q / np.linalg.norm(q))


def apply_rigid(
    points: np.ndarray, rotation: np.ndarray, translation: np.ndarray, scale: float = 1.0
) -> np.ndarray:
    """``s * R @ x + t`` for every row of ``points`` ``(N, 3)``; ``rotation`` is ``(3, 3)``."""
    return scale * np.asarray(points, dtype=float) @ np.asarray(rotation).T + np.asarray(
        translation, dtype=float
    )


def check_similarity(
    rotation: np.ndarray, translation: np.ndarray, scale: float
) -> tuple[np.ndarray, np.ndarray, float]:
    """``(R (3, 3), t (3,), s)`` of a fit's ``x' = s R x + t`` given as ``rotation (4,)``
    wxyz, ``translation (3,)`` and ``scale``; ``InvalidInputError`` for a non-positive or
    non-finite scale or a translation that is not 3 finite numbers."""
    s = float(scale)
    if not np.isfinite(s) or s <= 0:
        raise InvalidInputError("scale must be a positive finite number")
    R = quaternion_to_matrix(np.asarray(rotation, dtype=float))
    t = np.asarray(translation, dtype=float).reshape(-1)
    if t.shape != (3,) or not np.all(np.isfinite(t)):
        raise InvalidInputError("translation must be 3 finite numbers")
    return R, t, s

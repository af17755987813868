"""PCA by EM (Roweis 1998): the principal subspace of the training features.

EM never forms the ``3M x 3M`` covariance: each iteration is two ``(n, 3M) x (3M, q)``
products, so training stays linear in the number of points.
"""

from __future__ import annotations

import numpy as np
from shapespace.core.errors import InvalidInputError


def _orthonormal(a: np.ndarray) -> np.ndarray:
    q, _ = np.linalg.qr(a)
    return q


def _fix_signs(l: np.ndarray) -> np.ndarray:
    """Flip each column so that its largest-magnitude entry is positive (stable directions)."""
    idx = np.argmax(np.abs(l), axis=0)
    signs = np.sign(l[idx, np.arange(l.shape[1])])
    signs[signs == 0] = 1.0
    return l * signs


def pca_em(
    Y: np.ndarray,
    q: int,
    max_iterations: int = 2000,
    tolerance: float = 1e-12,
    rng: np.random.Generator | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Principal subspace of the (already centred) rows of ``Y`` ``(n, p)`` by EM.

    E-step ``X = Y L (L^T L)^-1``, M-step ``L = Y^T X (X^T X)^-1``, until the subspace moves
    less than ``tolerance`` (Frobenius norm of the change of its orthonormal basis). Then L is
    orthonormalised and rotated to the principal axes (ordered by variance, each column's
    largest-magnitude entry positive). Returns ``L`` ``(p, q)`` orthonormal and the latents
    ``X = Y L`` ``(n, q)``.
    """
    Y = np.asarray(Y, dtype=float)
    if Y.ndim != 2 or not np.all(np.isfinite(Y)):
        raise InvalidInputError("pca_em: Y must be a finite (n, p) array")
    n, p = Y.shape
    if not isinstance(q, (int, np.integer)) or not 1 <= q <= min(n, p):
        raise InvalidInputError(f"pca_em: q must be within 1..{min(n, p)}, got {q}")
    rng = rng if rng is not None else np.random.default_rng(0)
    L = rng.standard_normal((p, q))
    basis = _orthonormal(L)
    for _ in range(max_iterations):
        # Solves via least squares so that a rank-deficient Y (fewer distinct instances than
        # q) does not break the iteration; the spare directions then get zero variance.
        X = np.linalg.lstsq(L.T @ L, L.T @ Y.T, rcond=None)[0].T  # (n, q)
        L = np.linalg.lstsq(X.T @ X, X.T @ Y, rcond=None)[0].T  # (p, q)
        if not np.all(np.isfinite(L)) or np.linalg.norm(L) == 0.0:
            raise InvalidInputError("pca_em: the data has no variance")
        new_basis = _orthonormal(L)
        # Distance between subspaces, stable near zero (no 1 - cos^2 cancellation).
        change = np.linalg.norm(basis - new_basis @ (new_basis.T @ basis))
        basis = new_basis
        L = basis  # keeps the iteration well conditioned; spans the same subspace
        if change < tolerance:
            break
    # Rotate to the principal axes inside the subspace.
    Z = Y @ basis  # (n, q)
    _, _, vt = np.linalg.svd(Z, full_matrices=False)
    L = _fix_signs(basis @ vt.T)
    return L, Y @ L


def standardise(weights: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(Y (n, 3M), mu (3M,), s (3M,))`` from stacked weights ``(n, M, 3)``.

    Features with no spread (``s`` tiny against the largest) get ``s = 1`` so they stay 0.
    """
    n = weights.shape[0]
    flat = weights.reshape(n, -1)
    mu = flat.mean(axis=0)
    s = flat.std(axis=0)
    s = np.where(s > 1e-12 * max(float(s.max(initial=0.0)), 1e-300), s, 1.0)
    return (flat - mu) / s, mu, s

"""The coherence kernel of non-rigid CPD (:mod:`shapespace.core.registration.cpd`): the Gaussian
kernel ``G``, its low-rank eigen-approximation (Nyström on farthest-point landmarks) and the M-step
solve with either (LU for dense ``G``, Woodbury for low rank)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from shapespace.core.data.sampling import farthest_point_indices
from shapespace.core.errors import InvalidInputError
from shapespace.core.registration.common import _positive

#: Elements of one block of G(query, control) in warps (32 MiB).
_KERNEL_BLOCK = 1 << 22


def gaussian_kernel(a: np.ndarray, b: np.ndarray, beta: float) -> np.ndarray:
    """Kernel matrix ``(K, M)``: ``exp(-|a_k - b_m|² / 2β²)``, ``a (K, D)``, ``b (M, D)``."""
    beta = _positive(beta, "beta")
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1]:
        raise InvalidInputError(f"kernel inputs must be (K, D), (M, D): {a.shape}, {b.shape}")
    from scipy.spatial.distance import cdist  # here: the accelerated path never needs SciPy

    k = cdist(a, b, "sqeuclidean")
    k *= -0.5 / (beta * beta)
    return np.exp(k, out=k)


def _kernel_apply(a: np.ndarray, b: np.ndarray, beta: float, v: np.ndarray) -> np.ndarray:
    """``G(a, b) @ v`` ``(K, D')`` in row blocks, so memory stays at ``block × M``."""
    out = np.empty((a.shape[0], v.shape[1]))
    step = max(1, _KERNEL_BLOCK // max(1, b.shape[0]))
    for s in range(0, a.shape[0], step):
        out[s:s + step] = gaussian_kernel(a[s:s + step], b, beta) @ v
    return out


def lowrank_kernel(points: np.ndarray, beta: float, *, max_rank: int = 400,
                   rank_tolerance: float = 1e-11, landmarks: int = 1000
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Leading eigenpairs of ``G(points, points)``: ``Q (M, K)`` orthonormal, ``λ (K,)``.

    ``G ≈ Q diag(λ) Qᵀ`` keeping eigenvalues ≥ ``rank_tolerance · λ_max`` (at most
    ``max_rank``). For ``M ≤ landmarks`` the exact eigendecomposition; above, the Nyström
    extension from ``landmarks`` farthest points (cost O(M · landmarks²), memory
    O(M · landmarks)) — the Gaussian kernel's spectrum decays so fast that this is accurate.
    """
    M = points.shape[0]
    L = None if M <= landmarks else farthest_point_indices(points, landmarks, start=0)
    return _nystrom(points, L, lambda a, b: gaussian_kernel(a, b, beta), max_rank,
                    rank_tolerance)


def _nystrom(points: np.ndarray, L: np.ndarray | None, kernel, max_rank: int,
             rank_tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """Top eigenpairs ``(M, k)``, ``(k,)`` of ``kernel(points, points)``: exact when ``L`` is
    None, else the Nyström approximation on the landmark indices ``L``."""
    if L is None:
        lam, Q = np.linalg.eigh(kernel(points, points))
    else:
        Kml = kernel(points, points[L])  # (M, m)
        e, U = np.linalg.eigh(Kml[L])
        keep = e > rank_tolerance * 1e-2 * e[-1]
        F = Kml @ (U[:, keep] / np.sqrt(e[keep]))  # G ≈ F Fᵀ
        # Eigenpairs of F Fᵀ through a thin QR (orthonormal to rounding, unlike Fᵀ F):
        # F = Q_F R, R = U_R S V_Rᵀ  =>  F Fᵀ = (Q_F U_R) S² (Q_F U_R)ᵀ.
        QF, Rf = np.linalg.qr(F)
        Ur, S, _ = np.linalg.svd(Rf)
        Q = QF @ Ur
        lam = S * S
    order = np.argsort(lam)[::-1]
    lam, Q = lam[order], Q[:, order]
    k = int(min(max_rank, np.count_nonzero(lam >= rank_tolerance * lam[0])))
    return np.ascontiguousarray(Q[:, :k]), lam[:k].copy()


@dataclass(frozen=True, eq=False)
class _Kernel:
    """The coherence kernel: dense ``G (M, M)`` or low-rank ``Q (M, K)``, ``ev (K,)``."""

    G: np.ndarray | None = None
    Q: np.ndarray | None = None
    ev: np.ndarray | None = None

    @staticmethod
    def lowrank(Y: np.ndarray, beta: float, **options) -> _Kernel:
        Q, ev = lowrank_kernel(Y, beta, **options)
        return _Kernel(Q=Q, ev=ev)

    @property
    def rank(self) -> int:
        return int(self.G.shape[0]) if self.G is not None else int(self.ev.size)

    def solve(self, P1: np.ndarray, B: np.ndarray, reg: float) -> np.ndarray:
        """``W (M, D)`` solving ``(d(P1) G + reg I) W = B``."""
        if self.G is None:
            return _woodbury_solve(self.Q, self.ev, P1, B, reg)
        from scipy.linalg import lu_factor, lu_solve

        M = self.G.shape[0]
        A = P1[:, None] * self.G
        A.flat[:: M + 1] += reg
        return lu_solve(lu_factor(A, overwrite_a=True, check_finite=False), B,
                        check_finite=False)

    def apply(self, W: np.ndarray) -> np.ndarray:
        """``G W (M, D)``."""
        if self.G is not None:
            return self.G @ W
        return self.Q @ (self.ev[:, None] * (self.Q.T @ W))


def _woodbury_solve(Q: np.ndarray, ev: np.ndarray, P1: np.ndarray, B: np.ndarray,
                    reg: float) -> np.ndarray:
    """Solve ``(d(P1) Q Λ Qᵀ + reg·I) W = B`` ``(M, D)`` by the Woodbury identity, O(M K²).

    ``W = (B - d(P1) Q (reg Λ⁻¹ + Qᵀ d(P1) Q)⁻¹ Qᵀ B) / reg``; the inner matrix is SPD.
    """
    from scipy.linalg import cho_factor, cho_solve

    PQ = P1[:, None] * Q
    inner = Q.T @ PQ
    inner.flat[:: inner.shape[0] + 1] += reg / ev
    rhs = Q.T @ B
    try:
        sol = cho_solve(cho_factor(inner, check_finite=False), rhs, check_finite=False)
    except np.linalg.LinAlgError:  # numerically semi-definite: fall back to LU
        sol = np.linalg.solve(inner, rhs)
    return (B - PQ @ sol) / reg


# ----------------------------------------------------------------------------- accelerated path

def _gauss_gemm(a: np.ndarray, b: np.ndarray, beta: float) -> np.ndarray:
    """``exp(-|a_k - b_m|² / 2β²)`` ``(K, M)`` from one GEMM (no SciPy): for kernels of
    centred, unit-scale clouds the rounding of ``|a|² + |b|² - 2ab`` is ~1e-16 absolute."""
    d2 = np.einsum("ij,ij->i", a, a)[:, None] + np.einsum("ij,ij->i", b, b)[None, :]
    d2 -= 2.0 * (a @ b.T)
    np.maximum(d2, 0.0, out=d2)
    d2 *= -0.5 / (beta * beta)
    return np.exp(d2, out=d2)


def nystrom_eigen(points: np.ndarray, beta: float, landmarks: np.ndarray, max_rank: int,
                  rank_tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """Leading eigenpairs ``Q (M, K)``, ``λ (K,)`` of ``G(points, points)`` by the Nyström
    extension from the rows ``landmarks`` (all rows: the exact eigendecomposition).

    As :func:`lowrank_kernel`, without SciPy and with the landmarks given.
    """
    L = None if landmarks.size >= points.shape[0] else landmarks
    return _nystrom(points, L, lambda a, b: _gauss_gemm(a, b, beta), max_rank, rank_tolerance)


#: Row chunks of the accelerated M-step, summed in a fixed order (thread-count independent).
_SOLVE_CHUNKS = 8


@dataclass(frozen=True, eq=False)
class LowRankSolver:
    """The M-step ``(d(P1) Q Λ Qᵀ + reg I) W = B`` of the accelerated path, by Woodbury.

    ``Q (M, K)``, ``ev (K,)``; the ``K × K`` Gram ``Qᵀ d(P1) Q`` (the O(M K²) part) is summed
    over fixed row chunks, mapped by ``run(fn, items)`` (serially or on threads).
    """

    Q: np.ndarray
    ev: np.ndarray
    run: Callable

    @property
    def rank(self) -> int:
        return int(self.ev.size)

    def solve(self, P1: np.ndarray, B: np.ndarray, reg: float) -> np.ndarray:
        """``W (M, D)``: ``(B - d(P1) Q (reg Λ⁻¹ + Qᵀ d(P1) Q)⁻¹ Qᵀ B) / reg``."""
        M = self.Q.shape[0]
        bounds = np.linspace(0, M, num=min(_SOLVE_CHUNKS, M) + 1).astype(np.intp)
        sq = np.sqrt(P1)

        def gram(i: int) -> np.ndarray:
            R = sq[bounds[i]:bounds[i + 1], None] * self.Q[bounds[i]:bounds[i + 1]]
            return R.T @ R

        parts = self.run(gram, range(bounds.size - 1))
        inner = parts[0]
        for p in parts[1:]:
            inner += p
        inner.flat[:: inner.shape[0] + 1] += reg / self.ev
        sol = np.linalg.solve(inner, self.Q.T @ B)  # SPD; K ≤ a few hundred
        return (B - P1[:, None] * (self.Q @ sol)) / reg

    def apply(self, W: np.ndarray) -> np.ndarray:
        """``Q Λ Qᵀ W (M, D)``."""
        return self.Q @ (self.ev[:, None] * (self.Q.T @ W))

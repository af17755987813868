"""The E-step of CPD (:mod:`shapespace.core.cpd`): posteriors of target points under the
GMM of transformed source points, as sufficient statistics, exact (dense, in cache-sized
blocks) or truncated to the pairs within a few σ (k-d tree pairs, a sparse P); plus the
initial and floor σ². Internal to the ``cpd*`` modules."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

#: Elements of one E-step block (``M × chunk``): 2¹⁷ doubles = 1 MiB, cache-resident.
_BLOCK_ELEMENTS = 1 << 17
#: Truncation: pairs whose Gaussian term is below this (relative to 1) are dropped.
_TRUNCATION_EPS = 1e-6
#: Use the truncated E-step when the estimated pair count is below this fraction of M·N
#: (a listed pair costs about 5× a dense kernel entry, a k-d tree search about 15×).
_TRUNCATION_FRACTION = 0.1
#: Targets with no source within the truncation radius are given their nearest sources.
_FALLBACK_NEIGHBOURS = 8
#: Exponents are clamped here before exp(): e^-700 ≈ 1e-304 is numerically zero, and exp() is
#: several times slower on arguments whose result underflows.
_EXP_FLOOR = -700.0


@dataclass(frozen=True, eq=False)
class _EStats:
    """Sufficient statistics of one E-step: ``P1 (M,)``, ``Pt1 (N,)``, ``PX (M, D)``."""

    P1: np.ndarray
    Pt1: np.ndarray
    PX: np.ndarray
    Np: float
    log_den: float  # Σ_n log(den_n), for the negative log-likelihood
    mode: str


def _outlier_constant(sigma2: float, w: float, D: int, M: int, N: int) -> float:
    """``c = (2πσ²)^{D/2} · w/(1-w) · M/N`` (Myronenko & Song 2010, Eq. 7)."""
    if w == 0.0:
        return 0.0
    return (2.0 * math.pi * sigma2) ** (D / 2.0) * w / (1.0 - w) * M / N


def _estep_dense(TY: np.ndarray, X: np.ndarray, sigma2: float, c: float) -> _EStats:
    """Exact E-step in column blocks of the target: memory ``M × chunk``, cache-sized blocks.

    The exponent ``-|x_n - y_m|²/2σ²`` of a whole block is one GEMM of augmented coordinates,
    ``[y/σ², -|y|²/2σ², 1] · [x, 1, -|x|²/2σ²]ᵀ`` (the clouds are centred, so rounding is
    ~1e-16·|y|²/σ² — negligible), and the normalisation is folded into the right-hand side:
    ``P1 = K (1/den)``, ``PX = K (X / den)``, ``Pt1 = (den - c)/den``.
    """
    M, D = TY.shape
    N = X.shape[0]
    a = 1.0 / sigma2
    Ya = np.empty((M, D + 2))
    Ya[:, :D] = TY * a
    Ya[:, D] = -0.5 * a * np.sum(TY * TY, axis=1)
    Ya[:, D + 1] = 1.0
    Xa = np.empty((N, D + 2))
    Xa[:, :D] = X
    Xa[:, D] = 1.0
    Xa[:, D + 1] = -0.5 * a * np.sum(X * X, axis=1)
    chunk = max(16, _BLOCK_ELEMENTS // M)
    P1 = np.zeros(M)
    Pt1 = np.empty(N)
    PX = np.zeros((M, D))
    log_den = 0.0
    tiny = np.finfo(float).eps
    rhs = np.empty((min(chunk, N), D + 1))
    block = np.empty((M, min(chunk, N)))
    for s in range(0, N, chunk):
        e = min(N, s + chunk)
        K = block[:, : e - s]
        np.matmul(Ya, Xa[s:e].T, out=K)
        # exp() is ~4x slower on arguments that underflow; e^-700 ≈ 1e-304 is as good as 0.
        np.maximum(K, _EXP_FLOOR, out=K)
        np.exp(K, out=K)
        den = K.sum(axis=0)
        den[den == 0] = tiny  # as the reference implementations: avoid 0/0
        den += c
        log_den += float(np.log(den).sum())
        inv = 1.0 / den
        Pt1[s:e] = (den - c) * inv
        r = rhs[: e - s]
        r[:, 0] = inv
        r[:, 1:] = X[s:e] * inv[:, None]
        acc = K @ r
        P1 += acc[:, 0]
        PX += acc[:, 1:]
    return _EStats(P1, Pt1, PX, float(P1.sum()), log_den, "dense")


def _truncation_radius(sigma2: float) -> float:
    """Distance beyond which a Gaussian term is below ``_TRUNCATION_EPS``: ``√(2 ln 1/ε) σ``."""
    return math.sqrt(2.0 * math.log(1.0 / _TRUNCATION_EPS) * sigma2)


class _Truncator:
    """k-d tree of the target ``X (N, D)`` and a (source, target) pair list reused while valid.

    A list built with radius ``r_built`` around the sources at ``ref`` holds every pair within
    ``r`` of the current sources as long as ``r + max_m |TY_m - ref_m| ≤ r_built``, so most
    iterations only re-evaluate distances of known pairs (no tree search).
    """

    def __init__(self, X: np.ndarray) -> None:
        self.X = X
        self.Xt = np.ascontiguousarray(X.T)  # (D, N): fast 1-D gathers
        self.tree = cKDTree(X)
        self.n_idx: np.ndarray | None = None
        self.m_idx: np.ndarray | None = None
        self.ref: np.ndarray | None = None
        self.r_built = 0.0

    def estimate_pairs(self, TY: np.ndarray, radius: float) -> float:
        """Estimated number of pairs within ``radius``, from ≤ 256 evenly chosen sources."""
        M = TY.shape[0]
        idx = np.linspace(0, M - 1, num=min(M, 256)).astype(np.intp)
        counts = self.tree.query_ball_point(TY[idx], radius, return_length=True)
        return float(np.mean(counts)) * M

    def pairs(self, TY: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
        if self.ref is not None and radius >= 0.6 * self.r_built:
            moved = float(np.sqrt(np.max(np.sum((TY - self.ref) ** 2, axis=1))))
            if radius + moved <= self.r_built:
                return self.n_idx, self.m_idx
        r = 1.25 * radius  # margin: the list survives small moves of the sources
        M, N = TY.shape[0], self.X.shape[0]
        y_tree = cKDTree(TY)
        found = self.tree.sparse_distance_matrix(y_tree, r, output_type="ndarray")
        n_idx = found["i"].astype(np.intp)
        m_idx = found["j"].astype(np.intp)
        # A target far from every source would be ignored; the dense E-step still spreads its
        # unit mass (when w = 0) over its nearest sources, so give it those.
        lonely = np.flatnonzero(np.bincount(n_idx, minlength=N) == 0)
        if lonely.size:
            k = min(_FALLBACK_NEIGHBOURS, M)
            _, nn = y_tree.query(self.X[lonely], k=k)
            n_idx = np.concatenate([n_idx, np.repeat(lonely, k)])
            m_idx = np.concatenate([m_idx, np.asarray(nn, dtype=np.intp).reshape(-1)])
        self.n_idx, self.m_idx, self.ref, self.r_built = n_idx, m_idx, TY.copy(), r
        return n_idx, m_idx


def _estep_truncated(TY: np.ndarray, trunc: _Truncator, sigma2: float, c: float) -> _EStats:
    """E-step over the pairs within the truncation radius only (sparse P as index arrays)."""
    M, D = TY.shape
    N = trunc.X.shape[0]
    n_idx, m_idx = trunc.pairs(TY, _truncation_radius(sigma2))
    TYt = np.ascontiguousarray(TY.T)
    d2 = np.zeros(n_idx.size)
    for d in range(D):
        diff = trunc.Xt[d][n_idx] - TYt[d][m_idx]
        diff *= diff
        d2 += diff
    d2 *= -0.5 / sigma2
    np.maximum(d2, _EXP_FLOOR, out=d2)
    v = np.exp(d2, out=d2)
    den = np.bincount(n_idx, weights=v, minlength=N)
    den[den == 0] = np.finfo(float).eps
    den += c
    v /= den[n_idx]  # v is now p_mn on the listed pairs
    P1 = np.bincount(m_idx, weights=v, minlength=M)
    Pt1 = np.bincount(n_idx, weights=v, minlength=N)
    PX = np.empty((M, D))
    for d in range(D):
        PX[:, d] = np.bincount(m_idx, weights=v * trunc.Xt[d][n_idx], minlength=M)
    return _EStats(P1, Pt1, PX, float(P1.sum()), float(np.log(den).sum()), "truncated")


def _estep(TY: np.ndarray, X: np.ndarray, sigma2: float, w: float,
           trunc: _Truncator | None) -> _EStats:
    """Dispatch: truncated when allowed and few pairs lie within the radius, else dense."""
    M, D = TY.shape
    N = X.shape[0]
    c = _outlier_constant(sigma2, w, D, M, N)
    if trunc is not None:
        radius = _truncation_radius(sigma2)
        if trunc.estimate_pairs(TY, radius) < _TRUNCATION_FRACTION * M * N:
            return _estep_truncated(TY, trunc, sigma2, c)
    return _estep_dense(TY, X, sigma2, c)


def _initial_sigma2(X: np.ndarray, Y: np.ndarray) -> float:
    """``Σ_mn |x_n - y_m|² / (D M N)`` in closed form (pycpd's and Myronenko's start)."""
    M, D = Y.shape
    N = X.shape[0]
    o = 0.5 * (X.mean(axis=0) + Y.mean(axis=0))  # shift to avoid cancellation
    Xc, Yc = X - o, Y - o
    total = M * np.sum(Xc * Xc) + N * np.sum(Yc * Yc) - 2.0 * Xc.sum(axis=0) @ Yc.sum(axis=0)
    return float(total) / (D * M * N)


def _sigma2_floor(tolerance: float) -> float:
    # pycpd resets a non-positive σ² to tolerance / 10; keep it positive for tolerance = 0.
    return max(tolerance / 10.0, 1e-300)

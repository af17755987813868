"""Coherent Point Drift (Myronenko & Song, TPAMI 2010): rigid (with optional scale) and non-rigid.

Notation as in the paper and ``METHOD.md`` §1: the source (template) ``Y`` is ``(M, D)``, the
target ``X`` is ``(N, D)``; the GMM centroids are the transformed source, ``T(Y)``. The E-step
posterior is

    p_mn = exp(-|x_n - T(y_m)|² / 2σ²) / (Σ_k exp(-|x_n - T(y_k)|² / 2σ²) + c),
    c = (2πσ²)^{D/2} · w/(1-w) · M/N,

Non-rigid: ``T(Y) = Y + G W`` with ``G_ij = exp(-|y_i - y_j|² / 2β²)``; the M-step solves
``(d(P1) G + λσ² I) W = P X - d(P1) Y`` and updates σ² in closed form.

Two numerical paths give the same algorithm:

- ``method="dense"``: exact ``G`` and a full LU solve (O(M³)) per iteration; the E-step is
  evaluated in cache-sized column blocks (one GEMM each), so memory stays at ``M × chunk``
  (never ``M × N × D``).
- ``method="fast"``: ``G ≈ Q Λ Qᵀ`` with the few hundred leading eigenpairs (Nyström on
  farthest-point landmarks, never an M×M eigendecomposition), the M-step by the Woodbury
  identity (O(M K²)), and, once σ is small enough that few pairs lie within ``√(2 ln 1/ε)·σ``,
  a truncated E-step over k-d tree pairs (sparse P; the pair list is reused while the sources
  move less than its margin). Before that the blocked dense E-step is used, so the result
  matches the dense one closely (≈1e-8 relative at a few thousand points). For very large
  ``M·N`` (``coarse_above``, default 3e7: the 8k bunny, the 24k face) the large-σ iterations,
  where every pair interacts, first run on 2000-point farthest-point subsets; the full clouds
  take over from the coarse deformation field once the truncated E-step is cheap. That start
  is an approximation (a nearby optimum, not the dense path).

``method="auto"`` picks ``"fast"`` above :data:`AUTO_FAST_POINTS` points. Everything runs in
float64. Stopping rule (``criterion="sigma2"``, as pycpd): stop when ``|σ²_k - σ²_{k-1}| ≤
tolerance`` or after ``max_iterations``; ``criterion="likelihood"`` uses Myronenko's relative
change of the negative log-likelihood instead.
"""

from __future__ import annotations

import contextlib
import math
import numbers
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from scipy.linalg import cho_factor, cho_solve, lu_factor, lu_solve
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist
from shapespace.core.errors import InvalidInputError
from shapespace.core.sampling import farthest_point_indices
from threadpoolctl import threadpool_limits

Method = Literal["auto", "dense", "fast"]
Criterion = Literal["sigma2", "likelihood", "objective"]

#: ``method="auto"`` uses the fast path when the source or the target has more points.
AUTO_FAST_POINTS = 1200
#: Elements of one E-step block (``M × chunk``): 2¹⁷ doubles = 1 MiB, cache-resident.
_BLOCK_ELEMENTS = 1 << 17
#: Elements of one block of G(query, control) in warps (32 MiB).
_KERNEL_BLOCK = 1 << 22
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
#: Fast path with a coarse start (M·N > coarse_above): go to full resolution once the
#: truncated E-step needs at most this many pairs.
_SWITCH_PAIRS = 4.0e6


# ----------------------------------------------------------------------------- validation


def _as_cloud(points: object, name: str, min_points: int = 1) -> np.ndarray:
    """``points`` as a C-contiguous float64 ``(K, D)`` array with D in {2, 3}, or raise."""
    try:
        a = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{name} is not a numeric array: {exc}") from None
    if a.ndim != 2 or a.shape[1] not in (2, 3):
        raise InvalidInputError(f"{name} must have shape (K, 2) or (K, 3), got {a.shape}")
    if a.shape[0] < min_points:
        raise InvalidInputError(f"{name} needs at least {min_points} points, got {a.shape[0]}")
    if not np.all(np.isfinite(a)):
        raise InvalidInputError(f"{name} contains NaN or infinite coordinates")
    return np.ascontiguousarray(a)


def _check_pair(source: object, target: object) -> tuple[np.ndarray, np.ndarray]:
    Y = _as_cloud(source, "source", min_points=2)
    X = _as_cloud(target, "target", min_points=2)
    if X.shape[1] != Y.shape[1]:
        raise InvalidInputError(
            f"source and target dimensions differ: {Y.shape[1]} vs {X.shape[1]}"
        )
    return Y, X


def _check_common(w: float, max_iterations: int, tolerance: float, method: str,
                  criterion: str) -> None:
    if not (isinstance(w, numbers.Real) and 0.0 <= float(w) < 1.0):
        raise InvalidInputError(f"w must be in [0, 1), got {w!r}")
    if isinstance(max_iterations, bool) or not isinstance(max_iterations, int | np.integer) \
            or max_iterations < 0:
        raise InvalidInputError(f"max_iterations must be an integer >= 0, got {max_iterations!r}")
    if not (isinstance(tolerance, numbers.Real) and math.isfinite(tolerance) and tolerance >= 0):
        raise InvalidInputError(f"tolerance must be a finite number >= 0, got {tolerance!r}")
    if method not in ("auto", "dense", "fast"):
        raise InvalidInputError(f"method must be 'auto', 'dense' or 'fast', got {method!r}")
    if criterion not in ("sigma2", "likelihood", "objective"):
        raise InvalidInputError(
            f"criterion must be 'sigma2', 'likelihood' or 'objective', got {criterion!r}"
        )


def _positive(value: float, name: str) -> float:
    if not (isinstance(value, numbers.Real) and math.isfinite(value) and value > 0):
        raise InvalidInputError(f"{name} must be a finite number > 0, got {value!r}")
    return float(value)


# ----------------------------------------------------------------------------- kernel


def gaussian_kernel(a: np.ndarray, b: np.ndarray, beta: float) -> np.ndarray:
    """Kernel matrix ``(K, M)``: ``exp(-|a_k - b_m|² / 2β²)``, ``a (K, D)``, ``b (M, D)``."""
    beta = _positive(beta, "beta")
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1]:
        raise InvalidInputError(f"kernel inputs must be (K, D), (M, D): {a.shape}, {b.shape}")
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


# ----------------------------------------------------------------------------- BLAS threads


@contextlib.contextmanager
def blas_thread_limit(n: int | None) -> Iterator[None]:
    """Cap BLAS/LAPACK threads at ``n`` while CPD runs (``None``: leave them alone).

    CPD's per-iteration BLAS calls are small (a K×K Cholesky, M×K GEMMs); with the cores
    shared, OpenBLAS's worker threads spin, and the same run took 31 s instead of 4 s
    (4000 points, 2 busy cores).
    """
    if n is None:
        yield
        return
    if isinstance(n, bool) or not isinstance(n, numbers.Integral) or n < 1:
        raise InvalidInputError(f"blas_threads must be an integer >= 1 or None, got {n!r}")
    with threadpool_limits(limits=int(n), user_api="blas"):
        yield


# ----------------------------------------------------------------------------- results


@dataclass(frozen=True, eq=False)
class RigidResult:
    """Rigid CPD: maps source to target as ``s R x + t`` (input units).

    ``transformed (M, D)`` is the transformed source; ``sigma2`` is in input units².
    """

    rotation: np.ndarray
    translation: np.ndarray
    scale: float
    sigma2: float
    iterations: int
    transformed: np.ndarray
    seconds: float = 0.0
    converged: bool = False

    def apply(self, points: np.ndarray) -> np.ndarray:
        """``s R p + t`` for ``points (K, D)``."""
        p = _as_cloud(points, "points")
        return self.scale * p @ self.rotation.T + self.translation


@dataclass(frozen=True, eq=False)
class NonrigidResult:
    """Non-rigid CPD of a source ``(M, D)`` onto a target.

    ``weights (M, D)`` and ``control (M, D)`` (the normalised source, the kernel centres) live
    in the normalised frame ``x_n = (x - center) / scale``; ``deformed (M, D)`` and ``sigma2``
    are in input units (units²). The displacement of any point ``p`` is
    ``v(p) = scale · G(p_n, control) W``.
    """

    weights: np.ndarray
    deformed: np.ndarray
    sigma2: float
    iterations: int
    seconds: float
    beta: float
    center: np.ndarray
    scale: float
    control: np.ndarray = field(repr=False)
    method: str = "dense"
    rank: int = 0
    converged: bool = False
    coarse_iterations: int = 0

    def displacement(self, query: np.ndarray) -> np.ndarray:
        """``v(query) (K, D)`` in input units for ``query (K, D)`` in input units."""
        q = _as_cloud(query, "query")
        if q.shape[1] != self.control.shape[1]:
            raise InvalidInputError(
                f"query has dimension {q.shape[1]}, the registration {self.control.shape[1]}"
            )
        qn = (q - self.center) / self.scale
        return self.scale * _kernel_apply(qn, self.control, self.beta, self.weights)

    def warp(self, query: np.ndarray) -> np.ndarray:
        """``query + v(query)`` ``(K, D)``, input units."""
        q = _as_cloud(query, "query")
        return q + self.displacement(q)


# ----------------------------------------------------------------------------- E-step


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


# ----------------------------------------------------------------------------- low-rank G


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
    if M <= landmarks:
        lam, Q = np.linalg.eigh(gaussian_kernel(points, points, beta))
    else:
        L = farthest_point_indices(points, landmarks, start=0)
        Kml = gaussian_kernel(points, points[L], beta)  # (M, m)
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


# ----------------------------------------------------------------------------- non-rigid


def _choose_method(method: str, M: int, N: int) -> str:
    if method == "auto":
        return "fast" if max(M, N) > AUTO_FAST_POINTS else "dense"
    return method


def _frame(Y: np.ndarray, normalize: bool) -> tuple[np.ndarray, float]:
    """Shared frame (centre, scale): the source's centroid and RMS radius (scale 1 if off)."""
    center = Y.mean(axis=0)
    if not normalize:
        return center, 1.0  # a pure translation changes nothing in CPD but rounding
    rms = float(np.sqrt(np.mean(np.sum((Y - center) ** 2, axis=1))))
    if not rms > 0:
        raise InvalidInputError("source points are all identical")
    return center, rms


def nonrigid_cpd(
    source: np.ndarray,
    target: np.ndarray,
    *,
    beta: float = 1.0,
    lam: float = 3.0,
    w: float = 0.0,
    max_iterations: int = 100,
    tolerance: float = 1e-5,
    normalize: bool = True,
    method: Method = "auto",
    sigma2: float | None = None,
    criterion: Criterion = "sigma2",
    max_rank: int = 400,
    rank_tolerance: float = 1e-11,
    landmarks: int = 1000,
    coarse_above: float = 3.0e7,
    coarse_points: int = 2000,
    blas_threads: int | None = 1,
    progress: bool = False,
) -> NonrigidResult:
    """Non-rigid CPD of ``source (M, D)`` onto ``target (N, D)``, D ∈ {2, 3}.

    ``beta`` (kernel width) and ``lam`` (regularisation λ) act in the normalised frame when
    ``normalize`` (shared frame: the source's centroid and RMS radius), otherwise in input
    units. ``sigma2`` overrides the initial variance (normalised-frame units²). ``tolerance``
    applies to ``|Δσ²|`` in the working frame (``criterion="sigma2"``) or to the relative
    change of the negative log-likelihood (``"likelihood"``). See the module docstring for
    ``method``. Fast-path knobs: ``max_rank``, ``rank_tolerance``, ``landmarks`` (the low-rank
    G, see :func:`lowrank_kernel`); ``coarse_above``/``coarse_points`` (when ``M·N`` exceeds
    ``coarse_above``, the large-σ iterations run on ``coarse_points``-point farthest-point
    subsets first; ``result.coarse_iterations`` counts them, ``result.iterations`` the
    full-resolution ones). ``blas_threads`` caps OpenBLAS's threads during the call (``None``:
    leave them as they are); see :class:`_BlasThreads`.
    """
    with blas_thread_limit(blas_threads):
        return _nonrigid_cpd(source, target, beta, lam, w, max_iterations, tolerance,
                             normalize, method, sigma2, criterion, max_rank, rank_tolerance,
                             landmarks, coarse_above, coarse_points, progress)


def _nonrigid_cpd(source, target, beta, lam, w, max_iterations, tolerance, normalize,
                  method, sigma2, criterion, max_rank, rank_tolerance, landmarks,
                  coarse_above, coarse_points, progress) -> NonrigidResult:
    t0 = time.perf_counter()
    Y_in, X_in = _check_pair(source, target)
    beta = _positive(beta, "beta")
    lam = _positive(lam, "lam")
    _check_common(w, max_iterations, tolerance, method, criterion)
    if criterion == "objective":
        raise InvalidInputError("non-rigid CPD stops on 'sigma2' or 'likelihood'")
    if sigma2 is not None:
        sigma2 = _positive(sigma2, "sigma2")
    M, D = Y_in.shape
    N = X_in.shape[0]
    method = _choose_method(method, M, N)
    cfg = _EMConfig(lam=lam, w=float(w), max_iterations=int(max_iterations),
                    tolerance=float(tolerance), criterion=criterion)

    center, scale = _frame(Y_in, normalize)
    Y = (Y_in - center) / scale
    X = (X_in - center) / scale
    s2 = _initial_sigma2(X, Y) if sigma2 is None else sigma2
    bar = _progress_bar(progress, max_iterations, "CPD")
    coarse_iterations = 0
    if method == "dense":
        kernel = _Kernel(G=gaussian_kernel(Y, Y, beta))
        trunc = None
        TY = Y.copy()
    else:
        lr = dict(max_rank=int(max_rank), rank_tolerance=float(rank_tolerance),
                  landmarks=int(landmarks))
        kernel = _Kernel.lowrank(Y, beta, **lr)
        trunc = _Truncator(X)
        TY = Y.copy()
        if M * N > coarse_above and min(M, N) > 2 * coarse_points:
            TY, s2, coarse_iterations = _coarse_stage(Y, X, trunc, s2, beta, cfg, lr,
                                                      int(coarse_points))
    TY, W, s2, iteration, diff = _em_nonrigid(Y, X, TY, kernel, trunc, s2, cfg, bar)
    if bar is not None:
        bar.close()
    if iteration == 0 and coarse_iterations:
        # no full-resolution step was taken: weights that reproduce the coarse field
        W = kernel.Q @ ((kernel.Q.T @ (TY - Y)) / kernel.ev[:, None])
    if kernel.Q is not None:
        # Project W onto span(Q): then the exact kernel reproduces the low-rank deformation,
        # G Q Qᵀ W ≈ Q Λ Qᵀ W, so warp(source) == deformed up to the truncated spectrum.
        W = kernel.Q @ (kernel.Q.T @ W)
    deformed = center + scale * TY
    return NonrigidResult(
        weights=_readonly(W),
        deformed=_readonly(deformed),
        sigma2=float(s2 * scale * scale),
        iterations=iteration,
        seconds=time.perf_counter() - t0,
        beta=beta,
        center=_readonly(center),
        scale=float(scale),
        control=_readonly(Y),
        method=method,
        rank=kernel.rank,
        converged=bool(diff <= tolerance),
        coarse_iterations=coarse_iterations,
    )


@dataclass(frozen=True)
class _EMConfig:
    lam: float
    w: float
    max_iterations: int
    tolerance: float
    criterion: str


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


def _em_nonrigid(Y: np.ndarray, X: np.ndarray, TY: np.ndarray, kernel: _Kernel,
                 trunc: _Truncator | None, s2: float, cfg: _EMConfig, bar=None,
                 switch=None) -> tuple[np.ndarray, np.ndarray, float, int, float]:
    """EM iterations from centroids ``TY (M, D)`` and variance ``s2``.

    Returns ``(TY, W, σ², iterations, last change)``. ``switch(TY, W, σ²) -> bool`` ends the run
    early (used by the coarse stage).
    """
    M, D = Y.shape
    N = X.shape[0]
    W = np.zeros((M, D))
    xx = np.sum(X * X, axis=1)
    floor = _sigma2_floor(cfg.tolerance)
    diff = math.inf
    nll_prev = math.inf
    iteration = 0
    while iteration < cfg.max_iterations and diff > cfg.tolerance:
        st = _estep(TY, X, s2, cfg.w, trunc)
        if not st.Np > 0:  # every posterior underflowed: nothing left to fit
            break
        W = kernel.solve(st.P1, st.PX - st.P1[:, None] * Y, cfg.lam * s2)
        GW = kernel.apply(W)
        TY = Y + GW
        new = (st.Pt1 @ xx - 2.0 * np.sum(TY * st.PX) + st.P1 @ np.sum(TY * TY, axis=1)) / (
            st.Np * D
        )
        if not new > 0 or not math.isfinite(new):
            new = floor
        if cfg.criterion == "sigma2":
            diff = abs(new - s2)
        else:
            # Myronenko's objective at the E-step's σ², plus the smoothness term λ/2 tr(WᵀGW)
            nll = -st.log_den + 0.5 * N * D * math.log(s2) + 0.5 * cfg.lam * float(np.sum(W * GW))
            diff = abs(nll - nll_prev) / max(abs(nll), 1e-300)
            nll_prev = nll
        s2 = float(new)
        iteration += 1
        if bar is not None:
            bar.update(1)
            bar.set_postfix(sigma2=f"{s2:.3g}", estep=st.mode)
        if switch is not None and switch(TY, W, s2):
            break
    return TY, W, s2, iteration, diff


def _coarse_stage(Y: np.ndarray, X: np.ndarray, trunc: _Truncator, s2: float, beta: float,
                  cfg: _EMConfig, lowrank_options: dict, points: int
                  ) -> tuple[np.ndarray, float, int]:
    """Large-σ iterations on farthest-point subsets of both clouds (fast path, large M·N).

    While σ is large every target interacts with every source, so the full E-step is O(M N)
    however it is truncated; on farthest-point subsets it is cheap and, σ being large
    compared with their spacing, describes the same smooth mixture. The coarse deformation
    field (defined everywhere) then moves all sources, and the full-resolution iterations go on
    from there with the coarse σ², once the truncated E-step has few enough pairs (or the
    coarse run has converged). Returns ``(TY (M, D), σ², coarse iterations)``.
    """
    M = Y.shape[0]
    ys = farthest_point_indices(Y, points, start=0)
    xs = farthest_point_indices(X, points, start=0)
    Yc = Y[ys]
    kernel = _Kernel.lowrank(Yc, beta, **lowrank_options)
    budget = min(_TRUNCATION_FRACTION * M * X.shape[0], _SWITCH_PAIRS)
    probe = np.linspace(0, M - 1, num=min(M, 128)).astype(np.intp)
    G_probe = gaussian_kernel(Y[probe], Yc, beta)  # (128, m): moves the probe sources

    def switch(TYc: np.ndarray, Wc: np.ndarray, s2c: float) -> bool:
        ty_probe = Y[probe] + G_probe @ Wc
        counts = trunc.tree.query_ball_point(ty_probe, _truncation_radius(s2c),
                                             return_length=True)
        return float(np.mean(counts)) * M <= budget

    _, Wc, s2, iterations, _ = _em_nonrigid(Yc, X[xs], Yc.copy(), kernel, None, s2, cfg,
                                            switch=switch)
    TY = Y + _kernel_apply(Y, Yc, beta, Wc)
    return TY, s2, iterations


def _woodbury_solve(Q: np.ndarray, ev: np.ndarray, P1: np.ndarray, B: np.ndarray,
                    reg: float) -> np.ndarray:
    """Solve ``(d(P1) Q Λ Qᵀ + reg·I) W = B`` ``(M, D)`` by the Woodbury identity, O(M K²).

    ``W = (B - d(P1) Q (reg Λ⁻¹ + Qᵀ d(P1) Q)⁻¹ Qᵀ B) / reg``; the inner matrix is SPD.
    """
    PQ = P1[:, None] * Q
    inner = Q.T @ PQ
    inner.flat[:: inner.shape[0] + 1] += reg / ev
    rhs = Q.T @ B
    try:
        sol = cho_solve(cho_factor(inner, check_finite=False), rhs, check_finite=False)
    except np.linalg.LinAlgError:  # numerically semi-definite: fall back to LU
        sol = np.linalg.solve(inner, rhs)
    return (B - PQ @ sol) / reg


# ----------------------------------------------------------------------------- rigid


def rigid_cpd(
    source: np.ndarray,
    target: np.ndarray,
    *,
    scale: bool = True,
    w: float = 0.0,
    max_iterations: int = 100,
    tolerance: float = 1e-5,
    normalize: bool = True,
    method: Method = "auto",
    criterion: Criterion = "objective",
    blas_threads: int | None = 1,
    progress: bool = False,
) -> RigidResult:
    """Rigid CPD (Myronenko & Song 2010, Fig. 2): ``target ≈ s R source + t``.

    ``source (M, D)``, ``target (N, D)``, D ∈ {2, 3}; ``scale=False`` fixes ``s = 1``. Works in
    the source's normalised frame (so ``tolerance`` on ``|Δσ²|`` is unit-free) and reports
    ``R``, ``t``, ``s``, ``σ²`` and the transformed source in input units. ``method="fast"``
    (or ``"auto"`` at size) truncates the E-step once σ is small.

    Stopping rule ``criterion="objective"`` (default, as pycpd): the absolute change of the EM
    objective ``Q = (Σ p|x - T(y)|²)/2σ² + Np·D/2·log σ²`` ≤ ``tolerance``. ``|Δσ²|`` alone
    would stop early when an outlier-free start first shrinks the scale (σ² stalls while the
    scale recovers). ``blas_threads`` as in :func:`nonrigid_cpd`.
    """
    with blas_thread_limit(blas_threads):
        return _rigid_cpd(source, target, scale, w, max_iterations, tolerance, normalize,
                          method, criterion, progress)


def _rigid_cpd(source, target, scale, w, max_iterations, tolerance, normalize, method,
               criterion, progress) -> RigidResult:
    t0 = time.perf_counter()
    Y_in, X_in = _check_pair(source, target)
    _check_common(w, max_iterations, tolerance, method, criterion)
    M, D = Y_in.shape
    N = X_in.shape[0]
    w = float(w)
    method = _choose_method(method, M, N)
    center, k = _frame(Y_in, normalize)
    Y = (Y_in - center) / k
    X = (X_in - center) / k
    x_tree = _Truncator(X) if method == "fast" else None

    R = np.eye(D)
    t = np.zeros(D)
    s = 1.0
    TY = Y.copy()
    s2 = _initial_sigma2(X, Y)
    floor = _sigma2_floor(tolerance)
    diff = math.inf
    nll_prev = math.inf
    iteration = 0
    bar = _progress_bar(progress, max_iterations, "rigid CPD")
    while iteration < max_iterations and diff > tolerance:
        st = _estep(TY, X, s2, w, x_tree)
        if not st.Np > 0:
            break
        mu_x = st.Pt1 @ X / st.Np
        mu_y = st.P1 @ Y / st.Np
        # A = X̂ᵀ Pᵀ Ŷ, from the statistics without forming P.
        A = st.PX.T @ Y - st.Np * np.outer(mu_x, mu_y)
        U, _, Vt = np.linalg.svd(A)
        C = np.ones(D)
        C[-1] = np.sign(np.linalg.det(U @ Vt)) or 1.0
        R = (U * C) @ Vt
        Yh = Y - mu_y
        yPy = float(st.P1 @ np.sum(Yh * Yh, axis=1))
        Xh = X - mu_x
        xPx = float(st.Pt1 @ np.sum(Xh * Xh, axis=1))
        trAR = float(np.sum(A * R))
        if scale:
            s = trAR / yPy if yPy > 0 else 1.0
        t = mu_x - s * R @ mu_y
        TY = s * Y @ R.T + t
        new = (xPx - 2.0 * s * trAR + s * s * yPy) / (st.Np * D)
        if not new > 0 or not math.isfinite(new):
            new = floor
        if criterion == "objective":
            q = (xPx - 2.0 * s * trAR + s * s * yPy) / (2.0 * s2) + 0.5 * D * st.Np * math.log(s2)
            diff = abs(q - nll_prev)
            nll_prev = q
        elif criterion == "sigma2":
            diff = abs(new - s2)
        else:
            nll = -st.log_den + 0.5 * N * D * math.log(s2)
            diff = abs(nll - nll_prev) / max(abs(nll), 1e-300)
            nll_prev = nll
        s2 = float(new)
        iteration += 1
        if bar is not None:
            bar.update(1)
            bar.set_postfix(sigma2=f"{s2:.3g}")
    if bar is not None:
        bar.close()

    # Back to input units: x_t = s R x_s + (center + k t - s R center).
    t_in = center + k * t - s * R @ center
    return RigidResult(
        rotation=_readonly(R),
        translation=_readonly(t_in),
        scale=float(s),
        sigma2=float(s2 * k * k),
        iterations=iteration,
        transformed=_readonly(center + k * TY),
        seconds=time.perf_counter() - t0,
        converged=bool(diff <= tolerance),
    )


# ----------------------------------------------------------------------------- helpers


def mean_nn_error(a: np.ndarray, b: np.ndarray) -> float:
    """Mean Euclidean distance from each point of ``a (K, D)`` to its nearest in ``b (L, D)``."""
    d, _ = cKDTree(np.asarray(b, dtype=np.float64)).query(np.asarray(a, dtype=np.float64))
    return float(np.mean(d))


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype=np.float64)
    a.setflags(write=False)
    return a


def _progress_bar(enabled: bool, total: int, desc: str):  # noqa: ANN202 - tqdm or None
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, leave=False)

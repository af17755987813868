"""The E-step of CPD (:mod:`shapespace.core.registration.cpd`): posteriors of target points under
the GMM of transformed source points, as sufficient statistics, exact (dense, in cache-sized
blocks) or truncated to the pairs within a few σ (k-d tree pairs, a sparse P); plus the
initial and floor σ². Internal to the ``cpd*`` modules."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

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
        from scipy.spatial import cKDTree  # here: the accelerated path never needs SciPy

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
        from scipy.spatial import cKDTree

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


# ----------------------------------------------------------------------------- tiled E-step
# The accelerated path (``method="accel"``): both clouds sorted along a Z-order curve and cut
# into tiles; a target tile meets only the source tiles whose bounding boxes come within the
# truncation radius, in one dense float32 block (a GEMM of augmented coordinates and exp()).
# While σ is large that is the whole dense E-step at float32 speed; once it is small, only the
# nearby tiles, with no per-pair index lists.

#: Targets per tile (a block of columns) and sources per tile (the unit of pruning).
_TILE_X = 64
_TILE_Y = 32
#: Elements of one float32 block ``S × columns``: 2²⁰ floats = 4 MiB.
_TILE_BLOCK = 1 << 20
#: Target tiles are split into this many groups, each summing its own statistics, then added in
#: a fixed order: the result is the same whatever the number of threads that run the groups.
_GROUPS = 8
#: Columns whose largest exponent is below this get it subtracted before exp() (float32
#: underflows near -87).
_LOW_EXPONENT = -40.0
_EXP_FLOOR32 = -80.0


def morton_order(points: np.ndarray, bits: int = 10) -> np.ndarray:
    """Permutation ``(K,)`` sorting ``points (K, D)`` along a Z-order curve, ``bits`` per axis.

    Consecutive points of the sorted cloud are near each other, so consecutive runs make
    compact tiles. Deterministic (stable sort).
    """
    P = np.asarray(points, dtype=np.float64)
    K, D = P.shape
    lo = P.min(axis=0)
    span = max(float((P.max(axis=0) - lo).max()), 1e-300)
    q = np.minimum(((P - lo) * ((1 << bits) / span)).astype(np.int64), (1 << bits) - 1)
    code = np.zeros(K, dtype=np.int64)
    for b in range(bits):
        for d in range(D):
            code |= ((q[:, d] >> b) & 1) << (b * D + d)
    return np.argsort(code, kind="stable")


def _tile_boxes(P: np.ndarray, starts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bounding boxes ``(T, D)`` lo and hi of the runs of ``P`` beginning at ``starts``."""
    return np.minimum.reduceat(P, starts, axis=0), np.maximum.reduceat(P, starts, axis=0)


class TiledEStep:
    """E-step of the accelerated path for a fixed target ``X (N, D)`` in Z-order.

    Call with sources ``TY (M, D)`` (also in Z-order, fixed for the run), ``σ²`` and the outlier
    constant; ``run(fn, items)`` maps a function over work items (serially, or on threads).
    Statistics are float64; the Gaussian blocks float32, in coordinates relative to each
    target tile's centre (so the exponent's rounding is ~1e-7 of ``|x - y|²/2σ²``, not of
    ``|x|²/2σ²``).
    """

    def __init__(self, X: np.ndarray, M: int, run: Callable | None = None) -> None:
        self.X = np.ascontiguousarray(X, dtype=np.float64)
        self.N, self.D = X.shape
        self.M = M
        self.run = run or (lambda fn, items: [fn(i) for i in items])
        self.x_starts = np.arange(0, self.N, _TILE_X)
        self.x_ends = np.append(self.x_starts[1:], self.N)
        self.x_lo, self.x_hi = _tile_boxes(self.X, self.x_starts)
        self.x_center = 0.5 * (self.x_lo + self.x_hi)
        self.y_starts = np.arange(0, M, _TILE_Y)
        self.xx = np.sum(self.X * self.X, axis=1)
        n_tiles = self.x_starts.size
        bounds = np.linspace(0, n_tiles, num=min(_GROUPS, n_tiles) + 1).astype(np.intp)
        self.groups = [range(bounds[g], bounds[g + 1]) for g in range(bounds.size - 1)]
        self.last_fraction = 1.0  # fraction of the M·N entries the last call evaluated

    def kept_tiles(self, TY: np.ndarray, radius: float) -> np.ndarray:
        """Boolean ``(source tiles, target tiles)``: the pairs of tiles to evaluate.

        A pair is kept when its boxes come within ``radius`` of the target tile's nearest
        source box plus ``radius`` (``radius`` itself where the boxes overlap), so a target
        far from every source still meets its nearest ones, as in the dense E-step.
        """
        y_lo, y_hi = _tile_boxes(TY, self.y_starts)
        gap = np.maximum(self.x_lo[None, :, :] - y_hi[:, None, :],
                         y_lo[:, None, :] - self.x_hi[None, :, :])
        np.maximum(gap, 0.0, out=gap)
        d = np.sqrt(np.einsum("ijk,ijk->ij", gap, gap))
        return d <= d.min(axis=0, keepdims=True) + radius

    def __call__(self, TY: np.ndarray, sigma2: float, c: float,
                 radius: float | None = None) -> _EStats:
        M, D = TY.shape
        r = _truncation_radius(sigma2) if radius is None else radius
        keep = self.kept_tiles(TY, r)
        # gathering costs about what it saves when over half of the rows are kept
        all_rows = keep.mean(axis=0) > 0.5
        y_sizes = np.diff(np.append(self.y_starts, M))
        self.last_fraction = float((y_sizes @ keep) @ (self.x_ends - self.x_starts)) / (
            M * self.N)
        a = 1.0 / sigma2
        Pt1 = np.empty(self.N)
        lane = np.arange(_TILE_Y)

        def group(tiles: range) -> tuple[np.ndarray, np.ndarray, float]:
            P1 = np.zeros(M)
            PX = np.zeros((M, D))
            log_den = 0.0
            for j in tiles:
                s, e = int(self.x_starts[j]), int(self.x_ends[j])
                if all_rows[j]:
                    idx = None
                    yg = TY - self.x_center[j]
                else:
                    idx = (self.y_starts[np.flatnonzero(keep[:, j])][:, None] + lane).ravel()
                    if idx[-1] >= M:
                        idx = idx[idx < M]
                    yg = TY[idx] - self.x_center[j]
                log_den += self._tile(yg, idx, s, e, j, a, c, Pt1, P1, PX)
            return P1, PX, log_den

        parts = self.run(group, self.groups)
        P1 = parts[0][0]
        PX = parts[0][1]
        log_den = parts[0][2]
        for p in parts[1:]:
            P1 += p[0]
            PX += p[1]
            log_den += p[2]
        return _EStats(P1, Pt1, PX, float(P1.sum()), float(log_den), "tiled")

    def _tile(self, yg: np.ndarray, idx: np.ndarray | None, s: int, e: int, j: int, a: float,
              c: float, Pt1: np.ndarray, P1: np.ndarray, PX: np.ndarray) -> float:
        """One target tile ``[s, e)`` against the sources ``yg (S, D)`` (tile-centred)."""
        S, D = yg.shape
        xs = self.X[s:e] - self.x_center[j]  # (T, D), tile-centred
        Ya = np.empty((S, D + 2), dtype=np.float32)
        Ya[:, :D] = yg * a
        Ya[:, D] = -0.5 * a * np.einsum("ij,ij->i", yg, yg)
        Ya[:, D + 1] = 1.0
        Xa = np.empty((e - s, D + 2), dtype=np.float32)
        Xa[:, :D] = xs
        Xa[:, D] = 1.0
        Xa[:, D + 1] = -0.5 * a * np.einsum("ij,ij->i", xs, xs)
        acc = np.zeros((S, D + 1))
        ones = np.ones(S, dtype=np.float32)
        log_den = 0.0
        step = max(16, _TILE_BLOCK // max(S, 1))
        for cs in range(0, e - s, step):
            ce = min(e - s, cs + step)
            K = Ya @ Xa[cs:ce].T  # (S, cols): -|x - y|²/2σ²
            # A target far from every source it meets (all exponents below -40) would underflow
            # in float32: take its largest exponent out (exact: it cancels in p).
            mx = K.max(axis=0)
            low = np.flatnonzero(mx < _LOW_EXPONENT)
            shift = np.zeros(ce - cs)
            if low.size:
                shift[low] = mx[low]
                K[:, low] -= mx[low]
            # exp() of float32 below -87 gives subnormals, and every later product on those
            # runs ~50x slower: clamp (e^-80 ≈ 2e-35, against a column maximum ≥ e^-40)
            np.maximum(K, _EXP_FLOOR32, out=K)
            np.exp(K, out=K)
            # float32 sum (a GEMV): ~1e-6 relative, 6x faster than a float64 reduction
            den = (ones @ K).astype(np.float64)
            with np.errstate(over="ignore"):
                cd = c * np.exp(-shift) if c else 0.0
            tot = den + cd
            log_den += float(np.sum(np.log(tot) + shift))
            inv = 1.0 / tot
            Pt1[s + cs:s + ce] = den * inv
            rhs = np.empty((ce - cs, D + 1), dtype=np.float32)
            rhs[:, 0] = inv
            rhs[:, 1:] = xs[cs:ce] * inv[:, None]
            acc += K @ rhs
        # back from tile-centred coordinates: Σ p x = Σ p (x - c_j) + c_j Σ p
        acc[:, 1:] += acc[:, :1] * self.x_center[j]
        if idx is None:
            P1 += acc[:, 0]
            PX += acc[:, 1:]
        else:
            P1[idx] += acc[:, 0]
            PX[idx] += acc[:, 1:]
        return log_den

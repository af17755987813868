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

Modules: this one is the public API and the non-rigid EM loop; :mod:`~shapespace.core.cpd_rigid`
the rigid one; :mod:`~shapespace.core.cpd_estep` the E-steps; :mod:`~shapespace.core.cpd_kernel`
the kernel and M-step solves; :mod:`~shapespace.core.cpd_common` checks and shared helpers.
Every public name stays importable from here.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree
from shapespace.core.cpd_common import (
    AUTO_FAST_POINTS,
    Criterion,
    Method,
    _as_cloud,
    _check_common,
    _check_pair,
    _choose_method,
    _frame,
    _positive,
    _progress_bar,
    _readonly,
    blas_thread_limit,
)
from shapespace.core.cpd_estep import (
    _TRUNCATION_FRACTION,
    _estep,
    _initial_sigma2,
    _sigma2_floor,
    _truncation_radius,
    _Truncator,
)
from shapespace.core.cpd_kernel import _Kernel, _kernel_apply, gaussian_kernel, lowrank_kernel
from shapespace.core.cpd_rigid import RigidResult, rigid_cpd
from shapespace.core.errors import InvalidInputError
from shapespace.core.sampling import farthest_point_indices

__all__ = [
    "AUTO_FAST_POINTS", "Criterion", "Method", "NonrigidResult", "RigidResult",
    "blas_thread_limit", "gaussian_kernel", "lowrank_kernel", "mean_nn_error", "nonrigid_cpd",
    "rigid_cpd",
]
#: Fast path with a coarse start (M·N > coarse_above): go to full resolution once the
#: truncated E-step needs at most this many pairs.
_SWITCH_PAIRS = 4.0e6


# ----------------------------------------------------------------------------- results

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


# ----------------------------------------------------------------------------- non-rigid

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


# ----------------------------------------------------------------------------- helpers


def mean_nn_error(a: np.ndarray, b: np.ndarray) -> float:
    """Mean Euclidean distance from each point of ``a (K, D)`` to its nearest in ``b (L, D)``."""
    d, _ = cKDTree(np.asarray(b, dtype=np.float64)).query(np.asarray(a, dtype=np.float64))
    return float(np.mean(d))

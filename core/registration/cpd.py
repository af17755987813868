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

- ``method="accel"``: both clouds sorted along a Z-order curve and cut into tiles; the E-step
  evaluates, per target tile, one float32 block against the source tiles whose boxes come
  within the truncation radius (all of them while σ is large), in tile-centred coordinates;
  a rank-≤100 Nyström kernel on 300 farthest-point landmarks and the Woodbury M-step;
  above ``M·N = 10⁸`` a coarse start on strided Z-order subsets. ``threads`` runs the
  E-step's tile groups and the M-step's Gram chunks in parallel; the work split is fixed,
  so the result does not depend on the thread count. No SciPy import.

``method="auto"`` picks ``"fast"`` above :data:`AUTO_FAST_POINTS` points (training uses it;
``"accel"`` is opt-in, so the shipped models stay as they are). Everything but the accelerated
E-step runs in float64. Stopping rule (``criterion="sigma2"``, as pycpd): stop when
``|σ²_k - σ²_{k-1}| ≤ tolerance`` or after ``max_iterations``; ``criterion="likelihood"``
uses Myronenko's relative change of the negative log-likelihood instead.

Modules: this one is the public API and the non-rigid EM loop;
:mod:`~shapespace.core.registration.rigid`
the rigid one; :mod:`~shapespace.core.registration.estep` the E-steps;
:mod:`~shapespace.core.registration.kernel`
the kernel and M-step solves; :mod:`~shapespace.core.registration.common` checks and shared helpers.
Every public name stays importable from here.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from shapespace.core.data.sampling import farthest_point_indices
from shapespace.core.errors import InvalidInputError
from shapespace.core.registration.common import (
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
    resolve_threads,
    thread_runner,
)
from shapespace.core.registration.estep import (
    _TRUNCATION_FRACTION,
    TiledEStep,
    _estep,
    _initial_sigma2,
    _outlier_constant,
    _sigma2_floor,
    _truncation_radius,
    _Truncator,
    morton_order,
)
from shapespace.core.registration.kernel import (
    LowRankSolver,
    _gauss_gemm,
    _Kernel,
    _kernel_apply,
    gaussian_kernel,
    lowrank_kernel,
    nystrom_eigen,
)
from shapespace.core.registration.rigid import RigidResult, rigid_cpd

__all__ = [
    "ACCEL_DEFAULTS", "AUTO_FAST_POINTS", "FAST_DEFAULTS", "Criterion", "Method",
    "NonrigidResult", "RigidResult",
    "blas_thread_limit", "gaussian_kernel", "lowrank_kernel", "mean_nn_error", "nonrigid_cpd",
    "rigid_cpd",
]
#: Knobs of ``method="fast"`` (the path ``"auto"`` takes above AUTO_FAST_POINTS, which
#: training uses: keep these to keep the shipped models).
FAST_DEFAULTS = dict(max_rank=400, rank_tolerance=1e-11, landmarks=1000, coarse_above=3.0e7,
                     coarse_points=2000)
#: Knobs of ``method="accel"``: rank 100 gave the same NN error as rank 207 (mug pairs,
#: 2000 points); the coarse start above 10⁸ pairs.
ACCEL_DEFAULTS = dict(max_rank=100, rank_tolerance=1e-8, landmarks=300, coarse_above=1.0e8,
                      coarse_points=2000)
#: Accelerated coarse start: go to full resolution once the tiled E-step evaluates at most this
#: many entries (est. from the coarse clouds' tiles).
_ACCEL_SWITCH_ENTRIES = 3.0e7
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

# by default the accelerated path uses every core only above this many point pairs
# (benchmarks/results/cpd.md: 2 threads 0.47 s vs 1 thread 0.36 s at 1000 x 1000,
# 0.94 vs 0.79 s at 2000 x 2000, 1.83 vs 2.02 s at 4000 x 4000)
PARALLEL_PAIRS = 12e6


def _pairs(source: object, target: object) -> float:
    try:
        return float(len(source)) * float(len(target))  # type: ignore[arg-type]
    except TypeError:  # not sized: validated (and refused) later
        return 0.0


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
    max_rank: int | None = None,
    rank_tolerance: float | None = None,
    landmarks: int | None = None,
    coarse_above: float | None = None,
    coarse_points: int | None = None,
    blas_threads: int | None = 1,
    threads: int | None = None,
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
    full-resolution ones). Their defaults (``None``) depend on the path: see
    :data:`FAST_DEFAULTS` and :data:`ACCEL_DEFAULTS`. ``blas_threads`` caps OpenBLAS's threads
    during the call (``None``: leave them as they are); see :func:`blas_thread_limit`.
    ``threads`` (``method="accel"`` only; ``None``: every core this process may use, above
    ``PARALLEL_PAIRS`` point pairs, else one) runs the
    E-step and the M-step's Gram matrix on that many threads; the result does not depend on it.
    """
    knobs = ACCEL_DEFAULTS if method == "accel" else FAST_DEFAULTS
    given = dict(max_rank=max_rank, rank_tolerance=rank_tolerance, landmarks=landmarks,
                 coarse_above=coarse_above, coarse_points=coarse_points)
    knobs = {k: (knobs[k] if v is None else v) for k, v in given.items()}
    n_threads = resolve_threads(threads)
    if threads is None and _pairs(source, target) < PARALLEL_PAIRS:
        n_threads = 1  # measured: below ~4000 x 4000 a second thread costs more than it gives
    with blas_thread_limit(1 if method == "accel" else blas_threads):
        return _nonrigid_cpd(source, target, beta, lam, w, max_iterations, tolerance,
                             normalize, method, sigma2, criterion, knobs["max_rank"],
                             knobs["rank_tolerance"], knobs["landmarks"],
                             knobs["coarse_above"], knobs["coarse_points"], progress,
                             n_threads)


def _nonrigid_cpd(source, target, beta, lam, w, max_iterations, tolerance, normalize,
                  method, sigma2, criterion, max_rank, rank_tolerance, landmarks,
                  coarse_above, coarse_points, progress, threads=1) -> NonrigidResult:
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
    if method == "accel":
        TY, W, s2, iteration, diff, rank, coarse_iterations = _accel(
            Y, X, s2, beta, cfg, threads, int(max_rank), float(rank_tolerance), int(landmarks),
            float(coarse_above), int(coarse_points), bar)
        return NonrigidResult(
            weights=_readonly(W), deformed=_readonly(center + scale * TY),
            sigma2=float(s2 * scale * scale), iterations=iteration,
            seconds=time.perf_counter() - t0, beta=beta, center=_readonly(center),
            scale=float(scale), control=_readonly(Y), method=method, rank=rank,
            converged=bool(diff <= tolerance), coarse_iterations=coarse_iterations,
        )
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


def _em_nonrigid(Y: np.ndarray, X: np.ndarray, TY: np.ndarray, kernel: _Kernel | LowRankSolver,
                 trunc: _Truncator | None, s2: float, cfg: _EMConfig, bar=None,
                 switch=None, estep=None) -> tuple[np.ndarray, np.ndarray, float, int, float]:
    """EM iterations from centroids ``TY (M, D)`` and variance ``s2``.

    Returns ``(TY, W, σ², iterations, last change)``. ``switch(TY, W, σ²) -> bool`` ends the run
    early (used by the coarse stage). ``estep(TY, σ²) -> _EStats`` replaces the default
    (:func:`_estep` with ``trunc``); its ``Pt1`` follows the order of ``X``.
    """
    if estep is None:
        def estep(TY_: np.ndarray, s2_: float):
            return _estep(TY_, X, s2_, cfg.w, trunc)

    M, D = Y.shape
    N = X.shape[0]
    W = np.zeros((M, D))
    xx = np.sum(X * X, axis=1)
    floor = _sigma2_floor(cfg.tolerance)
    diff = math.inf
    nll_prev = math.inf
    iteration = 0
    while iteration < cfg.max_iterations and diff > cfg.tolerance:
        st = estep(TY, s2)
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


# ----------------------------------------------------------------------------- accelerated

def _accel(Y: np.ndarray, X: np.ndarray, s2: float, beta: float, cfg: _EMConfig, threads: int,
           max_rank: int, rank_tolerance: float, landmarks: int, coarse_above: float,
           coarse_points: int, bar):
    """``method="accel"``: both clouds in Z-order, a rank-``max_rank`` Nyström kernel, the tiled
    float32 E-step, optionally a coarse start on strided Z-order subsets.

    Returns ``(TY, W, σ², iterations, last change, rank, coarse iterations)`` in the input order.
    """
    M, D = Y.shape
    N = X.shape[0]
    py, px = morton_order(Y), morton_order(X)
    Ys, Xs = Y[py], X[px]
    coarse_iterations = 0
    with thread_runner(threads) as run:
        solver = _accel_solver(Ys, beta, landmarks, max_rank, rank_tolerance, run)
        TY = Ys.copy()
        if M * N > coarse_above and min(M, N) > 2 * coarse_points:
            TY, s2, coarse_iterations = _accel_coarse(Ys, Xs, s2, beta, cfg, landmarks, max_rank,
                                                      rank_tolerance, coarse_points, run)
        tiled = TiledEStep(Xs, M, run)

        def estep(TY_: np.ndarray, s2_: float):
            return tiled(TY_, s2_, _outlier_constant(s2_, cfg.w, D, M, N))

        TY, W, s2, iteration, diff = _em_nonrigid(Ys, Xs, TY, solver, None, s2, cfg, bar,
                                                  estep=estep)
    if bar is not None:
        bar.close()
    Q = solver.Q
    if iteration == 0:  # no full-resolution step: weights that reproduce the coarse field
        W = Q @ ((Q.T @ (TY - Ys)) / solver.ev[:, None])
    W = Q @ (Q.T @ W)  # in span(Q): the exact kernel then reproduces the deformation
    inv = np.empty_like(py)
    inv[py] = np.arange(M)
    return TY[inv], W[inv], s2, iteration, diff, solver.rank, coarse_iterations


def _accel_solver(Y: np.ndarray, beta: float, landmarks: int, max_rank: int,
                  rank_tolerance: float, run) -> LowRankSolver:
    L = farthest_point_indices(Y, min(landmarks, Y.shape[0]), start=0)
    Q, ev = nystrom_eigen(Y, beta, L, max_rank, rank_tolerance)
    return LowRankSolver(Q=Q, ev=ev, run=run)


def _accel_coarse(Ys: np.ndarray, Xs: np.ndarray, s2: float, beta: float, cfg: _EMConfig,
                  landmarks: int, max_rank: int, rank_tolerance: float, points: int, run
                  ) -> tuple[np.ndarray, float, int]:
    """Large-σ iterations on every k-th point of the Z-ordered clouds (an even subset), until the
    full-resolution tiled E-step would evaluate at most ``_ACCEL_SWITCH_ENTRIES`` entries (as in
    :func:`_coarse_stage`). Returns ``(TY (M, D), σ², coarse iterations)``."""
    M, D = Ys.shape
    N = Xs.shape[0]
    step_y = -(-M // points)
    Yc = Ys[::step_y]
    Xc = Xs[:: -(-N // points)]
    solver = _accel_solver(Yc, beta, landmarks, max_rank, rank_tolerance, run)
    tiled = TiledEStep(Xc, Yc.shape[0], run)

    def estep(TY_: np.ndarray, s2_: float):
        return tiled(TY_, s2_, _outlier_constant(s2_, cfg.w, D, TY_.shape[0], Xc.shape[0]))

    full = TiledEStep(Xs, M)
    up = np.arange(M) // step_y  # each source's coarse representative along the Z-order

    def switch(TYc: np.ndarray, Wc: np.ndarray, s2c: float) -> bool:
        # full-resolution tiles, sources placed at their coarse representatives
        keep = full.kept_tiles(TYc[up], _truncation_radius(s2c))
        return float(keep.mean()) * M * N <= _ACCEL_SWITCH_ENTRIES

    _, Wc, s2, iterations, _ = _em_nonrigid(Yc, Xc, Yc.copy(), solver, None, s2, cfg,
                                            switch=switch, estep=estep)
    TY = Ys.copy()
    step = max(1, (1 << 22) // Yc.shape[0])
    for s in range(0, M, step):
        TY[s:s + step] += _gauss_gemm(Ys[s:s + step], Yc, beta) @ Wc
    return TY, s2, iterations


# ----------------------------------------------------------------------------- helpers


def mean_nn_error(a: np.ndarray, b: np.ndarray) -> float:
    """Mean Euclidean distance from each point of ``a (K, D)`` to its nearest in ``b (L, D)``.

    Brute force in blocks (GEMM) up to ``K·L = 3·10⁷`` (no SciPy import: the CLI's cold start),
    a k-d tree above.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.shape[0] * b.shape[0] > 3.0e7:
        from scipy.spatial import cKDTree

        d, _ = cKDTree(b).query(a)
        return float(np.mean(d))
    o = b.mean(axis=0)  # centred: |a|² + |b|² - 2ab loses little to rounding
    a, b = a - o, b - o
    bb = np.einsum("ij,ij->i", b, b)
    total = 0.0
    step = max(1, (1 << 20) // max(1, b.shape[0]))
    for s in range(0, a.shape[0], step):
        blk = a[s:s + step]
        d2 = bb[None, :] - 2.0 * (blk @ b.T)
        best = d2.min(axis=1) + np.einsum("ij,ij->i", blk, blk)
        total += float(np.sqrt(np.maximum(best, 0.0)).sum())
    return total / a.shape[0]

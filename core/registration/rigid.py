"""Rigid CPD (Myronenko & Song 2010, Fig. 2), with optional scale; see
:mod:`shapespace.core.registration.cpd` for the algorithm's notation and :func:`rigid_cpd` for its
use."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from shapespace.core.registration.common import (
    Criterion,
    Method,
    _as_cloud,
    _check_common,
    _check_pair,
    _choose_method,
    _frame,
    _progress_bar,
    _readonly,
    blas_thread_limit,
)
from shapespace.core.registration.estep import _estep, _initial_sigma2, _sigma2_floor, _Truncator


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

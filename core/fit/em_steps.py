"""One EM iteration's closed forms for the fit (METHOD.md §3): E-step, pose, latent, σ².

Pure functions on the normalised frame (see ``core.fit.inference`` for the model and the energy):
the E-step's posterior or its sufficient statistics (:func:`e_step`, :func:`e_step_stats`),
the pose M-step (:func:`weighted_procrustes`), the latent M-step (:func:`solve_latent`) and
σ² (:func:`sigma2_from_stats`). The loops that iterate them are in ``core.fit.em``.
"""

from __future__ import annotations

import math

import numpy as np
from shapespace.core.transforms import axis_angle_to_matrix

SIGMA2_FLOOR = 1e-8  # normalised units² (RMS radius 1): far below any sensor noise


def squared_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(K, L)`` squared distances between the rows of ``a`` ``(K, 3)`` and ``b`` ``(L, 3)``."""
    return np.maximum(np.dot(augment_left(a), augment_right(b)), 0.0)


def augment_left(a: np.ndarray) -> np.ndarray:
    """``[a, |a|², 1]`` ``(K, 5)``: with :func:`augment_right` one matrix product gives all
    squared distances (one pass over the ``(K, L)`` array instead of three)."""
    return np.concatenate([a, (a * a).sum(1, keepdims=True), np.ones((len(a), 1))], axis=1)


def augment_right(b: np.ndarray) -> np.ndarray:
    """``[-2b, 1, |b|²]ᵀ`` ``(5, L)``, contiguous (a transposed view makes BLAS much slower)."""
    return np.ascontiguousarray(
        np.concatenate([-2.0 * b, np.ones((len(b), 1)), (b * b).sum(1, keepdims=True)], 1).T
    )


def e_step(
    T: np.ndarray,
    Y: np.ndarray,
    sigma2: float,
    w: float,
    energy: str = "cpd",
    Y_aug: np.ndarray | None = None,
) -> tuple[np.ndarray, float]:
    """Posterior ``P`` ``(M, N)`` and the data energy (negative log-likelihood, summed).

    ``T`` ``(M, 3)``: transformed deformed canonical; ``Y`` ``(N, 3)``: observed (``Y_aug``:
    its precomputed :func:`augment_right`). For ``"cpd"`` the mixture is
    ``p(y_n) = (1-w)/M Σ_m N(y_n; T_m, σ²) + w/N`` (CPD's uniform term, so the outlier constant
    is ``c = (2πσ²)^{3/2} w/(1-w) M/N``); for ``"paper"`` the roles swap:
    ``p(T_m) = (1-w)/N Σ_n N(T_m; y_n, σ²) + w/M``. With ``w > 0`` the denominator never
    vanishes (``c > 0``), so the plain exponentials are safe; with ``w = 0`` a log-sum-exp
    shift keeps far points finite.
    """
    axis = 0 if energy == "cpd" else 1
    if w > 0:
        P, c, K, L = _kernel(T, Y, sigma2, w, energy, Y_aug)
        den = P.sum(axis=axis, keepdims=True) + c
        P *= 1.0 / den
        return P, _nll(float(np.log(den).sum()), K, L, w, sigma2)
    M, N = len(T), len(Y)
    K, L = (M, N) if energy == "cpd" else (N, M)
    inv = -0.5 / sigma2
    d2 = np.dot(augment_left(T), augment_right(Y) if Y_aug is None else Y_aug)
    np.maximum(d2, 0.0, out=d2)
    dmin = d2.min(axis=axis, keepdims=True)
    d2 -= dmin
    np.multiply(d2, inv, out=d2)
    np.maximum(d2, -700.0, out=d2)
    P = np.exp(d2, out=d2)
    S = P.sum(axis=axis, keepdims=True)
    P *= 1.0 / S
    log_den = np.log(S) + dmin * inv
    return P, _nll(float(log_den.sum()), K, L, w, sigma2)


def _nll(sum_log_den: float, K: int, L: int, w: float, sigma2: float) -> float:
    """The data energy ``-Σ log p`` from ``Σ log den`` (den: the posterior's normaliser in
    units of the unnormalised kernel): ``-Σ log den - L·log((1-w)/K) + L·(3/2)log(2πσ²)``."""
    log_norm = 1.5 * math.log(2.0 * math.pi * sigma2)
    return float(-sum_log_den - L * math.log((1.0 - w) / K) + L * log_norm)


KERNEL_CUTOFF = -60.0  # exponents below: the kernel entry is 0 (see _kernel)


def _kernel(
    T: np.ndarray, Y: np.ndarray, sigma2: float, w: float, energy: str,
    Y_aug: np.ndarray | None,
) -> tuple[np.ndarray, float, int, int]:
    """For ``w > 0``: the unnormalised kernel ``exp(-|T_m - y_n|²/2σ²)`` ``(M, N)``, the
    outlier constant ``c``, and the mixture's ``K`` components and ``L`` data points (see
    :func:`e_step`)."""
    M, N = len(T), len(Y)
    K, L = (M, N) if energy == "cpd" else (N, M)
    c = math.exp(1.5 * math.log(2.0 * math.pi * sigma2) + math.log(w / (1.0 - w))
                 + math.log(K / L))
    # -d²/2σ² straight from the product (the factor folded into the small left operand)
    E = np.dot((-0.5 / sigma2) * augment_left(T), augment_right(Y) if Y_aug is None else Y_aug)
    # exp(-60) ~ 1e-26: next to the outlier constant c in every sum (c >= ~1e-6 at the default
    # sigma floor, >= ~1e-12 at SIGMA2_FLOOR) even thousands of such terms are below float64
    # rounding (resp. 1e-11 relative), so they are set to 0 without an exp. On a converged
    # level ~90 % of the entries are, and without a SIMD float64 exp (no AVX-512) the exp is
    # most of the E-step's time.
    # (gathered, exp'd and scattered back: cheaper than exp on all of them even at 80 %
    # density, unlike a ``where=`` mask, whose masked loop costs more than the exp it saves)
    flat = E.reshape(-1)  # a view: np.dot's result is contiguous
    keep = np.flatnonzero(flat >= KERNEL_CUTOFF)
    values = flat[keep]
    # min 0 (rounding can make tiny distances negative) on the kept entries only: the
    # same bits as on all of them, one pass over the (M, N) array fewer
    np.minimum(values, 0.0, out=values)
    np.exp(values, out=values)
    E.fill(0.0)
    flat[keep] = values
    return E, c, K, L


def e_step_stats(
    T: np.ndarray,
    Y: np.ndarray,
    sigma2: float,
    w: float,
    energy: str = "cpd",
    Y_aug: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """The E-step's sufficient statistics ``(P1 (M,), Pt1 (N,), PY (M, 3), nll)`` =
    ``(P.sum(1), P.sum(0), P @ Y, energy)`` of :func:`e_step`, without forming ``P``.

    The normaliser is applied inside one product (``E @ [Y/den, 1/den]`` for ``"cpd"``), so
    the ``(M, N)`` array is touched by five passes instead of eight: this is the inner loop.
    """
    if w <= 0:  # the log-sum-exp path (rare: w = 0 only when asked for)
        P, nll = e_step(T, Y, sigma2, w, energy, Y_aug)
        return P.sum(1), P.sum(0), P @ Y, nll
    E, c, K, L = _kernel(T, Y, sigma2, w, energy, Y_aug)
    if energy == "cpd":
        den = E.sum(axis=0) + c  # (N,)
        inv = 1.0 / den
        R = E @ np.concatenate([Y * inv[:, None], inv[:, None]], axis=1)  # (M, 4)
        PY, P1, Pt1 = R[:, :3], R[:, 3], (den - c) * inv
    else:
        den = E.sum(axis=1) + c  # (M,)
        inv = 1.0 / den
        PY, P1, Pt1 = (E @ Y) * inv[:, None], (den - c) * inv, inv @ E
    return P1, Pt1, PY, _nll(float(np.log(den).sum()), K, L, w, sigma2)


def weighted_procrustes(
    D: np.ndarray,
    PY: np.ndarray,
    P1: np.ndarray,
    *,
    estimate_scale: bool = True,
    scale_bounds: tuple[float, float] = (0.0, math.inf),
    about: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, float]:
    """``(R (3, 3), t (3,), s)`` minimising ``Σ_mn p_mn |y_n - (s R d_m + t)|²``.

    Needs only the sufficient statistics ``PY = P @ Y`` ``(M, 3)`` and ``P1 = P.sum(1)`` ``(M,)``
    (Umeyama 1991 with weights, as in rigid CPD). The scale is clamped to ``scale_bounds``
    (the objective is quadratic in ``s`` for fixed ``R``, so the clamp is the constrained optimum).
    ``about=(R0 (3, 3), axis (3,))`` restricts the rotation to ``Rot(axis, θ) @ R0`` (the
    closed-form optimal θ): used while the multi-start must keep its up axis.
    """
    Np = float(P1.sum())
    mu_d = P1 @ D / Np
    mu_y = PY.sum(0) / Np
    Dc = D - mu_d
    A = (PY - P1[:, None] * mu_y).T @ Dc  # Σ p (y - μy)(d - μd)ᵀ, (3, 3)
    if about is None:
        U, S, Vt = np.linalg.svd(A)
        c = np.ones(3)
        c[2] = np.sign(np.linalg.det(U @ Vt)) or 1.0
        R = U @ np.diag(c) @ Vt
        trace = float((S * c).sum())
    else:
        # maximise tr(Rᵀ A) over R = Rot(k, θ) R0: with B = A R0ᵀ and Rodrigues' formula,
        # tr(Rot(k,θ)ᵀ B) = kᵀBk + cosθ (tr B - kᵀBk) + sinθ (k · axial(B - Bᵀ))
        R0, k = about
        k = k / np.linalg.norm(k)
        B = A @ R0.T
        kBk = float(k @ B @ k)
        a = float(np.trace(B)) - kBk
        b = float(k @ np.array([B[2, 1] - B[1, 2], B[0, 2] - B[2, 0], B[1, 0] - B[0, 1]]))
        theta = math.atan2(b, a)
        R = axis_angle_to_matrix(k, theta) @ R0
        trace = float(np.trace(R.T @ A))
    if estimate_scale:
        denom = float(P1 @ (Dc * Dc).sum(1))
        s = float(np.clip(trace / max(denom, 1e-300), *scale_bounds))
    else:
        s = 1.0
    return R, mu_y - s * R @ mu_d, s


def solve_latent(
    base: np.ndarray,
    basis: np.ndarray,
    PY: np.ndarray,
    P1: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    s: float,
    sigma2: float,
    prior_precision: np.ndarray,
    gram: np.ndarray | None = None,
) -> np.ndarray:
    """Latent ``x`` ``(q,)`` minimising the expected energy given the pose.

    ``Σ_mn p_mn |y_n - s R (base_m + Σ_k x_k basis_km) - t|² / 2σ² + ½ xᵀ Λ x`` with
    ``base = C + B0`` ``(M, 3)``, ``basis`` ``(q, M, 3)``, ``Λ = diag(prior_precision)`` ``(q,)``.
    Writing ``P1_m u_m = Rᵀ(PY_m - P1_m t)/s`` (targets pulled back to the model frame) makes it a
    ``q x q`` linear system with no division by small ``P1_m``. ``gram`` ``(M, q*q)``: the
    per-point ``Σ_i basis[:, m, i] basis[:, m, i]ᵀ`` (see :func:`basis_gram`), which turns the
    Hessian into one ``(M,) @ (M, q²)`` product (it is solved every EM iteration).
    """
    q = basis.shape[0]
    if q == 0:
        return np.zeros(0)
    P1u = ((PY - P1[:, None] * t) @ R) / s  # rows are Rᵀ(...)/s
    r = P1u - P1[:, None] * base  # P1_m (u_m - base_m), (M, 3)
    Bf = basis.reshape(q, -1)
    if gram is None:
        gram = basis_gram(basis)
    k = s * s / sigma2
    H = k * (P1 @ gram).reshape(q, q) + np.diag(prior_precision)
    g = k * (Bf @ r.reshape(-1))
    try:
        return np.linalg.solve(H, g)
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(H, g, rcond=None)[0]


def basis_gram(basis: np.ndarray) -> np.ndarray:
    """``(M, q*q)``: row m is ``vec(Σ_i basis[:, m, i] basis[:, m, i]ᵀ)`` for ``basis``
    ``(q, M, 3)``, so that ``Σ_m P1_m B_mᵀB_m = P1 @ gram``."""
    q, M, _ = basis.shape
    return np.einsum("kmi,lmi->mkl", basis, basis).reshape(M, q * q)


def update_sigma2(
    Y: np.ndarray, T: np.ndarray, P: np.ndarray, PY: np.ndarray, P1: np.ndarray
) -> float:
    """Closed-form ``σ² = Σ p_mn |y_n - T_m|² / (3 Σ p)``."""
    return sigma2_from_stats(Y, T, P.sum(0), PY, P1)


def sigma2_from_stats(
    Y: np.ndarray, T: np.ndarray, Pt1: np.ndarray, PY: np.ndarray, P1: np.ndarray
) -> float:
    """:func:`update_sigma2` from the sufficient statistics (``Pt1 = P.sum(0)`` ``(N,)``)."""
    Np = float(P1.sum())
    num = Pt1 @ (Y * Y).sum(1) - 2.0 * float((PY * T).sum()) + P1 @ (T * T).sum(1)
    return max(float(num) / (3.0 * Np), SIGMA2_FLOOR)


def initial_sigma2(T: np.ndarray, Y: np.ndarray) -> float:
    """CPD's initial ``σ² = Σ_mn |y_n - T_m|² / (3MN)`` (in closed form, no ``(M, N)`` array)."""
    M, N = len(T), len(Y)
    v = (N * (T * T).sum() + M * (Y * Y).sum() - 2.0 * T.sum(0) @ Y.sum(0)) / (3.0 * M * N)
    return max(float(v), SIGMA2_FLOOR)

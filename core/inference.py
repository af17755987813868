"""Shape inference for a novel instance (METHOD.md §3): fit latent + rigid transform to a cloud.

Model: ``obs ≈ s R D(x) + t`` with ``D(x) = C + B0 + Σ_k x_k B_k`` (the deformed canonical,
linear in the latent ``x``). The fit maximises a Gaussian-mixture likelihood with a uniform
outlier term (plus a Gaussian prior on ``x``) by EM with closed-form M-steps:

* E-step: posterior ``P`` ``(M, N)`` between deformed canonical points and observed points.
  ``energy="cpd"`` normalises each column (every observed point is explained by the mixture of
  the M deformed canonical points, or by the outlier term): occluded canonical points simply
  get no weight, so partial views are fine. ``energy="paper"`` is the paper's Eq. 11 with the
  sign fixed: every canonical point is explained by the mixture of the observed points (rows
  normalised), which asks occluded parts to lie near observed points too.
* M-step (generalised EM: each sub-step minimises the expected energy exactly, so the energy
  never increases): (a) pose given ``x`` by weighted Procrustes with scale (Umeyama);
  (b) ``x`` given the pose by a ``q x q`` weighted linear least-squares solve with the prior;
  (c) ``σ²`` in closed form.

Everything runs in the model's normalised frame (unit RMS radius) for conditioning; a cheap
multi-start over rotations about the up axis (coarse subsets of both clouds) picks the basin,
then the best start is refined on larger subsets. All canonical points are only needed for the
output ``completed`` shape, since the shape is fully determined by ``x``.

Energies reported are per point (divided by the number of points outside the log), in the
normalised frame, so they are comparable between runs of one model and one energy order.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np
from shapespace.core.errors import InvalidInputError
from shapespace.core.sampling import farthest_point_indices
from shapespace.core.transforms import axis_angle_to_matrix, matrix_to_quaternion

ENERGIES = ("cpd", "paper")
MIN_POINTS = 10
# Clouds above this size are randomly thinned before the voxel filter: the voxel filter's
# bisection over 10^7 points would cost seconds for no gain in a fit of a few hundred points.
PRETHIN_POINTS = 50_000
SIGMA2_FLOOR = 1e-8  # normalised units² (RMS radius 1): far below any sensor noise


@dataclass(frozen=True)
class InferenceParams:
    """Options of :func:`infer`.

    ``energy``: ``"cpd"`` (default, occlusion tolerant) or ``"paper"``. ``w``: outlier weight in
    ``[0, 1)``. ``prior``: weight of the Gaussian prior ``prior/2 · Σ (x_k / latent_std_k)²``
    (1 = the plain Gaussian MAP prior, 0 = maximum likelihood). ``starts``: starting rotations
    (about ``up`` when ``rotations="yaw"``; a deterministic SO(3) set when ``"full"``).
    ``max_points``: observed points kept for the fit (voxel-downsampled); ``model_points``:
    canonical points used in the fit (farthest-point subset; ``None`` = all). ``coarse_points``
    and ``start_iterations`` size the cheap multi-start. ``quality_distance``: metres for
    ``fit_quality`` (``None`` = 10% of the model's RMS radius, ~5 mm for a mug).
    ``finalists``: the best starts (> 90° apart) refined to convergence on the coarse
    subsets; the lowest energy goes on to the fine subsets, and the energy gap to the
    runner-up (if it converged > 30° away) is reported: below ``ambiguity_gap`` (energy per
    point) the result is flagged ``ambiguous``. ``coarse_iterations``: that coarse-level
    refinement (0: none; finalists are then all refined on the fine subsets).
    ``retry_quality``: with ``rotations="yaw"``, a fit that explains fewer than this fraction
    of the observed points (within ``quality_distance``, or 3 × the cloud's own noise level if
    that is larger, see :func:`noise_estimate`) is retried with ``rotations="full"`` (the
    object may be tilted); the tilted fit is kept only if its energy is lower by more than
    ``retry_margin`` per point, with a note (``None``: never retry).
    ``occlusion``: on a partial view (the coarse fit brings fewer than ``occlusion_coverage``
    of the canonical points near the observation), the refinement leaves out the canonical
    points hidden behind the observed surface (:func:`core.sampling.unoccluded_indices`,
    ``occlusion_margin`` × the model's RMS radius deep): otherwise the observed front
    surface pulls on the shape's back (a mug's inner wall, the far side at the silhouette)
    and the whole shape drifts a few millimetres towards the camera. ``viewpoint``: where the
    sensor was, metres, in the cloud's frame (``(0, 0, 0)`` for a cloud in camera
    coordinates); ``None``: estimated from the coarse fit (the direction from the model's
    centre to its observed part, from far away).
    ``sigma_floor``: metres; σ is not allowed below it (sensor noise; it also ends the
    annealing of noiseless clouds). ``tolerance``: stop when the energy changes by less than
    ``tolerance · max(|E|, n)`` (n = points outside the log) between iterations.
    """

    energy: str = "cpd"
    w: float = 0.1
    max_iterations: int = 100
    tolerance: float = 2e-4
    starts: int = 8
    estimate_scale: bool = True
    max_points: int = 2000
    prior: float = 5.0
    model_points: int | None = 400
    fit_points: int = 400
    coarse_points: int = 150
    start_iterations: int = 10
    rotations: str = "yaw"
    scale_bounds: tuple[float, float] = (0.5, 2.0)
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    quality_distance: float | None = None
    sigma_floor: float = 0.0005
    start_sigma: float | None = 0.3
    upright_starts: bool = True
    start_latent: bool = True
    rotation_prior: float = 0.0
    accelerate: bool = True
    inner_iterations: int = 1
    finalists: int = 2
    coarse_iterations: int = 100
    ambiguity_gap: float = 0.15
    retry_quality: float | None = 0.8
    retry_margin: float = 0.2
    occlusion: bool = True
    occlusion_margin: float = 0.08
    occlusion_coverage: float = 0.7
    viewpoint: tuple[float, float, float] | None = None
    seed: int = 0


@dataclass(frozen=True)
class InferenceResult:
    """The fit. The transform maps the model's canonical frame to the observation:
    ``obs ≈ scale · R(rotation) · deform(model, latent) + translation``."""

    latent: np.ndarray  # (q,)
    rotation: np.ndarray  # (4,) wxyz
    translation: np.ndarray  # (3,) metres
    scale: float
    energy: float
    sigma2: float  # metres²
    fit_quality: float  # fraction of observed points within quality_distance of `completed`
    iterations: int
    seconds: float
    start: str
    completed: np.ndarray  # (M, 3) metres, observation frame
    notes: tuple[str, ...] = field(default_factory=tuple)
    # energy per point by which the best distinct alternative pose (a finalist that converged
    # > 30° away) is worse; None when there was none. Below ``ambiguity_gap`` the view does
    # not determine the pose (a mug seen from the side away from its handle): ``ambiguous``.
    energy_gap: float | None = None
    ambiguous: bool = False


# ----------------------------------------------------------------------------- pure pieces


def squared_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(K, L)`` squared distances between the rows of ``a`` ``(K, 3)`` and ``b`` ``(L, 3)``."""
    return np.maximum(np.dot(_augment_left(a), _augment_right(b)), 0.0)


def _augment_left(a: np.ndarray) -> np.ndarray:
    """``[a, |a|², 1]`` ``(K, 5)``: with :func:`_augment_right` one matrix product gives all
    squared distances (one pass over the ``(K, L)`` array instead of three)."""
    return np.concatenate([a, (a * a).sum(1, keepdims=True), np.ones((len(a), 1))], axis=1)


def _augment_right(b: np.ndarray) -> np.ndarray:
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
    its precomputed :func:`_augment_right`). For ``"cpd"`` the mixture is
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
    d2 = np.dot(_augment_left(T), _augment_right(Y) if Y_aug is None else Y_aug)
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
    # -d²/2σ² straight from the product (the factor folded into the small left operand);
    # clip: rounding can make tiny distances negative, and exp(-700) ~ 1e-304 is never a
    # (slow) subnormal
    E = np.dot((-0.5 / sigma2) * _augment_left(T), _augment_right(Y) if Y_aug is None else Y_aug)
    np.clip(E, -700.0, 0.0, out=E)
    np.exp(E, out=E)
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


def start_rotations(
    n: int, mode: str = "yaw", up: tuple[float, float, float] = (0.0, 0.0, 1.0)
) -> list[tuple[str, np.ndarray]]:
    """``[(label, R (3, 3))]``: ``n`` spins about ``up`` (``"yaw"``); for ``"full"`` the same
    ``n`` spins about the model's own up axis, with that axis pointed at 10 directions (up,
    tilted by 45° and 90° towards 4 azimuths, and upside down): ``10 n`` starts."""
    up = np.asarray(up, dtype=float)
    up = up / np.linalg.norm(up)
    spins = [360.0 * i / n for i in range(n)]
    yaw = [(f"yaw={a:g}deg", axis_angle_to_matrix(up, math.radians(a))) for a in spins]
    if mode != "full":
        return yaw
    h = np.cross(up, [1.0, 0.0, 0.0])
    if np.linalg.norm(h) < 1e-6:
        h = np.cross(up, [0.0, 1.0, 0.0])
    h /= np.linalg.norm(h)
    out = list(yaw)
    tilts = [(t, az) for t in (45.0, 90.0) for az in (0.0, 90.0, 180.0, 270.0)] + [(180.0, 0.0)]
    for tilt, az in tilts:
        # tilt about a horizontal axis (h turned by the azimuth about up), after the spin
        axis = axis_angle_to_matrix(up, math.radians(az)) @ h
        Rt = axis_angle_to_matrix(axis, math.radians(tilt))
        out += [(f"tilt={tilt:g}deg,azimuth={az:g}deg,{lb}", Rt @ R) for lb, R in yaw]
    return out


# ----------------------------------------------------------------------------- the EM loop


@dataclass(frozen=True)
class _State:
    x: np.ndarray
    R: np.ndarray
    t: np.ndarray
    s: float
    sigma2: float
    energy: float = math.inf
    iterations: int = 0


def _energy_total(nll: float, x: np.ndarray, prior_precision: np.ndarray) -> float:
    return nll + 0.5 * float(x @ (prior_precision * x))


@dataclass(frozen=True)
class _Problem:
    """The fixed data of one EM run (see :func:`run_em`)."""

    Y: np.ndarray
    Y_aug: np.ndarray
    base: np.ndarray
    basis: np.ndarray
    Bf: np.ndarray
    params: InferenceParams
    prior_precision: np.ndarray
    inner: int
    sigma2_floor: float
    upright: tuple[np.ndarray, np.ndarray] | None
    fit_latent: bool
    gram: np.ndarray

    def deformed(self, x: np.ndarray) -> np.ndarray:
        return self.base + (self.Bf.T @ x).reshape(-1, 3) if len(x) else self.base


def _em_map(pb: _Problem, st: _State) -> tuple[_State, float, bool]:
    """One EM iteration: ``(next state, energy of st, usable)``; ``usable`` is False when the
    outlier term explains everything (no M-step possible)."""
    x, R, t, s, sigma2 = st.x, st.R, st.t, st.s, st.sigma2
    params = pb.params
    D = pb.deformed(x)
    P1, Pt1, PY, nll = e_step_stats(s * D @ R.T + t, pb.Y, sigma2, params.w, params.energy,
                                    pb.Y_aug)
    energy = _energy_total(nll, x, pb.prior_precision)
    if float(P1.sum()) < 1e-9:
        return st, energy, False
    for _ in range(pb.inner):
        R, t, s = weighted_procrustes(
            D, PY, P1, estimate_scale=params.estimate_scale, scale_bounds=params.scale_bounds,
            about=pb.upright,
        )
        if len(x) and pb.fit_latent:
            x = solve_latent(pb.base, pb.basis, PY, P1, R, t, s, sigma2, pb.prior_precision,
                             pb.gram)
            D = pb.deformed(x)
    sigma2 = max(sigma2_from_stats(pb.Y, s * D @ R.T + t, Pt1, PY, P1), pb.sigma2_floor)
    return _State(x, R, t, s, sigma2, energy, st.iterations + 1), energy, True


def _pack(st: _State) -> np.ndarray:
    """Parameter vector ``(q + 14,)``: latent, rotation matrix entries, translation, log s,
    log σ². The rotation is extrapolated entry-wise and projected back onto SO(3) in
    :func:`_unpack` (cheaper than a log map, and SQUAREM keeps a step only if it lowers the
    energy anyway)."""
    return np.concatenate([st.x, st.R.ravel(), st.t, [math.log(st.s), math.log(st.sigma2)]])


def _unpack(vec: np.ndarray, pb: _Problem, iterations: int) -> _State:
    q = len(vec) - 14
    R = _nearest_rotation(vec[q : q + 9].reshape(3, 3))
    lo, hi = pb.params.scale_bounds
    s = float(np.clip(math.exp(vec[q + 12]), lo, hi)) if pb.params.estimate_scale else 1.0
    sigma2 = max(math.exp(vec[q + 13]), pb.sigma2_floor)
    return _State(vec[:q].copy(), R, vec[q + 9 : q + 12].copy(), s, sigma2, math.inf,
                  iterations)


def _nearest_rotation(A: np.ndarray) -> np.ndarray:
    """Closest proper rotation to one ``(3, 3)`` matrix (polar decomposition)."""
    U, _, Vt = np.linalg.svd(A)
    if np.linalg.det(U @ Vt) < 0:
        U[:, 2] *= -1.0
    return U @ Vt


def run_em(
    Y: np.ndarray,
    base: np.ndarray,
    basis: np.ndarray,
    state: _State,
    params: InferenceParams,
    prior_precision: np.ndarray,
    max_iterations: int,
    tolerance: float,
    history: list[tuple[float, float]] | None = None,
    inner: int = 2,
    sigma2_floor: float = SIGMA2_FLOOR,
    upright: tuple[np.ndarray, np.ndarray] | None = None,
    fit_latent: bool = True,
    accelerate: bool = False,
) -> _State:
    """EM iterations from ``state`` until the energy changes by less than
    ``tolerance · max(|E|, n)``, or ``max_iterations`` E-steps.

    ``Y`` ``(N, 3)`` normalised observation, ``base`` ``(M, 3)`` = C + B0 on the chosen canonical
    subset, ``basis`` ``(q, M, 3)``. Each iteration is one E-step followed by ``inner`` rounds of
    the (pose, latent) M-steps (cheap next to the E-step; more rounds approach the joint
    M-step) and the σ² update. ``accelerate``: SQUAREM (Varadhan & Roland 2008) on the
    parameter vector: two EM steps give a secant extrapolation, which is kept only if its
    energy is no worse than that of the second state, else plain EM continues — so the
    accepted energies still never increase. The returned state's ``energy`` is that of its
    own parameters; ``history`` receives ``(energy, σ²)`` of every accepted state.
    """
    q = basis.shape[0]
    pb = _Problem(Y, _augment_right(Y), base, basis, basis.reshape(q, -1), params,
                  prior_precision, inner, sigma2_floor, upright, fit_latent, basis_gram(basis))
    n_out = len(Y) if params.energy == "cpd" else len(base)
    start_iterations = state.iterations
    st = state
    prev = math.inf

    def done(energy: float) -> bool:
        return abs(prev - energy) <= tolerance * max(abs(energy), n_out)

    while True:
        used = st.iterations - start_iterations
        nxt, energy, ok = _em_map(pb, st)
        if history is not None:
            history.append((energy, st.sigma2))
        if not ok or done(energy) or used >= max_iterations:
            return replace(st, energy=energy)
        prev = energy
        if not accelerate or used + 3 > max_iterations:
            st = nxt
            continue
        # SQUAREM: θ1 = F(θ0) (= nxt), θ2 = F(θ1), extrapolate, evaluate F at the result
        nxt2, e1, ok = _em_map(pb, nxt)
        if history is not None:
            history.append((e1, nxt.sigma2))
        if not ok or done(e1):
            return replace(nxt, energy=e1)
        prev = e1
        t0, t1, t2 = _pack(st), _pack(nxt), _pack(nxt2)
        r, v = t1 - t0, t2 - 2.0 * t1 + t0
        nv = float(np.linalg.norm(v))
        alpha = min(-float(np.linalg.norm(r)) / nv, -1.0) if nv > 1e-300 else -1.0
        trial = _unpack(t0 - 2.0 * alpha * r + alpha * alpha * v, pb, nxt2.iterations)
        after, ep, ok = _em_map(pb, trial)
        if ok and math.isfinite(ep) and ep <= e1:
            if history is not None:
                history.append((ep, trial.sigma2))
            prev = ep
            st = after
        else:  # extrapolation overshot: plain EM (F(θ1) has energy <= e1 by EM's guarantee)
            st = replace(nxt2, iterations=nxt2.iterations + 1)  # the wasted E-step counts


def _rodrigues(k: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Rotations ``(S, 3, 3)`` by ``theta`` ``(S,)`` about unit axes ``k`` ``(S, 3)``."""
    K = np.zeros((len(k), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s, c = np.sin(theta)[:, None, None], np.cos(theta)[:, None, None]
    return np.eye(3)[None] + s * K + (1.0 - c) * (K @ K)


def run_starts(
    Y: np.ndarray,
    base: np.ndarray,
    basis: np.ndarray,
    R0: np.ndarray,
    t0: np.ndarray,
    sigma2: float,
    params: InferenceParams,
    prior_precision: np.ndarray,
    iterations: int,
    sigma2_floor: float = SIGMA2_FLOOR,
    axes: np.ndarray | None = None,
    fit_latent: bool = True,
) -> list[_State]:
    """``iterations`` EM updates of all starts at once (one ``(S, M, N)`` E-step per iteration).

    The same algebra as :func:`run_em` (``inner=1``, no acceleration), batched over the ``S``
    starting rotations ``R0`` ``(S, 3, 3)`` and translations ``t0`` ``(S, 3)`` so that the
    multi-start costs a few array passes instead of ``S`` Python loops. ``axes`` ``(S, 3)``:
    keep each rotation of the form ``Rot(axis, θ) @ R0`` (upright starts); ``None``: free.
    """
    S, q = len(R0), basis.shape[0]
    M, N = len(base), len(Y)
    Bf = basis.reshape(q, -1)
    gram = basis_gram(basis)
    x = np.zeros((S, q))
    R, t = R0.copy(), t0.copy()
    s = np.ones(S)
    s2 = np.full(S, float(sigma2))
    yy = (Y * Y).sum(1)
    w = params.w
    # float32 for the (S, M, N) arrays when the outlier term bounds the denominator: at the
    # multi-start's large σ the float32 exponents are exact to ~1e-5 (the refinement, where σ
    # reaches sensor noise, stays float64: there the cancellation in |t|² + |y|² - 2t·y would
    # cost float32 ~1e-3 in the exponents). The multi-start went 11.9 -> 10.0 ms per fit.
    single = w > 0
    dt = np.float32 if single else np.float64
    lo_exp = -80.0 if single else -700.0  # exp(lo_exp) stays a normal number in dt
    Y_aug = _augment_right(Y).astype(dt)  # (5, N)
    cpd = params.energy == "cpd"
    K, L = (M, N) if cpd else (N, M)
    lo, hi = params.scale_bounds
    for _ in range(iterations):
        D = base[None] + (x @ Bf).reshape(S, M, 3) if q else np.broadcast_to(base, (S, M, 3))
        T = s[:, None, None] * (D @ R.transpose(0, 2, 1)) + t[:, None, :]
        # -|T_m - y_n|² / 2σ² in one batched product: the scale is folded into the (S, M, 5)
        # left factor, so the (S, M, N) array is only touched by clip, exp, one sum, one
        # scaling and the two products below (the multi-start's cost is these passes)
        left = np.concatenate([T, (T * T).sum(2, keepdims=True), np.ones((S, M, 1))], axis=2)
        left *= (-0.5 / s2)[:, None, None]
        P = left.astype(dt) @ Y_aug
        np.clip(P, lo_exp, 0.0, out=P)  # distances >= 0; never a (slow) subnormal exponential
        np.exp(P, out=P)
        if w > 0:
            c = np.exp(1.5 * np.log(2.0 * np.pi * s2) + math.log(w / (1.0 - w)) + math.log(K / L))
        else:
            c = np.full(S, 1e-300)
        # the normaliser goes into the products (see e_step_stats), P itself stays unscaled
        if cpd:  # columns normalised
            den = P.sum(axis=1, dtype=float) + c[:, None]  # (S, N)
            inv = 1.0 / den
            rhs = np.concatenate([Y[None] * inv[:, :, None], inv[:, :, None]], axis=2)
            stats = (P @ rhs.astype(dt)).astype(float)  # (S, M, 4)
            PY, P1, Pt1 = stats[:, :, :3], stats[:, :, 3], (den - c[:, None]) * inv
        else:
            den = P.sum(axis=2, dtype=float) + c[:, None]  # (S, M)
            inv = 1.0 / den
            PY = (P @ Y.astype(dt)).astype(float) * inv[:, :, None]
            P1 = (den - c[:, None]) * inv
            Pt1 = (inv[:, None, :].astype(dt) @ P)[:, 0, :].astype(float)  # (S, N)
        Np = P1.sum(1)
        # pose (weighted Procrustes, Umeyama), batched
        mu_d = np.einsum("sm,smk->sk", P1, D) / Np[:, None]
        mu_y = PY.sum(1) / Np[:, None]
        Dc = D - mu_d[:, None, :]
        A = np.einsum("smi,smj->sij", PY - P1[:, :, None] * mu_y[:, None, :], Dc)
        if axes is None:
            U, _, Vt = np.linalg.svd(A)
            d = np.sign(np.linalg.det(U @ Vt))
            d[d == 0] = 1.0
            U[:, :, 2] *= d[:, None]
            R = U @ Vt
        else:
            B = A @ R0.transpose(0, 2, 1)
            kBk = np.einsum("si,sij,sj->s", axes, B, axes)
            a = np.trace(B, axis1=1, axis2=2) - kBk
            ax = np.stack([B[:, 2, 1] - B[:, 1, 2], B[:, 0, 2] - B[:, 2, 0],
                           B[:, 1, 0] - B[:, 0, 1]], 1)
            R = _rodrigues(axes, np.arctan2((axes * ax).sum(1), a)) @ R0
        if params.estimate_scale:
            trace = np.einsum("sij,sij->s", R, A)
            denom = np.einsum("sm,smk->s", P1, Dc * Dc)
            s = np.clip(trace / np.maximum(denom, 1e-300), lo, hi)
        t = mu_y - s[:, None] * np.einsum("sij,sj->si", R, mu_d)
        # latent given the pose, batched q x q solves
        if q and fit_latent:
            P1u = np.einsum("smi,sij->smj", PY - P1[:, :, None] * t[:, None, :], R)
            P1u /= s[:, None, None]
            r = (P1u - P1[:, :, None] * base[None]).reshape(S, -1)
            k = s * s / s2
            H = k[:, None, None] * (P1 @ gram).reshape(S, q, q) + np.diag(prior_precision)
            g = k[:, None] * (r @ Bf.T)
            x = np.linalg.solve(H, g[:, :, None])[:, :, 0]
            D = base[None] + (x @ Bf).reshape(S, M, 3)
        T = s[:, None, None] * (D @ R.transpose(0, 2, 1)) + t[:, None, :]
        num = (Pt1 * yy[None]).sum(1) - 2.0 * (PY * T).sum((1, 2)) + (P1 * (T * T).sum(2)).sum(1)
        s2 = np.maximum(num / (3.0 * Np), sigma2_floor)
    return [_State(x[i].copy(), R[i].copy(), t[i].copy(), float(s[i]), float(s2[i]),
                   math.inf, iterations) for i in range(S)]


# ----------------------------------------------------------------------------- input checks


def validate_observation(observed: np.ndarray) -> np.ndarray:
    """``(N, 3)`` float64 copy of ``observed``, or :class:`InvalidInputError` with a reason."""
    try:
        Y = np.asarray(observed, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"observed cloud is not numeric: {exc}") from None
    if Y.ndim != 2 or Y.shape[1] != 3:
        raise InvalidInputError(f"observed cloud must be (N, 3), got shape {Y.shape}")
    if len(Y) == 0:
        raise InvalidInputError("observed cloud is empty")
    if len(Y) < MIN_POINTS:
        raise InvalidInputError(f"observed cloud has {len(Y)} points; at least {MIN_POINTS} needed")
    if not np.isfinite(Y).all():
        raise InvalidInputError("observed cloud contains NaN or infinite coordinates")
    extent = float(np.ptp(Y, axis=0).max())
    if extent < 1e-9:
        raise InvalidInputError("observed cloud has zero extent (all points are equal)")
    return Y


def validate_viewpoint(viewpoint: object) -> tuple[float, float, float]:
    """``viewpoint`` as 3 floats (metres), or :class:`InvalidInputError`."""
    try:
        vp = np.asarray(viewpoint, dtype=float)
    except (TypeError, ValueError):
        vp = np.zeros(0)
    if vp.shape != (3,) or not np.isfinite(vp).all():
        raise InvalidInputError("viewpoint must be 3 finite numbers (metres) or None")
    return (float(vp[0]), float(vp[1]), float(vp[2]))


def validate_params(params: InferenceParams) -> None:
    if params.energy not in ENERGIES:
        raise InvalidInputError(f"energy must be one of {ENERGIES}, got {params.energy!r}")
    if not 0.0 <= params.w < 1.0:
        raise InvalidInputError("w (outlier weight) must be in [0, 1)")
    if params.starts < 1 or params.max_iterations < 1:
        raise InvalidInputError("starts and max_iterations must be at least 1")
    if params.max_points < MIN_POINTS or params.fit_points < MIN_POINTS:
        raise InvalidInputError(f"max_points and fit_points must be at least {MIN_POINTS}")
    if params.prior < 0 or not math.isfinite(params.prior):
        raise InvalidInputError("prior must be a finite non-negative weight")
    if params.rotations not in ("yaw", "full"):
        raise InvalidInputError("rotations must be 'yaw' or 'full'")
    lo, hi = params.scale_bounds
    if not 0 < lo <= 1.0 <= hi:
        raise InvalidInputError("scale_bounds must satisfy 0 < low <= 1 <= high")
    if params.model_points is not None and params.model_points < MIN_POINTS:
        raise InvalidInputError(f"model_points must be None or at least {MIN_POINTS}")
    if params.coarse_points < MIN_POINTS or params.start_iterations < 0:
        raise InvalidInputError(f"coarse_points >= {MIN_POINTS}, start_iterations >= 0 needed")
    if params.finalists < 1 or params.inner_iterations < 1:
        raise InvalidInputError("finalists and inner_iterations must be at least 1")
    if params.retry_quality is not None and not 0.0 <= params.retry_quality <= 1.0:
        raise InvalidInputError("retry_quality must be None or in [0, 1]")
    if not (math.isfinite(params.retry_margin) and params.retry_margin >= 0):
        raise InvalidInputError("retry_margin must be a finite number >= 0")
    if params.coarse_iterations < 0 or not params.ambiguity_gap >= 0:
        raise InvalidInputError("coarse_iterations and ambiguity_gap must be >= 0")
    if not (params.sigma_floor >= 0 and params.rotation_prior >= 0 and params.tolerance >= 0):
        raise InvalidInputError("sigma_floor, rotation_prior and tolerance must be >= 0")
    if params.start_sigma is not None and not params.start_sigma > 0:
        raise InvalidInputError("start_sigma must be positive (or None)")
    if not (0 < params.occlusion_margin < math.inf and 0 < params.occlusion_coverage <= 1):
        raise InvalidInputError("occlusion_margin must be > 0 and occlusion_coverage in (0, 1]")
    if params.viewpoint is not None:
        validate_viewpoint(params.viewpoint)
    up = np.asarray(params.up, dtype=float)
    if up.shape != (3,) or not np.isfinite(up).all() or np.linalg.norm(up) < 1e-9:
        raise InvalidInputError("up must be a finite non-zero 3-vector")


def reduce_observation(
    Y: np.ndarray, max_points: int, rng: np.random.Generator
) -> tuple[np.ndarray, list[str]]:
    """At most ``max_points`` points: random pre-thinning of huge clouds, then a voxel filter."""
    from shapespace.core.sampling import voxel_downsample

    notes: list[str] = []
    n0 = len(Y)
    if n0 > PRETHIN_POINTS:
        Y = Y[rng.choice(n0, PRETHIN_POINTS, replace=False)]
    if len(Y) > max_points:
        Y = voxel_downsample(Y, max_points)
        if len(Y) > max_points:  # the bisection may land slightly above: subsample the rest
            Y = Y[rng.choice(len(Y), max_points, replace=False)]
    if len(Y) < n0:
        how = "voxel filter"
        if n0 > PRETHIN_POINTS:
            how = f"random {PRETHIN_POINTS}, then voxel filter"
        notes.append(f"downsampled {n0} observed points to {len(Y)} ({how})")
    return Y, notes


# ----------------------------------------------------------------------------- infer


def infer(
    model, observed: np.ndarray, params: InferenceParams = InferenceParams()
) -> InferenceResult:
    """Fit latent and rigid transform of ``model`` to ``observed`` ``(N, 3)`` metres.

    Raises :class:`InvalidInputError` for empty, too small (< 10 points), non-finite or
    zero-extent clouds. Clouds larger than ``params.max_points`` are voxel-downsampled (noted).
    ``fit_quality`` = fraction of the (downsampled) observed points that lie within
    ``quality_distance`` of the completed shape: near 1 for a good fit, low when the shape or
    pose is wrong or the cloud is not of this category.
    """
    t0 = time.perf_counter()
    validate_params(params)
    Y_m = validate_observation(observed)
    rng = np.random.default_rng(params.seed)
    Y_fit, notes = reduce_observation(Y_m, params.max_points, rng)
    res = _fit(model, Y_fit, params, list(notes))
    if (params.rotations == "yaw" and params.retry_quality is not None
            and _quality_beyond_noise(model, Y_fit, res, params) < params.retry_quality):
        # the yaw starts assume the object is roughly upright; a poor fit may be a tilted
        # one: try the tilted starts too and keep the lower energy (same data, same objective)
        alt = _fit(model, Y_fit, replace(params, rotations="full"), list(notes))
        # a tilted pose must explain the view clearly better: among 80 starts some wrong pose
        # (an upside-down mug, say) often scores a little lower on a noisy or partial view
        better = alt.energy < res.energy - params.retry_margin
        kept, other = (alt, res) if better else (res, alt)
        res = replace(kept, notes=kept.notes + (
            f"yaw starts explained {res.fit_quality:.2f} of the points (< retry_quality "
            f"{params.retry_quality:g}): retried with tilted starts; kept the "
            f"{'tilted' if kept is alt else 'yaw'} fit (E {kept.energy:.4g} vs "
            f"{other.energy:.4g})",))
    return replace(res, seconds=time.perf_counter() - t0)


def _fit(model, Y_fit: np.ndarray, params: InferenceParams, notes: list[str]) -> InferenceResult:
    """One multi-start fit of ``model`` to the reduced observation ``Y_fit`` ``(N, 3)`` metres
    (see :func:`infer`); ``seconds`` is left for the caller to set."""
    center = np.asarray(model.center, dtype=float)
    mscale = float(model.scale)
    canonical = np.asarray(model.canonical, dtype=float)
    base_full = canonical + np.asarray(model.basis0, dtype=float)
    basis_full = np.asarray(model.basis, dtype=float)
    q = basis_full.shape[0]
    std = np.asarray(model.latent_std, dtype=float)
    std = np.where(std > 1e-12, std, 1.0)
    prior_precision = params.prior / std**2 if q else np.zeros(0)

    # normalised observation: same unit as the model, centred on its own centroid
    y_c = Y_fit.mean(0)
    Yn = (Y_fit - y_c) / mscale
    extent_ratio = float(np.sqrt((Yn**2).sum(1).mean()))
    if not 0.05 < extent_ratio < 20:
        notes.append(
            f"observed RMS radius is {extent_ratio:.3g}x the model's: check units (metres?)"
        )

    # subsets: coarse for the multi-start, finer for the refinement (a farthest-point prefix
    # is itself a farthest-point subset, so one pass gives both)
    fit_idx, coarse_idx = _nested_subsets(base_full, params.model_points, params.coarse_points,
                                          order=getattr(model, "point_order", None))
    y_fit_idx, y_coarse_idx = _nested_subsets(Yn, params.fit_points, params.coarse_points)
    Y_ref, Y_coarse = Yn[y_fit_idx], Yn[y_coarse_idx]
    if len(Y_ref) < len(Y_fit) or len(fit_idx) < len(base_full):
        notes.append(
            f"EM on farthest-point subsets: {len(Y_ref)} of {len(Y_fit)} observed and "
            f"{len(fit_idx)} of {len(base_full)} canonical points"
        )

    # multi-start: centroid alignment + starting rotations
    up = np.asarray(params.up, dtype=float)
    s2_floor = max((params.sigma_floor / mscale) ** 2, SIGMA2_FLOOR)
    base_c, basis_c = base_full[coarse_idx], basis_full[:, coarse_idx]
    starts = start_rotations(params.starts, params.rotations, up)
    R0s = np.stack([R for _, R in starts])
    t0s = Y_coarse.mean(0)[None] - R0s @ base_c.mean(0)
    if params.start_sigma is None:
        s2_start = initial_sigma2(base_c @ R0s[0].T + t0s[0], Y_coarse)
    else:
        s2_start = params.start_sigma**2
    states = run_starts(
        Y_coarse, base_c, basis_c, R0s, t0s, s2_start, params, prior_precision,
        params.start_iterations, s2_floor,
        axes=(R0s @ up) if params.upright_starts else None, fit_latent=params.start_latent,
    )
    candidates = [(label, st) for (label, _), st in zip(starts, states, strict=True)]
    # compare starts at one common σ² (energies at different σ² are not comparable): the
    # smallest one reached, where the energy is most selective about the pose
    s2_common = float(min(st.sigma2 for _, st in candidates))
    scored = []
    for label, st in candidates:
        D = base_c + np.tensordot(st.x, basis_c, axes=1) if q else base_c
        _, nll = e_step(st.s * D @ st.R.T + st.t, Y_coarse, s2_common, params.w, params.energy)
        # weak preference for the canonical orientation: decides between starts that explain
        # the cloud equally well (a mug seen from behind its handle is symmetric)
        cos = (float(np.trace(st.R)) - 1.0) / 2.0
        penalty = params.rotation_prior * (1.0 - cos) / 2.0
        scored.append((_energy_total(nll, st.x, prior_precision) + penalty, label, st))
    scored.sort(key=lambda v: v[0])
    # finalists: the best start plus the next ones whose rotation differs by > 90° (far apart,
    # so that on a symmetric view they stay apart and the energy gap shows the ambiguity); each is
    # refined and the lowest final energy (same objective, σ² included) wins
    finalists = [scored[0]]
    for cand in scored[1:]:
        if len(finalists) >= params.finalists:
            break
        if all(_angle(cand[2].R, f[2].R) > math.radians(90.0) for f in finalists):
            finalists.append(cand)

    # refinement: every finalist to convergence on the coarse subsets (cheap; the converged
    # energies, σ² included, compare like for like), then the best one on the finer subsets
    em = {"inner": params.inner_iterations, "sigma2_floor": s2_floor,
          "accelerate": params.accelerate}
    if params.coarse_iterations:
        converged = [
            (st.energy, label, st)
            for _, label, st0 in finalists
            for st in [run_em(Y_coarse, base_c, basis_c, st0, params, prior_precision,
                              params.coarse_iterations, params.tolerance, **em)]
        ]
    else:
        converged = [(0.0, label, st) for _, label, st in finalists]
    energy_gap = None
    if len(converged) > 1 and params.coarse_iterations:
        converged.sort(key=lambda v: v[0])
        notes.append(f"refined {len(converged)} starts (coarse level): " + ", ".join(
            f"{lb} E={e / len(Y_coarse):.4g}" for e, lb, _ in converged))
        e_best, best_st = converged[0][0], converged[0][2]
        distinct = [e for e, _, st in converged[1:]
                    if _angle(st.R, best_st.R) > math.radians(30.0)]
        if distinct:
            energy_gap = (min(distinct) - e_best) / len(Y_coarse)
        converged = converged[:1]
    ambiguous = energy_gap is not None and energy_gap < params.ambiguity_gap
    if ambiguous:
        notes.append(
            f"pose ambiguous: a pose more than 30 degrees away explains the view almost as "
            f"well (energy gap {energy_gap:.3g} per point < {params.ambiguity_gap:g}); the "
            "view may hide what fixes the orientation (e.g. a mug's handle): look again "
            "from another side")
    refined = []
    if params.occlusion:  # candidates of the occlusion step: all points, farthest-point order
        order = getattr(model, "point_order", None)
        if order is None:
            order = farthest_point_indices(base_full, len(base_full))
    for _, label, st in converged:
        sub = fit_idx
        if params.occlusion:
            visible, note = _unoccluded_subset(base_full, basis_full, order, st, Y_ref, params,
                                               y_c, mscale)
            if visible is not None:
                # the fine level's point budget goes to the side that was seen: the first
                # visible points of the farthest-point order (not the visible part of the
                # usual subset, which would leave ~half of them)
                sub = visible[: params.model_points] if params.model_points else visible
            if note:
                notes.append(note)
        st = run_em(Y_ref, base_full[sub], basis_full[:, sub], st, params, prior_precision,
                    params.max_iterations, params.tolerance, **em)
        refined.append((st.energy, label, st, len(sub)))
    _, best_label, best, n_model = min(refined, key=lambda v: v[0])
    if len(refined) > 1:
        notes.append(f"refined {len(refined)} starts: " + ", ".join(
            f"{lb} E={e / len(Y_ref):.4g}" for e, lb, _, _ in refined))

    # back to metres: obs = mscale·(s R D_n + t_n) + y_c, D_n = (D_m - center)/mscale
    R, s = best.R, best.s
    translation = mscale * best.t + y_c - s * R @ center
    D_n = base_full + np.tensordot(best.x, basis_full, axes=1) if q else base_full
    completed = mscale * (s * D_n @ R.T + best.t) + y_c
    tau = params.quality_distance if params.quality_distance is not None else 0.1 * mscale
    fit_quality = _fit_quality(Y_fit, completed, tau)
    n_fit = len(Y_ref)
    return InferenceResult(
        latent=best.x.copy(),
        rotation=matrix_to_quaternion(R),
        translation=translation,
        scale=float(s),
        energy=best.energy / (n_fit if params.energy == "cpd" else n_model),
        sigma2=float(best.sigma2 * mscale**2),
        fit_quality=fit_quality,
        iterations=int(best.iterations),
        seconds=0.0,
        start=best_label,
        completed=completed,
        notes=tuple(notes),
        energy_gap=None if energy_gap is None else float(energy_gap),
        ambiguous=bool(ambiguous),
    )


def _unoccluded_subset(
    base: np.ndarray, basis: np.ndarray, candidates: np.ndarray, st: _State, Y: np.ndarray,
    params: InferenceParams, y_c: np.ndarray, mscale: float,
) -> tuple[np.ndarray | None, str]:
    """The ``candidates`` (canonical indices, order kept) that the state ``st`` does not put
    behind the observed surface ``Y`` (normalised frame), and a note; ``None`` on a view that
    covers most of the shape (no note), or when the occlusion test cannot be used (a note
    may say why). See ``InferenceParams.occlusion``."""
    from scipy.spatial import cKDTree
    from shapespace.core.sampling import unoccluded_indices

    D = base + np.tensordot(st.x, basis, axes=1) if len(st.x) else base
    T = st.s * D @ st.R.T + st.t  # (M, 3) the whole shape, normalised observation frame
    near = cKDTree(Y).query(T)[0] < 2.0 * math.sqrt(st.sigma2)
    coverage = float(near.mean())
    if coverage >= params.occlusion_coverage or not near.any():
        return None, ""
    if params.viewpoint is not None:
        eye = (np.asarray(params.viewpoint, dtype=float) - y_c) / mscale
        how = "given viewpoint"
        reach = float(np.sqrt(((T - T.mean(0)) ** 2).sum(1).max()))
        if np.linalg.norm(eye - T.mean(0)) < reach:  # a sensor inside the object: wrong frame?
            return None, (
                "viewpoint ignored: it lies within the fitted shape's extent (is it in the "
                "cloud's frame?)")
    else:
        # the observed part of a shape lies towards the sensor; 20 RMS radii away (a mug:
        # ~1 m) the lines of sight are nearly parallel, so the distance hardly matters
        toward = T[near].mean(0) - T.mean(0)
        norm = float(np.linalg.norm(toward))
        if norm < 1e-9:
            return None, ""
        eye = T.mean(0) + 20.0 * toward / norm
        how = "estimated view direction"
    try:
        keep = unoccluded_indices(T[candidates], Y, eye, params.occlusion_margin)
    except InvalidInputError:  # the eye on a point (estimated eyes never are)
        return None, ""
    if len(keep) < MIN_POINTS:
        return None, ""
    return candidates[keep], (
        f"partial view ({coverage:.0%} of the shape near the points): refined on canonical "
        f"points not hidden behind it ({len(keep)} of {len(candidates)}; {how})")


def noise_estimate(points: np.ndarray, k: int = 40) -> float:
    """Median out-of-plane spread (metres) of the ``k``-neighbourhoods of ``points`` ``(N, 3)``:
    the square root of the smallest eigenvalue of each neighbourhood's covariance, a sensor
    noise level that needs no model. Rough: on mug views of 2000 points it reads ~1.9 mm at
    2 mm of noise (curvature adds) and ~4.8 mm at 8 mm (the plane blurs)."""
    from scipy.spatial import cKDTree

    k = min(k, len(points))
    _, idx = cKDTree(points).query(points, k=k)
    nb = points[idx]  # (N, k, 3)
    nb = nb - nb.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", nb, nb) / k
    return float(np.median(np.sqrt(np.maximum(np.linalg.eigvalsh(cov)[:, 0], 0.0))))


def _quality_beyond_noise(model, Y: np.ndarray, res: InferenceResult,
                          params: InferenceParams) -> float:
    """``fit_quality`` at a distance of at least 3 × the cloud's own noise: a correct fit of a
    very noisy cloud leaves many points beyond the usual few millimetres, a wrong pose leaves
    them beyond any noise level."""
    if res.fit_quality >= params.retry_quality:
        return res.fit_quality
    tau = params.quality_distance if params.quality_distance is not None else 0.1 * model.scale
    # neighbourhoods of ~2 % of the cloud: local on sparse clouds too (where 40 neighbours
    # would span the object and read its curvature as noise)
    tau_noise = 3.0 * noise_estimate(Y, k=int(np.clip(len(Y) // 50, 6, 40)))
    return res.fit_quality if tau_noise <= tau else _fit_quality(Y, res.completed, tau_noise)


def _angle(A: np.ndarray, B: np.ndarray) -> float:
    """Angle (radians) between rotations ``A`` and ``B`` ``(3, 3)``."""
    return math.acos(max(-1.0, min(1.0, (float(np.trace(A.T @ B)) - 1.0) / 2.0)))


def _nested_subsets(
    points: np.ndarray, fine: int | None, coarse: int, order: np.ndarray | None = None
):
    """Indices of a fine subset (``None`` or ``>= len``: all points) and of a coarse
    farthest-point subset ``(<= coarse,)`` of ``points`` ``(K, 3)``. ``order``: a precomputed
    full farthest-point ordering of ``points`` (the model's), whose prefixes are used."""
    K = len(points)
    if fine is None or fine >= K:
        coarse_idx = order[: min(coarse, K)] if order is not None else farthest_point_indices(
            points, min(coarse, K))
        return np.arange(K), coarse_idx
    idx = order if order is not None else farthest_point_indices(points, max(fine, coarse))
    return idx[:fine], idx[: min(coarse, fine)]


def _fit_quality(Y: np.ndarray, completed: np.ndarray, tau: float) -> float:
    """Fraction of rows of ``Y`` ``(N, 3)`` within ``tau`` metres of ``completed`` ``(M, 3)``."""
    from scipy.spatial import cKDTree

    d, _ = cKDTree(completed).query(Y, k=1)
    return float((d <= tau).mean())

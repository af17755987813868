"""The fit's EM loops: one start to convergence (with SQUAREM), all starts at once, the starts.

:func:`run_em` iterates the closed-form steps of ``core.fit.em_steps`` from one state until the
energy settles; :func:`run_starts` runs the same algebra batched over the multi-start's
rotations (one ``(S, M, N)`` E-step per iteration); :func:`start_rotations` makes those
starting rotations. All in the model's normalised frame (see ``core.fit.inference``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from shapespace.core.fit.em_steps import (
    SIGMA2_FLOOR,
    augment_right,
    basis_gram,
    e_step,
    e_step_stats,
    sigma2_from_stats,
    solve_latent,
    weighted_procrustes,
)
from shapespace.core.fit.params import InferenceParams
from shapespace.core.transforms import axis_angle_to_matrix, nearest_rotation


@dataclass(frozen=True)
class EMState:
    """Where one EM run stands: latent ``x`` ``(q,)``, pose ``R`` ``(3, 3)``, ``t`` ``(3,)``,
    ``s``, σ² (normalised frame), the energy of these parameters and the E-steps so far."""

    x: np.ndarray
    R: np.ndarray
    t: np.ndarray
    s: float
    sigma2: float
    energy: float = math.inf
    iterations: int = 0


def energy_total(nll: float, x: np.ndarray, prior_precision: np.ndarray) -> float:
    """The data energy ``nll`` plus the prior ``½ xᵀ Λ x``, ``Λ = diag(prior_precision)``."""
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


def _em_map(pb: _Problem, st: EMState) -> tuple[EMState, float, bool]:
    """One EM iteration: ``(next state, energy of st, usable)``; ``usable`` is False when the
    outlier term explains everything (no M-step possible)."""
    x, R, t, s, sigma2 = st.x, st.R, st.t, st.s, st.sigma2
    params = pb.params
    D = pb.deformed(x)
    P1, Pt1, PY, nll = e_step_stats(s * D @ R.T + t, pb.Y, sigma2, params.w, params.energy,
                                    pb.Y_aug)
    energy = energy_total(nll, x, pb.prior_precision)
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
    return EMState(x, R, t, s, sigma2, energy, st.iterations + 1), energy, True


def _pack(st: EMState) -> np.ndarray:
    """Parameter vector ``(q + 14,)``: latent, rotation matrix entries, translation, log s,
    log σ². The rotation is extrapolated entry-wise and projected back onto SO(3) in
    :func:`_unpack` (cheaper than a log map, and SQUAREM keeps a step only if it lowers the
    energy anyway)."""
    return np.concatenate([st.x, st.R.ravel(), st.t, [math.log(st.s), math.log(st.sigma2)]])


def _unpack(vec: np.ndarray, pb: _Problem, iterations: int) -> EMState:
    q = len(vec) - 14
    R = nearest_rotation(vec[q : q + 9].reshape(3, 3))
    lo, hi = pb.params.scale_bounds
    s = float(np.clip(math.exp(vec[q + 12]), lo, hi)) if pb.params.estimate_scale else 1.0
    sigma2 = max(math.exp(vec[q + 13]), pb.sigma2_floor)
    return EMState(vec[:q].copy(), R, vec[q + 9 : q + 12].copy(), s, sigma2, math.inf,
                   iterations)


def run_em(
    Y: np.ndarray,
    base: np.ndarray,
    basis: np.ndarray,
    state: EMState,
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
) -> EMState:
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
    pb = _Problem(Y, augment_right(Y), base, basis, basis.reshape(q, -1), params,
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
) -> list[EMState]:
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
    Y_aug = augment_right(Y).astype(dt)  # (5, N)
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
            R = nearest_rotation(A)  # Umeyama's rotation, det = +1
        else:
            B = A @ R0.transpose(0, 2, 1)
            kBk = np.einsum("si,sij,sj->s", axes, B, axes)
            a = np.trace(B, axis1=1, axis2=2) - kBk
            ax = np.stack([B[:, 2, 1] - B[:, 1, 2], B[:, 0, 2] - B[:, 2, 0],
                           B[:, 1, 0] - B[:, 0, 1]], 1)
            R = axis_angle_to_matrix(axes, np.arctan2((axes * ax).sum(1), a), normalize=False) @ R0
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
    return [EMState(x[i].copy(), R[i].copy(), t[i].copy(), float(s[i]), float(s2[i]),
                    math.inf, iterations) for i in range(S)]


def energies_at_common_sigma(
    states: list[EMState], Y: np.ndarray, base: np.ndarray, basis: np.ndarray,
    params: InferenceParams, prior_precision: np.ndarray,
) -> np.ndarray:
    """The total energy ``(S,)`` of each of ``states`` on ``Y`` ``(N, 3)`` at one common σ²,
    the smallest they reached (energies at different σ² do not compare; the smallest is
    where the energy is most selective about the pose). ``base`` ``(M, 3)``, ``basis``
    ``(q, M, 3)``: the subsets the states were fitted on."""
    s2_common = float(min(st.sigma2 for st in states))
    out = np.empty(len(states))
    for k, st in enumerate(states):
        D = base + np.tensordot(st.x, basis, axes=1) if len(st.x) else base
        _, nll = e_step(st.s * D @ st.R.T + st.t, Y, s2_common, params.w, params.energy)
        out[k] = energy_total(nll, st.x, prior_precision)
    return out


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

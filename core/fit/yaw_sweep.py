"""The free-space yaw sweep of an ambiguous fit (``core.fit.inference``).

A view that hides what fixes the pose (a mug seen from the side away from its handle) leaves
the energy flat in yaw: the fit's lowest-energy pose may put the handle beside the body,
where the sensor would have seen it. When the sensor is known (a viewpoint, a depth frame),
its free space rules those poses out: :func:`sweep_yaw` fits yaw hypotheses about the best
pose's up axis and puts first the middle of the arc that the sensor's free space allows, or,
when the caller prefers the canonical orientation (``InferenceParams.rotation_prior``), the
yaw of that arc nearest to it (with no sensor, of the arc that the energy allows).
The measurements behind the constants: docs/DESIGN.md, "Depth frames".
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from shapespace.core.fit.em import EMState, energies_at_common_sigma, run_em, run_starts
from shapespace.core.fit.em_steps import initial_sigma2
from shapespace.core.fit.params import prior_matrix
from shapespace.core.transforms import axis_angle_to_matrix

__all__ = ["SWEEP_ENERGY", "SWEEP_ITERATIONS", "SWEEP_STEPS", "SWEEP_SWITCH", "SWEEP_TIE",
           "circular_runs", "longest_circular_run", "sweep_yaw", "yaw_about", "yaw_in_arc"]

# the free-space sweep: yaw hypotheses 30° apart, each given 50 batched EM iterations (after
# the multi-start's 10 a shrunken or shifted body can still hide a handle inside the
# silhouette; at 50 the body sits on the seen points: measured on mug views, 90 ms for all
# 12); a hypothesis replaces the lowest-energy pose when it puts at least 1 % less of the
# shape where the sensor saw nothing; those within 0.5 % of the least count as equally free
SWEEP_STEPS = 12
SWEEP_ITERATIONS = 50
SWEEP_SWITCH = 0.01
# energy per point (at the hypotheses' smallest σ², where it is most selective) within which
# a hypothesis may replace the best: 50-iteration fits of a hidden handle's true side
# score up to 0.22 above the best on mug views, so the fit's own 0.15 gap would lose them
SWEEP_ENERGY = 0.25
SWEEP_TIE = 0.005


def sweep_yaw(
    converged: list[tuple[float, str, EMState]],
    free_space: Callable[[np.ndarray], float] | None,
    Y_coarse: np.ndarray,
    base_c: np.ndarray,
    basis_c: np.ndarray,
    params,
    prior_precision: np.ndarray,
    s2_floor: float,
    em: dict,
    completed_of: Callable[[EMState], np.ndarray],
    notes: list[str],
) -> list[tuple[float, str, EMState]]:
    """On an ambiguous view: ``converged`` (``[(energy, label, EMState)]``, best first, the
    coarse level's converged finalists) with the yaw hypothesis that the sensor's free space
    prefers put first, or ``converged`` itself when it prefers none.

    ``Y_coarse (N, 3)``, ``base_c (M, 3)``, ``basis_c (q, M, 3)``: the coarse subsets in the
    normalised frame; ``free_space``: a completed shape ``(K, 3)`` (metres, from
    ``completed_of(state)``) → the fraction the sensor would have seen (``None``: the sensor
    is unknown, only the energy and the prior below decide); ``em``: the options
    of :func:`~shapespace.core.fit.em.run_em`; a note is appended to ``notes`` on a change.

    The hypotheses are the best pose turned about its own up axis (``SWEEP_STEPS`` of them,
    each given ``SWEEP_ITERATIONS`` batched EM iterations so that the shape settles onto the
    seen points again); those within ``SWEEP_ENERGY`` per point of the lowest energy among them
    that put the least of the completed shape where the sensor would have seen it and did
    not (``free_space``) form an arc of yaws; the middle of the longest such arc is refined
    on the coarse level and put first. The view leaves the pose open within that arc (a mug
    whose body hides its handle: about ±30°), so the middle is the smallest worst-case error.

    With ``params.rotation_prior > 0`` (the caller knows the object stands roughly in the
    model's canonical orientation, as in the paper's experiments) the prior decides within
    what the sensor leaves open: the arc nearest to the canonical yaw, and in it the yaw
    nearest to the canonical one, is fitted and put first, even when the best pose already
    puts nothing in free space.
    """
    e0, _, st0 = converged[0]
    prior = params.rotation_prior > 0
    if free_space is None and not prior:
        return converged

    def violation(st: EMState) -> float:
        return 0.0 if free_space is None else float(free_space(completed_of(st)))

    before = violation(st0)
    if before <= SWEEP_SWITCH and not prior:  # no hypothesis can beat it by the switch
        return converged
    up = np.asarray(params.up, dtype=float)
    axis = st0.R @ (up / np.linalg.norm(up))
    angles = np.arange(SWEEP_STEPS) * (2.0 * math.pi / SWEEP_STEPS)
    R0s = np.stack([axis_angle_to_matrix(axis, a) @ st0.R for a in angles])
    t0s = Y_coarse.mean(0)[None] - R0s @ base_c.mean(0)
    s2_start = (params.start_sigma**2 if params.start_sigma is not None
                else initial_sigma2(base_c @ R0s[0].T + t0s[0], Y_coarse))
    states = run_starts(Y_coarse, base_c, basis_c, R0s, t0s, s2_start, params, prior_precision,
                        SWEEP_ITERATIONS, s2_floor, axes=np.tile(axis, (SWEEP_STEPS, 1)),
                        fit_latent=params.start_latent)
    energy = energies_at_common_sigma(states, Y_coarse, base_c, basis_c, params,
                                      prior_precision) / len(Y_coarse)
    free = np.array([violation(st) for st in states])
    allowed = energy - energy.min() <= SWEEP_ENERGY
    least = float(free[allowed].min())
    if before - least <= SWEEP_SWITCH and not prior:
        return converged
    ok = allowed & (free <= least + SWEEP_TIE)

    def arc(run: tuple[int, int]) -> tuple[float, float]:
        # the yaws (relative to the best pose) its end hypotheses settled at; a run of all
        # the hypotheses is the whole circle
        start, length = run
        if length == SWEEP_STEPS:
            return 0.0, 2.0 * math.pi
        first = yaw_about(axis, states[start].R @ st0.R.T)
        last = yaw_about(axis, states[(start + length - 1) % SWEEP_STEPS].R @ st0.R.T)
        return first, (last - first) % (2.0 * math.pi)

    if prior:  # the free arc nearest to the canonical yaw, and in it the yaw nearest to it
        canonical = yaw_about(axis, prior_matrix(params) @ st0.R.T)
        run = min(circular_runs(ok), key=lambda r: _circular_distance(
            yaw_in_arc(canonical, *arc(r)), canonical))
        turn = yaw_in_arc(canonical, *arc(run))
        how = "the yaw nearest to the canonical orientation (rotation_prior)"
    else:  # the middle of the longest (between two steps when the run is even)
        run = longest_circular_run(ok)
        first, span = arc(run)
        turn = (first + span / 2.0) % (2.0 * math.pi)
        how = "its middle"
    length = run[1]
    # fitted from there like the other hypotheses
    R_mid = (axis_angle_to_matrix(axis, turn) @ st0.R)[None]
    (mid,) = run_starts(Y_coarse, base_c, basis_c, R_mid, Y_coarse.mean(0)[None]
                        - R_mid @ base_c.mean(0), s2_start, params, prior_precision,
                        SWEEP_ITERATIONS, s2_floor, axes=axis[None],
                        fit_latent=params.start_latent)
    st = run_em(Y_coarse, base_c, basis_c, mid, params, prior_precision,
                params.coarse_iterations, params.tolerance, **em)
    turn = math.degrees(turn)
    label = f"{'prior' if free_space is None else 'free-space'} sweep {turn:.0f}deg"
    arc_deg, energy_change = length * 360 // SWEEP_STEPS, (st.energy - e0) / len(Y_coarse)
    if free_space is None:
        notes.append(
            f"orientation prior: of {SWEEP_STEPS} turns about the best pose's up axis, an arc "
            f"of {arc_deg} deg explains the view as well: kept {how}, turned {turn:.0f} deg "
            f"(energy {energy_change:+.3g} per point; a viewpoint would rule out the turns "
            "that put the shape where the sensor saw nothing)")
    else:
        notes.append(
            f"free space: the lowest-energy pose puts {before:.0%} of the shape where the "
            f"sensor saw nothing; of {SWEEP_STEPS} turns about its up axis, an arc of "
            f"{arc_deg} deg puts {least:.0%} there: kept {how}, turned {turn:.0f} deg "
            f"(energy {energy_change:+.3g} per point)")
    return [(st.energy, label, st), *converged]


def yaw_about(axis: np.ndarray, Q: np.ndarray) -> float:
    """The angle (radians, [0, 2π)) of the rotation ``Q`` ``(3, 3)`` about the unit ``axis``
    (its component about that axis, for a rotation close to one about it)."""
    sin = float(axis @ np.array([Q[2, 1] - Q[1, 2], Q[0, 2] - Q[2, 0], Q[1, 0] - Q[0, 1]])) / 2
    cos = (float(np.trace(Q)) - 1.0 - (1.0 - float(axis @ Q @ axis))) / 2.0
    return math.atan2(sin, cos) % (2.0 * math.pi)


def circular_runs(flags: np.ndarray) -> list[tuple[int, int]]:
    """``[(start, length)]`` of the runs of ``True`` in the circular ``flags``, by start (a
    run that wraps starts near the end); ``[(0, len)]`` when all are ``True``."""
    n = len(flags)
    if flags.all():
        return [(0, n)]
    off = int(np.argmin(flags))  # a False: no run crosses it
    runs, begin = [], None
    for k in range(1, n + 1):
        i = (off + k) % n
        if flags[i] and begin is None:
            begin = i
        elif not flags[i] and begin is not None:
            runs.append((begin, (i - begin) % n))
            begin = None
    return sorted(runs)


def longest_circular_run(flags: np.ndarray) -> tuple[int, int]:
    """``(start, length)`` of the longest run of ``True`` in the circular ``flags`` (some
    ``True``; the first by start among equals)."""
    return max(circular_runs(flags), key=lambda run: run[1])


def yaw_in_arc(angle: float, first: float, span: float) -> float:
    """``angle`` (radians) if it lies in the arc from ``first`` going ``span`` radians round
    (anticlockwise), else the arc's nearer end, in [0, 2π)."""
    two_pi = 2.0 * math.pi
    u = (angle - first) % two_pi
    if u <= span:
        return angle % two_pi
    return (first + span) % two_pi if u - span < two_pi - u else first % two_pi


def _circular_distance(a: float, b: float) -> float:
    d = (a - b) % (2.0 * math.pi)
    return min(d, 2.0 * math.pi - d)

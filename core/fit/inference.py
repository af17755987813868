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

The pieces: ``core.fit.params`` (options, result, input checks), ``core.fit.em_steps`` (the
closed-form steps), ``core.fit.em`` (the EM loops and the multi-start); here the fit that drives
them (subsets, starts, finalists, occlusion, the retry) and the way back to metres.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import replace
from functools import partial

import numpy as np
from shapespace.core.data.sampling import farthest_point_indices, silhouette_violation
from shapespace.core.errors import InvalidInputError
from shapespace.core.fit.confidence import assess
from shapespace.core.fit.em import (
    EMState,
    energies_at_common_sigma,
    run_em,
    run_starts,
    start_rotations,
)
from shapespace.core.fit.em_steps import SIGMA2_FLOOR, initial_sigma2
from shapespace.core.fit.params import (
    ENERGIES,
    MIN_POINTS,
    Hypothesis,
    InferenceParams,
    InferenceResult,
    prior_matrix,
    validate_observation,
    validate_params,
    validate_viewpoint,
)
from shapespace.core.fit.strays import drop_strays
from shapespace.core.fit.yaw_sweep import sweep_yaw
from shapespace.core.metrics import fraction_within
from shapespace.core.transforms import matrix_to_quaternion, rotation_angle

__all__ = [
    "ENERGIES", "MIN_POINTS", "PRETHIN_POINTS", "Hypothesis", "InferenceParams",
    "InferenceResult", "infer",
    "noise_estimate", "reduce_observation", "validate_observation", "validate_params",
    "validate_viewpoint",
]  # fmt: skip

# Clouds above this size are randomly thinned before the voxel filter: the voxel filter's
# bisection over 10^7 points would cost seconds for no gain in a fit of a few hundred points.
PRETHIN_POINTS = 50_000


def reduce_observation(
    Y: np.ndarray, max_points: int, rng: np.random.Generator
) -> tuple[np.ndarray, list[str]]:
    """At most ``max_points`` points: random pre-thinning of huge clouds, then a voxel filter."""
    from shapespace.core.data.sampling import voxel_downsample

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
    model,
    observed: np.ndarray,
    params: InferenceParams = InferenceParams(),  # noqa: B008 - frozen: a safe shared default
    *,
    free_space: Callable[[np.ndarray], float] | None = None,
    point_views: np.ndarray | None = None,
    judge: bool = True,
) -> InferenceResult:
    """Fit latent and rigid transform of ``model`` to ``observed`` ``(N, 3)`` metres.

    Raises :class:`InvalidInputError` for empty, too small (< 10 points), non-finite or
    zero-extent clouds. Clouds larger than ``params.max_points`` are voxel-downsampled (noted).
    ``fit_quality`` = fraction of the (downsampled) observed points that lie within
    ``quality_distance`` of the completed shape: near 1 for a good fit, low when the shape or
    pose is wrong or the cloud is not of this category.

    ``free_space``: what the sensor saw besides the points, as a function of a completed
    shape ``(K, 3)`` (metres, this cloud's frame) giving the fraction of it the sensor would
    have seen in front of what it measured (a depth frame's
    :func:`~shapespace.core.perception.free_space.free_space_violation`). ``None``: with a
    ``params.viewpoint``, the cloud's own silhouette from there
    (:func:`~shapespace.core.data.sampling.silhouette_violation`). Used on ambiguous views
    only (``params.free_space``).

    ``point_views`` ``(N,)`` ints: with ``params.viewpoints`` (several sensors), the index of
    the sensor that saw each observed point (may be left out for a single viewpoint). Each
    sensor's points are thinned to its share of ``max_points`` (and its strays left out) on
    their own; the occlusion step and the default free-space check use each sensor with its
    own points.

    ``judge``: the verdict from the cloud alone (``suspect``, ``reasons``, ``coverage``:
    :func:`~shapespace.core.fit.confidence.assess`); ``False``: unset, for a caller that
    judges the fit once itself, with more (a depth frame's free space, support, noise).
    """
    t0 = time.perf_counter()
    validate_params(params)
    Y_m = validate_observation(observed)
    views = _point_views(point_views, params, len(Y_m))
    rng = np.random.default_rng(params.seed)
    if views is None:
        Y_fit, notes = reduce_observation(Y_m, params.max_points, rng)
        if params.strays:
            Y_fit, note = drop_strays(Y_fit)
            if note:
                notes.append(note)
    else:
        Y_fit, views, notes = _reduce_views(Y_m, views, params, rng)
    if not params.free_space:
        free_space = None
    elif free_space is None and params.viewpoint is not None:
        free_space = partial(silhouette_violation, observed=Y_fit,
                             viewpoint=np.asarray(params.viewpoint, dtype=float))
    elif free_space is None and params.viewpoints is not None:
        free_space = partial(_views_silhouette, observed=Y_fit, views=views,
                             eyes=np.asarray(params.viewpoints, dtype=float))
    res = _fit(model, Y_fit, params, list(notes), free_space, views)
    if (params.rotations == "yaw" and params.retry_quality is not None
            and _quality_beyond_noise(model, Y_fit, res, params) < params.retry_quality):
        # the yaw starts assume the object is roughly upright; a poor fit may be a tilted
        # one: try the tilted starts too and keep the lower energy (same data, same objective)
        alt = _fit(model, Y_fit, replace(params, rotations="full"), list(notes), free_space,
                   views)
        # a tilted pose must explain the view clearly better: among 80 starts some wrong pose
        # (an upside-down mug, say) often scores a little lower on a noisy or partial view
        better = alt.energy < res.energy - params.retry_margin
        kept, other = (alt, res) if better else (res, alt)
        res = replace(kept, notes=kept.notes + (
            f"yaw starts explained {res.fit_quality:.2f} of the points (< retry_quality "
            f"{params.retry_quality:g}): retried with tilted starts; kept the "
            f"{'tilted' if kept is alt else 'yaw'} fit (E {kept.energy:.4g} vs "
            f"{other.energy:.4g})",))
    res = replace(res, notes=tuple(dict.fromkeys(res.notes)), observed_points=len(Y_m))
    if judge:
        v = assess(res, Y_m, float(model.scale))
        res = replace(res, suspect=v.suspect, reasons=v.reasons, coverage=v.coverage)
    return replace(res, seconds=time.perf_counter() - t0)


def _fit(model, Y_fit: np.ndarray, params: InferenceParams, notes: list[str],
         free_space: Callable[[np.ndarray], float] | None = None,
         views: np.ndarray | None = None) -> InferenceResult:
    """One multi-start fit of ``model`` to the reduced observation ``Y_fit`` ``(N, 3)`` metres
    (see :func:`infer`; ``views (N,)``: each point's sensor, with ``params.viewpoints``);
    ``seconds`` is left for the caller to set."""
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

    def to_metres(st: EMState) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        # obs = mscale·(s R D_n + t_n) + y_c, D_n = (D_m - center)/mscale
        t_m = mscale * st.t + y_c - st.s * st.R @ center
        D_n = base_full + np.tensordot(st.x, basis_full, axes=1) if q else base_full
        return st.R, t_m, mscale * (st.s * D_n @ st.R.T + st.t) + y_c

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
    up = up / np.linalg.norm(up)  # the upright starts' axes must be unit (validated non-zero)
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
    # compare starts at one common σ² (energies at different σ² are not comparable)
    energies = energies_at_common_sigma(states, Y_coarse, base_c, basis_c, params,
                                        prior_precision)
    scored = []
    R_prior = prior_matrix(params)
    for (label, _), st, e in zip(starts, states, energies, strict=True):
        # weak preference for the canonical orientation: decides between starts that explain
        # the cloud equally well (a mug seen from behind its handle is symmetric)
        cos = (float(np.trace(R_prior.T @ st.R)) - 1.0) / 2.0
        penalty = params.rotation_prior * (1.0 - cos) / 2.0
        scored.append((float(e) + penalty, label, st))
    scored.sort(key=lambda v: v[0])
    # finalists: the best start plus the next ones whose rotation differs by > 90° (far apart,
    # so that on a symmetric view they stay apart and the energy gap shows the ambiguity); each is
    # refined and the lowest final energy (same objective, σ² included) wins
    finalists = [scored[0]]
    for cand in scored[1:]:
        if len(finalists) >= params.finalists:
            break
        if all(_angle_between(cand[2].R, f[2].R) > math.radians(90.0) for f in finalists):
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
                    if _angle_between(st.R, best_st.R) > math.radians(30.0)]
        if distinct:
            energy_gap = (min(distinct) - e_best) / len(Y_coarse)
        runners = [(e, lb, st) for e, lb, st in converged[1:]
                   if _angle_between(st.R, best_st.R) > math.radians(30.0)]
        converged = converged[:1]
    ambiguous = energy_gap is not None and energy_gap < params.ambiguity_gap
    if ambiguous:  # the alternatives go through the fine level too (listed, not chosen)
        converged += [r for r in runners if (r[0] - e_best) / len(Y_coarse)
                      < params.ambiguity_gap]
    if ambiguous:
        notes.append(
            f"pose ambiguous: a pose more than 30 degrees away explains the view almost as "
            f"well (energy gap {energy_gap:.3g} per point < {params.ambiguity_gap:g}); the "
            "view may hide what fixes the orientation (e.g. a mug's handle): look again "
            "from another side")
    if ambiguous and (free_space is not None or params.rotation_prior > 0) \
            and params.coarse_iterations:
        swept = sweep_yaw(converged, free_space, Y_coarse, base_c, basis_c, params,
                          prior_precision, s2_floor, em, lambda st: to_metres(st)[2], notes)
        if swept is not converged:
            converged, e_best = swept, swept[0][0]
            energy_gap = (min(e for e, _, _ in swept[1:]) - e_best) / len(Y_coarse)
    refined = []
    if params.occlusion:  # candidates of the occlusion step: all points, farthest-point order
        order = getattr(model, "point_order", None)
        if order is None:
            order = farthest_point_indices(base_full, len(base_full))
    occlusion_notes: dict[str, str] = {}  # per candidate; only the result's is kept
    for _, label, st in converged:
        sub = fit_idx
        if params.occlusion:
            visible, note = _unoccluded_subset(
                base_full, basis_full, order, st, Y_ref, params, y_c, mscale,
                None if views is None else views[y_fit_idx])
            if visible is not None:
                # the fine level's point budget goes to the side that was seen: the first
                # visible points of the farthest-point order (not the visible part of the
                # usual subset, which would leave ~half of them)
                sub = visible[: params.model_points] if params.model_points else visible
            if note:
                occlusion_notes.setdefault(label, note)
        st = run_em(Y_ref, base_full[sub], basis_full[:, sub], st, params, prior_precision,
                    params.max_iterations, params.tolerance, **em)
        refined.append((st.energy, label, st, len(sub)))
    n_alternatives = len(refined) - 1 if ambiguous and params.coarse_iterations else 0
    if n_alternatives:
        # the result is the coarse level's choice; the others are its alternatives, listed in
        # the coarse level's order
        _, best_label, best, n_model = refined[0]
    else:
        _, best_label, best, n_model = min(refined, key=lambda v: v[0])
        if len(refined) > 1:
            notes.append(f"refined {len(refined)} starts: " + ", ".join(
                f"{lb} E={e / len(Y_ref):.4g}" for e, lb, _, _ in refined))
    if best_label in occlusion_notes:
        notes.append(occlusion_notes[best_label])
    tau = params.quality_distance if params.quality_distance is not None else 0.1 * mscale

    R, translation, completed = to_metres(best)
    s = best.s
    fit_quality = fraction_within(Y_fit, completed, tau)
    alternatives = []
    for k, (_, label, st, _) in enumerate(refined[1:1 + n_alternatives], start=1):
        R_k, t_k, c_k = to_metres(st)
        alternatives.append(Hypothesis(
            latent=st.x.copy(), rotation=matrix_to_quaternion(R_k), translation=t_k,
            scale=float(st.s), energy_gap=float((converged[k][0] - e_best) / len(Y_coarse)),
            fit_quality=fraction_within(Y_fit, c_k, tau), start=label, completed=c_k))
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
        alternatives=tuple(alternatives),
    )


def _unoccluded_subset(
    base: np.ndarray, basis: np.ndarray, candidates: np.ndarray, st: EMState, Y: np.ndarray,
    params: InferenceParams, y_c: np.ndarray, mscale: float,
    views: np.ndarray | None = None,
) -> tuple[np.ndarray | None, str]:
    """The ``candidates`` (canonical indices, order kept) that the state ``st`` does not put
    behind the observed surface ``Y`` (normalised frame), and a note; ``None`` on a view that
    covers most of the shape (no note), or when the occlusion test cannot be used (a note
    may say why). See ``InferenceParams.occlusion``."""
    from scipy.spatial import cKDTree
    from shapespace.core.data.sampling import unoccluded_indices

    D = base + np.tensordot(st.x, basis, axes=1) if len(st.x) else base
    T = st.s * D @ st.R.T + st.t  # (M, 3) the whole shape, normalised observation frame
    near = cKDTree(Y).query(T)[0] < 2.0 * math.sqrt(st.sigma2)
    coverage = float(near.mean())
    if coverage >= params.occlusion_coverage or not near.any():
        return None, ""
    if params.viewpoints is not None:
        return _unoccluded_views(T, candidates, Y, params, y_c, mscale, views, coverage)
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
        f"partial view: refined on canonical points not hidden behind it ({len(keep)} of "
        f"{len(candidates)}; {how})")


def _unoccluded_views(T: np.ndarray, candidates: np.ndarray, Y: np.ndarray,
                      params: InferenceParams, y_c: np.ndarray, mscale: float,
                      views: np.ndarray, coverage: float) -> tuple[np.ndarray | None, str]:
    """The occlusion step with several sensors: the ``candidates`` that at least one sensor
    (``params.viewpoints``) does not see hidden behind its own points (``Y`` ``(N, 3)``
    normalised, ``views (N,)`` their sensors), order kept; see :func:`_unoccluded_subset`."""
    from shapespace.core.data.sampling import unoccluded_indices

    reach = float(np.sqrt(((T - T.mean(0)) ** 2).sum(1).max()))
    seen = np.zeros(len(candidates), dtype=bool)
    used = 0
    for k, vp in enumerate(params.viewpoints):
        eye = (np.asarray(vp, dtype=float) - y_c) / mscale
        mine = Y[views == k]
        if len(mine) < 2 or np.linalg.norm(eye - T.mean(0)) < reach:
            continue  # no points of its own left, or a sensor inside the shape
        try:
            keep = unoccluded_indices(T[candidates], mine, eye, params.occlusion_margin)
        except InvalidInputError:
            continue
        seen[keep] = True
        used += 1
    if not used or seen.sum() < MIN_POINTS:
        return None, ""
    keep = candidates[seen]
    return keep, (
        f"partial view ({coverage:.0%} of the shape near the points): refined on canonical "
        f"points not hidden behind them from at least one of {used} viewpoints "
        f"({len(keep)} of {len(candidates)})")


def _point_views(point_views: np.ndarray | None, params: InferenceParams,
                 n: int) -> np.ndarray | None:
    """``(n,)`` ints, each point's sensor in ``params.viewpoints`` (``None`` without them),
    or :class:`InvalidInputError`."""
    if params.viewpoints is None:
        if point_views is not None:
            raise InvalidInputError("point_views needs params.viewpoints (one per sensor)")
        return None
    if point_views is None:
        if len(params.viewpoints) != 1:
            raise InvalidInputError("several viewpoints need point_views: each point's sensor")
        return np.zeros(n, dtype=int)
    v = np.asarray(point_views)
    if v.shape != (n,) or not np.issubdtype(v.dtype, np.integer):
        raise InvalidInputError(f"point_views must be {n} integers, one per observed point")
    if n and (v.min() < 0 or v.max() >= len(params.viewpoints)):
        raise InvalidInputError("point_views must index params.viewpoints")
    return v.astype(int)


def _reduce_views(Y: np.ndarray, views: np.ndarray, params: InferenceParams,
                  rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Each sensor's points thinned to its share of ``params.max_points`` (by its share of
    the points) and, with ``params.strays``, without its strays: ``(K, 3)``, their sensors
    ``(K,)`` and the notes."""
    parts, labels, notes = [], [], []
    for k in np.unique(views):
        mine = Y[views == k]
        budget = max(MIN_POINTS, int(round(params.max_points * len(mine) / len(Y))))
        mine, _ = reduce_observation(mine, budget, rng)
        if params.strays:
            mine, note = drop_strays(mine)
            if note:
                notes.append(f"frame {k + 1}: {note}")
        parts.append(mine)
        labels.append(np.full(len(mine), k))
    Y_fit, out = np.concatenate(parts), np.concatenate(labels)
    if len(Y_fit) < len(Y):
        notes.append(f"downsampled {len(Y)} observed points of {len(parts)} frames to "
                     f"{len(Y_fit)} (voxel filter, each frame its share)")
    return Y_fit, out, notes


def _views_silhouette(completed: np.ndarray, observed: np.ndarray, views: np.ndarray,
                      eyes: np.ndarray) -> float:
    """:func:`silhouette_violation` of ``completed (M, 3)`` summed over the sensors
    ``eyes (K, 3)``, each with its own points of ``observed (N, 3)`` (``views (N,)``)."""
    return float(sum(silhouette_violation(completed, observed[views == k], eye)
                     for k, eye in enumerate(eyes) if (views == k).sum() >= 2))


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


def _angle_between(A: np.ndarray, B: np.ndarray) -> float:
    """Angle (radians) between rotations ``A`` and ``B`` ``(3, 3)``."""
    return float(rotation_angle(A.T @ B))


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
    return res.fit_quality if tau_noise <= tau else fraction_within(Y, res.completed, tau_noise)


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

"""The options and the result of a fit (:func:`core.fit.inference.infer`), and the checks of its
inputs.

Apart from ``core.fit.inference`` so that the EM loops (``core.fit.em``), which read the options, do
not import the fit that drives them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from shapespace.core.errors import InvalidInputError

ENERGIES = ("cpd", "paper")
MIN_POINTS = 10
# the rotation_prior of "the object stands roughly as the canonical one" in the front ends and
# the grasp trials: weak against the energy (0.02 per point at 45° on the coarse level), so it
# only decides what the view leaves open (the yaw sweep needs only its sign)
ORIENTATION_PRIOR = 20.0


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
    points hidden behind the observed surface (:func:`core.data.sampling.unoccluded_indices`,
    ``occlusion_margin`` × the model's RMS radius deep): otherwise the observed front
    surface pulls on the shape's back (a mug's inner wall, the far side at the silhouette)
    and the whole shape drifts a few millimetres towards the camera. ``viewpoint``: where the
    sensor was, metres, in the cloud's frame (``(0, 0, 0)`` for a cloud in camera
    coordinates); ``None``: estimated from the coarse fit (the direction from the model's
    centre to its observed part, from far away).
    ``viewpoints``: several sensors (a fit of several frames, :mod:`core.perception.frames`):
    one position per frame, metres, in the cloud's frame; :func:`infer` then takes each
    observed point's frame (``point_views``) and a canonical point counts as seen when it is
    not hidden behind its own frame's points from at least one of them. Exclusive with
    ``viewpoint``.
    ``free_space``: on an ambiguous view whose sensor is known (``viewpoint``, or a depth
    frame's check given to :func:`infer`), sweep the pose about the up axis and keep the
    hypothesis that puts no part of the shape where the sensor would have seen it and did
    not (:func:`core.data.sampling.silhouette_violation`): a mug whose body hides its handle
    gets its handle behind the body, in the middle of the arc the view leaves open.
    ``rotation_prior``: weight of a preference for the model's canonical orientation in the
    cloud's frame (``rotation_prior · (1 − cos θ) / 2`` on the multi-start's energies, θ the
    start's rotation angle), for a caller who knows roughly how the object stands (the
    paper's experiments: misaligned by at most a few tens of degrees). It decides what the
    view leaves open: between starts that explain the cloud equally well, and on an
    ambiguous view, which yaw the sweep keeps of the arc that explains the view (and, with a
    known sensor, puts nothing in its free space): the one nearest to the canonical
    orientation instead of the middle. 0 (default): any yaw.
    ``prior_rotation``: the orientation that ``rotation_prior`` prefers, a unit quaternion
    ``[w, x, y, z]`` of the canonical frame in the cloud's frame (``None``: the identity,
    the model standing in the cloud's frame as in its own; a depth frame's camera pose sets
    it so that the preference is the robot base's).
    ``strays``: leave out the cloud's stray points (isolated points away from the surface,
    :func:`core.fit.strays.drop_strays`, noted) when they are at least 1 % of it: the
    farthest-point subsets of the fit would pick them first.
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
    prior_rotation: tuple[float, float, float, float] | None = None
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
    free_space: bool = True
    viewpoints: tuple[tuple[float, float, float], ...] | None = None
    strays: bool = True
    seed: int = 0


@dataclass(frozen=True)
class Hypothesis:
    """An alternative explanation of an ambiguous view: a distinct pose (> 30° from the
    result's) with its own latent, refined like the result. Same conventions as
    :class:`InferenceResult`; ``energy`` per point on the coarse level, where it was
    compared with the result's (``energy_gap`` = this − the result's)."""

    latent: np.ndarray  # (q,)
    rotation: np.ndarray  # (4,) wxyz
    translation: np.ndarray  # (3,) metres
    scale: float
    energy_gap: float
    fit_quality: float
    start: str
    completed: np.ndarray  # (M, 3) metres, observation frame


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
    # on an ambiguous view, the distinct runner-up poses, best first (empty otherwise)
    alternatives: tuple[Hypothesis, ...] = ()
    # the verdict (core.fit.confidence.assess, set by infer; a depth frame's complete_depth
    # puts its richer one here): suspect = probably wrong, reasons in plain words, coverage =
    # the share of the completed shape within 10 % of the model's RMS radius of a point
    suspect: bool = False
    reasons: tuple[str, ...] = ()
    coverage: float | None = None
    observed_points: int = 0  # points of the cloud given to infer (before any downsampling)

    def to_dict(self, model=None, grasps=None, *, folder=None,
                refine: bool = False) -> dict[str, Any]:
        """The result as JSON-ready plain types, with the field names of every front end
        (the REST API's completion schema, ``shapespace complete --json``).

        ``model`` (the fitted ``ShapeModel``) names the model and warps ``grasps`` (default:
        the model's own) into the observation's frame, for the result and each alternative;
        without it ``grasps`` are empty. ``folder``: the model folder it was loaded from, for
        ``source`` (``"shipped"`` or ``"user"``) and ``folder`` (both ``None`` without it).
        ``refine``: the result's grasps refined on its completed mesh, with ``refinement``
        (``core.grasping.refine.refine_answer``; a model with a surface, else
        ``InvalidInputError``).
        """
        chosen = () if model is None else tuple(model.grasps if grasps is None else grasps)
        if refine:
            from shapespace.core.grasping.refine import refine_answer

            return refine_answer(model, self.to_dict(model, grasps, folder=folder))
        return {
            **result_envelope(model, folder),
            "frame": "cloud",
            **_fit_fields(self),
            "grasps": _warped(model, chosen, self),
            "alternatives": [
                {"rank": rank, **_pose_fields(h), "energy_gap": float(h.energy_gap),
                 "fit_quality": float(h.fit_quality), "start": str(h.start),
                 "grasps": _warped(model, chosen, h)}
                for rank, h in enumerate(self.alternatives, start=1)
            ],
        }


def result_envelope(model, folder) -> dict[str, Any]:
    """``{model, source, folder, wait_seconds}`` of a result: which model and which copy of
    it (``source`` ``"shipped"`` when ``folder`` lies in the shipped models, else ``"user"``;
    ``None`` when the folder is not known)."""
    from pathlib import Path

    from shapespace.core.space.store import SHIPPED_MODELS_DIR

    source = None
    if folder is not None:
        folder = Path(folder).resolve()
        source = "shipped" if folder.is_relative_to(SHIPPED_MODELS_DIR.resolve()) else "user"
    return {"model": None if model is None else str(model.name), "source": source,
            "folder": None if folder is None else str(folder), "wait_seconds": 0.0}


def _pose_fields(h) -> dict[str, Any]:
    return {"latent": np.asarray(h.latent, float).tolist(),
            "rotation": np.asarray(h.rotation, float).tolist(),
            "translation": np.asarray(h.translation, float).tolist(),
            "scale": float(h.scale)}


def _fit_fields(r: InferenceResult) -> dict[str, Any]:
    """The fit's own fields of :meth:`InferenceResult.to_dict` (no grasps, no model)."""
    energy = float(r.energy)
    if not math.isfinite(energy):  # JSON has no inf: a huge finite number keeps the order
        energy = float(np.nan_to_num(energy, posinf=1e300, neginf=-1e300))
    return {
        **_pose_fields(r),
        "energy": energy,
        "sigma2": float(r.sigma2),
        "fit_quality": float(r.fit_quality),
        "iterations": int(r.iterations),
        "seconds": float(r.seconds),
        "start": str(r.start),
        "notes": [str(n) for n in r.notes],
        "ambiguous": bool(r.ambiguous),
        "energy_gap": None if r.energy_gap is None else float(r.energy_gap),
        "points": np.asarray(r.completed, float).tolist(),
        "observed_points": int(r.observed_points),
        "suspect": bool(r.suspect),
        "reasons": [str(x) for x in r.reasons],
        "coverage": None if r.coverage is None else float(r.coverage),
    }


def _warped(model, grasps: tuple, h) -> list[dict[str, Any]]:
    """``grasps`` warped through the latent and pose of ``h`` (a result or hypothesis), JSON."""
    if model is None or not grasps:
        return []
    from shapespace.core.data.grasps import grasps_to_json
    from shapespace.core.grasping.warp import warp_poses

    with np.errstate(all="ignore"):
        warped = warp_poses(model, np.asarray(h.latent, float), grasps,
                            rotation=np.asarray(h.rotation, float),
                            translation=np.asarray(h.translation, float), scale=float(h.scale))
    return grasps_to_json(warped)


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
    # column by column: the same extent, and numpy's min / max over axis 0 of an (N, 3)
    # array is many times slower than over one strided column
    extent = max(float(np.ptp(Y[:, j])) for j in range(3))
    if extent < 1e-9:
        raise InvalidInputError("observed cloud has zero extent (all points are equal)")
    return Y


def prior_matrix(params: InferenceParams) -> np.ndarray:
    """``(3, 3)``: the rotation ``params.rotation_prior`` prefers (``prior_rotation``)."""
    if params.prior_rotation is None:
        return np.eye(3)
    from shapespace.core.transforms import quaternion_to_matrix

    return quaternion_to_matrix(np.asarray(params.prior_rotation, dtype=float))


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
    """:class:`InvalidInputError` naming the first option of ``params`` out of range."""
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
    if params.prior_rotation is not None:
        q = np.asarray(params.prior_rotation, dtype=float)
        if q.shape != (4,) or not np.isfinite(q).all() or abs(np.linalg.norm(q) - 1.0) > 1e-6:
            raise InvalidInputError("prior_rotation must be a unit quaternion [w, x, y, z]")
    if not (params.sigma_floor >= 0 and params.rotation_prior >= 0 and params.tolerance >= 0):
        raise InvalidInputError("sigma_floor, rotation_prior and tolerance must be >= 0")
    if params.start_sigma is not None and not params.start_sigma > 0:
        raise InvalidInputError("start_sigma must be positive (or None)")
    if not (0 < params.occlusion_margin < math.inf and 0 < params.occlusion_coverage <= 1):
        raise InvalidInputError("occlusion_margin must be > 0 and occlusion_coverage in (0, 1]")
    if params.viewpoint is not None:
        validate_viewpoint(params.viewpoint)
    if params.viewpoints is not None:
        if params.viewpoint is not None:
            raise InvalidInputError("give viewpoint (one sensor) or viewpoints (several), not both")
        if len(params.viewpoints) < 1:
            raise InvalidInputError("viewpoints must hold at least one position")
        for vp in params.viewpoints:
            validate_viewpoint(vp)
    up = np.asarray(params.up, dtype=float)
    if up.shape != (3,) or not np.isfinite(up).all() or np.linalg.norm(up) < 1e-9:
        raise InvalidInputError("up must be a finite non-zero 3-vector")

"""Checks of client input before any work is done: names, numbers, clouds, latents, poses,
sizes; and the limits they enforce.

Every check raises ``core.errors.InvalidInputError`` (``PayloadTooLargeError`` for sizes) with
a message naming the offending field, so the API can answer 4xx without further handling.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from typing import Any

import numpy as np
from shapespace.core.errors import InvalidInputError

from .errors import PayloadTooLargeError

# used with fullmatch only: "$" of re.match also matches before a final newline ("evil\n")
MODEL_NAME = re.compile(r"[a-z0-9][a-z0-9_-]{0,63}")
JOB_ID = re.compile(r"[0-9a-f]{32}")
MESH_EXTENSIONS = ("obj", "ply", "stl", "off", "glb")
MAX_LATENT_ABS = 1e4  # far beyond any sensible latent; keeps deformations finite
MAX_ALPHA_ABS = 100.0
MAX_COORD_ABS = 1e6  # metres; rejects absurd inputs before they overflow
MAX_POSES = 256  # poses of one warp request
MAX_GRASPS = 64  # grasps of one model: far more than a gripper needs, bounded so warps stay cheap
MAX_GRASP_POSES = 16  # poses of one grasp (approach, pre-grasp, grasp, lift, ...)
# a cloud whose RMS radius is outside [SCALE_RATIO_MIN, SCALE_RATIO_MAX] x the model's cannot
# be of the category in metres (a partial view of the shape is typically 0.5-1x; a cloud in
# millimetres is 1000x): generous bounds, so that only a wrong unit is refused
SCALE_RATIO_MIN = 0.2
SCALE_RATIO_MAX = 5.0
MAX_JOBS_KEPT = 64
MAX_TRAINING_FILES = 256


# ----------------------------------------------------------------------------- names


def is_name(value: Any) -> bool:
    """Whether ``value`` is a string of the model/instance/category name form."""
    return isinstance(value, str) and MODEL_NAME.fullmatch(value) is not None


def is_job_id(value: Any) -> bool:
    """Whether ``value`` has the form of a job id (32 lowercase hex digits)."""
    return isinstance(value, str) and JOB_ID.fullmatch(value) is not None


def validate_model_name(name: Any) -> str:
    """``name`` if it matches ``MODEL_NAME``, else ``InvalidInputError``."""
    if not is_name(name):
        raise InvalidInputError(
            "model name must be 1-64 characters of a-z, 0-9, '_' or '-', starting with a letter "
            "or digit"
        )
    return name


def validate_category(category: Any) -> str:
    """``category`` if it matches ``MODEL_NAME``, else ``InvalidInputError``."""
    if not is_name(category):
        raise InvalidInputError("category must be 1-64 characters of a-z, 0-9, '_' or '-'")
    return category


# ----------------------------------------------------------------------------- sizes


def check_upload_size(size: int, limit: int, described: str) -> None:
    """``PayloadTooLargeError("<described>; the limit is <limit>")`` when ``size > limit``."""
    if size > limit:
        raise PayloadTooLargeError(f"{described}; the limit is {limit}")


# ----------------------------------------------------------------------------- numbers


def numbers(value: Any, where: str) -> np.ndarray:
    """A flat list of finite non-boolean numbers as ``(n,)`` float64."""
    if isinstance(value, np.ndarray):
        arr = np.asarray(value, dtype=float).ravel()
    else:
        if not isinstance(value, (list, tuple)) or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in value
        ):
            raise InvalidInputError(f"{where}: expected a list of numbers")
        arr = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{where}: numbers must be finite")
    return arr


def scalar(value: Any, where: str) -> float:
    """A finite real number (Python or numpy; never a boolean) as ``float``."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(
        value, (int, float, np.integer, np.floating)
    ):
        raise InvalidInputError(f"{where}: expected a number")
    v = float(value)
    if not math.isfinite(v):
        raise InvalidInputError(f"{where}: expected a finite number")
    return v


MAX_ROTATION_PRIOR = 1000.0


def validate_rotation_prior(value: Any) -> float:
    """``InferenceParams.rotation_prior`` from a request: a number in [0, 1000]."""
    try:
        v = scalar(value, "rotation_prior")
    except InvalidInputError:
        v = math.nan
    if not 0.0 <= v <= MAX_ROTATION_PRIOR:
        raise InvalidInputError(f"rotation_prior must be a number in [0, {MAX_ROTATION_PRIOR:g}]")
    return v


def validate_points(points: Any, where: str = "points") -> np.ndarray:
    """``(N, 3)`` finite float64 (at least 10 points) from a list of triples or an array.

    Checked here, before a fit worker is taken: the fit's own checks
    (``core.fit.inference.validate_observation``: shape, size, finite, extent) plus JSON's list
    form and a bound on the coordinates.
    """
    from shapespace.core.fit.inference import validate_observation

    if not isinstance(points, np.ndarray):
        if not isinstance(points, (list, tuple)) or not all(
            isinstance(p, (list, tuple))
            and len(p) == 3
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in p)
            for p in points
        ):
            raise InvalidInputError(f"{where}: expected a list of [x, y, z] number triples")
    try:
        arr = validate_observation(points)
    except InvalidInputError as exc:
        raise InvalidInputError(f"{where}: {exc}") from None
    if np.abs(arr).max() > MAX_COORD_ABS:
        raise InvalidInputError(f"{where}: coordinates beyond {MAX_COORD_ABS:g} m")
    return arr


def validate_viewpoint(viewpoint: Any) -> tuple[float, float, float]:
    """A sensor position: 3 finite numbers (metres) within ``MAX_COORD_ABS``."""
    from shapespace.core.fit.inference import validate_viewpoint as core_viewpoint

    vp = core_viewpoint(viewpoint)
    if max(abs(v) for v in vp) > MAX_COORD_ABS:
        raise InvalidInputError(f"viewpoint: beyond {MAX_COORD_ABS:g} m")
    return vp


def validate_direction(value: Any, where: str = "up") -> tuple[float, float, float]:
    """A direction (e.g. ``up``): 3 finite numbers, not all zero (JSON booleans and strings
    refused), as floats; its length is kept (callers normalise where they need to)."""
    if isinstance(value, (str, bytes)) or not isinstance(value, (list, tuple)) \
            or len(value) != 3 or not all(isinstance(v, (int, float))
                                          and not isinstance(v, bool) for v in value):
        raise InvalidInputError(f"{where} must be 3 numbers [x, y, z]")
    try:
        vec = tuple(float(v) for v in value)
    except OverflowError:  # a JSON integer beyond any float
        raise InvalidInputError(f"{where} must be a finite non-zero vector") from None
    norm = math.hypot(*vec)  # no overflow of the squares for large finite components
    if not math.isfinite(norm) or norm < 1e-9:
        raise InvalidInputError(f"{where} must be a finite non-zero vector")
    return vec


def validate_latent(q: int, latent: Any) -> np.ndarray:
    """``(q,)`` float64 latent within ``±MAX_LATENT_ABS`` for a model with ``q`` components."""
    x = numbers(latent, "latent")
    if x.shape != (q,):
        raise InvalidInputError(f"latent: expected {q} numbers, got {x.size}")
    if np.abs(x).max(initial=0.0) > MAX_LATENT_ABS:
        raise InvalidInputError(f"latent: values beyond ±{MAX_LATENT_ABS:g}")
    return x


def validate_alpha(alpha: Any) -> float:
    """An interpolation weight within ``±MAX_ALPHA_ABS``."""
    a = scalar(alpha, "alpha")
    if abs(a) > MAX_ALPHA_ABS:
        raise InvalidInputError(f"alpha must be within ±{MAX_ALPHA_ABS:g}")
    return a


# ----------------------------------------------------------------------------- poses


def check_pose_bounds(poses: Sequence[Any], where: str) -> None:
    """Positions within ``MAX_COORD_ABS`` and parameters within 1e9, so warps stay finite."""
    for i, p in enumerate(poses):
        if np.abs(p.position).max() > MAX_COORD_ABS:
            raise InvalidInputError(f"{where}[{i}].position: beyond {MAX_COORD_ABS:g} m")
        if any(abs(v) > 1e9 for v in p.params.values()):
            raise InvalidInputError(f"{where}[{i}].params: values beyond 1e9")


def validate_pose_list(poses: Any) -> tuple[Any, ...]:
    """``tuple[core.data.grasps.Pose, ...]`` from a JSON list of 1 to ``MAX_POSES`` pose objects."""
    from shapespace.core.data.grasps import pose_from_json

    if not isinstance(poses, (list, tuple)) or not 1 <= len(poses) <= MAX_POSES:
        raise InvalidInputError(f"poses: expected a list of 1-{MAX_POSES} poses")
    parsed = tuple(pose_from_json(p, f"poses[{i}]") for i, p in enumerate(poses))
    check_pose_bounds(parsed, "poses")
    return parsed


def validate_rigid(
    rotation: Any, translation: Any, scale: Any
) -> tuple[np.ndarray, np.ndarray, float]:
    """``(quaternion (4,) [w, x, y, z] not normalised, translation (3,), scale)`` of a
    similarity ``x' = s R x + t``; the quaternion must be non-zero, the scale in (1e-6, 1e6)."""
    q = numbers(rotation, "rotation")
    if q.shape != (4,) or np.linalg.norm(q) < 1e-9:
        raise InvalidInputError("rotation: expected a non-zero quaternion [w, x, y, z]")
    t = numbers(translation, "translation")
    if t.shape != (3,) or np.abs(t).max() > MAX_COORD_ABS:
        raise InvalidInputError("translation: expected 3 finite numbers (metres)")
    s = scalar(scale, "scale")
    if not 1e-6 < s < 1e6:
        raise InvalidInputError("scale: expected a positive number in (1e-6, 1e6)")
    return q, t, s


# ----------------------------------------------------------------------------- scale


def rms_radius(points: np.ndarray) -> float:
    """RMS distance of ``points (N, 3)`` from their centroid (metres if they are)."""
    p = np.asarray(points, dtype=float)
    return float(np.sqrt(((p - p.mean(axis=0)) ** 2).sum(axis=1).mean()))


def scale_factor(points: np.ndarray, model_radius: float, *, rescale: bool = False) -> float:
    """``1.0`` when the cloud ``(N, 3)`` can be of the model's size in metres; otherwise
    ``InvalidInputError`` with the reason, or with ``rescale`` the power of ten (1e-3 for
    millimetres, 1e-2 for centimetres, ...) that brings its RMS radius nearest the model's
    ``model_radius`` (metres)."""
    r = rms_radius(points)
    if not model_radius > 0 or not r > 0:
        return 1.0
    ratio = r / model_radius
    if SCALE_RATIO_MIN <= ratio <= SCALE_RATIO_MAX:
        return 1.0
    if rescale:
        k = 10.0 ** -round(math.log10(ratio))
        if SCALE_RATIO_MIN <= ratio * k <= SCALE_RATIO_MAX:
            return k
    hint = " (millimetres? send metres, or set rescale=true)" if ratio > 100 else ""
    raise InvalidInputError(
        f"points: the cloud's RMS radius is {r:.4g}, {ratio:.3g} times the model's "
        f"{model_radius:.4g} m; a cloud of this category in metres is within "
        f"[{SCALE_RATIO_MIN:g}, {SCALE_RATIO_MAX:g}] times{hint}"
    )

"""Grasps: ordered control poses defined on the canonical shape, and their JSON form.

JSON schema of a grasp file (``grasps.json`` in a model folder)::

    {"version": 3,                       # increases by one on every save
     "grasps": [{"name": "handle",
                 "poses": [{"name": "pre-grasp",
                            "position": [x, y, z],          # metres, canonical frame
                            "quaternion": [w, x, y, z],     # unit, scalar first
                            "params": {"opening": 0.08}}]}]}  # optional numbers

The warping of grasps through a deformation field lives here too (``warp_poses``).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from shapespace.core.errors import ConflictError, InvalidInputError
from shapespace.core.space import (
    ShapeModel,
    canonical_shape,
    deformation,
    displacement,
    field_jacobian,
)
from shapespace.core.transforms import normalize_quaternion

NAME_PATTERN = re.compile(r"^[A-Za-z0-9_. -]{1,64}$")
MAX_GRASPS = 256
MAX_POSES = 64


@dataclass(frozen=True)
class Pose:
    """One control pose: ``position`` ``(3,)`` metres, ``quaternion`` ``(4,)`` ``[w, x, y, z]``."""

    name: str
    position: np.ndarray
    quaternion: np.ndarray
    params: Mapping[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class Grasp:
    """A grasping action: an ordered tuple of control poses (approach, pre-grasp, grasp, ...)."""

    name: str
    poses: tuple[Pose, ...]


def _name(value: Any, where: str) -> str:
    if not isinstance(value, str) or not NAME_PATTERN.fullmatch(value):
        raise InvalidInputError(
            f"{where}: name must be 1-64 characters of letters, digits, space, '_', '-', '.'"
        )
    return value


def _vector(value: Any, n: int, where: str) -> np.ndarray:
    if (
        not isinstance(value, (list, tuple))
        or len(value) != n
        or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
    ):
        raise InvalidInputError(f"{where}: expected a list of {n} numbers")
    arr = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{where}: numbers must be finite")
    return arr


def pose_from_json(obj: Any, where: str = "pose") -> Pose:
    """Validate and parse one pose object."""
    if not isinstance(obj, Mapping):
        raise InvalidInputError(f"{where}: expected an object")
    unknown = set(obj) - {"name", "position", "quaternion", "params"}
    if unknown:
        raise InvalidInputError(f"{where}: unknown keys {sorted(unknown)}")
    name = _name(obj.get("name", "pose"), where)
    position = _vector(obj.get("position"), 3, f"{where}.position")
    q = _vector(obj.get("quaternion", [1.0, 0.0, 0.0, 0.0]), 4, f"{where}.quaternion")
    if np.linalg.norm(q) < 1e-9:
        raise InvalidInputError(f"{where}.quaternion: must not be zero")
    params = obj.get("params", {}) or {}
    if not isinstance(params, Mapping) or not all(
        isinstance(k, str)
        and isinstance(v, (int, float))
        and not isinstance(v, bool)
        and math.isfinite(v)
        for k, v in params.items()
    ):
        raise InvalidInputError(f"{where}.params: expected an object of finite numbers")
    return Pose(name, position, normalize_quaternion(q), {k: float(v) for k, v in params.items()})


def grasps_from_json(obj: Any) -> tuple[Grasp, ...]:
    """Validate and parse ``{"grasps": [...]}`` or a bare list of grasps."""
    items = obj.get("grasps") if isinstance(obj, Mapping) else obj
    if not isinstance(items, list):
        raise InvalidInputError("grasps: expected a list of grasps")
    if len(items) > MAX_GRASPS:
        raise InvalidInputError(f"grasps: at most {MAX_GRASPS} grasps")
    grasps = []
    for i, g in enumerate(items):
        where = f"grasps[{i}]"
        if not isinstance(g, Mapping):
            raise InvalidInputError(f"{where}: expected an object")
        poses = g.get("poses")
        if not isinstance(poses, list) or not 1 <= len(poses) <= MAX_POSES:
            raise InvalidInputError(f"{where}.poses: expected a list of 1-{MAX_POSES} poses")
        grasps.append(
            Grasp(
                _name(g.get("name"), where),
                tuple(pose_from_json(p, f"{where}.poses[{j}]") for j, p in enumerate(poses)),
            )
        )
    names = [g.name for g in grasps]
    if len(set(names)) != len(names):
        raise InvalidInputError("grasps: grasp names must be unique")
    return tuple(grasps)


def pose_to_json(pose: Pose) -> dict[str, Any]:
    return {
        "name": pose.name,
        "position": [float(v) for v in pose.position],
        "quaternion": [float(v) for v in pose.quaternion],
        "params": {k: float(v) for k, v in pose.params.items()},
    }


def grasps_to_json(grasps: Sequence[Grasp]) -> list[dict[str, Any]]:
    """The JSON list form of ``grasps`` (without the version wrapper)."""
    return [{"name": g.name, "poses": [pose_to_json(p) for p in g.poses]} for g in grasps]


# --------------------------------------------------------------------------------------------
# Grasp files: versioned, atomic, optimistic concurrency

GRASP_FILE_FORMAT_KEYS = {"version", "grasps"}


def read_grasp_file(path: str | os.PathLike) -> tuple[int, tuple[Grasp, ...]]:
    """``(version, grasps)`` of a grasp file; a missing file is version 0 with no grasps.

    Raises :class:`InvalidInputError` for a file that is not a valid grasp file.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        return 0, ()
    except (OSError, UnicodeDecodeError) as exc:
        raise InvalidInputError(f"{p.name}: cannot read grasp file: {exc}") from None
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InvalidInputError(f"{p.name}: not valid JSON: {exc}") from None
    if not isinstance(obj, Mapping):
        raise InvalidInputError(f"{p.name}: expected an object with 'version' and 'grasps'")
    version = obj.get("version", 1)
    if not isinstance(version, int) or isinstance(version, bool) or version < 0:
        raise InvalidInputError(f"{p.name}: 'version' must be a non-negative integer")
    return version, grasps_from_json(obj)


@contextlib.contextmanager
def _folder_lock(folder: Path):
    """An exclusive ``flock`` on ``folder`` for the read-compare-write of a grasp file.

    ``flock`` locks belong to the open file description, so two threads (each opening the
    folder) exclude each other as well as two processes do; no lock file is left behind.
    """
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX: fall back to no inter-process lock
        yield
        return
    fd = os.open(folder, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # closing releases the lock


def write_grasp_file(
    path: str | os.PathLike, grasps: Sequence[Grasp], expected_version: int
) -> int:
    """Save ``grasps`` if the file is still at ``expected_version``; returns the new version.

    Optimistic concurrency: a client reads ``(version, grasps)``, edits, and writes back with
    the version it read. If someone saved in between, :class:`ConflictError` is raised and the
    file is unchanged. The compare and the write happen under an exclusive lock so that two
    writers with the same ``expected_version`` cannot both win. Writes are atomic (temp file +
    ``os.replace``). A missing file has version 0, so the first save is ``expected_version=0``
    and yields version 1.
    """
    from shapespace.core.io import atomic_write_text

    p = Path(path)
    if not isinstance(expected_version, int) or isinstance(expected_version, bool):
        raise InvalidInputError("expected_version must be an integer")
    # validate before taking the lock: a bad payload never touches the file
    payload = grasps_to_json(grasps_from_json(grasps_to_json(grasps)))
    if not p.parent.is_dir():
        raise InvalidInputError(f"folder of {p.name} does not exist")
    with _folder_lock(p.parent):
        current, _ = read_grasp_file(p)
        if current != expected_version:
            raise ConflictError(
                f"{p.name} is at version {current}, not {expected_version}: reload and retry"
            )
        new_version = current + 1
        text = json.dumps({"version": new_version, "grasps": payload}, indent=2)
        atomic_write_text(p, text + "\n")
    return new_version


# --------------------------------------------------------------------------------------------
# Warping through a deformation field (METHOD.md §4)

# Pose parameters that are lengths across the gripper's closing axis: scaled by the local
# stretch of the field along that axis (times the rigid scale).
LENGTH_PARAMS = ("opening", "width")


def _is_length_param(key: str) -> bool:
    k = key.lower()
    return any(k == p or k.startswith(p + "_") or k.endswith("_" + p) for p in LENGTH_PARAMS)


def warp_poses(
    model: ShapeModel,
    latent: np.ndarray,
    grasps: Sequence[Grasp],
    rotation: np.ndarray = (1.0, 0.0, 0.0, 0.0),
    translation: np.ndarray = (0.0, 0.0, 0.0),
    scale: float = 1.0,
    orientation: str = "local",
    radius: float = 0.5,
    carry: str = "anchor",
) -> tuple[Grasp, ...]:
    """Grasps of the canonical shape transferred to the instance ``latent`` (and a pose).

    Gripper convention (each pose's frame, columns of its rotation matrix): x = the closing
    direction (the fingers move along ±x), y = the finger width direction, z = the approach
    direction (pointing from the hand towards the object).

    * position: ``p' = s R (p + v(p)) + t`` with ``v = space.displacement``;
    * orientation, ``"jacobian"``: the frame ``F`` (3, 3) maps to ``nearest_rotation(J F)``
      with the field Jacobian ``J = I + ∂v/∂p`` at ``p`` (polar decomposition: the paper's
      "orthonormalise the warped quaternions"), then ``R ·``;
    * orientation, ``"local"`` (default): ``F`` maps to ``R_loc F`` with ``R_loc`` the rotation
      that best carries the canonical points near ``p`` onto their deformed positions
      (Kabsch, Gaussian weights of width ``radius`` × the model's RMS radius), then ``R ·``.
      It is the Jacobian's rotation averaged over a gripper-sized patch: the point-wise
      Jacobian of the smooth CPD field rotates frames by 10-17° where the true grasps do not
      rotate at all (generated mugs), the patch fit by a few degrees (docs/DESIGN.md);
    * parameters named ``opening``/``width`` (or ``*_opening``, ``opening_*``, ...) are
      multiplied by the local stretch ``|J x̂|`` along the closing axis ``x̂``, times ``s``;
      other parameters are copied.

    * ``carry="anchor"`` (default): in each grasp only the *anchor* pose (the one nearest to
      the canonical surface: the grasp itself) goes through the field; the other poses
      (approach, pre-grasp, ...) keep their offset and relative orientation to it in the
      anchor's warped frame. The smooth field extrapolates poorly centimetres away from the
      surface, where approach poses live. ``carry="field"`` warps every pose independently.

    ``rotation`` ``(4,)`` wxyz, ``translation`` ``(3,)`` metres and ``scale`` are the rigid
    transform of an :class:`~core.inference.InferenceResult` (model frame -> observation);
    the defaults leave the instance in the model's canonical frame (slider use).
    """
    from shapespace.core.transforms import (
        matrix_to_quaternion,
        nearest_rotation,
        quaternion_to_matrix,
    )

    grasps = tuple(grasps)
    poses = [p for g in grasps for p in g.poses]
    if not poses:
        return grasps
    s = float(scale)
    if not math.isfinite(s) or s <= 0:
        raise InvalidInputError("scale must be a positive finite number")
    Rg = quaternion_to_matrix(np.asarray(rotation, dtype=float))
    t = np.asarray(translation, dtype=float).reshape(-1)
    if t.shape != (3,) or not np.all(np.isfinite(t)):
        raise InvalidInputError("translation must be 3 finite numbers")

    P = np.stack([p.position for p in poses])  # (K, 3)
    F = quaternion_to_matrix(np.stack([p.quaternion for p in poses]))  # (K, 3, 3)
    moved = P + displacement(model, latent, P)
    J = field_jacobian(model, latent, P)  # (K, 3, 3)
    JF = J @ F
    if orientation == "jacobian":
        R_loc = nearest_rotation(JF) @ np.transpose(F, (0, 2, 1))
    elif orientation == "local":
        R_loc = _patch_rotations(model, latent, P, radius)
    else:
        raise InvalidInputError("orientation must be 'local' or 'jacobian'")
    if carry == "anchor":
        anchors = _anchor_indices(model, grasps)
        moved = moved[anchors] + np.einsum("kij,kj->ki", R_loc[anchors], P - P[anchors])
        R_loc = R_loc[anchors]
    elif carry != "field":
        raise InvalidInputError("carry must be 'anchor' or 'field'")
    F_new = Rg[None] @ R_loc @ F
    stretch = np.linalg.norm(JF[:, :, 0], axis=1)  # |J x̂|, x̂ = F[:, :, 0]
    if carry == "anchor":
        # the whole grasp opens by the anchor's stretch: the field centimetres off the surface
        # (where a pre-grasp lives) is an extrapolation that scaled a 43 mm opening to 1-66 mm
        stretch = stretch[anchors]
    positions = s * moved @ Rg.T + t
    quats = matrix_to_quaternion(F_new)

    out, k = [], 0
    for g in grasps:
        new_poses = []
        for pose in g.poses:
            params = {
                key: float(v * stretch[k] * s) if _is_length_param(key) else float(v)
                for key, v in pose.params.items()
            }
            new_poses.append(Pose(pose.name, positions[k].copy(), quats[k].copy(), params))
            k += 1
        out.append(Grasp(g.name, tuple(new_poses)))
    return tuple(out)


def _patch_rotations(
    model: ShapeModel, latent: np.ndarray, P: np.ndarray, radius: float
) -> np.ndarray:
    """Rotations ``(K, 3, 3)`` carrying the canonical points around each of ``P`` ``(K, 3)``
    onto their deformed positions: weighted Kabsch with weights
    ``exp(-|c - p|² / 2 (radius·scale)²)`` (scale = the model's RMS radius, metres)."""
    from shapespace.core.transforms import nearest_rotation

    if not (isinstance(radius, (int, float)) and math.isfinite(radius) and radius > 0):
        raise InvalidInputError("radius must be a positive number")
    C = canonical_shape(model)  # (M, 3) metres
    D = C + deformation(model, latent)  # (M, 3)
    d2 = ((P[:, None, :] - C[None]) ** 2).sum(-1)  # (K, M)
    logw = -d2 / (2.0 * (radius * float(model.scale)) ** 2)
    w = np.exp(logw - logw.max(axis=1, keepdims=True))  # far poses: nearest points dominate
    w /= w.sum(axis=1, keepdims=True)
    mc, md = w @ C, w @ D  # (K, 3) weighted centroids
    H = np.einsum("km,kmi,kmj->kij", w, D[None] - md[:, None], C[None] - mc[:, None])
    return nearest_rotation(H)


def _anchor_indices(model: ShapeModel, grasps: Sequence[Grasp]) -> np.ndarray:
    """For every pose (flattened over ``grasps``) the flat index of its grasp's anchor: the
    pose nearest to the canonical points."""
    from scipy.spatial import cKDTree

    tree = cKDTree(canonical_shape(model))
    out, start = [], 0
    for g in grasps:
        dist, _ = tree.query(np.stack([p.position for p in g.poses]))
        out += [start + int(np.argmin(dist))] * len(g.poses)
        start += len(g.poses)
    return np.asarray(out, dtype=int)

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

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from core.errors import InvalidInputError
from core.transforms import normalize_quaternion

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
    if not isinstance(value, str) or not NAME_PATTERN.match(value):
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

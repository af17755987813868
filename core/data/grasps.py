"""Grasps: ordered control poses defined on the canonical shape, and their JSON form.

JSON schema of a grasp file (``grasps.json`` in a model folder)::

    {"version": 3,                       # increases by one on every save
     "grasps": [{"name": "handle",
                 "poses": [{"name": "pre-grasp",
                            "position": [x, y, z],          # metres, canonical frame
                            "quaternion": [w, x, y, z],     # unit, scalar first
                            "params": {"opening": 0.08}}]}]}  # optional numbers

Warping them through a shape's deformation field is ``core.grasping.warp``.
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
    from shapespace.core.data.io import atomic_write_text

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
# Pose parameters that are lengths across the gripper's closing axis: a warp scales them by the
# field's local stretch along that axis (times the rigid scale; core.grasping.warp, METHOD.md §4).
LENGTH_PARAMS = ("opening", "width")


def is_length_param(key: str) -> bool:
    """Whether pose parameter ``key`` is a length across the closing axis (``opening``,
    ``width``, ``*_opening``, ``opening_*``, ...)."""
    k = key.lower()
    return any(k == p or k.startswith(p + "_") or k.endswith("_" + p) for p in LENGTH_PARAMS)

"""Depth frames: a depth image, its intrinsics and optionally a mask / box / seed pixel, a
camera pose and an up direction, completed in the fit worker by
``core.perception.depth.complete_depth`` (segment, fit about the up direction with the camera as
viewpoint, judge, warp the grasps; with a camera pose also in the robot's base frame).

Server side: :class:`DepthInput` (the staged files and the small fields, checked before a
worker is taken). Worker side: :func:`fit_depth` (decode, complete, JSON-ready result).

The mask used is returned three ways (``core.perception.depth.mask_json``), so that a robot
pipeline takes whichever it reads: ``pixels`` and ``bbox`` ``[u_min, v_min, u_max, v_max]``
(inclusive pixel indices), ``rle`` (COCO's uncompressed run-length form: ``{"size": [H, W],
"counts": [...]}``, column-major runs starting with background; ``pycocotools.mask.
frPyObjects`` reads it) and ``png`` (base64 of an 8-bit PNG, 255 = object).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from shapespace.core.errors import InvalidInputError

from .validation import MAX_COORD_ABS


def _ints(value: Any, n: int, where: str) -> tuple[int, ...] | None:
    if value is None:
        return None
    if not isinstance(value, (list, tuple)) or len(value) != n or not all(
        isinstance(v, int) and not isinstance(v, bool) for v in value
    ):
        raise InvalidInputError(f"{where}: expected {n} integers (pixels)")
    if any(abs(v) > 1_000_000 for v in value):
        raise InvalidInputError(f"{where}: pixel indices out of range")
    return tuple(int(v) for v in value)


def _vec3(value: Any, where: str) -> tuple[float, float, float] | None:
    if value is None:
        return None
    if not isinstance(value, (list, tuple)) or len(value) != 3 or not all(
        isinstance(v, (int, float)) and not isinstance(v, bool) for v in value
    ):
        raise InvalidInputError(f"{where}: expected 3 numbers [x, y, z]")
    vec = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(vec)) or np.linalg.norm(vec) < 1e-9:
        raise InvalidInputError(f"{where}: expected a finite non-zero vector")
    return tuple(float(v) for v in vec)


@dataclass(frozen=True)
class DepthInput:
    """One depth frame as the API received it. Files stay on disk (the worker reads them).

    ``depth``: the staged depth image (16-bit PNG/TIFF with ``depth_scale`` metres per unit,
    or float32 ``.npy``/TIFF in metres) and ``depth_name`` its client file name (only the
    extension is used); ``intrinsics``: text (JSON / YAML / ``fx fy cx cy``) or a mapping
    (``fx fy cx cy [width height]``, ``K``, CameraInfo ``k``); ``mask``/``mask_name``: an
    optional mask image (non-zero = object); ``bbox`` ``(u0, v0, u1, v1)``, ``seed_pixel``
    ``(u, v)``; ``camera_pose``: a parsed JSON 4×4 or ``{position, quaternion [w, x, y,
    z]}`` (camera → base); ``up`` in the camera frame.
    """

    depth: Path
    depth_name: str | None
    intrinsics: str | Mapping[str, Any]
    intrinsics_name: str | None = None
    depth_scale: float = 0.001
    mask: Path | None = None
    mask_name: str | None = None
    bbox: tuple[int, int, int, int] | None = None
    seed_pixel: tuple[int, int] | None = None
    camera_pose: Any = None
    up: tuple[float, float, float] | None = None

    def validated(self) -> DepthInput:
        """Checks that need no decoding (types, ranges, the pose); ``InvalidInputError``."""
        from dataclasses import replace

        from shapespace.core.perception.camera import parse_camera_pose

        from .validation import scalar

        scale = scalar(self.depth_scale, "depth_scale")
        if not 1e-9 < scale <= 10.0:
            raise InvalidInputError("depth_scale: expected metres per unit in (0, 10]")
        if not isinstance(self.intrinsics, (str, Mapping)):
            raise InvalidInputError("intrinsics: expected a JSON/YAML part or fx, fy, cx, cy")
        pose = self.camera_pose
        if pose is not None:
            pose = parse_camera_pose(pose)
            if np.abs(pose[:3, 3]).max() > MAX_COORD_ABS:
                raise InvalidInputError(f"camera_pose: position beyond {MAX_COORD_ABS:g} m")
            pose = pose.tolist()
        return replace(
            self,
            depth_scale=scale,
            bbox=_ints(self.bbox, 4, "bbox"),
            seed_pixel=_ints(self.seed_pixel, 2, "seed_pixel"),
            up=_vec3(self.up, "up"),
            camera_pose=pose,
        )

    def as_request(self) -> dict[str, Any]:
        """The picklable part of a worker request."""
        return {
            "depth": (str(self.depth), _safe_name(self.depth_name)),
            "depth_scale": self.depth_scale,
            "intrinsics": (
                dict(self.intrinsics) if isinstance(self.intrinsics, Mapping)
                else str(self.intrinsics)
            ),
            "intrinsics_name": _safe_name(self.intrinsics_name),
            "mask": None if self.mask is None else (str(self.mask), _safe_name(self.mask_name)),
            "bbox": self.bbox,
            "seed_pixel": self.seed_pixel,
            "camera_pose": self.camera_pose,
            "up": self.up,
        }


def _safe_name(filename: str | None) -> str | None:
    """``upload.<ext>`` from a client's file name (only its extension matters), or None."""
    import re

    if filename:
        ext = Path(str(filename)).suffix.lower()
        if re.fullmatch(r"\.[a-z0-9]{1,8}", ext):
            return f"upload{ext}"
    return None


# ----------------------------------------------------------------------------- worker side


def fit_depth(request: dict[str, Any], cache: dict, known: set[str]) -> dict[str, Any]:
    """Complete one depth frame in the worker; the JSON-ready result (camera frame, and the
    base frame under ``base`` when a camera pose was given)."""
    from shapespace.core.perception.camera import (
        intrinsics_from_dict,
        parse_intrinsics,
        read_depth,
        read_mask,
    )
    from shapespace.core.perception.depth import complete_depth

    from .tasks import cached_model, inference_params

    model, _ = cached_model(request, cache)
    f = request["frame"]
    depth = read_depth(Path(f["depth"][0]).read_bytes(), f["depth"][1], f["depth_scale"])
    intr = f["intrinsics"]
    intrinsics = (intrinsics_from_dict(intr) if isinstance(intr, dict)
                  else parse_intrinsics(intr, f["intrinsics_name"]))
    mask = None
    if f["mask"] is not None:
        mask = read_mask(Path(f["mask"][0]).read_bytes(), f["mask"][1])
    pose = None if f["camera_pose"] is None else np.asarray(f["camera_pose"], dtype=float)
    grasps = tuple(request.get("grasps") or ())
    params = inference_params(request["overrides"], known)
    done = complete_depth(
        model, depth, intrinsics, mask=mask, bbox=f["bbox"], seed_pixel=f["seed_pixel"],
        camera_pose=pose, up=f["up"], params=params, grasps=grasps,
    )
    # one result schema for every front end: DepthCompletion.to_dict (camera frame, and the
    # base frame under ``base`` when a camera pose was given)
    return done.to_dict(model, grasps)

"""Depth frames: a depth image, its intrinsics and optionally a mask / box / seed pixel, a
camera pose and an up direction, completed in the fit worker by
``core.perception.depth.complete_depth`` (segment, fit about the up direction with the camera as
viewpoint, judge, warp the grasps; with a camera pose also in the robot's base frame).

Server side: :class:`DepthInput` (the staged files and the small fields, checked before a
worker is taken). Worker side: :func:`fit_depth` (decode, complete, JSON-ready result).

Several frames of one object (each with its camera pose; at most ``MAX_DEPTH_FRAMES`` and
``max_upload_bytes`` in all) are completed together by ``core.perception.frames.
complete_frames`` in the base frame (:func:`fit_frames`). A flagged fit with a camera pose
carries ``next_view``: the camera pose (camera → base) that would best settle it.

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

from .validation import MAX_COORD_ABS, validate_direction

MAX_DEPTH_FRAMES = 8  # frames in one request (each is segmented in the worker)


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


@dataclass(frozen=True)
class DepthInput:
    """One depth frame as the API received it. Files stay on disk (the worker reads them).

    ``depth``: the staged depth image (16-bit PNG/TIFF with ``depth_scale`` metres per unit,
    or float32 ``.npy``/TIFF in metres) and ``depth_name`` its client file name (only the
    extension is used); ``intrinsics``: text (JSON / YAML / ``fx fy cx cy``) or a mapping
    (``fx fy cx cy [width height]``, ``K``, CameraInfo ``k``); ``mask``/``mask_name``: an
    optional mask image (non-zero = object; a label image with ``mask_label``, the object's
    id); ``rgb``/``rgb_name``: an optional colour image registered to the depth (splits a
    touching neighbour of another colour off a boxed object); ``bbox`` ``(u0, v0, u1, v1)``,
    ``seed_pixel`` ``(u, v)``; ``camera_pose``: a parsed JSON 4×4 or ``{position,
    quaternion [w, x, y, z]}`` (camera → base); ``up`` in the camera frame.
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
    mask_label: int | None = None
    rgb: Path | None = None
    rgb_name: str | None = None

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
            up=None if self.up is None else validate_direction(self.up, "up"),
            camera_pose=pose,
            mask_label=_label(self.mask_label, self.mask is not None),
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
            "mask_label": self.mask_label,
            "rgb": None if self.rgb is None else (str(self.rgb), _safe_name(self.rgb_name)),
        }


def _label(value: Any, has_mask: bool) -> int | None:
    """A label image's object id (a positive integer), or ``InvalidInputError``."""
    if value is None:
        return None
    if not has_mask:
        raise InvalidInputError("mask_label: needs a mask part (the label image)")
    if isinstance(value, bool) or not isinstance(value, int) or not 0 < value < 2**31:
        raise InvalidInputError("mask_label: expected a positive integer id (0 is background)")
    return int(value)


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
        read_rgb,
    )
    from shapespace.core.perception.depth import DEPTH_PARAMS, complete_depth

    from .tasks import cached_model, inference_params

    model, _ = cached_model(request, cache)
    f = request["frame"]
    depth = read_depth(Path(f["depth"][0]).read_bytes(), f["depth"][1], f["depth_scale"])
    intr = f["intrinsics"]
    intrinsics = (intrinsics_from_dict(intr) if isinstance(intr, dict)
                  else parse_intrinsics(intr, f["intrinsics_name"]))
    mask = None
    if f["mask"] is not None:
        mask = read_mask(Path(f["mask"][0]).read_bytes(), f["mask"][1],
                         label=f.get("mask_label"))
    rgb = None
    if f.get("rgb") is not None:
        rgb = read_rgb(Path(f["rgb"][0]).read_bytes(), f["rgb"][1])
    pose = None if f["camera_pose"] is None else np.asarray(f["camera_pose"], dtype=float)
    grasps = tuple(request.get("grasps") or ())
    params = inference_params(request["overrides"], known, DEPTH_PARAMS)
    if "frames" in request:
        return fit_frames(request, model, params, grasps)
    done = complete_depth(
        model, depth, intrinsics, mask=mask, bbox=f["bbox"], seed_pixel=f["seed_pixel"],
        camera_pose=pose, up=f["up"], params=params, grasps=grasps, rgb=rgb,
    )
    from shapespace.core.perception.next_view import next_view_of_depth

    # one result schema for every front end: DepthCompletion.to_dict (camera frame, and the
    # base frame under ``base`` when a camera pose was given), with the next view to take
    return done.to_dict(model, grasps, next_view=next_view_of_depth(done, depth, intrinsics),
                        refine=bool(request["overrides"].get("refine")))


def _read_frame(f: dict[str, Any]):
    """A worker request's frame as a :class:`~shapespace.core.perception.frames.Frame`."""
    from shapespace.core.perception.camera import (
        intrinsics_from_dict,
        parse_intrinsics,
        read_depth,
        read_mask,
    )
    from shapespace.core.perception.frames import Frame

    depth = read_depth(Path(f["depth"][0]).read_bytes(), f["depth"][1], f["depth_scale"])
    intr = f["intrinsics"]
    intrinsics = (intrinsics_from_dict(intr) if isinstance(intr, dict)
                  else parse_intrinsics(intr, f["intrinsics_name"]))
    mask = None if f["mask"] is None else read_mask(Path(f["mask"][0]).read_bytes(),
                                                    f["mask"][1], label=f.get("mask_label"))
    return Frame(depth, intrinsics, np.asarray(f["camera_pose"], dtype=float), mask=mask,
                 bbox=f["bbox"], seed_pixel=f["seed_pixel"])


def fit_frames(request: dict[str, Any], model: Any, params: Any, grasps: tuple
               ) -> dict[str, Any]:
    """Several frames (``request["frames"]``, each with its camera pose) completed as one
    observation in the worker (``core.perception.frames.complete_frames``); the JSON-ready
    result, in the base frame (``"frame": "base"``; ``base`` repeats it, as for one frame with
    a pose)."""
    from shapespace.core.perception.frames import complete_frames

    frames = [_read_frame(f) for f in [request["frame"], *request["frames"]]]
    done = complete_frames(model, frames, params=params, grasps=grasps)
    return frames_answer(done, model, grasps, refine=bool(request["overrides"].get("refine")))


def frames_answer(done: Any, model: Any, grasps: tuple | None = None, *,
                  folder: Any = None, refine: bool = False) -> dict[str, Any]:
    """Several frames completed (``core.perception.frames.complete_frames``) as the one
    result schema (base frame; ``base`` repeats it), for the service and the CLI alike;
    ``refine``: the grasps refined on the completed mesh (``core.grasping.refine``)."""
    from shapespace.core.data.grasps import grasps_to_json
    from shapespace.core.perception.depth import mask_json

    r, obs, a = done.result, done.observation, done.assessment
    first = obs.observations[0]
    out = r.to_dict(model, grasps, folder=folder)  # the result's fields, in the base frame
    out_grasps = grasps_to_json(done.grasps)
    out.update({
        "frame": "base",
        "grasps": out_grasps,
        "observed_points": int(len(obs.points)),
        "suspect": bool(a.suspect), "reasons": [str(x) for x in a.reasons],
        "coverage": float(a.coverage),
        "free_space": None if a.free_space is None else float(a.free_space),
        "contact": None if a.contact is None else float(a.contact),
        "mask": mask_json(first.mask),
        "viewpoint": np.asarray(obs.viewpoints[0], float).tolist(),
        "up": [0.0, 0.0, 1.0], "up_source": "camera pose",
        "plane": None if obs.plane is None else {
            "normal": np.asarray(obs.plane.normal, float).tolist(),
            "offset": float(obs.plane.offset),
            "inlier_rms": float(obs.plane.inlier_rms),
        },
        "camera_pose": np.asarray(obs.fused[0].frame.camera_pose, float).tolist(),
        "base": {"frame": "base", "rotation": out["rotation"],
                 "translation": out["translation"], "points": out["points"],
                 "grasps": out_grasps, "alternatives": [
                     {"rank": h["rank"], "rotation": h["rotation"],
                      "translation": h["translation"], "grasps": h["grasps"]}
                     for h in out["alternatives"]]},
        "frames": sum(len(ff.members) for ff in obs.fused),
        "fused": [list(ff.members) for ff in obs.fused],
        "next_view": None if done.next_view is None else done.next_view.to_dict(),
    })
    if refine:
        from shapespace.core.grasping.refine import refine_answer

        out = refine_answer(model, out)
    return out

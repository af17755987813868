"""``POST /models/{name}/complete-depth``: complete the model from a depth camera's frame sent
as multipart parts (depth image, intrinsics, optional mask, box, seed pixel, camera pose, up);
answer the fit in the camera frame and, with a camera pose, in the robot's base frame."""

from __future__ import annotations

from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Annotated, Any, Literal

import anyio
import anyio.to_thread
from fastapi import FastAPI, Query, Request
from fastapi.responses import JSONResponse, Response
from shapespace.app.api.errors import error_responses
from shapespace.app.api.forms import REFINE_HELP, check_parts, number, stage, text, value
from shapespace.app.api.routes_complete import mesh_response
from shapespace.app.api.schemas import CompletionOut
from shapespace.app.service import DepthInput, PayloadTooLargeError, Service
from shapespace.app.service.depth import MAX_DEPTH_FRAMES
from shapespace.core.errors import InvalidInputError

FILE_PARTS = ("depth", "mask", "rgb")  # always files
TEXT_OR_FILE_PARTS = ("intrinsics", "camera_pose")  # a small file or a text field
TEXT_PARTS = ("depth_scale", "fx", "fy", "cx", "cy", "width", "height", "K", "bbox",
              "seed_pixel", "up", "mask_label")
PARTS = (*FILE_PARTS, *TEXT_OR_FILE_PARTS, *TEXT_PARTS)
# several frames of one object: these parts repeated, the k-th of each belonging together
# (intrinsics once for all frames or once per frame; mask none or once per frame)
REPEATABLE = ("depth", "camera_pose", "intrinsics", "mask")

DEPTH_DESCRIPTION = """
Complete the model from one depth frame, as an RGB-D camera gives it. The object is found in
the frame (by `mask`, else `bbox`, else `seed_pixel`, else by removing the support plane and
keeping the cluster nearest the image centre), back-projected, and fitted with the camera as
the viewpoint and the yaw starts about the up direction (from `up`, else the camera pose,
else the support plane), in the fit worker under its time and memory limits.

**multipart/form-data** parts:
- `depth` (file, required): 16-bit PNG/TIFF (`depth_scale` metres per unit, default 0.001 =
  millimetres) or float32 `.npy`/TIFF in metres; 0 and NaN are invalid pixels;
- intrinsics, one of: `intrinsics` (file or text: JSON/YAML with `fx fy cx cy`, a 3×3 `K`,
  a ROS CameraInfo `K`/`k` with `width`/`height`, or `camera_matrix.data`; or plain
  `fx fy cx cy [width height]`), or the fields `fx`, `fy`, `cx`, `cy` (+ `width`, `height`),
  or `K` (JSON 3×3 or 9 numbers). A size given must match the depth image's;
- `mask` (file, optional): PNG/NPY/TIFF, non-zero = object, the depth image's size; or an
  instance segmenter's label image (integer ids, 0 = background) with `mask_label` (text,
  optional): the id of the object;
- `rgb` (file, optional): the colour image registered to the depth (PNG/JPEG/TIFF, the depth
  image's size, within the upload limit): with `bbox`, a touching neighbour of another colour
  that the depth alone merges with the object is split off (one frame only);
- `bbox` (optional): `[u_min, v_min, u_max, v_max]` pixels; `seed_pixel`: `[u, v]`;
- `camera_pose` (file or text, optional): camera → base as a 4×4 (`[[...], ...]` or
  `{"matrix": ...}`) or `{"position": [x, y, z], "quaternion": [w, x, y, z]}`;
- `up` (optional): `[x, y, z]` in the camera frame.

**Several frames** of one object (a wrist camera moved, a robot driving round the table,
or several frames of a still camera): repeat `depth` and `camera_pose` in pairs, the k-th of
each belonging together (`intrinsics` once for all or once per frame, `mask` none or once
per frame; `bbox`, `seed_pixel` and `up` are for one frame). At most 8 frames, and the files
together within the upload limit: 413 beyond. They are fitted as one observation in the
base frame (`"frame": "base"`, frames of one pose fused by their per-pixel median first).

A flagged fit (ambiguous, or suspect) with a camera pose answers `next_view`:
`{"camera_pose": 4x4 camera → base, "gain": metres, azimuth_deg, elevation_deg, distance}`,
the view within 10–70° elevation at the current distance that best tells the fit's
hypotheses apart; take that frame and send both.

Fit options are query parameters, as for `/complete`. Unknown parts and query parameters
answer 422. The answer is the fit as for `/complete`, labelled `"frame": "camera"`, with the
mask used (`mask`: pixel count, bbox, COCO run-length `rle`, base64 PNG `png`), the up
direction used and where it came from, the support plane, and with a camera pose `base`:
`{"frame": "base", rotation, translation, points, grasps, alternatives}` in the base frame.
"""

DEPTH_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["depth"],
                    "properties": {
                        "depth": {"type": "string", "format": "binary",
                                  "description": "16-bit PNG/TIFF or float32 .npy/TIFF"},
                        "depth_scale": {"type": "number", "default": 0.001,
                                        "description": "metres per unit of an integer image"},
                        "intrinsics": {"type": "string",
                                       "description": "file or text: JSON/YAML/'fx fy cx cy'",
                                       "example": '{"fx": 365.0, "fy": 365.0, "cx": 256.0, '
                                       '"cy": 212.0, "width": 512, "height": 424}'},
                        "fx": {"type": "number", "example": 365.0},
                        "fy": {"type": "number", "example": 365.0},
                        "cx": {"type": "number", "example": 256.0},
                        "cy": {"type": "number", "example": 212.0},
                        "width": {"type": "integer", "example": 512},
                        "height": {"type": "integer", "example": 424},
                        "K": {"type": "string", "description": "JSON 3x3 or 9 numbers",
                              "example": "[[365, 0, 256], [0, 365, 212], [0, 0, 1]]"},
                        "mask": {"type": "string", "format": "binary",
                                 "description": "non-zero = object (or a label image, with "
                                 "mask_label)"},
                        "mask_label": {"type": "integer", "example": 3,
                                       "description": "the object's id in a label-image mask"},
                        "rgb": {"type": "string", "format": "binary",
                                "description": "colour image registered to the depth"},
                        "bbox": {"type": "string", "example": "[200, 150, 320, 280]",
                                 "description": "[u_min, v_min, u_max, v_max] pixels"},
                        "seed_pixel": {"type": "string", "example": "[256, 212]"},
                        "camera_pose": {
                            "type": "string",
                            "description": "camera -> base: 4x4 or position + quaternion "
                            "[w, x, y, z] (JSON, file or text)",
                            "example": '{"position": [0.4, 0.0, 0.5], '
                            '"quaternion": [0.0, 0.924, -0.383, 0.0]}',
                        },
                        "up": {"type": "string", "example": "[0, -0.7071, -0.7071]",
                               "description": "up direction in the camera frame"},
                    },
                },
                "encoding": {
                    "depth": {"contentType": "image/png, application/octet-stream"},
                    "mask": {"contentType": "image/png, application/octet-stream"},
                    "rgb": {"contentType": "image/png, image/jpeg"},
                },
            },
        },
    },
}


def install(app: FastAPI, svc: Service, run_fit: Callable[..., Awaitable[Any]]) -> None:
    """The depth completion route; ``run_fit(fn, *args)`` runs under a fit slot."""

    @app.post(
        "/models/{name}/complete-depth",
        response_model=CompletionOut,
        response_model_exclude_unset=True,
        responses=error_responses(404, 413, 415, 422, 503, 504),
        openapi_extra=DEPTH_BODY,
        description=DEPTH_DESCRIPTION,
        tags=["completion"],
    )
    async def complete_depth(
        name: str,
        request: Request,
        estimate_scale: Annotated[bool | None, Query(description="fit a uniform scale")] = None,
        starts: Annotated[int | None, Query(ge=1, le=64, description="starting rotations")] = None,
        max_iterations: Annotated[
            int | None, Query(ge=1, le=1000, description="EM iterations per start")
        ] = None,
        energy: Annotated[Literal["cpd", "paper"] | None, Query()] = None,
        rotations: Annotated[
            Literal["yaw", "full"] | None,
            Query(description="yaw (default: about the up direction) or full"),
        ] = None,
        retry: Annotated[bool | None, Query(description="redo a poor yaw fit tilted")] = None,
        occlusion: Annotated[bool | None, Query(description="occlusion-aware refinement")] = None,
        free_space: Annotated[
            bool | None,
            Query(description="on an ambiguous view, choose the pose by the frame's free space "
                  "(default true)"),
        ] = None,
        rotation_prior: Annotated[
            float | None,
            Query(ge=0, le=1000,
                  description="the object stands roughly in the model's canonical orientation "
                  "in the robot's base frame (a weight, e.g. 20; needs the camera_pose part): "
                  "what the view leaves open, e.g. a hidden handle's yaw, is decided towards it"),
        ] = None,
        refine: Annotated[
            bool | None,
            Query(description=REFINE_HELP),
        ] = None,
        output: Annotated[
            Literal["json", "mesh"],
            Query(description="json, or mesh: the completed surface (camera frame) as a file "
                  "download, the fit's summary in the X-Shapespace-Fit header"),
        ] = "json",
        mesh_format: Annotated[
            Literal["ply", "glb"], Query(description="file format of output=mesh")
        ] = "ply",
    ) -> Response:
        options = {
            "estimate_scale": estimate_scale, "starts": starts,
            "max_iterations": max_iterations, "energy": energy, "rotations": rotations,
            "retry": retry, "occlusion": occlusion, "free_space": free_space,
            "rotation_prior": rotation_prior, "refine": refine,
        }
        model = svc.get_model(name)  # 404 before reading a large body
        if output == "mesh":  # a points-only model: 422 before the fit
            from shapespace.core.space.surface import require_surface

            require_surface(model)
        ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if ctype != "multipart/form-data":
            raise InvalidInputError(
                "send the depth frame as multipart/form-data (parts: depth, intrinsics, ...)"
            )
        paths: list[Path] = []
        form = await request.form(max_files=2 * MAX_DEPTH_FRAMES + 4,
                                  max_fields=24 + 2 * MAX_DEPTH_FRAMES)
        try:
            frame = await anyio.to_thread.run_sync(_frames_from_form, svc, form, paths)
            result = await run_fit(svc.complete_depth, name, frame, options)
        finally:
            await form.close()
            for p in paths:
                p.unlink(missing_ok=True)
        if output == "mesh":
            return await mesh_response(svc, name, result, mesh_format)
        return JSONResponse(result)


class _Part:
    """One value of each part of a multipart form: the k-th frame's view of it."""

    def __init__(self, form: Any, k: int) -> None:
        self._form, self._k = form, k

    def _values(self, key: str) -> list:
        values = self._form.getlist(key)
        return values if len(values) <= 1 or key not in REPEATABLE else [values[self._k]]

    def keys(self):
        return [k for k in self._form.keys() if self._values(k)]

    def getlist(self, key: str) -> list:
        return self._values(key)

    def __contains__(self, key: str) -> bool:
        return bool(self._values(key))

    def __getitem__(self, key: str) -> Any:
        return self._values(key)[0]

    def get(self, key: str, default: Any = None) -> Any:
        values = self._values(key)
        return values[0] if values else default


def _frames_from_form(svc: Service, form: Any, paths: list[Path]
                      ) -> DepthInput | list[DepthInput]:
    """One :class:`DepthInput`, or one per repeated ``depth`` part (see ``REPEATABLE``)."""
    n = len(form.getlist("depth"))
    if n <= 1:
        return _frame_from_form(svc, form, paths)
    if n > MAX_DEPTH_FRAMES:
        raise PayloadTooLargeError(f"{n} depth frames in one request; the limit is "
                                   f"{MAX_DEPTH_FRAMES}")
    counts = {k: len(form.getlist(k)) for k in REPEATABLE}
    if counts["camera_pose"] != n:
        raise InvalidInputError(f"several frames need depth and camera_pose parts in pairs: "
                                f"{n} depth, {counts['camera_pose']} camera_pose")
    if counts["intrinsics"] not in (0, 1, n) or counts["mask"] not in (0, n):
        raise InvalidInputError(f"give intrinsics once or once per frame ({n}), and no mask "
                                "or one per frame")
    once = [k for k in ("bbox", "seed_pixel", "up", "rgb") if k in form]
    if once:
        raise InvalidInputError(f"{', '.join(once)}: for one frame only (several frames: a "
                                "mask per frame; up is the base frame's +z)")
    return [_frame_from_form(svc, _Part(form, k), paths) for k in range(n)]


def _frame_from_form(svc: Service, form: Any, paths: list[Path]) -> DepthInput:
    """The :class:`DepthInput` of a parsed multipart form (files staged to disk; appended to
    ``paths`` for the caller to remove). Runs in a worker thread."""
    check_parts(form, PARTS, "fit options are query parameters")
    if "depth" not in form:
        raise InvalidInputError("depth: the depth image part is required")
    depth = form["depth"]
    depth_path = stage(svc, depth, "depth", paths)
    mask = form.get("mask")
    mask_path = stage(svc, mask, "mask", paths) if mask is not None else None
    rgb = form.get("rgb")
    rgb_path = stage(svc, rgb, "rgb", paths) if rgb is not None else None

    fields = {k: form[k] for k in ("fx", "fy", "cx", "cy") if k in form}
    given = [k for k in ("intrinsics", "K") if k in form] + (["fx, fy, cx, cy"] if fields else [])
    if len(given) != 1:
        raise InvalidInputError(
            "give the intrinsics once: an 'intrinsics' part, the fields fx, fy, cx, cy, or K"
            + (f" (got {', '.join(given)})" if given else "")
        )
    intrinsics: str | dict[str, Any]
    intrinsics_name = None
    if "intrinsics" in form:
        part = form["intrinsics"]
        intrinsics = text(part, "intrinsics")
        intrinsics_name = None if isinstance(part, str) else part.filename
    else:
        size = {k: number(text(form[k], k), k) for k in ("width", "height") if k in form}
        if "K" in form:
            intrinsics = {"K": value(text(form["K"], "K"), "K"), **size}
        else:
            missing = [k for k in ("fx", "fy", "cx", "cy") if k not in form]
            if missing:
                raise InvalidInputError(f"intrinsics: missing {', '.join(missing)}")
            intrinsics = {k: number(text(form[k], k), k) for k in ("fx", "fy", "cx", "cy")}
            intrinsics.update(size)

    def opt(key: str) -> Any:
        return value(text(form[key], key), key) if key in form else None

    pose = opt("camera_pose")
    return DepthInput(
        depth=depth_path,
        depth_name=depth.filename,
        intrinsics=intrinsics,
        intrinsics_name=intrinsics_name,
        depth_scale=(number(text(form["depth_scale"], "depth_scale"), "depth_scale")
                     if "depth_scale" in form else 0.001),
        mask=mask_path,
        mask_name=None if mask is None else mask.filename,
        mask_label=opt("mask_label"),
        rgb=rgb_path,
        rgb_name=None if rgb is None else rgb.filename,
        bbox=opt("bbox"),
        seed_pixel=opt("seed_pixel"),
        camera_pose=pose,
        up=opt("up"),
    ).validated()

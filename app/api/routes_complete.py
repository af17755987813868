"""``POST /models/{name}/complete``: fit the model to an observed cloud sent as a multipart
file, a raw body or JSON; answer JSON or the completed cloud as a file."""

from __future__ import annotations

import json
import shutil
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Annotated, Any, Literal

import anyio
import anyio.to_thread
from fastapi import FastAPI, Query, Request
from fastapi.responses import JSONResponse, Response
from shapespace.app.api.bodies import complete_json
from shapespace.app.api.errors import error_responses
from shapespace.app.api.forms import REFINE_HELP
from shapespace.app.api.schemas import CompletionOut
from shapespace.app.service import Service
from shapespace.core.errors import InvalidInputError

COMPLETE_DESCRIPTION = """
Fit the model to an observed (partial, noisy, misaligned) cloud: returns the latent, the rigid
transform (obs ≈ s R shape + t, quaternion [w, x, y, z]), energy, σ², fit quality, the completed
shape (M, 3) in the observation's frame and the model's grasps warped into that frame, plus
`suspect` / `reasons` (the fit is probably wrong, and why: a calibrated flag) and
`alternatives` (on an ambiguous view, the other pose hypotheses with their grasps, best first).
`up` (the direction the object stands along, in the cloud's frame) turns the yaw starts about
it, e.g. for a cloud in camera coordinates. Depth frames: `POST /models/{name}/complete-depth`.

The cloud can be sent three ways:
- **multipart/form-data** with the file in field `file` (PLY, PCD, XYZ/TXT, NPY; the format
  comes from `format`, else the file name's extension, else the content);
- a raw **application/octet-stream** body (the file's bytes; `format` or content sniffing);
- **application/json** `{"points": [[x, y, z], ...], "starts": 8, ...}` (JSON fields override
  the query options).

`output=json` (default) answers JSON; `output=ply|pcd|xyz|npy` answers the completed cloud as a
file download (`application/octet-stream`) with the fit summary (everything except `points` and
`grasps`; the alternatives without their grasps) as JSON in the `X-Shapespace-Fit` response
header. `output=mesh` answers the completed *mesh* (the model's closed canonical surface
through the fitted field; `mesh_format=ply` binary PLY, default, or `glb`) the same way, its
summary with `mesh` (vertex and face counts, `folded`, notes); a model with points only gives
422. Bodies over the limit give 413.
"""

CLOUD_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["file"],
                    "properties": {"file": {"type": "string", "format": "binary"}},
                }
            },
            "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
            "application/json": {
                "schema": {"$ref": "#/components/schemas/CompleteJSON"},
                "example": {
                    "points": [[0.01 * i, 0.002 * i * i % 0.05, 0.003 * i] for i in range(12)],
                    "starts": 4,
                },
            },
        },
    },
}


def install(app: FastAPI, svc: Service, run_fit: Callable[..., Awaitable[Any]]) -> None:
    """The completion route; ``run_fit(fn, *args)`` runs a fit under a fit slot (FitGate.run)."""

    @app.post(
        "/models/{name}/complete",
        response_model=CompletionOut,
        response_model_exclude_unset=True,  # a cloud has no depth-frame fields
        responses={
            200: {
                "description": "the fit (JSON), or the completed cloud file when `output` "
                "is not json",
                "content": {
                    "application/octet-stream": {"schema": {"type": "string", "format": "binary"}}
                },
            },
            **error_responses(404, 413, 415, 422, 503, 504),
        },
        openapi_extra=CLOUD_BODY,
        description=COMPLETE_DESCRIPTION,
        tags=["completion"],
    )
    async def complete(
        name: str,
        request: Request,
        format: Annotated[
            str | None,
            Query(
                description="cloud format of the upload: ply, pcd, xyz, txt or npy (default: "
                "from the file name, else the content); anything else gives 415",
                examples=["ply"],
                max_length=16,
            ),
        ] = None,
        output: Annotated[
            Literal["json", "ply", "pcd", "xyz", "npy", "mesh"],
            Query(description="json, a cloud file format for the completed shape, or mesh "
                  "(the completed surface, see mesh_format)"),
        ] = "json",
        mesh_format: Annotated[
            Literal["ply", "glb"],
            Query(description="file format of output=mesh: binary PLY or GLB"),
        ] = "ply",
        estimate_scale: Annotated[bool | None, Query(description="fit a uniform scale")] = None,
        starts: Annotated[int | None, Query(ge=1, le=64, description="starting rotations")] = None,
        max_iterations: Annotated[
            int | None, Query(ge=1, le=1000, description="EM iterations per start")
        ] = None,
        energy: Annotated[
            Literal["cpd", "paper"] | None,
            Query(description="energy order: cpd (default, occlusion tolerant) or paper"),
        ] = None,
        rotations: Annotated[
            Literal["yaw", "full"] | None,
            Query(
                description="starting rotations about the up axis (yaw, default) or over "
                "all orientations (full, ~6x slower)"
            ),
        ] = None,
        retry: Annotated[
            bool | None,
            Query(description="with yaw starts, redo a fit that explains < 80 % of the points "
                  "with tilted starts (default true)"),
        ] = None,
        occlusion: Annotated[
            bool | None,
            Query(description="on a partial view, leave the shape's points hidden behind the "
                  "observed surface out of the refinement (default true)"),
        ] = None,
        free_space: Annotated[
            bool | None,
            Query(description="on an ambiguous view with a viewpoint, choose the pose that "
                  "puts no part of the shape where the sensor saw nothing around the cloud "
                  "(default true; false for a cloud occluded by something else)"),
        ] = None,
        rescale: Annotated[
            bool | None,
            Query(description="a cloud whose size cannot be the category's in metres (e.g. "
                  "millimetres: RMS radius outside [0.2, 5] x the model's) is rescaled by the "
                  "power of ten that fits instead of refused with 422; results stay in the "
                  "cloud's units (default false)"),
        ] = None,
        viewpoint: Annotated[
            list[float] | None,
            Query(min_length=3, max_length=3,
                  description="sensor position in the cloud's frame, metres, as three values "
                  "(?viewpoint=0&viewpoint=0&viewpoint=0 for camera coordinates); default: "
                  "estimated from the fit"),
        ] = None,
        up: Annotated[
            list[float] | None,
            Query(min_length=3, max_length=3,
                  description="the direction the object stands along in the cloud's frame, as "
                  "three values (?up=0&up=-0.7&up=-0.7); the yaw starts turn about it. Default: "
                  "the cloud's +z"),
        ] = None,
        rotation_prior: Annotated[
            float | None,
            Query(ge=0, le=1000,
                  description="the object stands roughly in the model's canonical orientation "
                  "in the cloud's frame (a weight; 0: none, the default; 20: the grasp "
                  "trials'): what the view leaves open is decided towards it, e.g. a hidden "
                  "handle's yaw"),
        ] = None,
        refine: Annotated[
            bool | None,
            Query(description=REFINE_HELP),
        ] = None,
    ) -> Response:
        options: dict[str, Any] = {
            "up": up,
            "rotation_prior": rotation_prior,
            "estimate_scale": estimate_scale,
            "starts": starts,
            "max_iterations": max_iterations,
            "energy": energy,
            "rotations": rotations,
            "retry": retry,
            "occlusion": occlusion,
            "free_space": free_space,
            "viewpoint": viewpoint,
            "rescale": rescale,
            "refine": refine,
        }
        model = svc.get_model(name)  # 404 before reading a large body
        if output == "mesh":  # a points-only model: 422 before the fit, not after it
            from shapespace.core.space.surface import require_surface

            require_surface(model)
        ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if ctype == "application/json" or ctype.endswith("+json"):
            raw = await request.body()
            # parsing and validating megabytes of JSON must not block the event loop
            body = await anyio.to_thread.run_sync(complete_json, raw)
            for k in options:  # a JSON field overrides the query parameter of the same name
                if getattr(body, k) is not None:
                    options[k] = getattr(body, k)
            result = await run_fit(svc.complete, name, body.points, options)
        else:
            # the upload goes to a temporary file, never whole into memory; the fit worker
            # reads and decodes it under its time and memory limits
            path = svc.new_upload_path()
            try:
                filename = await _stream_upload(request, ctype, path)
                result = await run_fit(
                    svc.complete_file, name, path, filename, format, options
                )
            finally:
                path.unlink(missing_ok=True)
        if output == "json":
            return JSONResponse(result)
        if output == "mesh":
            return await mesh_response(svc, name, result, mesh_format)
        from shapespace.core.data.io import cloud_to_bytes

        payload = await anyio.to_thread.run_sync(cloud_to_bytes, result["points"], output)
        summary = {k: v for k, v in result.items() if k not in ("points", "grasps")}
        # a header stays small: the alternatives' poses without their grasps
        summary["alternatives"] = [
            {k: v for k, v in h.items() if k != "grasps"} for h in result["alternatives"]
        ]
        return Response(
            payload,
            media_type="application/octet-stream",
            headers={
                "Content-Disposition": f'attachment; filename="{name}-completed.{output}"',
                "X-Shapespace-Fit": json.dumps(summary, separators=(",", ":"), ensure_ascii=True),
            },
        )



async def mesh_response(svc: Service, name: str, result: dict, fmt: str) -> Response:
    """The completed mesh of a fit's ``result`` as a download (``output=mesh``), its summary
    in the ``X-Shapespace-Fit`` header."""
    payload, summary = await anyio.to_thread.run_sync(svc.completed_mesh, name, result, fmt)
    return Response(
        payload,
        media_type="model/gltf-binary" if fmt == "glb" else "application/octet-stream",
        headers={
            "Content-Disposition": f'attachment; filename="{name}-completed-mesh.{fmt}"',
            "X-Shapespace-Fit": json.dumps(summary, separators=(",", ":"), ensure_ascii=True),
        },
    )


async def _stream_upload(request: Request, ctype: str, path: Path) -> str | None:
    """Write the request's cloud (multipart field ``file``, or the raw body) to ``path`` in
    chunks; returns the client's file name (multipart) or ``None``."""
    if ctype != "multipart/form-data":
        with path.open("wb") as fh:
            async for chunk in request.stream():
                fh.write(chunk)
        return None
    form = await request.form(max_files=1, max_fields=16)
    try:
        unknown = sorted(k for k in form.keys() if k != "file")
        if unknown:
            raise InvalidInputError(
                f"unknown multipart fields {unknown[:8]}: send the cloud in field 'file' and "
                "the options as query parameters"
            )
        upload = form.get("file")
        if upload is None or isinstance(upload, str):
            raise InvalidInputError("multipart upload: put the cloud file in field 'file'")
        # Starlette spooled it to disk past 1 MiB; copied in chunks, off the event loop
        await anyio.to_thread.run_sync(_copy_file, upload.file, path)
        return upload.filename
    finally:
        await form.close()


def _copy_file(src: Any, path: Path) -> None:
    src.seek(0)
    with path.open("wb") as fh:
        shutil.copyfileobj(src, fh, 1024 * 1024)


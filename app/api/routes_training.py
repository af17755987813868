"""Routes of model training: ``POST /models`` (uploaded meshes -> a background job, 202),
``GET /jobs/{id}`` (its state, progress, result or error) and ``DELETE /jobs/{id}`` (cancel)."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Annotated, Any

import anyio
import anyio.to_thread
from fastapi import FastAPI, File, Form, Request, UploadFile
from fastapi.responses import FileResponse, JSONResponse
from shapespace.app.api.errors import error_responses
from shapespace.app.api.schemas import JobOut
from shapespace.app.service import Service, TrainingOptions
from shapespace.app.service.training import alignment_file
from shapespace.core.errors import InvalidInputError

FORM_FIELDS = (
    "files", "name", "category", "points", "canonical", "variance", "components", "beta", "lam",
    "max_iterations", "align", "units", "up", "overrides", "drop_outliers",
)
MAX_OVERRIDES_CHARS = 65536


def install(app: FastAPI, svc: Service) -> None:
    """``POST /models`` and ``GET /jobs/{job_id}``."""

    @app.post(
        "/models",
        response_model=JobOut,
        status_code=202,
        responses=error_responses(409, 413, 415, 422),
        tags=["training"],
    )
    async def train_model(
        request: Request,
        files: Annotated[
            list[UploadFile],
            File(
                description="at least 2 meshes (OBJ, PLY, STL, OFF, GLB), one per instance, "
                "in the category's canonical frame (metres)"
            ),
        ],
        name: Annotated[
            str, Form(description="new model name (a-z, 0-9, _, -)", examples=["cups"])
        ],
        category: Annotated[str, Form(examples=["cup"])],
        points: Annotated[int, Form(ge=50, le=5000, description="canonical points M")] = 500,
        canonical: Annotated[str, Form(description="'auto' or an instance (file stem)")] = "auto",
        variance: Annotated[float, Form(gt=0, le=1)] = TrainingOptions.variance,
        components: Annotated[int | None, Form(ge=1, le=256)] = None,
        beta: Annotated[float, Form(gt=0, le=100)] = TrainingOptions.beta,
        lam: Annotated[float, Form(gt=0, le=1e6)] = TrainingOptions.lam,
        max_iterations: Annotated[int, Form(ge=1, le=1000)] = 150,
        align: Annotated[bool, Form(
            description="bring the meshes into one frame first (units, up, yaw about up, "
            "outliers named): the job's result carries the report, and the report and "
            "contact sheet are at /models/{name}/alignment/")] = False,
        units: Annotated[str | None, Form(description="with align: the unit of every file "
                                          "(m, cm, mm, in; default: found per file)")] = None,
        up: Annotated[str | None, Form(description="with align: the up direction of every "
                                       "file, JSON [x, y, z] (default: voted)")] = None,
        overrides: Annotated[str | None, Form(
            description='with align: JSON {"<instance>": {"skip": true} | {"scale": s} | '
            '{"up": [x, y, z]} | {"rotation": [w, x, y, z] or 3×3}}')] = None,
        drop_outliers: Annotated[bool, Form(description="with align: leave out instances "
                                            "that did not align")] = False,
    ) -> JSONResponse:
        """Train a new model from uploaded meshes as a background job; poll `GET /jobs/{id}`.
        The model appears in `GET /models` when the job is done."""
        unknown = sorted(set((await request.form()).keys()) - set(FORM_FIELDS))
        if unknown:
            raise InvalidInputError(f"unknown form fields {unknown[:8]} (known: "
                                    f"{', '.join(FORM_FIELDS)})")
        opts = TrainingOptions(
            points=points,
            canonical=canonical,
            variance=variance,
            components=components,
            beta=beta,
            lam=lam,
            max_iterations=max_iterations,
            align=align,
            units=units or None,
            up=_json_field(up, "up", 1000),
            overrides=_json_field(overrides, "overrides", MAX_OVERRIDES_CHARS),
            drop_outliers=drop_outliers,
        ).validated()
        # the client's file names are only labels (extension, instance name), never paths;
        # the meshes stay on disk (Starlette spools them), copied in chunks off the loop
        job_id = await anyio.to_thread.run_sync(_start, svc, name, category, files, opts)
        return JSONResponse(svc.job(job_id), 202, headers={"Location": f"/jobs/{job_id}"})

    @app.get(
        "/models/{name}/alignment/{file}",
        response_class=FileResponse,
        responses={**error_responses(404), 200: {"content": {
            "image/png": {}, "text/markdown": {}, "application/json": {}}}},
        tags=["training"],
    )
    async def alignment_output(name: str, file: str) -> FileResponse:
        """A model trained with `align`: its report (`alignment.md`), contact sheet
        (`contact_sheet.png`: every aligned mesh from the side and from above) or record
        (`alignment.json`)."""
        path, media = alignment_file(svc.models_dir, name, file)
        return FileResponse(path, media_type=media, filename=file)

    @app.get(
        "/jobs/{job_id}", response_model=JobOut, responses=error_responses(404), tags=["training"]
    )
    async def job(job_id: str) -> dict[str, Any]:
        """State (queued, running, done, failed, cancelled), progress 0..1, result or error of
        a job."""
        return svc.job(job_id)

    @app.delete(
        "/jobs/{job_id}", response_model=JobOut, responses=error_responses(404), tags=["training"]
    )
    async def cancel_job(job_id: str) -> dict[str, Any]:
        """Cancel a queued or running job (its process is stopped, no model is saved; the
        record stays as `cancelled`), or remove a finished job's record."""
        return await anyio.to_thread.run_sync(svc.cancel_job, job_id)


def _start(
    svc: Service, name: str, category: str, files: list[UploadFile], opts: TrainingOptions
) -> str:
    """Copy the uploads to files of their own and start the job (in a worker thread)."""
    paths: list[Path] = []
    try:
        for f in files:
            p = svc.new_upload_path()
            paths.append(p)
            f.file.seek(0)
            with p.open("wb") as fh:
                shutil.copyfileobj(f.file, fh, 1024 * 1024)
        return svc.start_training(
            name, category, [(f.filename or "", p) for f, p in zip(files, paths, strict=True)],
            opts,
        )
    finally:
        for p in paths:
            p.unlink(missing_ok=True)


def _json_field(text: str | None, key: str, limit: int) -> Any:
    """A form field holding JSON (``None`` when empty), bounded in size."""
    import json

    if text is None or not text.strip():
        return None
    if len(text) > limit:
        raise InvalidInputError(f"{key}: at most {limit} characters")
    try:
        return json.loads(text)
    except ValueError as exc:
        raise InvalidInputError(f"{key}: not valid JSON ({exc})") from None


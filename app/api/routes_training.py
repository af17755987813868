"""Routes of model training: ``POST /models`` (uploaded meshes -> a background job, 202) and
``GET /jobs/{id}`` (its state, progress, result or error)."""

from __future__ import annotations

from typing import Annotated, Any

import anyio
import anyio.to_thread
from fastapi import FastAPI, File, Form, UploadFile
from fastapi.responses import JSONResponse
from shapespace.app.api.errors import error_responses
from shapespace.app.api.schemas import JobOut
from shapespace.app.service import Service, TrainingOptions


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
    ) -> JSONResponse:
        """Train a new model from uploaded meshes as a background job; poll `GET /jobs/{id}`.
        The model appears in `GET /models` when the job is done."""
        # the client's file names are only labels (extension, instance name), never paths
        uploads = [(f.filename or "", await f.read()) for f in files]
        opts = TrainingOptions(
            points=points,
            canonical=canonical,
            variance=variance,
            components=components,
            beta=beta,
            lam=lam,
            max_iterations=max_iterations,
        )
        job_id = await anyio.to_thread.run_sync(svc.start_training, name, category, uploads, opts)
        return JSONResponse(svc.job(job_id), 202, headers={"Location": f"/jobs/{job_id}"})

    @app.get(
        "/jobs/{job_id}", response_model=JobOut, responses=error_responses(404), tags=["training"]
    )
    async def job(job_id: str) -> dict[str, Any]:
        """State (queued, running, done, failed), progress 0..1, result or error of a job."""
        return svc.job(job_id)

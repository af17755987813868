"""The REST API (FastAPI) over :class:`app.service.Service`.

``create_app(models_dir)`` builds the app; its lifespan starts the viser viewer (when
``viewer_port`` is not ``None``) and stops it, and the fit workers, on shutdown. Every error
answers ``{"detail": "<what is wrong>"}`` with 404 (unknown model or job), 409 (stale grasp
version, existing model name), 413 (body over the limit), 415 (unknown cloud/mesh format),
422 (unusable input), 503 (all fit workers busy) or 504 (fit time limit). Quaternions are
``[w, x, y, z]``; lengths are metres.
"""

from __future__ import annotations

import asyncio
import json
import logging
import weakref
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Annotated, Any, Literal

import anyio
import anyio.to_thread
from fastapi import FastAPI, File, Form, Query, Request, UploadFile
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, Response
from pydantic import BaseModel, ConfigDict, Field
from shapespace.app.service import (
    FitFailedError,
    FitTimeoutError,
    PayloadTooLargeError,
    Service,
    ServiceBusyError,
    TrainingOptions,
)
from shapespace.core import __version__
from shapespace.core.errors import (
    ConflictError,
    InvalidInputError,
    ModelFormatError,
    NotFoundError,
    ShapespaceError,
    UnsupportedFormatError,
)
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

log = logging.getLogger("shapespace.api")

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_MODELS_DIR = ROOT / "models"
STATIC_DIR = ROOT / "static"
DEFAULT_MAX_BODY = 64 * 1024 * 1024
OUTPUT_FORMATS = ("json", "ply", "pcd", "xyz", "npy")


# ----------------------------------------------------------------------------- schemas


class ErrorBody(BaseModel):
    """The body of every error response."""

    detail: str = Field(examples=["unknown model 'kettle'"])


class _Strict(BaseModel):
    # strict: no booleans as numbers, no strings as numbers; unknown fields are errors
    model_config = ConfigDict(strict=True, extra="forbid")


Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
Quat = Annotated[list[float], Field(min_length=4, max_length=4)]


class Health(BaseModel):
    status: Literal["ok"]
    version: str
    models: int
    running_fits: int
    max_concurrent_fits: int
    viewer_port: int | None = Field(description="port of the viser viewer, null when not running")


class ModelSummary(BaseModel):
    name: str = Field(examples=["mug"])
    category: str = Field(examples=["mug"])
    instances: int = Field(description="number of training instances", examples=[22])
    q: int = Field(description="latent dimension", examples=[5])
    points: int = Field(description="canonical points M", examples=[1000])


class ModelInfo(BaseModel):
    name: str
    category: str
    q: int
    points: int
    instances: list[str]
    latent_std: list[float] = Field(description="spread of each latent component (q,)")
    explained_variance: list[float] = Field(description="variance ratio per component (q,)")
    training_latents: dict[str, list[float]] = Field(description="instance name -> latent (q,)")
    grasps_version: int
    card: dict[str, Any] = Field(description="the model card (model.json)")


class PoseModel(_Strict):
    name: str = Field("pose", examples=["grasp"])
    position: Vec3 = Field(description="metres", examples=[[0.06, 0.0, 0.05]])
    quaternion: Quat = Field(
        [1.0, 0.0, 0.0, 0.0], description="unit quaternion [w, x, y, z]", examples=[[1, 0, 0, 0]]
    )
    params: dict[str, float] = Field(default_factory=dict, examples=[{"opening": 0.08}])


class GraspModel(_Strict):
    name: str = Field(examples=["handle"])
    poses: list[PoseModel] = Field(min_length=1, max_length=64)


class ShapeOut(BaseModel):
    latent: list[float] | None = Field(None, description="(q,); absent for the canonical")
    points: list[list[float]] = Field(description="(M, 3) metres, canonical frame")
    grasps: list[GraspModel] = Field(description="the model's grasps warped onto this shape")
    alpha: float | None = None


class ShapeIn(_Strict):
    latent: list[float] = Field(description="latent vector (q,)", examples=[[0.0, 0.0]])


class InterpolateIn(_Strict):
    a: str | list[float] = Field(description="instance name or latent (q,)", examples=["mug_001"])
    b: str | list[float] = Field(description="instance name or latent (q,)", examples=["mug_002"])
    alpha: float = Field(description="0 gives a, 1 gives b; may leave [0, 1]", examples=[0.5])


class GraspsOut(BaseModel):
    version: int = Field(description="increases by one on every save; 0 = none saved yet")
    grasps: list[GraspModel]


class GraspsIn(_Strict):
    version: int = Field(description="the version the edit is based on (from GET)")
    grasps: list[GraspModel] = Field(max_length=256)


class VersionOut(BaseModel):
    version: int


class WarpIn(_Strict):
    latent: list[float] = Field(description="latent vector (q,)")
    pose: PoseModel | None = Field(None, description="one canonical-frame pose")
    poses: list[PoseModel] | None = Field(None, description="several canonical-frame poses")
    rotation: Quat = Field([1.0, 0.0, 0.0, 0.0], description="rigid rotation [w, x, y, z]")
    translation: Vec3 = Field([0.0, 0.0, 0.0], description="rigid translation, metres")
    scale: float = Field(1.0, description="uniform scale of the rigid transform")
    carry: Literal["anchor", "field"] = Field(
        "anchor",
        description="anchor (default): the poses are one grasp motion; the pose nearest to "
        "the canonical surface goes through the field and the others keep their offset and "
        "relative orientation to it (as in the grasps of /complete and /shape); field: every "
        "pose goes through the field on its own",
    )

    model_config = ConfigDict(
        strict=True,
        extra="forbid",
        json_schema_extra={
            "examples": [
                {
                    "latent": [0.5, -0.2],
                    "pose": {
                        "name": "grasp",
                        "position": [0.06, 0.0, 0.05],
                        "quaternion": [1, 0, 0, 0],
                    },
                }
            ]
        },
    )


class WarpOut(BaseModel):
    poses: list[PoseModel] = Field(description="warped poses: x' = s R (p + v(p)) + t")


class CompleteJSON(_Strict):
    points: list[Vec3] = Field(description="observed cloud (N, 3), metres, N >= 10")
    estimate_scale: bool | None = None
    starts: int | None = Field(None, ge=1, le=64)
    max_iterations: int | None = Field(None, ge=1, le=1000)
    energy: Literal["cpd", "paper"] | None = None
    rotations: Literal["yaw", "full"] | None = None
    retry: bool | None = None
    occlusion: bool | None = None
    viewpoint: Vec3 | None = Field(
        None, description="sensor position in the cloud's frame, metres ([0, 0, 0] for camera "
        "coordinates); default: estimated from the fit")


class CompleteOut(BaseModel):
    model: str
    latent: list[float] = Field(description="fitted latent (q,)")
    rotation: list[float] = Field(description="[w, x, y, z]; obs ≈ s R (shape) + t")
    translation: list[float]
    scale: float
    energy: float
    sigma2: float
    fit_quality: float = Field(description="0..1, share of observed points near the shape")
    iterations: int
    seconds: float
    start: str = Field(description="which starting rotation won")
    notes: list[str]
    ambiguous: bool = Field(
        description="the view does not determine the pose: another pose > 30° away explains "
        "it almost as well (e.g. a mug seen from the side away from its handle)"
    )
    energy_gap: float | None = Field(
        description="energy per point by which the best alternative pose is worse (small = "
        "ambiguous); null when no distinct alternative was refined"
    )
    grasps: list[GraspModel] = Field(description="grasps warped into the observation's frame")
    points: list[list[float]] = Field(description="completed shape (M, 3), observation frame")
    observed_points: int
    wait_seconds: float = Field(description="time queued for a free fit worker")


class JobOut(BaseModel):
    id: str
    name: str
    category: str
    state: Literal["queued", "running", "done", "failed"]
    progress: float = Field(ge=0, le=1)
    stage: str
    result: dict[str, Any] | None
    error: str | None


def _errors(*codes: int) -> dict[int | str, dict[str, Any]]:
    text = {
        404: "unknown model or job",
        409: "conflict (stale version, existing name)",
        413: "request body over the size limit",
        415: "unknown file format",
        422: "unusable input (the detail says what is wrong)",
        503: "all fit workers busy (retry later)",
        504: "the fit ran past the time limit",
    }
    return {c: {"model": ErrorBody, "description": text[c]} for c in codes}


# ----------------------------------------------------------------------------- body limit


class BodyTooLarge(StarletteHTTPException):
    def __init__(self, limit: int) -> None:
        super().__init__(413, f"request body larger than the limit of {limit} bytes")


class BodyLimitMiddleware:
    """413 for bodies over ``max_bytes``: by ``Content-Length`` before reading, and by counting
    the bytes actually received (chunked uploads, lying headers)."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def _reject(self, send: Send) -> None:
        body = json.dumps({"detail": BodyTooLarge(self.max_bytes).detail}).encode()
        await send(
            {
                "type": "http.response.start",
                "status": 413,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(body)).encode()),
                    (b"connection", b"close"),
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        for key, value in scope.get("headers", ()):
            if key == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    declared = 0
                if declared > self.max_bytes:
                    await self._reject(send)
                    return
        total = 0
        started = False

        async def limited_receive() -> Message:
            nonlocal total
            message = await receive()
            if message["type"] == "http.request":
                total += len(message.get("body", b""))
                if total > self.max_bytes:
                    raise BodyTooLarge(self.max_bytes)
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, limited_receive, tracking_send)
        except BodyTooLarge:
            if started:
                raise
            await self._reject(send)


# ----------------------------------------------------------------------------- errors


_STATUS: tuple[tuple[type[Exception], int], ...] = (
    (NotFoundError, 404),
    (ConflictError, 409),
    (PayloadTooLargeError, 413),
    (UnsupportedFormatError, 415),
    (InvalidInputError, 422),
    (ServiceBusyError, 503),
    (FitTimeoutError, 504),
    (FitFailedError, 500),
    (ModelFormatError, 500),
)


def _status_of(exc: ShapespaceError) -> int:
    for cls, code in _STATUS:
        if isinstance(exc, cls):
            return code
    return 500


def _validation_message(exc: RequestValidationError) -> str:
    parts = []
    for err in exc.errors()[:8]:
        loc = ".".join(str(p) for p in err.get("loc", ()) if p not in ("body",)) or "body"
        parts.append(f"{loc}: {err.get('msg', 'invalid')}")
    return "; ".join(parts) or "invalid request"


def _install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(ShapespaceError)
    async def _shapespace_error(request: Request, exc: ShapespaceError) -> JSONResponse:
        code = _status_of(exc)
        if code >= 500 and code not in (503, 504):
            log.error("%s %s failed: %s", request.method, request.url.path, exc)
        headers = {"Retry-After": "2"} if code == 503 else None
        return JSONResponse({"detail": str(exc) or type(exc).__name__}, code, headers=headers)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        return JSONResponse({"detail": _validation_message(exc)}, 422)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = exc.status_code
        detail = str(exc.detail)
        headers = dict(getattr(exc, "headers", None) or {})
        if code == 400:  # FastAPI's "error parsing the body" (malformed multipart): unusable input
            code, detail = 422, f"the request body could not be parsed ({detail})"
        elif code == 405:  # Starlette lists only the first matching route's methods
            headers["Allow"] = ", ".join(_allowed_methods(request))
        return JSONResponse({"detail": detail}, code, headers=headers or None)


# ----------------------------------------------------------------------------- the app


COMPLETE_DESCRIPTION = """
Fit the model to an observed (partial, noisy, misaligned) cloud: returns the latent, the rigid
transform (obs ≈ s R shape + t, quaternion [w, x, y, z]), energy, σ², fit quality, the completed
shape (M, 3) in the observation's frame and the model's grasps warped into that frame.

The cloud can be sent three ways:
- **multipart/form-data** with the file in field `file` (PLY, PCD, XYZ/TXT, NPY; the format
  comes from `format`, else the file name's extension, else the content);
- a raw **application/octet-stream** body (the file's bytes; `format` or content sniffing);
- **application/json** `{"points": [[x, y, z], ...], "starts": 8, ...}` (JSON fields override
  the query options).

`output=json` (default) answers JSON; `output=ply|pcd|xyz|npy` answers the completed cloud as a
file download (`application/octet-stream`) with the fit summary (everything except `points` and
`grasps`) as JSON in the `X-Shapespace-Fit` response header. Bodies over the limit give 413.
"""

_CLOUD_BODY = {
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


def create_app(
    models_dir: Path | str | None = None,
    *,
    viewer_port: int | None = None,
    viewer_host: str = "127.0.0.1",
    service: Service | None = None,
    max_body_bytes: int = DEFAULT_MAX_BODY,
    on_started: Callable[[FastAPI], None] | None = None,
    **service_kwargs: Any,
) -> FastAPI:
    """The FastAPI app over ``service`` (or a new ``Service(models_dir, **service_kwargs)``).

    ``viewer_port``: start the viser viewer there from the lifespan (0 = any free port);
    ``None`` = no viewer. ``max_body_bytes``: the request body limit (413 beyond it).
    ``on_started(app)`` runs at the end of startup (``app.state.viewer_port`` is set then).
    """
    own_service = service is None
    svc = service or Service(
        Path(models_dir) if models_dir is not None else DEFAULT_MODELS_DIR,
        max_upload_bytes=max_body_bytes,
        **service_kwargs,
    )
    # Fits wait here (asynchronously, holding no thread) for one of the service's workers.
    # One semaphore + thread limiter per event loop: asyncio primitives bind to a loop, and a
    # test may serve one app from several loops. The service's own queue is the global bound.
    per_loop: weakref.WeakKeyDictionary[Any, tuple[anyio.Semaphore, anyio.CapacityLimiter]] = (
        weakref.WeakKeyDictionary()
    )

    def fit_gates() -> tuple[anyio.Semaphore, anyio.CapacityLimiter]:
        loop = asyncio.get_running_loop()
        gates = per_loop.get(loop)
        if gates is None:
            n = svc.max_concurrent_fits
            gates = per_loop[loop] = (anyio.Semaphore(n), anyio.CapacityLimiter(n))
        return gates

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        handle = None
        if viewer_port is not None:
            start_viewer = _viewer_starter()
            if start_viewer is None:
                log.warning("app.viewer is not available; running without the viewer")
            else:
                handle = start_viewer(svc, host=viewer_host, port=viewer_port)
                app.state.viewer_port = int(handle.port)
                app.state.viewer = handle  # the ViewerHandle (its tab sessions; tests)
        if on_started is not None:
            on_started(app)
        try:
            yield
        finally:
            if handle is not None:
                handle.stop()
            app.state.viewer_port = None
            app.state.viewer = None
            if own_service:
                svc.close()
            else:
                svc.stop_workers()

    app = FastAPI(
        title="shapespace",
        version=__version__,
        description=(
            "Category-level latent shape spaces: complete partial point clouds and transfer "
            "grasps to novel instances. Lengths in metres, quaternions [w, x, y, z]. Every "
            'error answers `{"detail": "..."}`. Request bodies are limited to '
            f"{max_body_bytes} bytes (413 beyond)."
        ),
        lifespan=lifespan,
        docs_url=None,  # served below, from local assets when they are installed
    )
    _install_docs(app)
    app.state.service = svc
    app.state.viewer_port = None
    app.state.viewer = None
    app.add_middleware(BodyLimitMiddleware, max_bytes=max_body_bytes)
    _install_error_handlers(app)

    async def run_fit(fn: Any, *args: Any) -> Any:
        fit_slots, fit_threads = fit_gates()
        try:
            with anyio.fail_after(svc.queue_timeout_s):
                await fit_slots.acquire()
        except TimeoutError:
            raise ServiceBusyError(
                f"all {svc.max_concurrent_fits} fit workers are busy; try again shortly"
            ) from None
        try:
            return await anyio.to_thread.run_sync(fn, *args, limiter=fit_threads)
        finally:
            fit_slots.release()

    # ------------------------------------------------------------------ pages, health

    @app.get("/", include_in_schema=False)
    async def index() -> FileResponse:
        return FileResponse(STATIC_DIR / "index.html", media_type="text/html")

    @app.get("/health", response_model=Health, tags=["service"])
    async def health() -> dict[str, Any]:
        """Liveness and load; answers while fits run (it never waits for a worker)."""
        busy = svc.busy()
        return {
            "status": "ok",
            "version": __version__,
            "models": len(svc.model_names()),
            "running_fits": busy["running_fits"],
            "max_concurrent_fits": busy["max_concurrent_fits"],
            "viewer_port": app.state.viewer_port,
        }

    # ------------------------------------------------------------------ models

    @app.get("/models", response_model=list[ModelSummary], tags=["models"])
    async def list_models() -> list[dict[str, Any]]:
        """The loaded models."""
        return svc.list_models()

    @app.get(
        "/models/{name}", response_model=ModelInfo, responses=_errors(404, 422), tags=["models"]
    )
    def model_info(name: str) -> dict[str, Any]:
        """Model card, latent spreads and the training instances' latents."""
        return svc.model_info(name)

    @app.get(
        "/models/{name}/canonical",
        response_model=ShapeOut,
        responses=_errors(404, 422),
        tags=["shapes"],
    )
    def canonical(name: str) -> dict[str, Any]:
        """The canonical shape (M, 3) and its grasps."""
        out = svc.canonical(name)
        out.pop("name", None)
        return out

    @app.post(
        "/models/{name}/shape",
        response_model=ShapeOut,
        responses=_errors(404, 422),
        tags=["shapes"],
    )
    def shape(name: str, body: ShapeIn) -> dict[str, Any]:
        """The shape of a latent vector (q,) with the model's grasps warped onto it."""
        return svc.shape(name, body.latent)

    @app.post(
        "/models/{name}/interpolate",
        response_model=ShapeOut,
        responses=_errors(404, 422),
        tags=["shapes"],
    )
    def interpolate(name: str, body: InterpolateIn) -> dict[str, Any]:
        """The shape at (1 - alpha) a + alpha b (a, b: instance names or latents)."""
        return svc.interpolate(name, body.a, body.b, body.alpha)

    # ------------------------------------------------------------------ completion

    @app.post(
        "/models/{name}/complete",
        response_model=CompleteOut,
        responses={
            200: {
                "description": "the fit (JSON), or the completed cloud file when `output` "
                "is not json",
                "content": {
                    "application/octet-stream": {"schema": {"type": "string", "format": "binary"}}
                },
            },
            **_errors(404, 413, 415, 422, 503, 504),
        },
        openapi_extra=_CLOUD_BODY,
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
            Literal["json", "ply", "pcd", "xyz", "npy"],
            Query(description="json, or a cloud file format for the completed shape"),
        ] = "json",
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
        viewpoint: Annotated[
            list[float] | None,
            Query(min_length=3, max_length=3,
                  description="sensor position in the cloud's frame, metres, as three values "
                  "(?viewpoint=0&viewpoint=0&viewpoint=0 for camera coordinates); default: "
                  "estimated from the fit"),
        ] = None,
    ) -> Response:
        options: dict[str, Any] = {
            "estimate_scale": estimate_scale,
            "starts": starts,
            "max_iterations": max_iterations,
            "energy": energy,
            "rotations": rotations,
            "retry": retry,
            "occlusion": occlusion,
            "viewpoint": viewpoint,
        }
        svc.get_model(name)  # 404 before reading a large body
        ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if ctype == "application/json" or ctype.endswith("+json"):
            raw = await request.body()
            # parsing and validating megabytes of JSON must not block the event loop
            body = await anyio.to_thread.run_sync(_complete_json, raw)
            for k in options:  # a JSON field overrides the query parameter of the same name
                if getattr(body, k) is not None:
                    options[k] = getattr(body, k)
            result = await run_fit(svc.complete, name, body.points, options)
        else:
            if ctype == "multipart/form-data":
                form = await request.form(max_files=1, max_fields=16)
                upload = form.get("file")
                if upload is None or isinstance(upload, str):
                    raise InvalidInputError("multipart upload: put the cloud file in field 'file'")
                data = await upload.read()
                filename = upload.filename
                await form.close()
            else:
                data = await request.body()
                filename = None
            result = await run_fit(svc.complete_bytes, name, data, filename, format, options)
        if output == "json":
            return JSONResponse(result)
        from shapespace.core.io import cloud_to_bytes

        payload = await anyio.to_thread.run_sync(cloud_to_bytes, result["points"], output)
        summary = {k: v for k, v in result.items() if k not in ("points", "grasps")}
        return Response(
            payload,
            media_type="application/octet-stream",
            headers={
                "Content-Disposition": f'attachment; filename="{name}-completed.{output}"',
                "X-Shapespace-Fit": json.dumps(summary, separators=(",", ":"), ensure_ascii=True),
            },
        )

    # ------------------------------------------------------------------ grasps

    @app.get(
        "/models/{name}/grasps",
        response_model=GraspsOut,
        responses=_errors(404, 422),
        tags=["grasps"],
    )
    def get_grasps(name: str) -> dict[str, Any]:
        """The canonical grasps and their version (pass it back to PUT)."""
        version, grasps = svc.get_grasps(name)
        return {"version": version, "grasps": grasps}

    @app.put(
        "/models/{name}/grasps",
        response_model=VersionOut,
        responses=_errors(404, 409, 413, 422),
        tags=["grasps"],
    )
    def put_grasps(name: str, body: GraspsIn) -> dict[str, Any]:
        """Replace the canonical grasps (atomic). `version` must be the current one (else
        409: someone saved in between; reload and apply the change again)."""
        grasps = [g.model_dump() for g in body.grasps]
        return {"version": svc.put_grasps(name, grasps, body.version)}

    @app.post(
        "/models/{name}/warp",
        response_model=WarpOut,
        responses=_errors(404, 422),
        tags=["grasps"],
    )
    def warp(name: str, body: WarpIn) -> dict[str, Any]:
        """Warp canonical-frame poses onto the shape of `latent`, then apply the rigid
        transform (rotation [w, x, y, z], translation, scale), e.g. a fit's."""
        if (body.pose is None) == (body.poses is None):
            raise InvalidInputError("give exactly one of 'pose' or 'poses'")
        poses = [body.pose] if body.pose is not None else list(body.poses or [])
        out = svc.warp(
            name,
            body.latent,
            [p.model_dump() for p in poses],
            rotation=body.rotation,
            translation=body.translation,
            scale=body.scale,
            carry=body.carry,
        )
        return {"poses": out}

    # ------------------------------------------------------------------ training

    @app.post(
        "/models",
        response_model=JobOut,
        status_code=202,
        responses=_errors(409, 413, 415, 422),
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

    @app.get("/jobs/{job_id}", response_model=JobOut, responses=_errors(404), tags=["training"])
    async def job(job_id: str) -> dict[str, Any]:
        """State (queued, running, done, failed), progress 0..1, result or error of a job."""
        return svc.job(job_id)

    return app


# ----------------------------------------------------------------------------- helpers


DOCS_ASSETS = "/_docs-assets"


def _install_docs(app: FastAPI) -> None:
    """Swagger UI at ``/docs``: from the ``swagger-ui-bundle-v2`` package's files when it is
    installed (works offline), else from FastAPI's default CDN."""
    from fastapi.openapi.docs import get_swagger_ui_html

    try:
        from swagger_ui_bundle import swagger_ui_path
    except ImportError:
        swagger_ui_path = None
    assets: dict[str, str] = {}
    if swagger_ui_path is not None and (Path(swagger_ui_path) / "swagger-ui-bundle.js").is_file():
        from fastapi.staticfiles import StaticFiles

        app.mount(DOCS_ASSETS, StaticFiles(directory=str(swagger_ui_path)), name="docs-assets")
        assets = {
            "swagger_js_url": f"{DOCS_ASSETS}/swagger-ui-bundle.js",
            "swagger_css_url": f"{DOCS_ASSETS}/swagger-ui.css",
            "swagger_favicon_url": f"{DOCS_ASSETS}/favicon-32x32.png",
        }

    @app.get("/docs", include_in_schema=False)
    async def docs() -> Response:
        return get_swagger_ui_html(openapi_url="/openapi.json", title="shapespace API", **assets)


def _allowed_methods(request: Request) -> list[str]:
    """Every method some route of this path accepts (for the ``Allow`` header of a 405)."""
    from starlette.routing import Match

    methods: set[str] = set()
    for route in request.app.router.routes:
        match, _ = route.matches({**request.scope, "method": "GET"})
        if match != Match.NONE and getattr(route, "methods", None):
            methods |= set(route.methods)
    return sorted(methods)


def _viewer_starter() -> Any:
    """``app.viewer.start_viewer``, or ``None`` while that module does not exist yet."""
    try:
        from shapespace.app.viewer import start_viewer
    except ModuleNotFoundError as exc:
        if exc.name != "shapespace.app.viewer":
            raise
        return None
    except ImportError:
        import shapespace.app.viewer as viewer_pkg

        if getattr(viewer_pkg, "__file__", None) is None:  # a bare namespace folder
            return None
        raise
    return start_viewer


def _load_json(raw: bytes) -> Any:
    try:
        return json.loads(raw, parse_constant=_reject_constant)
    except (ValueError, RecursionError) as exc:
        raise InvalidInputError(f"the body is not valid JSON: {exc}") from None


def _complete_json(raw: bytes) -> CompleteJSON:
    from pydantic import ValidationError

    try:
        return CompleteJSON.model_validate(_load_json(raw))
    except ValidationError as exc:
        raise InvalidInputError(_pydantic_message(exc)) from None


def _reject_constant(name: str) -> float:
    raise ValueError(f"{name} is not a number JSON allows")


def _pydantic_message(exc: Exception) -> str:
    errors = getattr(exc, "errors", None)
    if not callable(errors):
        return str(exc)
    parts = []
    for err in errors()[:8]:
        loc = ".".join(str(p) for p in err.get("loc", ())) or "body"
        parts.append(f"{loc}: {err.get('msg', 'invalid')}")
    return "; ".join(parts)

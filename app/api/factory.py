"""``create_app``: the FastAPI app over one :class:`app.service.Service`, assembled from the
route modules, the body-limit middleware and the error handlers.

The API knows no other front end. Whatever should run beside it for the app's lifetime (the
``serve`` command's viewer) comes in as a *companion*: a callable ``(app, service)`` returning
a context manager, entered at startup and exited at shutdown, before the service closes.
"""

from __future__ import annotations

from collections.abc import AsyncIterator, Callable, Sequence
from contextlib import AbstractContextManager, ExitStack, asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import FastAPI
from shapespace.app.api import (
    routes_complete,
    routes_depth,
    routes_grasps,
    routes_models,
    routes_pages,
    routes_training,
    routes_trial,
)
from shapespace.app.api.errors import install_error_handlers
from shapespace.app.api.fit_gate import FitGate
from shapespace.app.api.guard import GuardMiddleware
from shapespace.app.api.middleware import (
    DEFAULT_BODY_TIMEOUT_S,
    DEFAULT_MAX_BODY,
    DEFAULT_MAX_CLOUD_JSON,
    DEFAULT_MAX_JSON,
    BodyLimitMiddleware,
)
from shapespace.app.api.routing import StrictRoute
from shapespace.app.service import Service
from shapespace.app.service.user_data import shipped_models_dir, user_models_dir
from shapespace.core import __version__

Companion = Callable[[FastAPI, Service], AbstractContextManager[Any]]


def create_app(
    models_dir: Path | str | None = None,
    *,
    shipped_dir: Path | str | None = None,
    service: Service | None = None,
    max_body_bytes: int = DEFAULT_MAX_BODY,
    max_json_bytes: int = DEFAULT_MAX_JSON,
    max_cloud_json_bytes: int = DEFAULT_MAX_CLOUD_JSON,
    body_timeout_s: float = DEFAULT_BODY_TIMEOUT_S,
    allowed_hosts: Sequence[str] | None = None,
    allowed_origins: Sequence[str] = (),
    cors_origins: Sequence[str] = (),
    token: str | None = None,
    companions: Sequence[Companion] = (),
    on_started: Callable[[FastAPI], None] | None = None,
    **service_kwargs: Any,
) -> FastAPI:
    """The FastAPI app over ``service`` (or a new ``Service(models_dir, shipped_dir=...,
    **service_kwargs)``).

    ``models_dir``: the user's models folder, where grasp edits and trained models go
    (default: ``user_data.user_models_dir()``, i.e. ``$SHAPESPACE_MODELS`` or the platform's
    user data folder, over the shipped models); ``shipped_dir``: read-only models beneath it
    (default: the shipped ones when ``models_dir`` is defaulted, else none).

    ``max_body_bytes``: the request body limit (413 beyond it); JSON bodies are bounded far
    lower (``max_json_bytes``, and ``max_cloud_json_bytes`` for a JSON cloud);
    ``body_timeout_s``: a body that stops arriving for this long is answered 408.
    ``allowed_hosts``: the ``Host`` names answered (``None``: any; ``serve`` passes the
    loopback names when bound to loopback); ``allowed_origins``: origins besides the service's
    own whose state-changing requests are accepted; ``cors_origins``: origins given CORS
    headers (none by default: CORS off), accepted too; ``token``: required as
    ``Authorization: Bearer <token>`` on all but the public pages. ``companions``: entered in
    order at startup, exited in reverse at shutdown (a companion that runs a viewer sets
    ``app.state.viewer_port``, which ``/health`` reports; ``None`` otherwise).
    ``on_started(app)`` runs at the end of startup, after the companions. On shutdown the
    fit workers stop, and a service this function created is closed.
    """
    own_service = service is None
    if service is None and models_dir is None:
        models_dir = user_models_dir()
        shipped_dir = shipped_dir if shipped_dir is not None else shipped_models_dir()
    svc = service or Service(
        Path(models_dir),
        shipped_dir=shipped_dir,
        max_upload_bytes=max_body_bytes,
        **service_kwargs,
    )

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        stack = ExitStack()
        try:
            for companion in companions:
                stack.enter_context(companion(app, svc))
            if on_started is not None:
                on_started(app)
            yield
        finally:
            try:
                stack.close()
            finally:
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
        docs_url=None,  # served by routes_pages, from local assets when they are installed
    )
    app.router.route_class = StrictRoute  # unknown query parameters: 422; JSON off the loop
    routes_pages.install_docs(app)
    app.state.service = svc
    app.state.viewer_port = None
    app.add_middleware(
        BodyLimitMiddleware,
        max_bytes=max_body_bytes,
        max_json_bytes=max_json_bytes,
        max_cloud_json_bytes=max_cloud_json_bytes,
        body_timeout_s=body_timeout_s,
    )
    if cors_origins:
        from starlette.middleware.cors import CORSMiddleware

        app.add_middleware(
            CORSMiddleware,
            allow_origins=list(cors_origins),
            allow_methods=["GET", "POST", "PUT", "DELETE"],
            allow_headers=["Authorization", "Content-Type"],
        )
    # outermost: a refused request is answered before any body is read
    app.add_middleware(
        GuardMiddleware,
        allowed_hosts=allowed_hosts,
        allowed_origins=[*allowed_origins, *cors_origins],
        token=token,
    )
    install_error_handlers(app)

    # the order of the routes is the order of the OpenAPI paths
    gate = FitGate(svc)
    routes_pages.install(app, svc)
    routes_models.install(app, svc)
    routes_complete.install(app, svc, gate.run)
    routes_depth.install(app, svc, gate.run)
    routes_grasps.install(app, svc)
    routes_trial.install(app, svc, gate.run)
    routes_training.install(app, svc)
    return app

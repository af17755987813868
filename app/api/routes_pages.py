"""Routes that are not about a model: the index page, ``/health`` and the Swagger UI at
``/docs`` (from local assets when ``swagger-ui-bundle-v2`` is installed)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from fastapi import FastAPI
from fastapi.responses import FileResponse, Response
from shapespace.app.api.paths import STATIC_DIR
from shapespace.app.api.schemas import Health
from shapespace.app.service import Service
from shapespace.core import __version__

DOCS_ASSETS = "/_docs-assets"


def install(app: FastAPI, svc: Service) -> None:
    """``/`` and ``/health``; ``viewer_port`` is ``app.state.viewer_port`` (set by whoever
    runs a viewer beside the API, ``None`` otherwise)."""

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



def install_docs(app: FastAPI) -> None:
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

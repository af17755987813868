"""How errors become HTTP answers: every error is ``{"detail": "<what is wrong>"}`` with 404
(unknown model or job), 409 (stale grasp version, existing model name), 413 (body over the
limit), 415 (unknown cloud/mesh format), 422 (unusable input), 503 (all fit workers busy, with
``Retry-After``), 504 (fit time limit) or 500; plus the matching OpenAPI ``responses``.
"""

from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from shapespace.app.api.schemas import ErrorBody
from shapespace.app.service import (
    FitFailedError,
    FitTimeoutError,
    PayloadTooLargeError,
    ServiceBusyError,
)
from shapespace.core.errors import (
    ConflictError,
    InvalidInputError,
    ModelFormatError,
    NotFoundError,
    ShapespaceError,
    UnsupportedFormatError,
)
from starlette.exceptions import HTTPException as StarletteHTTPException

log = logging.getLogger("shapespace.api")

_DESCRIPTIONS = {
    401: "missing or wrong token (the service was started with one)",
    403: "unknown Host header or cross-origin request",
    404: "unknown model or job",
    409: "conflict (stale version, existing name)",
    413: "request body over the size limit",
    415: "unknown file format",
    422: "unusable input (the detail says what is wrong)",
    408: "the request body stopped arriving",
    503: "all fit workers busy, or a fit worker died (retry after Retry-After seconds)",
    504: "the fit ran past the time limit",
}


def error_responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """The OpenAPI ``responses`` entries of a route that may answer ``codes``."""
    return {c: {"model": ErrorBody, "description": _DESCRIPTIONS[c]} for c in codes}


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


def status_of(exc: ShapespaceError) -> int:
    """The HTTP status of a service error (the first matching class of ``_STATUS``)."""
    for cls, code in _STATUS:
        if isinstance(exc, cls):
            return code
    return 500


def validation_message(exc: RequestValidationError) -> str:
    """FastAPI's validation errors as one line: ``loc: msg; ...`` (the first 8)."""
    parts = []
    for err in exc.errors()[:8]:
        loc = ".".join(str(p) for p in err.get("loc", ()) if p not in ("body",)) or "body"
        parts.append(f"{loc}: {err.get('msg', 'invalid')}")
    return "; ".join(parts) or "invalid request"


def install_error_handlers(app: FastAPI) -> None:
    """Answer service errors, validation errors and Starlette's HTTP errors as ``{"detail"}``."""

    @app.exception_handler(ShapespaceError)
    async def _shapespace_error(request: Request, exc: ShapespaceError) -> JSONResponse:
        code = status_of(exc)
        if code >= 500 and code not in (503, 504):
            log.error("%s %s failed: %s", request.method, request.url.path, exc)
        headers = {"Retry-After": "2"} if code == 503 else None
        return JSONResponse({"detail": str(exc) or type(exc).__name__}, code, headers=headers)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        return JSONResponse({"detail": validation_message(exc)}, 422)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = exc.status_code
        detail = str(exc.detail)
        headers = dict(getattr(exc, "headers", None) or {})
        if code == 400:  # FastAPI's "error parsing the body" (malformed multipart): unusable input
            code, detail = 422, f"the request body could not be parsed ({detail})"
        elif code == 405:  # Starlette lists only the first matching route's methods
            headers["Allow"] = ", ".join(allowed_methods(request))
        return JSONResponse({"detail": detail}, code, headers=headers or None)


def allowed_methods(request: Request) -> list[str]:
    """Every method some route of this path accepts (for the ``Allow`` header of a 405)."""
    from starlette.routing import Match

    methods: set[str] = set()
    for route in request.app.router.routes:
        match, _ = route.matches({**request.scope, "method": "GET"})
        if match != Match.NONE and getattr(route, "methods", None):
            methods |= set(route.methods)
    return sorted(methods)

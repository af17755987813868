"""ASGI middleware of the REST API: request body bounds, acting before a route runs.

- The body limit (413): ``max_bytes`` for clouds and meshes; JSON bodies far less
  (``max_json_bytes``; a JSON cloud to ``/complete`` ``max_cloud_json_bytes``), since parsed
  JSON costs many times its size in memory and time.
- The slow-body timeout (408): a request whose body stops arriving for ``body_timeout_s``
  is answered and closed, so a slow client cannot hold a connection and a request forever.
- A client that disconnects mid-request is logged as one line, not a traceback.
"""

from __future__ import annotations

import json
import logging

import anyio
from fastapi import HTTPException
from starlette.requests import ClientDisconnect
from starlette.types import ASGIApp, Message, Receive, Scope, Send

log = logging.getLogger("shapespace.api")

DEFAULT_MAX_BODY = 64 * 1024 * 1024
DEFAULT_MAX_JSON = 1024 * 1024  # grasps, warps, shapes: a few hundred KB at the schema bounds
DEFAULT_MAX_CLOUD_JSON = 4 * 1024 * 1024  # ~100k points as JSON; larger clouds go as files
DEFAULT_BODY_TIMEOUT_S = 30.0


class BodyTooLarge(HTTPException):  # FastAPI's: its body parsing re-raises it as is
    """Raised by the counting receive when the body passes the limit."""

    def __init__(self, limit: int, what: str = "request body") -> None:
        super().__init__(413, f"{what} larger than the limit of {limit} bytes")


class BodyTimeout(HTTPException):
    """Raised by the receive when the client sends no part of the body in time."""

    def __init__(self, seconds: float) -> None:
        super().__init__(408, f"the request body stopped arriving for {seconds:g} s")


def _is_json(scope: Scope) -> bool:
    for key, value in scope.get("headers", ()):
        if key == b"content-type":
            ctype = value.split(b";")[0].strip().lower()
            return ctype == b"application/json" or ctype.endswith(b"+json")
    return False


class BodyLimitMiddleware:
    """413 for bodies over their limit: by ``Content-Length`` before reading, and by counting
    the bytes actually received (chunked uploads, lying headers); 408 for a stalled body."""

    def __init__(
        self,
        app: ASGIApp,
        max_bytes: int,
        *,
        max_json_bytes: int = DEFAULT_MAX_JSON,
        max_cloud_json_bytes: int = DEFAULT_MAX_CLOUD_JSON,
        body_timeout_s: float = DEFAULT_BODY_TIMEOUT_S,
    ) -> None:
        self.app = app
        self.max_bytes = max_bytes
        self.max_json_bytes = min(max_json_bytes, max_bytes)
        self.max_cloud_json_bytes = min(max_cloud_json_bytes, max_bytes)
        self.body_timeout_s = body_timeout_s

    def limit_of(self, scope: Scope) -> tuple[int, str]:
        """``(limit, what)`` for this request's body."""
        if not _is_json(scope):
            return self.max_bytes, "request body"
        if scope.get("path", "").endswith("/complete"):
            return self.max_cloud_json_bytes, "JSON body (send large clouds as a file)"
        return self.max_json_bytes, "JSON body"

    async def _reject(self, send: Send, exc: HTTPException) -> None:
        body = json.dumps({"detail": exc.detail}).encode()
        await send(
            {
                "type": "http.response.start",
                "status": exc.status_code,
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
        limit, what = self.limit_of(scope)
        for key, value in scope.get("headers", ()):
            if key == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    declared = 0
                if declared > limit:
                    await self._reject(send, BodyTooLarge(limit, what))
                    return
        total = 0
        started = False
        body_done = False

        async def limited_receive() -> Message:
            nonlocal total, body_done
            if body_done:  # e.g. waiting for a disconnect while a response streams: no limit
                return await receive()
            try:
                with anyio.fail_after(self.body_timeout_s):
                    message = await receive()
            except TimeoutError:
                raise BodyTimeout(self.body_timeout_s) from None
            if message["type"] == "http.request":
                total += len(message.get("body", b""))
                if total > limit:
                    raise BodyTooLarge(limit, what)
                body_done = not message.get("more_body", False)
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, limited_receive, tracking_send)
        except (BodyTooLarge, BodyTimeout) as exc:
            if started:
                raise
            if isinstance(exc, BodyTimeout):
                log.info("%s %s: %s", scope.get("method"), scope.get("path"), exc.detail)
            await self._reject(send, exc)
        except ClientDisconnect:
            # the client went away mid-upload: nothing to answer, nothing to trace
            log.info(
                "client disconnected during %s %s after %d bytes of the body",
                scope.get("method"), scope.get("path"), total,
            )

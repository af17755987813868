"""``GuardMiddleware``: who may talk to the API, checked before a route runs.

- **Host** (DNS rebinding): with ``allowed_hosts`` set (``serve`` sets the loopback names when
  it binds to loopback), a request whose ``Host`` header names another host is refused (403).
- **Origin** (cross-site requests): a state-changing request (any method but GET, HEAD,
  OPTIONS) that carries an ``Origin`` header is refused (403) unless the origin is the
  service's own (``http://<Host>``) or in ``allowed_origins``. Browsers send ``Origin`` on
  every cross-site POST/PUT/DELETE; clients that are not browsers (curl, Python) send none.
- **Token** (optional): with ``token`` set, every request but the public pages (``/``,
  ``/health``, ``/docs``, ``/openapi.json``) must carry ``Authorization: Bearer <token>``
  (401 otherwise).

WebSocket scopes get the same Host, Origin and token checks (the API has none today).
"""

from __future__ import annotations

import hmac
import json
import logging
from collections.abc import Iterable

from starlette.types import ASGIApp, Receive, Scope, Send

log = logging.getLogger("shapespace.api")

LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")
PUBLIC_PATHS = ("/", "/health", "/docs", "/openapi.json")
PUBLIC_PREFIXES = ("/_docs-assets/",)
SAFE_METHODS = ("GET", "HEAD", "OPTIONS")


def host_name(host_header: str) -> str:
    """The host of a ``Host`` header value, lowercase, without port or IPv6 brackets."""
    h = host_header.strip().lower()
    if h.startswith("["):
        return h[1:].split("]", 1)[0]
    return h.rsplit(":", 1)[0] if h.count(":") == 1 else h


def is_loopback(host: str) -> bool:
    """Whether a bind address or host name is the loopback interface."""
    h = host_name(host) if host.startswith("[") else host.strip().lower()
    return h in LOOPBACK_HOSTS or h.startswith("127.")


class GuardMiddleware:
    """Host, Origin and token checks (see the module docstring); answers ``{"detail"}``."""

    def __init__(
        self,
        app: ASGIApp,
        *,
        allowed_hosts: Iterable[str] | None = None,
        allowed_origins: Iterable[str] = (),
        token: str | None = None,
    ) -> None:
        self.app = app
        self.allowed_hosts = (
            None if allowed_hosts is None else {host_name(h) for h in allowed_hosts}
        )
        self.allowed_origins = {o.rstrip("/").lower() for o in allowed_origins}
        self.token = token or None

    def refusal(self, scope: Scope) -> tuple[int, str, dict[str, str]] | None:
        """``(status, detail, headers)`` of a refused request, ``None`` if it may pass."""
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope["headers"]}
        host = headers.get("host", "")
        if self.allowed_hosts is not None and host_name(host) not in self.allowed_hosts:
            return 403, f"unknown Host header {host[:64]!r}: this service answers only to " + (
                ", ".join(sorted(self.allowed_hosts))
            ), {}
        method = scope.get("method", "GET") if scope["type"] == "http" else "WEBSOCKET"
        origin = headers.get("origin")
        if origin is not None and method not in SAFE_METHODS:
            o = origin.strip().rstrip("/").lower()
            scheme = "https" if scope.get("scheme") in ("https", "wss") else "http"
            own = f"{scheme}://{host.strip().lower()}"
            if o != own and o not in self.allowed_origins:
                return 403, (
                    f"cross-origin request from {origin[:64]!r} refused (allowed: the "
                    "service's own origin" + (
                        ", " + ", ".join(sorted(self.allowed_origins))
                        if self.allowed_origins else ""
                    ) + ")"
                ), {}
        if self.token is not None and method != "OPTIONS":
            path = scope.get("path", "")
            public = method in ("GET", "HEAD") and (
                path in PUBLIC_PATHS or path.startswith(PUBLIC_PREFIXES)
            )
            if not public:
                auth = headers.get("authorization", "")
                given = auth[7:].strip() if auth[:7].lower() == "bearer " else ""
                if not hmac.compare_digest(given.encode(), self.token.encode()):
                    return 401, "missing or wrong token: send 'Authorization: Bearer <token>'", {
                        "www-authenticate": "Bearer"
                    }
        return None

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        refused = self.refusal(scope)
        if refused is None:
            await self.app(scope, receive, send)
            return
        status, detail, extra = refused
        log.info("refused %s %s: %s", scope.get("method", "WS"), scope.get("path"), detail)
        if scope["type"] == "websocket":
            await send({"type": "websocket.close", "code": 1008})
            return
        body = json.dumps({"detail": detail}).encode()
        headers = [
            (b"content-type", b"application/json"),
            (b"content-length", str(len(body)).encode()),
            *((k.encode(), v.encode()) for k, v in extra.items()),
        ]
        await send({"type": "http.response.start", "status": status, "headers": headers})
        await send({"type": "http.response.body", "body": body})

"""The viewer's WebSocket Origin and Host check: a web page from another site (or a DNS
rebinding page) must not drive the viewer, which can save grasps and start training.

viser (1.x) offers no handshake hook: ``process_request`` is its own static file server. What
it does offer (privately: ``viser_internals.connection_registry``) is that a client's raw
connection (``websockets`` ``ServerConnection``, with the
handshake request's headers) is registered before the connect callbacks run. The check is the
first of those callbacks: a connection whose ``Origin`` is not the viewer's own (or whose
``Host`` is not a loopback name, when bound to loopback) is closed with 1008 (policy
violation) before viser creates its client handle, so no tab session ever starts for it.
A handshake without ``Origin`` (not a browser) passes: browsers always send it.

Call ``install_origin_check(server, host, port)`` right after creating the ``ViserServer``.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from typing import Any

from shapespace.app.viewer.viser_internals import connection_registry, viser_version

log = logging.getLogger("shapespace.viewer")

LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")


def _host_name(host_header: str) -> str:
    h = host_header.strip().lower()
    if h.startswith("["):
        return h[1:].split("]", 1)[0]
    return h.rsplit(":", 1)[0] if h.count(":") == 1 else h


def _is_loopback(host: str) -> bool:
    h = _host_name(host)
    return h in LOOPBACK_HOSTS or h.startswith("127.")


def allowed_origins(host: str, port: int, extra: Iterable[str] = ()) -> set[str]:
    """The origins of the viewer's own page on ``host:port`` (every loopback name when
    ``host`` is loopback) plus ``extra``; lowercase, without a trailing slash."""
    names = LOOPBACK_HOSTS if _is_loopback(host) else (host,)
    out = {o.rstrip("/").lower() for o in extra}
    for n in names:
        shown = f"[{n}]" if ":" in n else n
        out |= {f"http://{shown}:{port}", f"https://{shown}:{port}"}
    return out


def refusal(
    origin: str | None, host: str | None, origins: set[str], hosts: set[str] | None
) -> str | None:
    """Why a handshake with these ``Origin`` and ``Host`` headers is refused (``None``: it
    is not). ``hosts``: the Host names accepted (``None``: any)."""
    if hosts is not None and _host_name(host or "") not in hosts:
        return f"unknown Host header {str(host)[:64]!r}"
    if origin is not None and origin.strip().rstrip("/").lower() not in origins:
        return f"cross-origin WebSocket from {origin[:64]!r}"
    return None


def install_origin_check(
    server: Any, host: str, port: int, extra_origins: Iterable[str] = ()
) -> None:
    """Close every viewer WebSocket of ``server`` (a ``viser.ViserServer`` bound to
    ``host:port``) whose handshake came from another origin or, when bound to loopback,
    named another Host. ``RuntimeError`` if this viser version lacks what the check uses."""
    registry = connection_registry(server)
    if registry is None:
        raise RuntimeError(
            f"viser {viser_version()} has no client connection registry: the viewer's Origin "
            "check cannot be installed"
        )
    callbacks, live = registry
    origins = allowed_origins(host, port, extra_origins)
    hosts = set(LOOPBACK_HOSTS) if _is_loopback(host) else None

    async def check_origin(conn: Any) -> None:
        ws = live.get(conn.client_id)
        request = getattr(ws, "request", None)
        if request is None:
            return
        why = refusal(request.headers.get("Origin"), request.headers.get("Host"), origins, hosts)
        if why is not None:
            log.warning("viewer: refused a WebSocket: %s", why)
            await ws.close(1008, "origin not allowed")

    callbacks.insert(0, check_origin)  # before viser builds the client's handle

"""The few private parts of viser the viewer relies on, in one place.

viser (1.1) has no public API for three things the viewer needs:

- running a script in a client's page (the latent map forwards chart clicks through one):
  ``viser._messages.RunJavascriptMessage`` queued on ``ClientHandle._websock_interface``;
- a GUI handle's id as the page knows it (the chart's uuid): ``handle._impl.uuid``;
- the handshake request of a client's WebSocket, before its handle exists (the Origin
  check): ``ViserServer._websock_server._client_connect_cb`` and ``._live_connections``;

and the page side of the latent map's clicks reads uPlot charts from viser's end-to-end test
registry ``window.__viserTestpoints.uplots`` (checked by the browser tests).

Every use goes through this module, and :func:`missing_internals` lists what a viser release
no longer has; ``tests/app/viewer/test_viser_internals.py`` fails on it, naming the version,
so an upgrade that breaks them is caught before a user meets a dead map or an open door.
"""

from __future__ import annotations

from importlib import metadata
from pathlib import Path
from typing import Any


def viser_version() -> str:
    try:
        return metadata.version("viser")
    except metadata.PackageNotFoundError:  # pragma: no cover - viser is a dependency
        return "unknown"


def run_page_script(client: Any, source: str) -> None:
    """Run JavaScript ``source`` in the page of viser ``client`` (a ``ClientHandle``)."""
    from viser import _messages

    client._websock_interface.queue_message(_messages.RunJavascriptMessage(source=source))


def handle_uuid(handle: Any) -> str:
    """The id the page knows a GUI ``handle`` by (uPlot charts are registered under it)."""
    return str(handle._impl.uuid)


def connection_registry(server: Any) -> tuple[list, dict] | None:
    """``(connect callbacks, live connections by client id)`` of a ``ViserServer``: the
    callbacks run in order before viser builds a client's handle, and the live connection
    (a ``websockets`` ``ServerConnection``) carries the handshake ``request``. ``None`` if
    this viser has neither."""
    infra = getattr(server, "_websock_server", None)
    callbacks = getattr(infra, "_client_connect_cb", None)
    live = getattr(infra, "_live_connections", None)
    if not isinstance(callbacks, list) or not isinstance(live, dict):
        return None
    return callbacks, live


def missing_internals(server: Any = None, client: Any = None, handle: Any = None) -> list[str]:
    """What of the above this viser lacks (empty: all present). Checks the module-level
    parts always, and a live ``server``, ``client`` and GUI ``handle`` when given."""
    missing = []
    try:
        from viser import _messages

        if not hasattr(_messages, "RunJavascriptMessage"):
            missing.append("viser._messages.RunJavascriptMessage")
    except ImportError:
        missing.append("viser._messages")
    if server is not None and connection_registry(server) is None:
        missing.append("ViserServer._websock_server._client_connect_cb / _live_connections")
    if client is not None:
        queue = getattr(getattr(client, "_websock_interface", None), "queue_message", None)
        if not callable(queue):
            missing.append("ClientHandle._websock_interface.queue_message")
    if handle is not None and getattr(getattr(handle, "_impl", None), "uuid", None) is None:
        missing.append("GuiHandle._impl.uuid")
    src = _client_source("components/UplotComponent.tsx")
    if src is not None and "__viserTestpoints" not in src:
        missing.append("window.__viserTestpoints.uplots (viser's uPlot test registry)")
    return missing


def _client_source(relative: str) -> str | None:
    """A file of the client sources viser ships (``None`` where it ships none)."""
    import viser

    path = Path(viser.__file__).parent / "client" / "src" / relative
    return path.read_text(encoding="utf-8") if path.exists() else None

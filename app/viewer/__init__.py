"""The viser explorer: latent sliders, completion of partial clouds, grasp annotation.

``start_viewer(service, host, port) -> ViewerHandle`` starts a viser server (its own thread and
websocket port) whose every browser tab gets a ``TabSession``. The FastAPI app starts it from
its lifespan (``shapespace serve``: API on :8000, viewer on :8080).
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field
from typing import Any

from shapespace.app.viewer.drawing import MAX_DISPLAY_POINTS
from shapespace.app.viewer.session import TabSession

log = logging.getLogger("shapespace.viewer")

__all__ = ["TabSession", "ViewerHandle", "start_viewer"]


@dataclass
class ViewerHandle:
    """A running viewer: ``port`` (the bound one), ``sessions`` (client id -> TabSession)."""

    server: Any
    port: int
    sessions: dict[int, TabSession] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)

    @property
    def url(self) -> str:
        return f"http://{self.server.get_host()}:{self.port}/"

    def stop(self) -> None:
        """Close every tab's session and stop the server. Idempotent."""
        with self.lock:
            sessions = list(self.sessions.values())
            self.sessions.clear()
        for s in sessions:
            s.close()
        self.server.stop()


def start_viewer(
    service: Any,
    host: str = "127.0.0.1",
    port: int = 8080,
    *,
    max_display_points: int = MAX_DISPLAY_POINTS,
    verbose: bool = False,
) -> ViewerHandle:
    """Start the explorer for ``service`` on ``host:port`` (the next free port if taken;
    ``port=0`` is not special to viser, so the bound port is read back)."""
    import viser

    server = viser.ViserServer(host=host, port=port, verbose=verbose)
    server.gui.configure_theme(
        show_share_button=False,
        titlebar_content=None,
        control_layout="fixed",
        control_width="large",
    )
    handle = ViewerHandle(server=server, port=int(server.get_port()))

    @server.on_client_connect
    def _connect(client: viser.ClientHandle) -> None:
        try:
            session = TabSession(client, service, max_display_points=max_display_points)
        except Exception:
            log.exception("could not set up the viewer for client %s", client.client_id)
            client.gui.add_markdown("**Error:** the viewer could not start; see the server log.")
            return
        with handle.lock:
            handle.sessions[client.client_id] = session

    @server.on_client_disconnect
    def _disconnect(client: viser.ClientHandle) -> None:
        with handle.lock:
            session = handle.sessions.pop(client.client_id, None)
        if session is not None:
            session.close()

    return handle

"""The uvicorn settings of a service that can be left running: idle connections, slow
request heads and stalled bodies are all timed out.

uvicorn times out an idle keep-alive connection (``timeout_keep_alive``) but not a client that
sends its request head slowly (or never): ``HeadTimeoutH11Protocol`` closes a connection whose
request line and headers are not complete ``head_timeout_s`` after its first byte (or after the
connection opened). A stalled *body* is the body-limit middleware's 408 (``body_timeout_s``).
"""

from __future__ import annotations

import logging
from typing import Any

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

log = logging.getLogger("shapespace.api")

DEFAULT_HEAD_TIMEOUT_S = 10.0
DEFAULT_KEEP_ALIVE_S = 5.0
MAX_HEAD_BYTES = 32 * 1024  # request line + headers
MAX_CONNECTIONS = 1000  # beyond: 503 at once, instead of memory growing without bound


class HeadTimeoutH11Protocol(H11Protocol):
    """uvicorn's h11 protocol plus a time limit on receiving each request head."""

    head_timeout_s: float = DEFAULT_HEAD_TIMEOUT_S

    def connection_made(self, transport: Any) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._head_timer: Any = None
        self._arm_head_timer()

    def _arm_head_timer(self) -> None:
        if self._head_timer is None:
            self._head_timer = self.loop.call_later(self.head_timeout_s, self._head_timed_out)

    def _cancel_head_timer(self) -> None:
        if getattr(self, "_head_timer", None) is not None:
            self._head_timer.cancel()
            self._head_timer = None

    def data_received(self, data: bytes) -> None:
        super().data_received(data)
        if self.conn.their_state is h11.IDLE and not self.transport.is_closing():
            self._arm_head_timer()  # a head has begun (or the connection is new)
        else:
            self._cancel_head_timer()

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_head_timer()
        super().connection_lost(exc)

    def _head_timed_out(self) -> None:
        self._head_timer = None
        if self.conn.their_state is h11.IDLE and not self.transport.is_closing():
            peer = f"{self.client[0]}:{self.client[1]}" if self.client else "a client"
            log.info("closed the connection of %s: no complete request head within %g s",
                     peer, self.head_timeout_s)
            self.transport.close()


def protocol_class(head_timeout_s: float) -> type[HeadTimeoutH11Protocol]:
    """``HeadTimeoutH11Protocol`` with its head time limit set."""
    return type(
        "HeadTimeoutH11Protocol", (HeadTimeoutH11Protocol,), {"head_timeout_s": head_timeout_s}
    )


def uvicorn_config_kwargs(head_timeout_s: float = DEFAULT_HEAD_TIMEOUT_S) -> dict[str, Any]:
    """The ``uvicorn.Config`` arguments of the bounds above."""
    return {
        "http": protocol_class(head_timeout_s),
        "timeout_keep_alive": DEFAULT_KEEP_ALIVE_S,
        "h11_max_incomplete_event_size": MAX_HEAD_BYTES,
        "limit_concurrency": MAX_CONNECTIONS,
    }

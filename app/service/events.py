"""Change notifications from the service to its front ends (the viewer redraws on them).

Events: ``"grasps"`` (grasps of model ``name`` changed), ``"model_added"`` (model ``name``
loaded), ``"job"`` (job ``name`` changed state).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

log = logging.getLogger("shapespace.service")

Listener = Callable[[str, str], None]


class Listeners:
    """A thread-safe list of ``callback(event, name)``; callbacks run on the notifying thread,
    outside the lock, and one that raises is logged and skipped."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._callbacks: list[Listener] = []

    def add(self, callback: Listener) -> Callable[[], None]:
        """Subscribe ``callback``; returns a function that unsubscribes it."""
        with self._lock:
            self._callbacks.append(callback)

        def remove() -> None:
            with self._lock:
                if callback in self._callbacks:
                    self._callbacks.remove(callback)

        return remove

    def notify(self, event: str, name: str) -> None:
        """Call every callback with ``(event, name)``."""
        with self._lock:
            callbacks = list(self._callbacks)
        for cb in callbacks:
            try:
                cb(event, name)
            except Exception:  # a broken listener must not break the service
                log.exception("listener %r failed on %s %s", cb, event, name)

"""Fit admission: a fit request waits (asynchronously, holding no thread) for one of the
service's fit workers, at most the service's ``queue_timeout_s`` (then 503), and runs in a
worker thread so that the event loop keeps answering (``/health`` while fits run).
"""

from __future__ import annotations

import asyncio
import weakref
from collections.abc import Callable
from typing import Any

import anyio
import anyio.to_thread
from shapespace.app.service import Service, ServiceBusyError


class FitGate:
    """``await gate.run(fn, *args)``: ``fn(*args)`` in a thread once a fit slot is free."""

    def __init__(self, service: Service) -> None:
        self._svc = service
        # One semaphore + thread limiter per event loop: asyncio primitives bind to a loop, and
        # a test may serve one app from several loops. The service's own queue is the global
        # bound.
        self._per_loop: weakref.WeakKeyDictionary[
            Any, tuple[anyio.Semaphore, anyio.CapacityLimiter]
        ] = weakref.WeakKeyDictionary()

    def _gates(self) -> tuple[anyio.Semaphore, anyio.CapacityLimiter]:
        loop = asyncio.get_running_loop()
        gates = self._per_loop.get(loop)
        if gates is None:
            n = self._svc.max_concurrent_fits
            gates = self._per_loop[loop] = (anyio.Semaphore(n), anyio.CapacityLimiter(n))
        return gates

    async def run(self, fn: Callable[..., Any], *args: Any) -> Any:
        """``fn(*args)`` under a fit slot; ServiceBusyError (503) after the queue timeout."""
        fit_slots, fit_threads = self._gates()
        try:
            with anyio.fail_after(self._svc.queue_timeout_s):
                await fit_slots.acquire()
        except TimeoutError:
            raise ServiceBusyError(
                f"all {self._svc.max_concurrent_fits} fit workers are busy; try again shortly"
            ) from None
        try:
            return await anyio.to_thread.run_sync(fn, *args, limiter=fit_threads)
        finally:
            fit_slots.release()

"""The fit worker processes and their pool: shape inference outside the server process, at
most ``size`` fits at once, each under a time limit (a fit past it is killed, so a fit can
never leave the server hung).

Protocol (one request at a time over a socket pair): the server sends a request dict (a
cloud fit, a depth frame, a live frame or a grasp trial: ``tasks.py``) and receives
``("ok", result dict)``, ``("error", core.errors type name, message)`` (bad input) or
``("crash", traceback)`` (a bug in core); ``None`` asks the worker to exit.
"""

from __future__ import annotations

import contextlib
import logging
import os
import queue
import socket
import subprocess
import sys
import threading
import time
import traceback
from dataclasses import fields
from typing import Any

from shapespace.core.errors import (
    ConflictError,
    InvalidInputError,
    ModelFormatError,
    NotFoundError,
    ShapespaceError,
    UnsupportedFormatError,
)

from .errors import FitFailedError, FitTimeoutError, PayloadTooLargeError, ServiceBusyError

log = logging.getLogger("shapespace.service")

# the module a worker process imports: keep in step with this file's place in the package
_ENTRY_CODE = (
    "import sys; from shapespace.app.service.workers import _fit_worker_entry; "
    "_fit_worker_entry(int(sys.argv[1]), int(sys.argv[2]))"
)
DEFAULT_FIT_MEMORY_MB = 2048  # address space of one fit worker (imports take ~0.45 GiB)


class WorkerLostError(FitFailedError):
    """The worker process died during a request (killed, out of memory): retryable."""


def _fit_worker_main(conn: Any) -> None:
    """Worker process loop: a request dict in, result or error out.

    A cloud fit is ``{folder, stamp, source, overrides, grasps, rescale, up}``: ``source`` is
    ``("points", (N, 3))`` or ``("file", path, safe name, format)`` (an upload streamed to a
    temporary file: decoded here, under this process's time and memory limits, never in the
    server); ``grasps`` (the model's, ``core.data.grasps.Grasp`` tuple) are warped here too. Depth
    frames and grasp trials: ``tasks.py``.
    Loaded models are cached by folder and file stamp, so a worker loads each model once.
    """
    from shapespace.core.fit.inference import InferenceParams

    cache: dict[str, tuple[float, Any]] = {}
    known = {f.name for f in fields(InferenceParams)}
    while True:
        try:
            request = conn.recv()
        except (EOFError, OSError):
            return
        if request is None:
            return
        try:
            reply: tuple = ("ok", _fit_one(request, cache, known))
        except MemoryError:
            reply = (
                "error",
                "PayloadTooLargeError",
                "the cloud needs more memory than a fit may use; send fewer points",
            )
        except ShapespaceError as exc:
            reply = ("error", type(exc).__name__, str(exc))
        except Exception:  # a bug in core: report it, keep the worker alive
            reply = ("crash", traceback.format_exc(limit=8))
        try:
            conn.send(reply)
        except (EOFError, OSError):
            return


def _fit_one(request: dict[str, Any], cache: dict[str, tuple[float, Any]], known: set[str]):
    """One request in the worker, by its ``kind`` (``tasks.py``): the reply's result dict;
    errors are raised as the ``core.errors`` types the server maps to 4xx."""
    kind = request.get("kind", "cloud")
    if kind == "depth":
        from .depth import fit_depth

        return fit_depth(request, cache, known)
    if kind == "trial":
        from .grasp_trial import run_grasp_trial

        return run_grasp_trial(request, cache, known)
    if kind == "live":
        from .tasks import fit_live_frame

        return fit_live_frame(request, cache)
    if kind == "decode":
        from .tasks import decode_file

        return decode_file(request)
    from .tasks import fit_cloud

    return fit_cloud(request, cache, known)


_ERROR_TYPES: dict[str, type[ShapespaceError]] = {
    "InvalidInputError": InvalidInputError,
    "UnsupportedFormatError": UnsupportedFormatError,
    "NotFoundError": NotFoundError,
    "ModelFormatError": ModelFormatError,
    "ConflictError": ConflictError,
    "PayloadTooLargeError": PayloadTooLargeError,
}


def limit_memory(megabytes: int) -> None:
    """Bound this process's address space (``RLIMIT_AS``) to ``megabytes`` MiB (0: none), so
    that a request needing more raises ``MemoryError`` instead of swapping the machine."""
    import resource

    if megabytes > 0:
        limit = int(megabytes) * 1024 * 1024
        _, hard = resource.getrlimit(resource.RLIMIT_AS)
        if hard != resource.RLIM_INFINITY:
            limit = min(limit, hard)
        resource.setrlimit(resource.RLIMIT_AS, (limit, hard))


def _fit_worker_entry(fd: int, memory_mb: int = 0) -> None:
    """Entry point of a worker process started by :class:`FitWorker` (``fd``: its socket,
    ``memory_mb``: its address-space bound)."""
    from multiprocessing.connection import Connection

    limit_memory(memory_mb)
    os.dup2(2, 1)  # stray prints go to stderr, never into the protocol
    _fit_worker_main(Connection(fd))


def fit_result(reply: tuple, what: str) -> dict[str, Any]:
    """The result dict of an ``"ok"`` reply; the worker's error re-raised as its
    ``core.errors`` type, or ``FitFailedError`` for a crash (logged with ``what``)."""
    if reply[0] == "error":
        raise _ERROR_TYPES.get(reply[1], InvalidInputError)(reply[2])
    if reply[0] == "crash":
        log.error("fit of %s crashed:\n%s", what, reply[1])
        raise FitFailedError("the fit failed with an internal error (see the server log)")
    return reply[1]


class FitWorker:
    """One fit worker process (started lazily, killed and replaced after a timeout).

    A plain ``python -c`` subprocess talking over a socket pair, not ``multiprocessing``'s
    spawn/forkserver: those re-import the parent's ``__main__``, which breaks callers whose
    script has no ``if __name__ == "__main__"`` guard, and fork is unsafe in a threaded server.
    Not thread-safe on its own: the pool hands each worker to one caller at a time.
    """

    def __init__(self, memory_mb: int = DEFAULT_FIT_MEMORY_MB) -> None:
        self._proc: subprocess.Popen | None = None
        self._conn: Any = None
        self.memory_mb = int(memory_mb)

    def ensure(self) -> None:
        """Start the process unless it is running."""
        if self._proc is not None and self._proc.poll() is None:
            return
        self.kill()
        from multiprocessing.connection import Connection

        ours, theirs = socket.socketpair()
        env = dict(os.environ)
        env.setdefault("OMP_NUM_THREADS", "1")  # one fit per core; no oversubscription
        env.setdefault("OPENBLAS_NUM_THREADS", "1")
        env.setdefault("MKL_NUM_THREADS", "1")
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-c", _ENTRY_CODE, str(theirs.fileno()), str(self.memory_mb)],
                pass_fds=(theirs.fileno(),),
                stdin=subprocess.DEVNULL,
                env=env,
                close_fds=True,
            )
        finally:
            theirs.close()
        self._conn = Connection(ours.detach())

    def run(self, request: tuple, timeout_s: float) -> tuple:
        """Send one request and wait at most ``timeout_s`` for its reply."""
        self.ensure()
        conn = self._conn  # the pool's stop may kill the process meanwhile: EOF/OSError here
        try:
            if conn is None:
                raise OSError("the fit worker was stopped")
            conn.send(request)
            if not conn.poll(timeout_s):
                self.kill()
                raise FitTimeoutError(f"the fit took longer than {timeout_s:g} s and was stopped")
            return conn.recv()
        except (EOFError, OSError) as exc:
            self.kill()
            raise WorkerLostError("the fit worker exited unexpectedly") from exc

    def kill(self) -> None:
        """Kill the process now (it restarts on the next request)."""
        if self._proc is not None:
            try:
                if self._proc.poll() is None:
                    self._proc.kill()
                self._proc.wait(timeout=5)
            except (OSError, subprocess.TimeoutExpired):
                pass
        if self._conn is not None:
            try:
                self._conn.close()
            except OSError:
                pass
        self._proc = self._conn = None

    def interrupt(self) -> None:
        """Kill the process only (from another thread than its caller's, whose request then
        fails with ``WorkerLostError``; the caller cleans up)."""
        proc = self._proc
        if proc is not None:
            with contextlib.suppress(OSError):
                proc.kill()

    def stop(self) -> None:
        """Ask the process to exit (2 s), then kill it."""
        if self._proc is not None and self._proc.poll() is None and self._conn is not None:
            try:
                self._conn.send(None)
                self._proc.wait(timeout=2)
            except (OSError, subprocess.TimeoutExpired):
                pass
        self.kill()

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None and self._proc.poll() is None else None


class FitPool:
    """``size`` fit workers; a caller takes an idle one or waits for one. Thread-safe."""

    def __init__(self, size: int, memory_mb: int = DEFAULT_FIT_MEMORY_MB) -> None:
        if size < 1:
            raise ValueError("max_concurrent_fits must be >= 1")
        self.size = int(size)
        self.workers = tuple(FitWorker(memory_mb) for _ in range(self.size))
        self._idle: queue.Queue[FitWorker] = queue.Queue()
        for w in self.workers:
            self._idle.put(w)
        self._lock = threading.Lock()
        self._running = 0
        self._stops = 0  # stop() calls so far: a request lost to one is not retried
        self._stopping = False  # set only by stop(), with its _stops increment

    def run(
        self, request: tuple, *, fit_timeout_s: float, queue_timeout_s: float
    ) -> tuple[tuple, float]:
        """``(reply, seconds waited for a worker)``; ``ServiceBusyError`` when no worker came
        free within ``queue_timeout_s``, ``FitTimeoutError`` past ``fit_timeout_s``.

        A worker that dies during the request (killed, out of memory) is replaced and the
        request retried once on the fresh one; a second death answers ``ServiceBusyError``
        (503 with ``Retry-After``: the failure is the server's, the request may succeed later).
        """
        t0 = time.perf_counter()
        try:
            worker = self._idle.get(timeout=queue_timeout_s)
        except queue.Empty:
            raise ServiceBusyError(
                f"all {self.size} fit workers are busy; try again shortly"
            ) from None
        waited = time.perf_counter() - t0
        with self._lock:
            if self._stopping:
                self._idle.put(worker)
                raise ServiceBusyError("the fit workers are stopping; try again shortly")
            self._running += 1
            stops = self._stops
        try:
            try:
                reply = worker.run(request, fit_timeout_s)
            except WorkerLostError:
                with self._lock:
                    stopped = self._stops != stops  # a stop() since this request started
                if stopped:  # stopped by stop(), not died: no fresh worker
                    raise ServiceBusyError(
                        "the fit workers were stopped during this request; try again"
                    ) from None
                log.warning("a fit worker died during a request; retrying on a fresh worker")
                try:
                    reply = worker.run(request, fit_timeout_s)
                except WorkerLostError:
                    raise ServiceBusyError(
                        "the fit worker died twice on this request; try again shortly"
                    ) from None
        finally:
            with self._lock:
                self._running -= 1
            self._idle.put(worker)
        return reply, waited

    def running(self) -> int:
        """Number of fits running now."""
        with self._lock:
            return self._running

    def warm_up(self) -> None:
        """Start every worker process now instead of on its first fit."""
        for w in self.workers:
            w.ensure()

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop every worker process (each restarts on its next fit). Meanwhile no request
        starts; a worker busy past ``timeout_s`` is killed, its request answered
        ``ServiceBusyError`` and never retried on a fresh worker (none is started)."""
        with self._lock:
            self._stopping = True
            self._stops += 1
        held: list[FitWorker] = []
        try:
            deadline = time.monotonic() + timeout_s
            for _ in self.workers:  # each worker once it is idle: no two threads on one
                try:
                    held.append(self._idle.get(timeout=max(0.0, deadline - time.monotonic())))
                except queue.Empty:
                    break
            for w in self.workers:
                if w not in held:
                    w.interrupt()  # its caller sees the loss, kills and returns it
            for _ in range(len(self.workers) - len(held)):
                with contextlib.suppress(queue.Empty):
                    held.append(self._idle.get(timeout=5.0))
            for w in held:
                w.stop()
        finally:
            for w in held:
                self._idle.put(w)
            with self._lock:
                self._stopping = False

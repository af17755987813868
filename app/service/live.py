"""A live feed: depth frames of a camera (or of a recording replayed at its own rate, as if
it were one) fitted in the service's fit workers as they arrive, the newest result handed to
a front end (the viewer's "Live camera" folder).

The source is the operator's choice when the server starts (``live_source.LiveSource``:
``shapespace serve --live-source realsense --camera-pose FILE`` or ``--live-source BAG
--depth-topic ... --info-topic ... --base-frame ...``), never a path from the network; a
client only starts and stops the feed and picks the model, every-N and the rate.

Flow (:class:`LiveFeed`): a reader thread takes the source's frames at the source's pace (a
camera's own; a recording's stamps, ``speed`` × real time, looped on request), keeps every
``every``-th and at most ``rate_hz`` a second, and puts them into a ``FrameBuffer`` of
``capacity`` frames where the newest wins: when the fits are slower than the camera, the
oldest waiting frame is dropped (counted), never queued without bound. ``workers`` fit
threads take frames from it and fit each in a fit worker process of the service's pool
(under its time limit, shared with the REST fits) with
:func:`~shapespace.core.robot.track.fit_or_reason`: the per-frame fit of ``shapespace
track`` (its default parameters), so the results equal ``track``'s on the same frames. Each
result goes to ``on_update`` (never two calls at once; a result older than one already
handed on is dropped as stale). A frame that cannot be fitted is counted and reported with
its reason, never the end of the feed; a source that fails (no ``pyrealsense2``, no camera,
a broken recording) ends the feed with its message. :meth:`LiveFeed.stop` ends it: the
threads exit after the fit in flight, whose result is dropped.

Server side: ``live_source`` (``LiveSource``, ``FrameBuffer``), :class:`LiveFeed`,
:func:`start_live_feed`, :class:`LiveFeeds` (the service's feeds, what ``Service.live_feed``
starts: at most one fewer than the fit workers at once, all stopped on ``Service.close``).
A feed reads its model's entry per frame (a rewritten folder is fitted from its next frame;
a removed one ends the feed). Worker side: ``tasks.fit_live_frame``.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

from shapespace.core.errors import InvalidInputError, NotFoundError, ShapespaceError

from .live_source import FrameBuffer, LiveSource

log = logging.getLogger("shapespace.service")

MAX_EVERY = 1000  # every-N beyond this is a typo
MAX_RATE_HZ = 100.0
FPS_WINDOW = 10  # results the frames-per-second figure is taken over
NO_SOURCE = ("no live source: start the server with `shapespace serve --live-source realsense "
             "--camera-pose FILE` (an Intel RealSense camera) or `--live-source BAG "
             "--depth-topic T --info-topic T --base-frame F` (a recording replayed as a camera)")


@dataclass(frozen=True)
class LiveStats:
    """What a feed has done: frames ``received`` from the source, ``taken`` (every-N and
    rate), ``dropped`` (the fit was slower than the camera), ``fitted``, ``skipped`` (could
    not be fitted; ``last_skip`` ``(index, reason)``), ``stale`` (finished after a newer
    one was shown); ``fps``: results a second over the last few; ``state``: ``starting``,
    ``running``, ``ended`` (the source ended), ``failed`` (``message`` says why) or
    ``stopped``."""

    received: int = 0
    taken: int = 0
    dropped: int = 0
    fitted: int = 0
    skipped: int = 0
    stale: int = 0
    fps: float = 0.0
    last_skip: tuple[int, str] | None = None
    state: str = "starting"
    message: str = ""


@dataclass(frozen=True, eq=False)
class LiveUpdate:
    """What ``on_update`` gets: the new ``result`` (a ``core.robot.results.FrameResult``, in
    the source's base frame) and the ``frame`` it was fitted on (depth, intrinsics, camera
    pose), or ``None`` for a skip or a change of state; the feed's ``stats``."""

    stats: LiveStats
    result: Any = None
    frame: Any = field(default=None, repr=False)


class LiveFeed:
    """Frames of ``source`` fitted by ``fit(frame) -> FrameResult | reason`` in ``workers``
    threads, each result handed to ``on_update(LiveUpdate)`` (module docstring). Made by
    :func:`start_live_feed`; :meth:`start` once, :meth:`stop` any time."""

    def __init__(self, fit: Callable[[Any], Any], source: LiveSource,
                 on_update: Callable[[LiveUpdate], None], *, every: int = 1,
                 rate_hz: float | None = None, workers: int = 1, capacity: int = 1) -> None:
        self._fit, self.source, self._on_update = fit, source, on_update
        self.every, self.rate_hz = check_pace(every, rate_hz)
        if not 1 <= int(workers) <= 8:
            raise InvalidInputError("live workers: expected 1 to 8")
        self.workers = int(workers)
        self.buffer = FrameBuffer(capacity)
        self._stop = threading.Event()
        self._lock = threading.Lock()  # the counters
        self._deliver = threading.RLock()  # one on_update at a time, in order
        self._stats = LiveStats()
        self._shown = -1  # sequence number of the newest result handed on (the reader's)
        self._times: deque[float] = deque(maxlen=FPS_WINDOW)
        self._threads: list[threading.Thread] = []
        self._fitting = 0  # fit threads still running
        self._ending: dict[str, Any] | None = None  # the source's end, told after the fits

    # ------------------------------------------------------------------ control

    def start(self) -> LiveFeed:
        self._fitting = self.workers
        self._threads = [threading.Thread(target=self._read, daemon=True,
                                          name="shapespace-live-reader")]
        self._threads += [threading.Thread(target=self._fit_loop, daemon=True,
                                           name=f"shapespace-live-fit-{k}")
                          for k in range(self.workers)]
        for t in self._threads:
            t.start()
        return self

    def configure(self, every: int, rate_hz: float | None) -> None:
        """New every-N and rate, from the next frame on."""
        self.every, self.rate_hz = check_pace(every, rate_hz)

    def stop(self, timeout: float = 0.0) -> bool:
        """End the feed (idempotent); wait up to ``timeout`` seconds for its threads (a fit
        in flight finishes in its worker; its result is dropped). Whether they all ended."""
        if not self._stop.is_set():
            self._stop.set()
            self.buffer.close()
            if self.stats.state in ("starting", "running"):
                self._set(state="stopped")
        return self.join(timeout)

    def join(self, timeout: float | None = None) -> bool:
        """Wait for the threads (``None``: as long as it takes); whether they all ended."""
        deadline = None if timeout is None else time.monotonic() + timeout
        for t in self._threads:
            t.join(None if deadline is None else max(0.0, deadline - time.monotonic()))
        return not any(t.is_alive() for t in self._threads)

    @property
    def stats(self) -> LiveStats:
        with self._lock:
            return replace(self._stats, dropped=self.buffer.dropped)

    @property
    def running(self) -> bool:
        return not self._stop.is_set() and self.stats.state in ("starting", "running")

    # ------------------------------------------------------------------ threads

    def _set(self, **changes: Any) -> LiveStats:
        with self._lock:
            self._stats = replace(self._stats, **changes)
        return self.stats

    def _count(self, name: str) -> None:
        with self._lock:
            self._stats = replace(self._stats, **{name: getattr(self._stats, name) + 1})

    def _read(self) -> None:
        """The reader thread: source → every-N and rate → buffer."""
        last = -float("inf")
        try:
            for n, frame in enumerate(self.source.frames(self._stop)):
                if n == 0:
                    self._tell(self._set(state="running"))
                self._count("received")
                now = time.monotonic()
                rate = self.rate_hz
                if n % self.every or (rate is not None and now - last < 1.0 / rate):
                    continue
                last = now
                self._count("taken")
                self.buffer.put((n, frame))
            if not self._stop.is_set():
                self._end(state="ended", message="the source has no more frames")
        except ShapespaceError as exc:
            self._end(state="failed", message=str(exc))
        except Exception as exc:  # a bug or a driver's own error: the feed ends, said so
            log.exception("the live source failed")
            self._end(state="failed", message=f"the live source failed: {type(exc).__name__}: "
                      f"{exc}")
        finally:
            self.buffer.close()

    def _end(self, **changes: Any) -> None:
        """The source is done: the state is told once the fits in flight are in."""
        with self._lock:
            self._ending = changes

    def _fit_loop(self) -> None:
        """A fit thread: buffer → fit worker → ``on_update``."""
        from shapespace.core.robot.recordings import SkippedFrame

        try:
            while not self._stop.is_set():
                item = self.buffer.get(timeout=0.2)
                if item is None:
                    if self.buffer.finished:
                        break
                    continue
                seq, frame = item
                if isinstance(frame, SkippedFrame):
                    outcome = frame.reason
                else:
                    try:
                        outcome = self._fit(frame)
                    except ModelGoneError as exc:  # deleted while fitting: the feed ends
                        self._fail(str(exc))
                        break
                    except ShapespaceError as exc:  # busy, timed out, crashed: a skip
                        outcome = str(exc)
                    except Exception as exc:  # a bug: said in the panel, the feed goes on
                        log.exception("a live frame's fit failed")
                        outcome = f"internal error: {type(exc).__name__}: {exc}"
                if self._stop.is_set():
                    break
                self._handle(seq, frame, outcome)
        finally:
            with self._lock:
                self._fitting -= 1
                last = self._fitting == 0
                ending = self._ending
            if last and ending is not None and not self._stop.is_set():
                self._tell(self._set(**ending))

    def _fail(self, message: str) -> None:
        """End the feed as failed with ``message`` (told once), from a fit thread."""
        with self._deliver:
            if self._stop.is_set():
                return
            self._tell(self._set(state="failed", message=message))
            self._stop.set()
            self.buffer.close()

    def _handle(self, seq: int, frame: Any, outcome: Any) -> None:
        with self._deliver:
            if isinstance(outcome, str):
                with self._lock:
                    self._stats = replace(self._stats, skipped=self._stats.skipped + 1,
                                          last_skip=(int(frame.index), outcome))
                self._tell(self.stats)
                return
            with self._lock:
                if seq < self._shown:
                    self._stats = replace(self._stats, stale=self._stats.stale + 1)
                    return
                self._shown = seq
                self._times.append(time.monotonic())
                span = self._times[-1] - self._times[0]
                fps = (len(self._times) - 1) / span if span > 0 else 0.0
                self._stats = replace(self._stats, fitted=self._stats.fitted + 1, fps=fps)
            self._tell(self.stats, outcome, frame)

    def _tell(self, stats: LiveStats, result: Any = None, frame: Any = None) -> None:
        """``on_update``; its failure is logged, never the end of the feed."""
        with self._deliver:
            if self._stop.is_set():
                return
            try:
                self._on_update(LiveUpdate(stats, result, frame))
            except Exception:
                log.exception("a live feed's consumer failed")


def check_pace(every: Any, rate_hz: Any) -> tuple[int, float | None]:
    """``(every, rate_hz)`` checked: every-N in ``[1, MAX_EVERY]``, the rate ``None`` (as
    the source comes) or in ``(0, MAX_RATE_HZ]`` frames a second."""
    if isinstance(every, bool) or not isinstance(every, (int, float)) or every != int(every) \
            or not 1 <= int(every) <= MAX_EVERY:
        raise InvalidInputError(f"every: expected a whole number from 1 to {MAX_EVERY}")
    if rate_hz is not None:
        if isinstance(rate_hz, bool) or not isinstance(rate_hz, (int, float)) \
                or not 0 < float(rate_hz) <= MAX_RATE_HZ:
            raise InvalidInputError(f"rate: expected frames a second in (0, {MAX_RATE_HZ:g}]")
        rate_hz = float(rate_hz)
    return int(every), rate_hz


class ModelGoneError(NotFoundError):
    """The feed's model was removed (its folder deleted) while the feed ran: the feed ends."""


class LiveFeeds:
    """The service's live feeds: each started by :meth:`start` (at most ``limit`` running at
    once: each holds a fit worker, and at least one is left for the REST fits), all stopped
    by :meth:`stop_all` (before the fit workers stop). Thread-safe."""

    def __init__(self, registry: Any, pool: Any) -> None:
        import weakref

        self._registry, self._pool = registry, pool
        self._feeds: weakref.WeakSet[LiveFeed] = weakref.WeakSet()
        self._lock = threading.Lock()

    @property
    def limit(self) -> int:
        """Feeds that may run at once: one fit worker fewer than the pool has (at least 1)."""
        return max(1, int(self._pool.size) - 1)

    def start(self, source: LiveSource | None, name: str,
              on_update: Callable[[LiveUpdate], None], **kw: Any) -> LiveFeed:
        """:func:`start_live_feed`, refused (``ServiceBusyError``) while ``limit`` feeds
        run."""
        from .errors import ServiceBusyError

        with self._lock:
            running = sum(f.running for f in self._feeds)
            if running >= self.limit:
                raise ServiceBusyError(
                    f"{running} live feed{'s' if running > 1 else ''} already running (at most "
                    f"{self.limit} with {self._pool.size} fit workers: one is kept for other "
                    "fits); stop one first or start the server with more --fits")
            feed = start_live_feed(self._registry, self._pool, source, name, on_update, **kw)
            self._feeds.add(feed)
        return feed

    def stop_all(self, timeout: float) -> bool:
        """Stop every feed, waiting up to ``timeout`` seconds in all for their fits in
        flight; whether all ended."""
        with self._lock:
            feeds = list(self._feeds)
        for f in feeds:
            f.stop()
        deadline = time.monotonic() + timeout
        return all([f.join(max(0.0, deadline - time.monotonic())) for f in feeds])


def start_live_feed(registry: Any, pool: Any, source: LiveSource | None, name: str,
                    on_update: Callable[[LiveUpdate], None], *, fit_timeout_s: float,
                    queue_timeout_s: float, every: int = 1, rate_hz: float | None = None
                    ) -> LiveFeed:
    """A started :class:`LiveFeed` of ``source`` fitting model ``name`` (404 when unknown;
    ``NotFoundError`` without a source) in ``pool``'s fit workers."""
    from .workers import fit_result

    if source is None:
        raise NotFoundError(NO_SOURCE)
    registry.entry(name)  # 404 now

    def fit(frame: Any) -> Any:
        # looked up per frame: a refresh replaces the entry (a rewritten folder)
        try:
            entry = registry.entry(name)
        except NotFoundError as exc:
            raise ModelGoneError(f"the live feed stopped: {exc}") from None
        stamp = entry.stamp()  # 0.0: the arrays are gone (one stat for the check and the key)
        if stamp == 0.0:
            raise ModelGoneError(f"the live feed stopped: model {name!r} was removed (its "
                                 f"folder {entry.folder.name} is gone)")
        with entry.lock:
            grasps, version, folder = entry.grasps, entry.grasps_version, str(entry.folder)
        request = {"kind": "live", "folder": folder, "stamp": stamp, "frame": frame,
                   "base_frame": source.base_frame, "grasps": grasps,
                   "grasps_key": (folder, version)}
        reply, _ = pool.run(request, fit_timeout_s=fit_timeout_s,
                            queue_timeout_s=queue_timeout_s)
        out = fit_result(reply, name)
        return out["result"] if "result" in out else out["skipped"]

    return LiveFeed(fit, source, on_update, every=every, rate_hz=rate_hz).start()

"""The source of a live feed's frames and the buffer they wait in.

:class:`LiveSource`: where the frames come from, the operator's choice when the server starts
(``shapespace serve --live-source realsense --camera-pose FILE`` or ``--live-source BAG
--depth-topic ... --info-topic ... --base-frame ...``), never a path from the network: a
RealSense camera at a fixed pose, or a recording replayed at the rate of its stamps
(``speed`` × real time, looped on request) as if it were one; :meth:`LiveSource.frames`
yields them at that pace. :class:`FrameBuffer`: the frames waiting for a fit, at most
``capacity`` of them, the newest winning (the oldest waiting one dropped, counted), never
queued without bound. ``live.py`` reads the one into the other and fits what waits.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from shapespace.core.errors import InvalidInputError


@dataclass(frozen=True, eq=False)
class LiveSource:
    """Where live frames come from: ``kind`` ``"realsense"`` (the first RealSense camera at
    the fixed ``camera_pose (4, 4)``, camera → ``base_frame``; ``width`` × ``height`` at
    ``fps``) or ``"recording"`` (the bag at ``path`` read with ``topics``, paired within
    ``tolerance_s``, replayed at ``speed`` × the rate of its stamps; ``loop``: from its
    start again when it ends)."""

    kind: str
    base_frame: str
    path: Path | None = None
    topics: Any = None  # core.robot.recordings.FrameTopics
    tolerance_s: float = 0.02
    speed: float = 1.0
    loop: bool = False
    camera_pose: np.ndarray | None = None
    width: int = 640
    height: int = 480
    fps: int = 30
    # the recording's checksums were checked (by check() or a first pass): replays skip it
    _verified: threading.Event = field(default_factory=threading.Event, init=False,
                                       repr=False, compare=False)

    @classmethod
    def realsense(cls, camera_pose: Any, base_frame: str = "base_link", **kw: Any
                  ) -> LiveSource:
        """A RealSense camera at ``camera_pose`` (a parsed JSON 4×4 or ``{position,
        quaternion}``: ``core.perception.camera.parse_camera_pose``)."""
        from shapespace.core.perception.camera import parse_camera_pose

        return cls("realsense", base_frame, camera_pose=parse_camera_pose(camera_pose), **kw)

    @classmethod
    def recording(cls, path: str | Path, topics: Any, *, tolerance_s: float = 0.02,
                  speed: float = 1.0, loop: bool = False) -> LiveSource:
        """The recording at ``path`` (ROS 1 / ROS 2 bag, MCAP) replayed as a camera."""
        if not 0.01 <= float(speed) <= 100.0:
            raise InvalidInputError("the replay speed must be in [0.01, 100]")
        return cls("recording", topics.base_frame, path=Path(path), topics=topics,
                   tolerance_s=float(tolerance_s), speed=float(speed), loop=bool(loop))

    def describe(self) -> str:
        """The source in a few words, for the panel."""
        if self.kind == "realsense":
            return (f"RealSense camera ({self.width}×{self.height} at {self.fps} Hz), fixed "
                    f"pose in {self.base_frame}")
        loop = ", looped" if self.loop else ""
        return (f"recording {self.path.name} replayed at {self.speed:g}×{loop} "
                f"({self.topics.depth}, base frame {self.base_frame})")

    def check(self) -> None:
        """A recording's topics and first frame read now (the clear error of ``track``:
        missing topics listed, a broken file named); a camera is only opened by the feed."""
        if self.kind != "recording":
            return
        from shapespace.core.robot.recordings import read_frames

        with contextlib.closing(read_frames(self.path, self.topics,
                                            tolerance_s=self.tolerance_s)) as frames:
            if next(frames, None) is None:
                raise InvalidInputError(f"recording {self.path.name}: no depth frames on "
                                        f"{self.topics.depth}")
        self._verified.set()

    def frames(self, stop: threading.Event) -> Iterator[Any]:
        """The source's frames (``RecordedFrame`` or ``SkippedFrame``) at its own pace, until
        it ends or ``stop`` is set; the camera or the file is closed after."""
        if self.kind == "realsense":
            from shapespace.core.robot.realsense import realsense_frames

            with contextlib.closing(realsense_frames(
                    self.camera_pose, width=self.width, height=self.height,
                    fps=self.fps)) as frames:
                for f in frames:
                    if stop.is_set():
                        return
                    yield f
            return
        from shapespace.core.robot.recordings import read_frames

        while True:
            t0, first, n = None, None, 0
            # the whole file's checksums once (check() or the first pass), not every replay
            with contextlib.closing(read_frames(self.path, self.topics,
                                                tolerance_s=self.tolerance_s,
                                                verify=not self._verified.is_set())) as frames:
                for f in frames:
                    if first is None:  # the clock starts at the first frame, not the open
                        t0, first = time.monotonic(), f.stamp_ns
                    last, n = f.stamp_ns, n + 1
                    due = t0 + (f.stamp_ns - first) / 1e9 / self.speed
                    if stop.wait(max(0.0, due - time.monotonic())):
                        return
                    yield f
            self._verified.set()
            if not self.loop or not n:
                return
            # looped: the next pass one mean frame period later, as a camera keeps its rate
            period = (last - first) / 1e9 / (n - 1) if n > 1 else 0.1
            if stop.wait(period / self.speed):
                return


class FrameBuffer:
    """At most ``capacity`` frames waiting for a fit, the newest winning: :meth:`put` on a
    full buffer drops the oldest waiting frame (counted in ``dropped``). Thread-safe."""

    def __init__(self, capacity: int = 1) -> None:
        if int(capacity) < 1:
            raise InvalidInputError("the frame buffer holds at least 1 frame")
        self.capacity = int(capacity)
        self.dropped = 0
        self.most_held = 0  # the most frames that ever waited at once
        self._items: deque = deque()
        self._closed = False
        self._cond = threading.Condition()

    def put(self, item: Any) -> bool:
        """Add ``item``; whether an older one was dropped to make room."""
        with self._cond:
            dropped = len(self._items) >= self.capacity
            if dropped:
                self._items.popleft()
                self.dropped += 1
            self._items.append(item)
            self.most_held = max(self.most_held, len(self._items))
            self._cond.notify()
            return dropped

    def get(self, timeout: float) -> Any:
        """The oldest waiting item, or ``None`` after ``timeout`` seconds (or when closed
        and empty)."""
        with self._cond:
            if not self._items and not self._closed:
                self._cond.wait(timeout)
            return self._items.popleft() if self._items else None

    def close(self) -> None:
        """No more items will come: waiting takers return."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    @property
    def finished(self) -> bool:
        """Closed and empty."""
        with self._cond:
            return self._closed and not self._items

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)

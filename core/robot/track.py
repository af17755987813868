"""Track a recording: every depth frame completed in the robot's base frame, results written.

:func:`track` streams the frames of a recording (:func:`~shapespace.core.robot.recordings.
read_frames`), completes each with :func:`~shapespace.core.perception.depth.complete_depth`
and its camera pose (the same call as ``shapespace complete --depth --camera-pose``), and
hands the results in frame order to a sink (the MCAP :class:`~shapespace.core.robot.results.
ResultWriter`, a live server, a list). A frame that cannot be fitted is skipped with its
reason, never the end of the run.

``workers > 1`` fits frames in that many processes (each loads the model once, BLAS single
threaded); at most ``2 × workers`` frames are in flight, so memory stays bounded however long
the recording. Results keep the frames' order whatever the completion order.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from shapespace.core.errors import InvalidInputError, ShapespaceError
from shapespace.core.robot.recordings import RecordedFrame, SkippedFrame
from shapespace.core.robot.results import FrameResult


@dataclass(frozen=True)
class TrackSummary:
    """What a run did: frames fitted and skipped (``(index, reason)`` each), wall seconds."""

    fitted: int
    skipped: tuple[tuple[int, str], ...]
    seconds: float
    results: tuple[FrameResult, ...] = field(default=(), repr=False)

    @property
    def frames(self) -> int:
        return self.fitted + len(self.skipped)


def fit_frame(model, frame: RecordedFrame, base_frame: str, params=None) -> FrameResult:
    """One recorded frame completed in ``base_frame`` (needs its camera pose)."""
    from shapespace.core.perception.depth import complete_depth

    if frame.camera_pose is None:
        raise InvalidInputError("the frame has no camera pose in the base frame")
    t = time.perf_counter()
    done = complete_depth(model, frame.depth, frame.intrinsics, mask=frame.mask,
                          camera_pose=frame.camera_pose, params=params)
    verdict = done.assessment
    return FrameResult(
        index=frame.index, stamp_ns=frame.stamp_ns, base_frame=base_frame,
        camera_frame=frame.camera_frame, camera_pose=frame.camera_pose,
        grasps=done.grasps_base, completed=done.completed_base,
        suspect=bool(verdict.suspect), reasons=tuple(verdict.reasons),
        fit_quality=float(done.result.fit_quality), seconds=time.perf_counter() - t,
        notes=tuple(done.result.notes))


_WORKER: dict = {}


def _init_worker(model_path: str, params) -> None:
    from shapespace.core.executors import single_threaded_blas
    from shapespace.core.space import load_model

    single_threaded_blas()
    _WORKER["model"] = load_model(model_path)
    _WORKER["params"] = params


def _fit_in_worker(frame: RecordedFrame, base_frame: str) -> FrameResult | str:
    return _guarded(_WORKER["model"], frame, base_frame, _WORKER["params"])


def _guarded(model, frame, base_frame, params) -> FrameResult | str:
    """The frame's result, or the reason it could not be fitted."""
    try:
        return fit_frame(model, frame, base_frame, params)
    except ShapespaceError as exc:
        return str(exc)
    except (ValueError, FloatingPointError, np.linalg.LinAlgError) as exc:  # degenerate fit
        return f"the fit failed: {type(exc).__name__}: {exc}"


def track(model_path: str | Path, frames: Iterable[RecordedFrame | SkippedFrame],
          base_frame: str, *, sink: Callable[[FrameResult], None] | None = None,
          on_skip: Callable[[int, int, str], None] | None = None, params=None,
          workers: int = 1, progress=None, keep: bool = False) -> TrackSummary:
    """Fit every frame of ``frames`` with the model at ``model_path``.

    ``sink(result)`` receives the results in frame order; ``on_skip(index, stamp_ns,
    reason)`` every skipped frame; ``progress`` (a tqdm bar, optional) is advanced once per
    frame. ``keep`` also returns the results in the summary (tests, small runs).
    """
    from shapespace.core.space import load_model

    if workers < 1:
        raise InvalidInputError("workers must be at least 1")
    t0 = time.perf_counter()
    skipped: list[tuple[int, str]] = []
    kept: list[FrameResult] = []
    fitted = 0

    def done(item, outcome) -> None:
        nonlocal fitted
        if isinstance(outcome, str):
            skipped.append((item.index, outcome))
            if on_skip is not None:
                on_skip(item.index, item.stamp_ns, outcome)
        else:
            fitted += 1
            if sink is not None:
                sink(outcome)
            if keep:
                kept.append(outcome)
        if progress is not None:
            progress.update()

    if workers == 1:
        from threadpoolctl import threadpool_limits

        model = load_model(model_path)
        for item in frames:
            if isinstance(item, SkippedFrame):
                done(item, item.reason)
                continue
            with threadpool_limits(limits=1, user_api="blas"):  # as in the workers
                outcome = _guarded(model, item, base_frame, params)
            done(item, outcome)
    else:
        pool = ProcessPoolExecutor(workers, initializer=_init_worker,
                                   initargs=(str(model_path), params))
        inflight: deque = deque()
        try:
            for item in frames:
                if isinstance(item, SkippedFrame):
                    inflight.append((item, item.reason))
                else:
                    inflight.append((item, pool.submit(_fit_in_worker, item, base_frame)))
                while len(inflight) > 2 * workers or (inflight and isinstance(
                        inflight[0][1], str)):
                    head, fut = inflight.popleft()
                    done(head, fut if isinstance(fut, str) else fut.result())
            while inflight:
                head, fut = inflight.popleft()
                done(head, fut if isinstance(fut, str) else fut.result())
        finally:
            for _, fut in inflight:
                if not isinstance(fut, str):
                    fut.cancel()
            pool.shutdown(wait=True, cancel_futures=True)
    return TrackSummary(fitted, tuple(skipped), time.perf_counter() - t0, tuple(kept))

"""Track a recording: every depth frame completed in the robot's base frame, results written.

:func:`track` streams the frames of a recording (:func:`~shapespace.core.robot.recordings.
read_frames`), completes each with :func:`~shapespace.core.perception.depth.complete_depth`
and its camera pose (the same call as ``shapespace complete --depth --camera-pose``), and
hands the results in frame order to a sink (the MCAP :class:`~shapespace.core.robot.results.
ResultWriter`, a live server, a list). A frame that cannot be fitted is skipped with its
reason, never the end of the run. Each result carries the completed mesh (when the model has
a surface) and the observed points, coloured from the colour image when there is one.

The recording is read in a thread of its own (:func:`prefetch`, a few frames ahead), so
reading overlaps fitting. ``workers > 1`` fits frames in that many processes (each loads the
model once, BLAS single threaded); a bounded number of frames is in flight, so memory stays
bounded however long the recording. Results keep the frames' order whatever the completion
order.

**Warm start** (:class:`WarmStart`, opt-in): an object on a table keeps its orientation in
the base frame while the camera moves, so a frame's fit can begin from an earlier frame's:
its orientation becomes the ``prior_rotation`` the multi-start prefers, with fewer starts.
The warm fit is checked and, when it is suspect, ambiguous, turned far from the pose it
started from, or explains the frame clearly worse than that earlier frame (energy per point,
fit quality), the frame is fitted again cold and the cold fit is kept (noted in ``start``).
The earlier frame is the newest fitted one at least ``lag`` frames back (1 with one worker,
``workers + 1`` with several): the same frame whatever the timing, so runs repeat exactly.
"""

from __future__ import annotations

import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from shapespace.core.errors import InvalidInputError, ShapespaceError
from shapespace.core.robot.recordings import RecordedFrame, SkippedFrame
from shapespace.core.robot.results import FrameResult

MAX_OBSERVED = 20_000  # observed points published per frame (a regular subset beyond)


@dataclass(frozen=True)
class WarmStart:
    """How a frame's fit starts from an earlier frame's pose (module docstring).

    ``starts``: starting rotations of the warm fit (fixed yaws about up, so 4 keep one within
    45° of the earlier orientation; 2 were found to end 60–100° away and fall back every
    frame); ``finalists``: starts refined (1: no second pose is searched for, so a warm fit
    is never flagged ambiguous: the earlier frame's orientation, not this view, decides);
    ``rotation_prior``: the weight of the earlier orientation in the multi-start (the
    ``InferenceParams`` option). The warm fit is redone cold when it is suspect or ambiguous,
    when its orientation is more than ``max_turn_deg`` from the earlier one, when its energy
    per point exceeds the earlier frame's by more than ``max_energy_rise``, or its fit
    quality is lower by more than ``max_quality_drop``.
    """

    starts: int = 4
    finalists: int = 1
    rotation_prior: float = 20.0
    max_turn_deg: float = 30.0
    max_energy_rise: float = 0.5
    max_quality_drop: float = 0.05

    def __post_init__(self) -> None:
        if self.starts < 1 or self.finalists < 1:
            raise InvalidInputError("warm start: starts and finalists must be at least 1")
        if not (self.rotation_prior >= 0 and self.max_turn_deg >= 0
                and self.max_energy_rise >= 0 and self.max_quality_drop >= 0):
            raise InvalidInputError("warm start: weights and margins must be >= 0")


@dataclass(frozen=True)
class TrackSummary:
    """What a run did: frames fitted and skipped (``(index, reason)`` each), wall seconds;
    ``warm`` frames kept from a warm fit, ``fallbacks`` warm fits redone cold."""

    fitted: int
    skipped: tuple[tuple[int, str], ...]
    seconds: float
    results: tuple[FrameResult, ...] = field(default=(), repr=False)
    warm: int = 0
    fallbacks: int = 0

    @property
    def frames(self) -> int:
        return self.fitted + len(self.skipped)


def _complete(model, frame: RecordedFrame, params):
    from shapespace.core.perception.depth import complete_depth

    return complete_depth(model, frame.depth, frame.intrinsics, mask=frame.mask,
                          camera_pose=frame.camera_pose, params=params)


def _warm_problem(done, previous: FrameResult, warm: WarmStart) -> str | None:
    """Why the warm fit ``done`` is not kept (``None``: kept)."""
    from shapespace.core.transforms import quaternion_angle

    res = done.result
    if done.assessment.suspect:
        return "warm fit suspect"
    if res.ambiguous:
        return "warm fit ambiguous"
    turn = math.degrees(float(quaternion_angle(_base_rotation(done, res), previous.rotation)))
    if turn > warm.max_turn_deg:
        return f"warm fit turned {turn:.0f} degrees"
    if previous.energy is not None and res.energy > previous.energy + warm.max_energy_rise:
        return f"warm fit energy {res.energy:.3g} > {previous.energy:.3g}"
    if res.fit_quality < previous.fit_quality - warm.max_quality_drop:
        return f"warm fit quality {res.fit_quality:.2f} < {previous.fit_quality:.2f}"
    return None


def _base_rotation(done, res) -> np.ndarray:
    """``(4,)`` [w, x, y, z]: the fit's canonical → base orientation."""
    from shapespace.core.transforms import matrix_to_quaternion, quaternion_to_matrix

    pose = np.asarray(done.observation.camera_pose, dtype=float)
    return matrix_to_quaternion(pose[:3, :3] @ quaternion_to_matrix(res.rotation))


def _base_translation(done, res) -> np.ndarray:
    """``(3,)`` metres: the fit's canonical → base translation."""
    pose = np.asarray(done.observation.camera_pose, dtype=float)
    return pose[:3, :3] @ np.asarray(res.translation, dtype=float) + pose[:3, 3]


def fit_frame(model, frame: RecordedFrame, base_frame: str, params=None, *,
              warm: WarmStart | None = None,
              previous: FrameResult | None = None) -> FrameResult:
    """One recorded frame completed in ``base_frame`` (needs its camera pose); with ``warm``
    and a ``previous`` result (its ``rotation``), a warm fit checked against it first."""
    from shapespace.core.perception.depth import DEPTH_PARAMS

    if frame.camera_pose is None:
        raise InvalidInputError("the frame has no camera pose in the base frame")
    params = DEPTH_PARAMS if params is None else params
    t = time.perf_counter()
    start = "cold"
    if warm is not None and previous is not None and previous.rotation is not None:
        warm_params = replace(
            params, starts=min(warm.starts, params.starts),
            finalists=min(warm.finalists, params.finalists),
            rotation_prior=max(warm.rotation_prior, params.rotation_prior),
            prior_rotation=tuple(float(v) for v in previous.rotation))
        done = _complete(model, frame, warm_params)
        problem = _warm_problem(done, previous, warm)
        if problem is None:
            start = f"warm from frame {previous.index}"
        else:
            done, start = _complete(model, frame, params), f"cold ({problem})"
    else:
        done = _complete(model, frame, params)
    res, verdict = done.result, done.assessment
    observed, rgb = _observed(done, frame)
    vertices, faces, mesh_notes = _mesh(model, done)
    return FrameResult(
        index=frame.index, stamp_ns=frame.stamp_ns, base_frame=base_frame,
        camera_frame=frame.camera_frame, camera_pose=frame.camera_pose,
        grasps=done.grasps_base, completed=done.completed_base,
        suspect=bool(verdict.suspect), reasons=tuple(verdict.reasons),
        fit_quality=float(res.fit_quality), seconds=time.perf_counter() - t,
        notes=tuple(res.notes) + mesh_notes, rotation=_base_rotation(done, res),
        energy=float(res.energy), start=start, ambiguous=bool(res.ambiguous),
        mesh_vertices=vertices, mesh_faces=faces, observed=observed, observed_rgb=rgb,
        latent=np.asarray(res.latent, dtype=float), translation=_base_translation(done, res),
        scale=float(res.scale))


def _mesh(model, done) -> tuple[np.ndarray | None, np.ndarray | None, tuple[str, ...]]:
    """The completed mesh in the base frame ``(V, 3), (F, 3)`` and its notes; ``None`` for a
    points-only model."""
    if getattr(model, "surface", None) is None:
        return None, None, ()
    from shapespace.core.space.surface import completed_mesh

    try:
        mesh = completed_mesh(model, done.result)
    except InvalidInputError as exc:
        return None, None, (f"no mesh: {exc}",)
    return done.observation.to_base(mesh.vertices), np.asarray(mesh.faces), mesh.notes


def _observed(done, frame: RecordedFrame) -> tuple[np.ndarray, np.ndarray | None]:
    """The segmented points in the base frame ``(K, 3)`` (at most :data:`MAX_OBSERVED`) and,
    with a colour image, their colours ``(K, 3)`` uint8 (see :func:`point_colors`)."""
    pts = np.asarray(done.observation.points, dtype=float)
    if len(pts) > MAX_OBSERVED:
        pts = pts[:: -(-len(pts) // MAX_OBSERVED)]
    rgb = None
    if frame.color is not None:
        rgb = point_colors(pts, frame.intrinsics, frame.color, frame.depth.shape)
    return done.observation.to_base(pts), rgb


def point_colors(points: np.ndarray, intrinsics, color: np.ndarray,
                 depth_shape: tuple[int, int]) -> np.ndarray:
    """``(K, 3)`` uint8: the colour image's pixel under each camera-frame point ``(K, 3)``
    (metres, z forward). The colour image is taken as registered to the depth image (the
    drivers' ``aligned_depth_to_color`` / ``depth_registered``): same view, pixel
    coordinates scaled by the size ratio when its size differs."""
    P = np.asarray(points, dtype=float).reshape(-1, 3)
    img = np.asarray(color)
    H, W = depth_shape
    Hc, Wc = img.shape[:2]
    z = np.where(P[:, 2] > 1e-9, P[:, 2], np.nan)
    u = (intrinsics.fx * P[:, 0] / z + intrinsics.cx) * (Wc / W)
    v = (intrinsics.fy * P[:, 1] / z + intrinsics.cy) * (Hc / H)
    iu = np.clip(np.nan_to_num(np.floor(u), nan=0.0), 0, Wc - 1).astype(int)
    iv = np.clip(np.nan_to_num(np.floor(v), nan=0.0), 0, Hc - 1).astype(int)
    return np.ascontiguousarray(img[iv, iu, :3], dtype=np.uint8)


def _slim(result: FrameResult | None) -> FrameResult | None:
    """``result`` without its arrays: what a worker needs of the frame it warm-starts from."""
    if result is None:
        return None
    return replace(result, grasps=(), completed=np.zeros((0, 3)), mesh_vertices=None,
                   mesh_faces=None, observed=None, observed_rgb=None)


_WORKER: dict = {}


def _init_worker(model_path: str, params, warm) -> None:
    from shapespace.core.executors import single_threaded_blas
    from shapespace.core.space import load_model

    single_threaded_blas()
    _WORKER["model"] = load_model(model_path)
    _WORKER["params"] = params
    _WORKER["warm"] = warm


def _fit_in_worker(frame: RecordedFrame, base_frame: str, previous) -> FrameResult | str:
    return fit_or_reason(_WORKER["model"], frame, base_frame, _WORKER["params"],
                         _WORKER["warm"], previous)


def fit_or_reason(model, frame: RecordedFrame, base_frame: str, params=None, warm=None,
                  previous=None) -> FrameResult | str:
    """:func:`fit_frame`'s result, or the reason the frame could not be fitted (what
    :func:`track` reports as a skip; the live feed of the service calls it too)."""
    try:
        return fit_frame(model, frame, base_frame, params, warm=warm, previous=previous)
    except ShapespaceError as exc:
        return str(exc)
    except (ValueError, FloatingPointError, np.linalg.LinAlgError) as exc:  # degenerate fit
        return f"the fit failed: {type(exc).__name__}: {exc}"


_END = object()


def prefetch(items: Iterable, size: int = 4) -> Iterator:
    """``items`` produced by a thread of their own, at most ``size`` ahead of the consumer
    (reading a recording overlaps the fit). An error of ``items`` is raised here, after the
    items before it; closing this iterator early stops the thread."""
    q: queue.Queue = queue.Queue(max(1, int(size)))
    stop = threading.Event()

    def put(entry) -> bool:
        while not stop.is_set():
            try:
                q.put(entry, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def run() -> None:
        try:
            for item in items:
                if not put((True, item)):
                    return
            put((False, _END))
        except BaseException as exc:  # handed to the consumer, raised there
            put((False, exc))

    thread = threading.Thread(target=run, name="shapespace-track-reader", daemon=True)
    thread.start()
    try:
        while True:
            ok, value = q.get()
            if ok:
                yield value
            elif value is _END:
                return
            else:
                raise value
    finally:
        stop.set()
        thread.join(timeout=10.0)


def track(model_path: str | Path, frames: Iterable[RecordedFrame | SkippedFrame],
          base_frame: str, *, sink: Callable[[FrameResult], None] | None = None,
          on_skip: Callable[[int, int, str], None] | None = None, params=None,
          workers: int = 1, progress=None, keep: bool = False,
          warm: WarmStart | None = None, read_ahead: bool = True) -> TrackSummary:
    """Fit every frame of ``frames`` with the model at ``model_path``.

    ``sink(result)`` receives the results in frame order; ``on_skip(index, stamp_ns,
    reason)`` every skipped frame; ``progress`` (a tqdm bar, optional) is advanced once per
    frame. ``keep`` also returns the results in the summary (tests, small runs). ``warm``:
    warm-start each fit from an earlier frame's (module docstring); ``read_ahead``: read the
    recording in a thread of its own.
    """
    from shapespace.core.space import load_model

    if workers < 1:
        raise InvalidInputError("workers must be at least 1")
    t0 = time.perf_counter()
    skipped: list[tuple[int, str]] = []
    kept: list[FrameResult] = []
    counts = {"fitted": 0, "warm": 0, "fallbacks": 0}
    latest: list[FrameResult] = []  # the newest fitted result handed on (warm start source)

    def done(item, outcome) -> None:
        if isinstance(outcome, str):
            skipped.append((item.index, outcome))
            if on_skip is not None:
                on_skip(item.index, item.stamp_ns, outcome)
        else:
            counts["fitted"] += 1
            counts["warm"] += outcome.start.startswith("warm")
            counts["fallbacks"] += outcome.start.startswith("cold (")
            latest[:] = [outcome]
            if sink is not None:
                sink(outcome)
            if keep:
                kept.append(outcome)
        if progress is not None:
            progress.update()

    def previous():
        return _slim(latest[0]) if warm is not None and latest else None

    lag = 1 if workers == 1 else workers + 1  # frames in flight; the warm source is older
    stream = prefetch(frames, size=lag + 2) if read_ahead else iter(frames)
    try:
        if workers == 1:
            from threadpoolctl import threadpool_limits

            model = load_model(model_path)
            for item in stream:
                if isinstance(item, SkippedFrame):
                    done(item, item.reason)
                    continue
                with threadpool_limits(limits=1, user_api="blas"):  # as in the workers
                    outcome = fit_or_reason(model, item, base_frame, params, warm,
                                            previous())
                done(item, outcome)
        else:
            _track_pool(model_path, stream, base_frame, params, warm, workers, lag, done,
                        previous)
    finally:
        if hasattr(stream, "close"):
            stream.close()
    return TrackSummary(counts["fitted"], tuple(skipped), time.perf_counter() - t0,
                        tuple(kept), counts["warm"], counts["fallbacks"])


def _track_pool(model_path, stream, base_frame, params, warm, workers, lag, done,
                previous) -> None:
    """The frames fitted by ``workers`` processes; every frame ``lag`` positions back is
    handed to ``done`` (in order) before the next is submitted, so the warm source of a frame
    does not depend on timing."""
    pool = ProcessPoolExecutor(workers, initializer=_init_worker,
                               initargs=(str(model_path), params, warm))
    inflight: deque = deque()  # (position, item, future or reason)

    def pop() -> None:
        _, head, fut = inflight.popleft()
        done(head, fut if isinstance(fut, str) else fut.result())

    try:
        for pos, item in enumerate(stream):
            while inflight and inflight[0][0] <= pos - lag:
                pop()
            if isinstance(item, SkippedFrame):
                inflight.append((pos, item, item.reason))
            else:
                inflight.append((pos, item, pool.submit(_fit_in_worker, item, base_frame,
                                                        previous())))
        while inflight:
            pop()
    finally:
        for _, _, fut in inflight:
            if not isinstance(fut, str):
                fut.cancel()
        pool.shutdown(wait=True, cancel_futures=True)

"""Live depth frames from an Intel RealSense camera, as the recorded frames of a bag.

The device layer is thin on purpose: :func:`realsense_frames` opens the camera with
``pyrealsense2`` (an optional extra: ``pip install 'shapespace[realsense]'``) and hands raw
depth units, the depth scale and the intrinsics to :func:`frames_from_units`, which makes the
same :class:`~shapespace.core.robot.recordings.RecordedFrame` s a recording gives. Everything
after that (the fit, the results, the live server) is the recorded path, tested on recorded
frames. Without the package, or without a camera, a clear :class:`RealSenseError`.

A live camera has no tf tree: its pose in the base frame is given (a fixed mount, e.g. from a
hand-eye calibration).
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Iterator

import numpy as np
from shapespace.core.errors import ShapespaceError
from shapespace.core.perception.camera import Intrinsics, make_intrinsics
from shapespace.core.robot.recordings import RecordedFrame

CAMERA_FRAME = "camera_depth_optical_frame"  # the RealSense ROS driver's name


class RealSenseError(ShapespaceError):
    """No ``pyrealsense2``, no camera, or the camera stopped sending frames."""


def frames_from_units(units: Iterable[np.ndarray], depth_scale: float,
                      intrinsics: Intrinsics, camera_pose: np.ndarray | None,
                      camera_frame: str = CAMERA_FRAME,
                      clock=time.time_ns) -> Iterator[RecordedFrame]:
    """Frames of raw ``(H, W)`` uint16 depth units (``depth_scale`` metres each, 0 = none),
    each at the fixed ``camera_pose (4, 4)`` (read once: every frame holds the same array)."""
    pose = None if camera_pose is None else np.asarray(camera_pose, float)
    for index, raw in enumerate(units):
        depth = np.asarray(raw, dtype=np.float64) * float(depth_scale)
        depth[~(depth > 0)] = np.nan
        intr = intrinsics.with_size(depth.shape[1], depth.shape[0])
        yield RecordedFrame(index, int(clock()), depth, intr, pose, camera_frame)


def realsense_frames(camera_pose: np.ndarray | None, *, width: int = 640, height: int = 480,
                     fps: int = 30, count: int | None = None,
                     timeout_ms: int = 5000) -> Iterator[RecordedFrame]:
    """Live frames from the first RealSense camera (``count`` of them, or until stopped)."""
    try:
        import pyrealsense2 as rs
    except ImportError:
        raise RealSenseError(
            "live capture needs pyrealsense2: pip install 'shapespace[realsense]'") from None
    if not len(rs.context().query_devices()):
        raise RealSenseError("no RealSense camera is connected")
    pipeline = rs.pipeline()
    config = rs.config()
    config.enable_stream(rs.stream.depth, width, height, rs.format.z16, fps)
    try:
        profile = pipeline.start(config)
    except RuntimeError as exc:
        raise RealSenseError(f"the RealSense camera did not start: {exc}") from None
    try:
        scale = profile.get_device().first_depth_sensor().get_depth_scale()
        ri = profile.get_stream(rs.stream.depth).as_video_stream_profile().get_intrinsics()
        intr = make_intrinsics(ri.fx, ri.fy, ri.ppx, ri.ppy, ri.width, ri.height)

        def units() -> Iterator[np.ndarray]:
            n = 0
            while count is None or n < count:
                try:
                    frames = pipeline.wait_for_frames(timeout_ms)
                except RuntimeError as exc:
                    raise RealSenseError(f"no frame from the camera: {exc}") from None
                yield np.asanyarray(frames.get_depth_frame().get_data()).copy()
                n += 1

        yield from frames_from_units(units(), scale, intr, camera_pose)
    finally:
        pipeline.stop()

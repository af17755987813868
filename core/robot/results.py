"""The results of a tracked recording as an MCAP file of ROS 2 messages.

Foxglove opens the file; ``ros2 bag play results.mcap`` replays it (profile ``ros2``, schemas
``ros2msg``, messages CDR, serialised by the ``rosbags`` type store). Per fitted frame, at
the depth frame's stamp:

- ``/shapespace/grasps`` (``geometry_msgs/PoseArray``): every pose of every warped grasp,
  base frame;
- ``/shapespace/completed`` (``sensor_msgs/PointCloud2``): the completed shape, base frame;
- ``/shapespace/verdict`` (``std_msgs/String``): JSON: frame index, suspect and reasons, fit
  quality, the grasp/pose names in PoseArray order; skipped frames too (``"skipped"``);
- ``/tf`` (``tf2_msgs/TFMessage``): the camera pose used (base → camera frame).

The file is written next to its final name and renamed into place when finished: a run
that fails or is interrupted leaves no half file behind (:class:`ResultWriter`).
"""

from __future__ import annotations

import json
import os
import secrets
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from shapespace.core.robot import messages as m

TOPICS = {
    "/shapespace/grasps": "geometry_msgs/msg/PoseArray",
    "/shapespace/completed": "sensor_msgs/msg/PointCloud2",
    "/shapespace/verdict": "std_msgs/msg/String",
    "/tf": "tf2_msgs/msg/TFMessage",
}


@dataclass(frozen=True)
class FrameResult:
    """One fitted frame in the base frame: ``grasps`` (the warped
    :class:`~shapespace.core.data.grasps.Grasp` tuple), ``completed (M, 3)`` metres, the
    ``camera_pose (4, 4)``, and the fit's verdict (``suspect``, ``reasons``) and numbers."""

    index: int
    stamp_ns: int
    base_frame: str
    camera_frame: str
    camera_pose: np.ndarray
    grasps: tuple
    completed: np.ndarray
    suspect: bool
    reasons: tuple[str, ...]
    fit_quality: float
    seconds: float
    notes: tuple[str, ...] = field(default=())

    def verdict(self) -> dict:
        """The JSON object of the verdict topic."""
        return {
            "index": self.index, "stamp_ns": self.stamp_ns, "frame": self.base_frame,
            "suspect": self.suspect, "reasons": list(self.reasons),
            "fit_quality": self.fit_quality, "seconds": self.seconds,
            "poses": [f"{g.name}/{p.name}" for g in self.grasps for p in g.poses],
            "notes": list(self.notes),
        }


class ResultWriter:
    """Writes :class:`FrameResult` s to ``path`` (``.mcap``); a context manager: the file
    appears on a clean exit and is removed on an error."""

    def __init__(self, path: str | Path, metadata: dict[str, str] | None = None) -> None:
        from mcap.writer import Writer

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # as core.data.io.atomic_write_bytes: a private temp name, the umask's mode
        self._tmp = self.path.parent / f".{self.path.name}.{secrets.token_hex(8)}.tmp"
        fd = os.open(self._tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        self._file = os.fdopen(fd, "wb")
        self._writer = Writer(self._file)
        self._writer.start(profile="ros2", library="shapespace")
        self._channels: dict[str, int] = {}
        for topic, msgtype in TOPICS.items():
            text = m.TYPESTORE.generate_msgdef(msgtype, ros_version=2)[0]
            schema = self._writer.register_schema(msgtype, "ros2msg", text.encode())
            self._channels[topic] = self._writer.register_channel(
                topic, "cdr", schema, {"offered_qos_profiles": ""})
        if metadata:
            self._writer.add_metadata("shapespace", {k: str(v) for k, v in metadata.items()})
        self._sequence = 0
        self.frames = 0
        self.skipped = 0

    def _add(self, topic: str, stamp: int, message) -> None:
        data = m.TYPESTORE.serialize_cdr(message, TOPICS[topic])
        self._sequence += 1
        self._writer.add_message(self._channels[topic], log_time=stamp, data=bytes(data),
                                 publish_time=stamp, sequence=self._sequence)

    def write(self, result: FrameResult) -> None:
        """One fitted frame on every topic."""
        s, base = result.stamp_ns, result.base_frame
        poses = [(p.position, p.quaternion) for g in result.grasps for p in g.poses]
        self._add("/tf", s, m.tf_message(s, [(base, result.camera_frame, result.camera_pose)]))
        self._add("/shapespace/grasps", s, m.pose_array(s, base, poses))
        self._add("/shapespace/completed", s, m.point_cloud2(s, base, result.completed))
        self._add("/shapespace/verdict", s, m.string_msg(json.dumps(result.verdict())))
        self.frames += 1

    def skip(self, index: int, stamp_ns: int, reason: str) -> None:
        """A frame that was not fitted: its reason on the verdict topic."""
        self._add("/shapespace/verdict", stamp_ns, m.string_msg(json.dumps(
            {"index": index, "stamp_ns": stamp_ns, "skipped": reason})))
        self.skipped += 1

    def close(self) -> None:
        """Finish the file and move it into place."""
        self._writer.finish()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        os.replace(self._tmp, self.path)

    def abort(self) -> None:
        """Drop the half-written file."""
        try:
            self._file.close()
        finally:
            self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> ResultWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

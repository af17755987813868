"""The results of a tracked recording as an MCAP file of ROS 2 messages.

Foxglove opens the file; ``ros2 bag play results.mcap`` replays it (profile ``ros2``, schemas
``ros2msg``, messages CDR, serialised by the ``rosbags`` type store). Per fitted frame, at
the depth frame's stamp:

- ``/shapespace/grasps`` (``geometry_msgs/PoseArray``): every pose of every warped grasp,
  base frame;
- ``/shapespace/completed`` (``sensor_msgs/PointCloud2``): the completed shape, base frame;
- ``/shapespace/mesh`` (``visualization_msgs/Marker``, ``TRIANGLE_LIST``): the completed
  mesh, base frame, when the model has a surface; green, or orange when the fit is suspect;
- ``/shapespace/observed`` (``sensor_msgs/PointCloud2``): the object's points as the camera
  saw them (the segmented depth pixels), base frame; with a colour topic each point has the
  colour image's ``rgb`` (PCL packing), so the 3D panel shows what was seen, in colour,
  beside the completion;
- ``/shapespace/verdict`` (``std_msgs/String``): JSON: frame index, suspect and reasons, fit
  quality, the grasp/pose names in PoseArray order; skipped frames too (``"skipped"``);
- ``/tf`` (``tf2_msgs/TFMessage``): the camera pose used (base → camera frame).

Metadata as rosbag2's MCAP storage plugin writes and reads it: profile ``ros2``, one
``ros2msg`` schema per type (the full definition text), CDR channels with
``offered_qos_profiles``; :func:`write_rosbag2_metadata` adds the ``metadata.yaml`` that makes
a folder of it a ROS 2 bag (``ros2 bag play DIR``).

The file is written next to its final name and renamed into place when finished: a run
that fails or is interrupted leaves no half file behind (:class:`ResultWriter`).
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from shapespace.core.robot import messages as m

TOPICS = {
    "/shapespace/grasps": "geometry_msgs/msg/PoseArray",
    "/shapespace/completed": "sensor_msgs/msg/PointCloud2",
    "/shapespace/mesh": "visualization_msgs/msg/Marker",
    "/shapespace/observed": "sensor_msgs/msg/PointCloud2",
    "/shapespace/verdict": "std_msgs/msg/String",
    "/tf": "tf2_msgs/msg/TFMessage",
}

MESH_RGBA = (0.25, 0.75, 0.35, 0.85)  # a fit that passed its checks
SUSPECT_RGBA = (1.0, 0.5, 0.1, 0.85)  # a suspect one: look before grasping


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
    # the fit's orientation in the base frame (canonical -> base, [w, x, y, z]) and energy
    # per point: what the next frame's warm start begins from
    rotation: np.ndarray | None = None
    energy: float | None = None
    # how the fit started: "cold", "warm from frame N", or "cold (warm fit ...)" on a fallback
    start: str = "cold"
    ambiguous: bool = False
    mesh_vertices: np.ndarray | None = field(default=None, repr=False)  # (V, 3) base frame
    mesh_faces: np.ndarray | None = field(default=None, repr=False)  # (F, 3)
    observed: np.ndarray | None = field(default=None, repr=False)  # (K, 3) base frame
    observed_rgb: np.ndarray | None = field(default=None, repr=False)  # (K, 3) uint8
    # the fit in the base frame: ``completed = scale R deform(latent) + translation`` with R
    # of ``rotation`` (what a viewer needs to draw the fit through the model's field)
    latent: np.ndarray | None = field(default=None, repr=False)  # (q,)
    translation: np.ndarray | None = None  # (3,) metres, base frame
    scale: float | None = None

    def verdict(self) -> dict:
        """The JSON object of the verdict topic."""
        return {
            "index": self.index, "stamp_ns": self.stamp_ns, "frame": self.base_frame,
            "suspect": self.suspect, "reasons": list(self.reasons),
            "fit_quality": self.fit_quality, "seconds": self.seconds,
            "poses": [f"{g.name}/{p.name}" for g in self.grasps for p in g.poses],
            "notes": list(self.notes), "start": self.start,
        }


class ResultWriter:
    """Writes :class:`FrameResult` s to ``path``: an ``.mcap`` file, or with ``bag=True`` a
    ROS 2 bag folder (``PATH/PATH_0.mcap`` + ``metadata.yaml``, refused if ``path`` exists);
    a context manager: the result appears on a clean exit and is removed on an error."""

    def __init__(self, path: str | Path, metadata: dict[str, str] | None = None, *,
                 bag: bool = False) -> None:
        from mcap.writer import Writer
        from shapespace.core.errors import InvalidInputError

        self.path = Path(path)
        self.bag = bool(bag)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # as core.data.io.atomic_write_bytes: a private temp name, the umask's mode
        tmp = self.path.parent / f".{self.path.name}.{secrets.token_hex(8)}.tmp"
        self._tmp_dir = None
        if self.bag:
            if self.path.exists():
                raise InvalidInputError(
                    f"{self.path} exists: a ROS 2 bag folder is written new (remove it or "
                    "name another)")
            tmp.mkdir()
            self._tmp_dir, tmp = tmp, tmp / f"{self.path.name}_0.mcap"
        self._tmp = tmp
        fd = os.open(self._tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        self._file = os.fdopen(fd, "wb")
        self._writer = Writer(self._file)
        self._writer.start(profile="ros2", library="shapespace")
        self._channels: dict[str, int] = {}
        schemas: dict[str, int] = {}  # one schema per type, as rosbag2 writes them
        for topic, msgtype in TOPICS.items():
            if msgtype not in schemas:
                text = m.TYPESTORE.generate_msgdef(msgtype, ros_version=2)[0]
                schemas[msgtype] = self._writer.register_schema(msgtype, "ros2msg",
                                                                text.encode())
            self._channels[topic] = self._writer.register_channel(
                topic, "cdr", schemas[msgtype], {"offered_qos_profiles": ""})
        self.counts = dict.fromkeys(TOPICS, 0)  # messages written per topic
        self.first_ns: int | None = None  # log times of the first and last message
        self.last_ns: int | None = None
        if metadata:
            self._writer.add_metadata("shapespace", {k: str(v) for k, v in metadata.items()})
        self._sequence = 0
        self.frames = 0
        self.skipped = 0

    def _add(self, topic: str, stamp: int, message) -> None:
        data = message if isinstance(message, bytes) else m.TYPESTORE.serialize_cdr(
            message, TOPICS[topic])
        self._sequence += 1
        self.counts[topic] += 1
        self.first_ns = stamp if self.first_ns is None else min(self.first_ns, stamp)
        self.last_ns = stamp if self.last_ns is None else max(self.last_ns, stamp)
        self._writer.add_message(self._channels[topic], log_time=stamp, data=bytes(data),
                                 publish_time=stamp, sequence=self._sequence)

    def write(self, result: FrameResult) -> None:
        """One fitted frame on every topic."""
        s, base = result.stamp_ns, result.base_frame
        poses = [(p.position, p.quaternion) for g in result.grasps for p in g.poses]
        self._add("/tf", s, m.tf_message(s, [(base, result.camera_frame, result.camera_pose)]))
        self._add("/shapespace/grasps", s, m.pose_array(s, base, poses))
        self._add("/shapespace/completed", s, m.point_cloud2(s, base, result.completed))
        if result.mesh_vertices is not None and len(result.mesh_faces):
            self._add("/shapespace/mesh", s, m.triangle_marker_cdr(
                s, base, result.mesh_vertices, result.mesh_faces,
                SUSPECT_RGBA if result.suspect else MESH_RGBA))
        if result.observed is not None and len(result.observed):
            self._add("/shapespace/observed", s, m.point_cloud2(
                s, base, result.observed, result.observed_rgb))
        self._add("/shapespace/verdict", s, m.string_msg(json.dumps(result.verdict())))
        self.frames += 1

    def skip(self, index: int, stamp_ns: int, reason: str) -> None:
        """A frame that was not fitted: its reason on the verdict topic."""
        self._add("/shapespace/verdict", stamp_ns, m.string_msg(json.dumps(
            {"index": index, "stamp_ns": stamp_ns, "skipped": reason})))
        self.skipped += 1

    def close(self) -> None:
        """Finish the file (and the bag's ``metadata.yaml``) and move it into place."""
        self._writer.finish()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        if self._tmp_dir is None:
            os.replace(self._tmp, self.path)
            return
        write_rosbag2_metadata(self._tmp_dir, self._tmp.name, self.counts, self.first_ns,
                               self.last_ns)
        os.replace(self._tmp_dir, self.path)

    def abort(self) -> None:
        """Drop the half-written file (or folder)."""
        try:
            self._file.close()
        finally:
            self._tmp.unlink(missing_ok=True)
            if self._tmp_dir is not None:
                shutil.rmtree(self._tmp_dir, ignore_errors=True)

    def __enter__(self) -> ResultWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def write_rosbag2_metadata(folder: str | Path, mcap_name: str, counts: dict[str, int],
                           first_ns: int | None, last_ns: int | None) -> Path:
    """``folder/metadata.yaml`` for one MCAP file of :data:`TOPICS` (``counts`` messages per
    topic, log times ``first_ns`` … ``last_ns``): rosbag2's bag description, format version
    5 (what ROS 2 Humble writes; later releases read it too), storage ``mcap``, CDR."""
    start = int(first_ns or 0)
    duration = int((last_ns or start) - start)
    total = int(sum(counts.values()))
    lines = ["rosbag2_bagfile_information:", "  version: 5", "  storage_identifier: mcap",
             "  duration:", f"    nanoseconds: {duration}", "  starting_time:",
             f"    nanoseconds_since_epoch: {start}", f"  message_count: {total}",
             "  topics_with_message_count:"]
    for topic, msgtype in TOPICS.items():
        lines += ["    - topic_metadata:", f"        name: {json.dumps(topic)}",
                  f"        type: {json.dumps(msgtype)}",
                  "        serialization_format: cdr", '        offered_qos_profiles: ""',
                  f"      message_count: {int(counts.get(topic, 0))}"]
    lines += ['  compression_format: ""', '  compression_mode: ""',
              "  relative_file_paths:", f"    - {json.dumps(mcap_name)}", "  files:",
              f"    - path: {json.dumps(mcap_name)}", "      starting_time:",
              f"        nanoseconds_since_epoch: {start}", "      duration:",
              f"        nanoseconds: {duration}", f"      message_count: {total}"]
    path = Path(folder) / "metadata.yaml"
    path.write_text("\n".join(lines) + "\n")
    return path

"""A Foxglove WebSocket server of tracking results (``foxglove-sdk``), on 127.0.0.1 only.

Open Foxglove → "Open connection" → ``ws://127.0.0.1:PORT``. Topics (Foxglove's own message
types, which its 3D panel draws without a ROS install):

- ``/shapespace/grasps`` (``foxglove.PosesInFrame``): every pose of every warped grasp,
  base frame;
- ``/shapespace/completed`` (``foxglove.PointCloud``): the completed shape (float32 x, y, z),
  base frame;
- ``/shapespace/mesh`` (``foxglove.SceneUpdate``, one triangle list, indexed): the completed
  mesh, base frame, when the model has a surface; green, orange when the fit is suspect;
- ``/shapespace/observed`` (``foxglove.PointCloud``): the object's points as seen, base frame,
  with ``red``/``green``/``blue`` uint8 fields from the colour image when there is one;
- ``/tf`` (``foxglove.FrameTransforms``): the camera pose (base → camera frame);
- ``/shapespace/verdict`` (JSON): each frame's verdict (the result MCAP's JSON), skips too.

Each server has its own ``foxglove.Context``, so two servers (or tests) never share channels.
"""

from __future__ import annotations

import json

import numpy as np

HOST = "127.0.0.1"  # never the network: a result stream is not for other machines


def _timestamp(stamp_ns: int):
    from foxglove.messages import Timestamp

    return Timestamp(int(stamp_ns // 1_000_000_000), int(stamp_ns % 1_000_000_000))


def _pose(position, quaternion):
    from foxglove.messages import Pose, Quaternion, Vector3

    p = np.asarray(position, dtype=float)
    q = np.asarray(quaternion, dtype=float)  # [w, x, y, z]
    return Pose(position=Vector3(x=p[0], y=p[1], z=p[2]),
                orientation=Quaternion(x=q[1], y=q[2], z=q[3], w=q[0]))


class LiveResults:
    """A running server and its channels; :meth:`publish` a result, :meth:`stop` at the end."""

    def __init__(self, server, context) -> None:
        import foxglove
        from foxglove.channels import (
            FrameTransformsChannel,
            PointCloudChannel,
            PosesInFrameChannel,
            SceneUpdateChannel,
        )

        self.server = server
        self.context = context  # the channels live while their context does
        self.port = int(server.port)
        self._grasps = PosesInFrameChannel("/shapespace/grasps", context=context)
        self._cloud = PointCloudChannel("/shapespace/completed", context=context)
        self._mesh = SceneUpdateChannel("/shapespace/mesh", context=context)
        self._observed = PointCloudChannel("/shapespace/observed", context=context)
        self._tf = FrameTransformsChannel("/tf", context=context)
        self._verdict = foxglove.Channel("/shapespace/verdict", message_encoding="json",
                                         context=context)

    @classmethod
    def start(cls, port: int = 8765, name: str = "shapespace") -> LiveResults:
        """Serve on ``ws://127.0.0.1:PORT`` (``port=0``: any free port, see :attr:`port`)."""
        import foxglove
        from shapespace.core.errors import InvalidInputError

        if not 0 <= int(port) <= 65535:
            raise InvalidInputError(f"port {port} is out of range")
        context = foxglove.Context()
        try:
            server = foxglove.start_server(name=name, host=HOST, port=int(port),
                                           context=context)
        except Exception as exc:  # the SDK raises its own error type for a busy port
            raise InvalidInputError(f"cannot serve on {HOST}:{port}: {exc}") from None
        return cls(server, context)

    def publish(self, result) -> None:
        """One :class:`~shapespace.core.robot.results.FrameResult` on every channel."""
        from foxglove.messages import (
            FrameTransform,
            FrameTransforms,
            PosesInFrame,
            Quaternion,
            Vector3,
        )
        from shapespace.core.transforms import matrix_to_quaternion

        s = int(result.stamp_ns)
        ts = _timestamp(s)
        T = np.asarray(result.camera_pose, dtype=float)
        q = matrix_to_quaternion(T[:3, :3])
        self._tf.log(FrameTransforms(transforms=[FrameTransform(
            timestamp=ts, parent_frame_id=result.base_frame,
            child_frame_id=result.camera_frame,
            translation=Vector3(x=T[0, 3], y=T[1, 3], z=T[2, 3]),
            rotation=Quaternion(x=q[1], y=q[2], z=q[3], w=q[0]))]), log_time=s)
        self._grasps.log(PosesInFrame(timestamp=ts, frame_id=result.base_frame, poses=[
            _pose(p.position, p.quaternion) for g in result.grasps for p in g.poses]),
            log_time=s)
        self._cloud.log(_cloud(result.completed, None, ts, result.base_frame), log_time=s)
        if result.mesh_vertices is not None and len(result.mesh_faces):
            self._mesh.log(_scene(result, ts), log_time=s)
        if result.observed is not None and len(result.observed):
            self._observed.log(_cloud(result.observed, result.observed_rgb, ts,
                                      result.base_frame), log_time=s)
        self._verdict.log(json.dumps(result.verdict()), log_time=s)

    def skip(self, index: int, stamp_ns: int, reason: str) -> None:
        """A frame that was not fitted, on the verdict channel."""
        self._verdict.log(json.dumps({"index": index, "stamp_ns": stamp_ns,
                                      "skipped": reason}), log_time=int(stamp_ns))

    def stop(self) -> None:
        self.server.stop()


def _scene(result, ts):
    """A ``foxglove.SceneUpdate`` of the result's completed mesh (base frame)."""
    from foxglove.messages import Color, Point3, SceneEntity, SceneUpdate, TriangleListPrimitive
    from shapespace.core.robot.results import MESH_RGBA, SUSPECT_RGBA

    r, g, b, a = SUSPECT_RGBA if result.suspect else MESH_RGBA
    V = np.asarray(result.mesh_vertices, dtype=float)
    tri = TriangleListPrimitive(
        pose=_pose((0, 0, 0), (1, 0, 0, 0)), points=[Point3(x=x, y=y, z=z) for x, y, z in
                                                     V.tolist()],
        color=Color(r=r, g=g, b=b, a=a),
        indices=[int(i) for i in np.asarray(result.mesh_faces).ravel()])
    return SceneUpdate(entities=[SceneEntity(timestamp=ts, frame_id=result.base_frame,
                                             id="completed", triangles=[tri])])


def _cloud(points, rgb, ts, frame: str):
    """A ``foxglove.PointCloud`` of ``points (N, 3)`` (float32 x, y, z) with, given ``rgb
    (N, 3)`` uint8, ``red``/``green``/``blue`` fields."""
    from foxglove.messages import PackedElementField, PackedElementFieldNumericType, PointCloud

    pts = np.asarray(points, dtype="<f4").reshape(-1, 3)
    kind = PackedElementFieldNumericType
    fields = [PackedElementField(name=n, offset=4 * i, type=kind.Float32)
              for i, n in enumerate("xyz")]
    data, stride = pts.tobytes(), 12
    if rgb is not None:
        rows = np.zeros(len(pts), dtype=[("p", "<f4", 3), ("c", "u1", 3), ("pad", "u1")])
        rows["p"], rows["c"] = pts, np.asarray(rgb, dtype=np.uint8).reshape(-1, 3)
        fields += [PackedElementField(name=n, offset=12 + i, type=kind.Uint8)
                   for i, n in enumerate(("red", "green", "blue"))]
        data, stride = rows.tobytes(), 16
    return PointCloud(timestamp=ts, frame_id=frame, pose=_pose((0, 0, 0), (1, 0, 0, 0)),
                      point_stride=stride, fields=fields, data=data)

"""Recordings a robot would make, written with ``rosbags``: rendered depth frames of a held-out
mug (procedural, seed 1000, never trained on) seen by a camera that moves on a tf tree

    base_link --(static)--> arm_mount --(/tf, moving)--> camera_link
              --(static)--> camera_depth_optical_frame

with CameraInfo on every frame and the dynamic transform sampled at each frame's stamp and
half-way between frames. Shared by the robot tests and the track benchmark; conftest.py
writes the live-feed tests' bag (``live_bag``) and tracks it (``live_track``) once a session.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from shapespace.core.data.categories import CATEGORIES, instance_params
from shapespace.core.perception import depth_sim
from shapespace.core.perception.camera import look_at
from shapespace.core.robot.recordings import FrameTopics
from shapespace.core.robot.tf_tree import interpolate, transform_matrix
from shapespace.core.transforms import axis_angle_to_matrix, matrix_to_quaternion

T0 = 1_700_000_000_000_000_000  # the recording's first stamp, ns
PERIOD = 100_000_000  # 10 Hz
MOUNT = transform_matrix((0.1, -0.05, 0.2), matrix_to_quaternion(axis_angle_to_matrix(
    np.array([0.0, 0.0, 1.0]), 0.3)))  # base_link -> arm_mount
OPTICAL = transform_matrix((0.0, 0.02, 0.0), (0.5, -0.5, 0.5, -0.5))  # link -> optical
TOPICS = FrameTopics("/camera/depth/image_rect", "/camera/depth/camera_info", "base_link")
"""The bags' depth and CameraInfo topics, the camera pose asked for in ``base_link``."""
LIVE_FRAMES = 4  # the frames of the session's live-feed bag (``live_bag`` in conftest.py); the live
# tests spell out what happens at each of these four frames (cold fits, then a warm one)


@dataclass(frozen=True)
class Scene:
    stamps: list[int]
    poses: list[np.ndarray]  # camera (optical) -> base_link, per frame
    depths: list[np.ndarray]  # metres, NaN invalid
    masks: list[np.ndarray]
    intrinsics: object
    obj_to_world: np.ndarray
    truth: dict  # grasp name -> Grasp on the instance (object frame)


def scene(frames: int = 3, seed: int = 3, intrinsics=depth_sim.KINECT) -> Scene:
    mug = CATEGORIES["mug"]
    params = instance_params("mug", 1, 1000)
    placed, obj_to_world = depth_sim.place_on_table(mug.make_mesh(params), xy=(0.02, 0.01))
    stamps, poses, depths, masks = [], [], [], []
    for i in range(frames):
        a = np.radians(-30 + 60 * i / max(frames - 1, 1))
        eye = (0.45 * np.cos(a), 0.45 * np.sin(a), 0.5)
        pose = look_at(eye, (0.0, 0.0, 0.05))
        frame = depth_sim.render_frame(placed, pose, intrinsics,
                                       rng=np.random.default_rng([seed, i]))
        stamps.append(T0 + i * PERIOD)
        poses.append(pose)
        depths.append(np.round(frame.depth * 1000.0) / 1000.0)  # the 16UC1 quantum
        masks.append(frame.object_mask)
    truth = {g.name: g for g in mug.ground_truth_grasps(params)}
    return Scene(stamps, poses, depths, masks, intrinsics, obj_to_world, truth)


def _moving(pose: np.ndarray) -> np.ndarray:
    """arm_mount -> camera_link for a camera (optical) pose in base_link."""
    return np.linalg.inv(MOUNT) @ pose @ np.linalg.inv(OPTICAL)


def _messages(ts, sc: Scene, ros1: bool, with_mask: bool, with_color: bool = False):
    """(topic, msgtype, stamp_ns, message) in time order."""
    T = ts.types
    hdr_kw = {"seq": 0} if ros1 else {}

    def header(stamp, frame):
        return T["std_msgs/msg/Header"](**hdr_kw, stamp=T["builtin_interfaces/msg/Time"](
            sec=stamp // 10**9, nanosec=stamp % 10**9), frame_id=frame)

    def tfs(stamp, parent, child, M):
        q = matrix_to_quaternion(M[:3, :3])
        return T["geometry_msgs/msg/TransformStamped"](
            header=header(stamp, parent), child_frame_id=child,
            transform=T["geometry_msgs/msg/Transform"](
                translation=T["geometry_msgs/msg/Vector3"](x=M[0, 3], y=M[1, 3], z=M[2, 3]),
                rotation=T["geometry_msgs/msg/Quaternion"](x=q[1], y=q[2], z=q[3], w=q[0])))

    def image(stamp, array, encoding, itemsize):
        h, w = array.shape[:2]
        return T["sensor_msgs/msg/Image"](
            header=header(stamp, "camera_depth_optical_frame"), height=h, width=w,
            encoding=encoding, is_bigendian=0, step=w * itemsize,
            data=np.ascontiguousarray(array).view(np.uint8).ravel())

    intr = sc.intrinsics
    k = intr.matrix.ravel()
    info_kw = ({"D": np.zeros(5), "K": k, "R": np.eye(3).ravel(),
                "P": np.c_[intr.matrix, np.zeros(3)].ravel()} if ros1 else
               {"d": np.zeros(5), "k": k, "r": np.eye(3).ravel(),
                "p": np.c_[intr.matrix, np.zeros(3)].ravel()})
    TFM = "tf2_msgs/msg/TFMessage"
    out = [(
        "/tf_static", TFM, sc.stamps[0] - 1, T[TFM](transforms=[
            tfs(sc.stamps[0], "base_link", "arm_mount", MOUNT),
            tfs(sc.stamps[0], "camera_link", "camera_depth_optical_frame", OPTICAL)]))]
    for i, (stamp, pose, depth) in enumerate(zip(sc.stamps, sc.poses, sc.depths, strict=True)):
        out.append(("/tf", TFM, stamp, T[TFM](transforms=[
            tfs(stamp, "arm_mount", "camera_link", _moving(pose))])))
        if ros1:
            out.append((TOPICS.depth, "sensor_msgs/msg/Image", stamp + 1,
                        image(stamp, np.nan_to_num(depth).astype("<f4"), "32FC1", 4)))
        else:
            mm = np.where(np.isfinite(depth), np.round(depth * 1000), 0).astype("<u2")
            out.append((TOPICS.depth, "sensor_msgs/msg/Image", stamp + 1,
                        image(stamp, mm, "16UC1", 2)))
        out.append((TOPICS.info, "sensor_msgs/msg/CameraInfo", stamp + 2,
                    T["sensor_msgs/msg/CameraInfo"](
                        header=header(stamp, "camera_depth_optical_frame"),
                        height=intr.height, width=intr.width, distortion_model="plumb_bob",
                        **info_kw, binning_x=0, binning_y=0,
                        roi=T["sensor_msgs/msg/RegionOfInterest"](
                            x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))))
        if with_mask:
            out.append(("/camera/mask", "sensor_msgs/msg/Image", stamp + 3,
                        image(stamp, sc.masks[i].astype(np.uint8) * 255, "mono8", 1)))
        if with_color:  # the object blue, the rest grey, as BGR bytes
            bgr = np.where(sc.masks[i][..., None], [200, 0, 0], [90, 90, 90]).astype(np.uint8)
            out.append(("/camera/color", "sensor_msgs/msg/Image", stamp + 4,
                        image(stamp + 5_000_000, bgr, "bgr8", 3)))
        if i + 1 < len(sc.stamps):  # a sample half-way: lookups at the stamps stay exact
            mid = interpolate(_moving(pose), _moving(sc.poses[i + 1]), 0.5)
            out.append(("/tf", TFM, stamp + PERIOD // 2, T[TFM](transforms=[
                tfs(stamp + PERIOD // 2, "arm_mount", "camera_link", mid)])))
    return sorted(out, key=lambda m: m[2])


def write_ros2_bag(path: Path, sc: Scene, storage: str = "sqlite3",
                   with_mask: bool = False, with_color: bool = False) -> Path:
    """A ROS 2 bag folder (``storage``: sqlite3 or mcap) of the scene."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    conns = {}
    with Writer(path, version=9, storage_plugin=plugin) as w:
        for topic, msgtype, stamp, msg in _messages(ts, sc, False, with_mask, with_color):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=ts)
            w.write(conns[topic], stamp, ts.serialize_cdr(msg, msgtype))
    return path


def write_ros1_bag(path: Path, sc: Scene, with_mask: bool = False,
                   lz4_chunks: int | None = None) -> Path:
    """A ROS 1 ``.bag`` of the scene (32FC1 depth in metres); ``lz4_chunks``: LZ4-compressed
    chunks of about that many bytes."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)  # has no tf2_msgs: its one-line definition
    ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms",
                                   "tf2_msgs/msg/TFMessage"))
    conns = {}
    w = Writer(path)
    if lz4_chunks:
        w.set_compression(Writer.CompressionFormat.LZ4)
        w.chunk_threshold = int(lz4_chunks)
    with w:
        for topic, msgtype, stamp, msg in _messages(ts, sc, True, with_mask):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=ts)
            w.write(conns[topic], stamp, ts.serialize_ros1(msg, msgtype))
    return path


def rewrite_with_crcs(src: Path, dst: Path, compression: str = "none") -> Path:
    """``src`` (an MCAP file rosbags wrote: its chunks carry no CRC) rewritten by the ``mcap``
    library's writer, which records each chunk's CRC as rosbag2 and Foxglove do; uncompressed
    chunks of ~200 kB (``compression`` none or zstd, rosbag2's default), so damage can be put
    inside one."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    with src.open("rb") as fi, dst.open("wb") as fo:
        reader = make_reader(fi)
        w = Writer(fo, chunk_size=200_000, compression=CompressionType[compression.upper()])
        w.start(profile="ros2", library="shapespace tests")
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = w.register_channel(
                    channel.topic, channel.message_encoding, schemas[schema.id],
                    channel.metadata)
            w.add_message(channels[channel.id], message.log_time, message.data,
                          message.publish_time, message.sequence)
        w.finish()
    return dst

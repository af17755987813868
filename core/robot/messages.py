"""ROS messages to arrays and back: images, CameraInfo, transforms, and the result messages.

Decoding works on the message objects ``rosbags`` deserialises (ROS 1 and ROS 2 alike: a
stamp is ``sec``/``nanosec``, ROS 1 CameraInfo says ``K``, ROS 2 ``k``). Encoding builds
ROS 2 messages of the ``rosbags`` type store (:data:`TYPESTORE`, Humble's definitions, the
same in every ROS 2 release for these types) for CDR serialisation.

Depth images: ``16UC1``/``mono16`` in millimetres (ROS's depth convention, REP 118) or
``32FC1`` in metres; zeros and NaN are invalid pixels (returned as NaN). Masks: ``mono8``,
``8UC1``, ``16UC1`` (non-zero = object). Colour: ``rgb8``, ``bgr8``, ``rgba8``, ``bgra8``.
Quaternions leave here as [w, x, y, z] (ROS orders them x, y, z, w).
"""

from __future__ import annotations

import numpy as np
from shapespace.core.errors import InvalidInputError, UnsupportedFormatError
from shapespace.core.perception.camera import MAX_PIXELS, Intrinsics, intrinsics_from_matrix
from shapespace.core.robot.tf_tree import transform_matrix
from shapespace.core.transforms import matrix_to_quaternion

DEPTH_ENCODINGS = {"16UC1": ("<u2", 0.001), "mono16": ("<u2", 0.001), "32FC1": ("<f4", 1.0)}
MASK_ENCODINGS = {"mono8": "u1", "8UC1": "u1", "16UC1": "<u2", "mono16": "<u2"}
COLOR_ENCODINGS = {"rgb8": (3, (0, 1, 2)), "bgr8": (3, (2, 1, 0)),
                   "rgba8": (4, (0, 1, 2)), "bgra8": (4, (2, 1, 0))}


def stamp_ns(header) -> int:
    """A message header's stamp in integer nanoseconds."""
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _pixels(msg, dtype: str, channels: int, what: str) -> np.ndarray:
    """The ``(H, W)`` or ``(H, W, C)`` array of an Image message (row padding and byte order
    honoured; sizes checked before anything is copied)."""
    h, w = int(msg.height), int(msg.width)
    if h < 1 or w < 1 or h * w > MAX_PIXELS:
        raise InvalidInputError(f"{what}: image size {w}x{h} is out of range")
    dt = np.dtype(dtype)
    if msg.is_bigendian and dt.itemsize > 1:
        dt = dt.newbyteorder(">")
    row = w * channels * dt.itemsize
    step = int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8)
    if step < row or data.size < step * (h - 1) + row:
        raise InvalidInputError(
            f"{what}: {data.size} bytes for a {w}x{h} {msg.encoding} image with step {step}"
        )
    rows = np.lib.stride_tricks.as_strided(data, shape=(h, row), strides=(step, 1))
    out = np.ascontiguousarray(rows).view(dt).reshape(h, w, channels)
    return out[..., 0] if channels == 1 else out


def depth_image(msg) -> np.ndarray:
    """``(H, W)`` float64 metres (NaN invalid) of a ``16UC1``/``mono16``/``32FC1`` Image."""
    enc = str(msg.encoding)
    if enc not in DEPTH_ENCODINGS:
        raise UnsupportedFormatError(
            f"depth encoding {enc!r}: expected one of {', '.join(DEPTH_ENCODINGS)}")
    dtype, scale = DEPTH_ENCODINGS[enc]
    raw = _pixels(msg, dtype, 1, "depth").astype(np.float64) * scale
    raw[~np.isfinite(raw) | (raw <= 0)] = np.nan
    return raw


def mask_image(msg) -> np.ndarray:
    """``(H, W)`` bool (non-zero = object) of a ``mono8``/``8UC1``/``16UC1`` Image."""
    enc = str(msg.encoding)
    if enc not in MASK_ENCODINGS:
        raise UnsupportedFormatError(
            f"mask encoding {enc!r}: expected one of {', '.join(MASK_ENCODINGS)}")
    return _pixels(msg, MASK_ENCODINGS[enc], 1, "mask") != 0


def color_image(msg) -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB of an ``rgb8``/``bgr8``/``rgba8``/``bgra8`` Image."""
    enc = str(msg.encoding)
    if enc not in COLOR_ENCODINGS:
        raise UnsupportedFormatError(
            f"colour encoding {enc!r}: expected one of {', '.join(COLOR_ENCODINGS)}")
    channels, order = COLOR_ENCODINGS[enc]
    return _pixels(msg, "u1", channels, "colour")[..., list(order)]


def camera_info_intrinsics(msg) -> Intrinsics:
    """The pinhole intrinsics of a CameraInfo (``K`` of ROS 1, ``k`` of ROS 2).

    Distortion is not applied: depth images are rectified by the drivers (``D`` of a
    depth camera is zero).
    """
    k = getattr(msg, "k", None)
    if k is None:
        k = getattr(msg, "K", None)
    if k is None:
        raise InvalidInputError("CameraInfo without K")
    if not np.any(np.asarray(k, dtype=float)):
        raise InvalidInputError("CameraInfo with an all-zero K (an uncalibrated camera)")
    return intrinsics_from_matrix(np.asarray(k, dtype=float), int(msg.width), int(msg.height))


def transform_stamped(msg) -> tuple[str, str, int, np.ndarray]:
    """``(parent, child, stamp_ns, T (4, 4))`` of a ``geometry_msgs/TransformStamped``."""
    tr, q = msg.transform.translation, msg.transform.rotation
    quat = np.array([q.w, q.x, q.y, q.z], dtype=float)
    norm = float(np.linalg.norm(quat))
    if not np.isfinite(norm) or norm < 1e-9:
        raise InvalidInputError(
            f"transform {msg.header.frame_id} -> {msg.child_frame_id}: zero quaternion")
    T = transform_matrix((tr.x, tr.y, tr.z), quat / norm)
    return str(msg.header.frame_id), str(msg.child_frame_id), stamp_ns(msg.header), T


# --- encoding the results (ROS 2) ---------------------------------------------------------

def _typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


TYPESTORE = _typestore()
_T = TYPESTORE.types


def _header(stamp: int, frame: str):
    time = _T["builtin_interfaces/msg/Time"](sec=int(stamp // 1_000_000_000),
                                             nanosec=int(stamp % 1_000_000_000))
    return _T["std_msgs/msg/Header"](stamp=time, frame_id=frame)


def _pose(position, quaternion):
    p = np.asarray(position, dtype=float)
    q = np.asarray(quaternion, dtype=float)  # [w, x, y, z]
    return _T["geometry_msgs/msg/Pose"](
        position=_T["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
        orientation=_T["geometry_msgs/msg/Quaternion"](x=q[1], y=q[2], z=q[3], w=q[0]))


def pose_array(stamp: int, frame: str, poses) -> object:
    """A ``geometry_msgs/PoseArray`` of ``poses``: (position (3,), quaternion [w, x, y, z])."""
    return _T["geometry_msgs/msg/PoseArray"](
        header=_header(stamp, frame), poses=[_pose(p, q) for p, q in poses])


def point_cloud2(stamp: int, frame: str, points: np.ndarray,
                 rgb: np.ndarray | None = None) -> object:
    """A ``sensor_msgs/PointCloud2`` of ``points (N, 3)`` metres: float32 x, y, z, unorganised;
    with ``rgb (N, 3)`` uint8 also an ``rgb`` field, PCL's packing (a float32 whose bits are
    ``0x00RRGGBB``), which RViz and Foxglove colour by."""
    pts = np.asarray(points, dtype="<f4").reshape(-1, 3)
    field = _T["sensor_msgs/msg/PointField"]
    names = "xyz" if rgb is None else ("x", "y", "z", "rgb")
    fields = [field(name=n, offset=4 * i, datatype=field.FLOAT32, count=1)
              for i, n in enumerate(names)]
    if rgb is None:
        data = np.ascontiguousarray(pts)
    else:
        c = np.asarray(rgb, dtype=np.uint32).reshape(-1, 3)
        if len(c) != len(pts):
            raise InvalidInputError(f"{len(c)} colours for {len(pts)} points")
        packed = ((c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]).astype("<u4")
        data = np.concatenate([pts.view("<u4"), packed[:, None]], axis=1)
    step = 4 * len(names)
    return _T["sensor_msgs/msg/PointCloud2"](
        header=_header(stamp, frame), height=1, width=len(pts), fields=fields,
        is_bigendian=False, point_step=step, row_step=step * len(pts),
        data=np.ascontiguousarray(data).view(np.uint8).ravel(), is_dense=True)


_SENTINEL = (1.2345678901234567e-300, -2.3456789012345678e-300, 3.4567890123456789e-300)


def triangle_marker_cdr(stamp: int, frame: str, vertices: np.ndarray, faces: np.ndarray,
                        rgba: tuple[float, float, float, float], ns: str = "shapespace",
                        marker_id: int = 0) -> bytes:
    """The CDR bytes of a ``visualization_msgs/Marker`` ``TRIANGLE_LIST`` of a mesh:
    ``vertices (V, 3)`` metres, ``faces (F, 3)`` indices; three points per triangle, one
    colour ``rgba`` (0..1), identity pose, unit scale, kept until replaced (zero lifetime,
    same ``ns``/``id``).

    A mug's mesh is ~10,000 points: as ``rosbags`` message objects that costs ~100 ms a
    frame. So the marker is serialised once with a single sentinel point, and the points
    array (CDR: a uint32 count, then float64 triples 8-aligned) is spliced in from numpy:
    24 bytes a point keep everything after it on the same alignment.
    """
    V = np.asarray(vertices, dtype=float).reshape(-1, 3)
    F = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if F.size and (F.min() < 0 or F.max() >= len(V)):
        raise InvalidInputError("mesh faces index vertices that do not exist")
    if not len(F):
        raise InvalidInputError("a triangle marker needs at least one face")
    point = _T["geometry_msgs/msg/Point"]
    r, g, b, a = (float(v) for v in rgba)
    marker = _T["visualization_msgs/msg/Marker"]
    msg = marker(
        header=_header(stamp, frame), ns=ns, id=int(marker_id), type=marker.TRIANGLE_LIST,
        action=marker.ADD, pose=_pose((0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)),
        scale=_T["geometry_msgs/msg/Vector3"](x=1.0, y=1.0, z=1.0),
        color=_T["std_msgs/msg/ColorRGBA"](r=r, g=g, b=b, a=a),
        lifetime=_T["builtin_interfaces/msg/Duration"](sec=0, nanosec=0), frame_locked=False,
        points=[point(x=_SENTINEL[0], y=_SENTINEL[1], z=_SENTINEL[2])], colors=[],
        texture_resource="", texture=_T["sensor_msgs/msg/CompressedImage"](
            header=_header(stamp, frame), format="", data=np.zeros(0, np.uint8)),
        uv_coordinates=[], text="", mesh_resource="",
        mesh_file=_T["visualization_msgs/msg/MeshFile"](filename="",
                                                        data=np.zeros(0, np.uint8)),
        mesh_use_embedded_materials=False)
    one = bytes(TYPESTORE.serialize_cdr(msg, "visualization_msgs/msg/Marker"))
    at = one.index(np.asarray(_SENTINEL, "<f8").tobytes())
    count = next(c for c in (at - 4, at - 8) if one[c:c + 4] == b"\x01\x00\x00\x00")
    corners = np.ascontiguousarray(V[F.ravel()], dtype="<f8")
    return b"".join([one[:count], np.uint32(len(corners)).astype("<u4").tobytes(),
                     one[count + 4:at], corners.tobytes(), one[at + 24:]])


def string_msg(text: str) -> object:
    """A ``std_msgs/String``."""
    return _T["std_msgs/msg/String"](data=text)


def tf_message(stamp: int, transforms) -> object:
    """A ``tf2_msgs/TFMessage`` of ``transforms``: (parent, child, T (4, 4))."""
    out = []
    for parent, child, T in transforms:
        q = matrix_to_quaternion(np.asarray(T)[:3, :3])
        t = np.asarray(T)[:3, 3]
        out.append(_T["geometry_msgs/msg/TransformStamped"](
            header=_header(stamp, parent), child_frame_id=child,
            transform=_T["geometry_msgs/msg/Transform"](
                translation=_T["geometry_msgs/msg/Vector3"](x=t[0], y=t[1], z=t[2]),
                rotation=_T["geometry_msgs/msg/Quaternion"](x=q[1], y=q[2], z=q[3], w=q[0]))))
    return _T["tf2_msgs/msg/TFMessage"](transforms=out)

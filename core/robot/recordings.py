"""Robot recordings as a stream of depth frames with their camera pose, without a ROS install.

Reads ROS 1 ``.bag`` files, ROS 2 bags (a folder with ``metadata.yaml``, sqlite3 or MCAP
storage, or a bare ``.db3``) and plain ``.mcap`` files with ROS 2 (CDR) messages, through
``rosbags``. The file is read message by message in time order: memory holds the frames
waiting for their partners (bounded), never the recording.

A frame is a depth ``Image`` paired with the ``CameraInfo`` whose header stamp is nearest
(within ``tolerance_s``; else the newest one before it: a camera's intrinsics do not change),
with the optional mask and colour images within ``tolerance_s`` of its stamp, and with the
camera pose in ``base_frame`` chained through ``/tf`` and ``/tf_static`` at its stamp
(:mod:`shapespace.core.robot.tf_tree`). A depth frame waits until the recording's clock has
passed its stamp by ``latency_s`` (partners and transforms recorded after it arrive in that
time), then leaves as a :class:`RecordedFrame` or, when something is missing, a
:class:`SkippedFrame` with the reason.

Bad recordings get a clear error (:class:`~shapespace.core.errors.UnsupportedFormatError`)
naming the message (its number, topic and time) and the file offset where reading stopped.
"""

from __future__ import annotations

import bisect
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from shapespace.core.errors import InvalidInputError, NotFoundError, UnsupportedFormatError
from shapespace.core.perception.camera import Intrinsics
from shapespace.core.robot import messages as m
from shapespace.core.robot.tf_tree import TfTree, frame_name

TF_TOPICS = ("/tf", "/tf_static")
IMAGE = ("sensor_msgs/msg/Image",)
INFO = ("sensor_msgs/msg/CameraInfo",)
TF = ("tf2_msgs/msg/TFMessage",)
MAX_MESSAGE_BYTES = 256 << 20  # 256 MiB: larger than any camera image; a corrupt size field
MAX_PENDING = 256  # depth frames waiting for partners (about 8 s at 30 Hz)
PARTNERS = 64  # recent CameraInfo / mask / colour messages kept for pairing


@dataclass(frozen=True)
class FrameTopics:
    """Which topics make a frame: ``depth`` and ``info`` (CameraInfo) are required, ``mask``
    and ``color`` optional; ``base_frame`` the frame the camera pose is given in (``None``:
    no pose)."""

    depth: str
    info: str
    base_frame: str | None = None
    mask: str | None = None
    color: str | None = None


@dataclass(frozen=True)
class RecordedFrame:
    """One depth frame: ``depth (H, W)`` metres (NaN invalid), its ``intrinsics``, the
    ``camera_pose (4, 4)`` camera → base (or ``None``), the camera's frame id, and the
    optional ``mask (H, W)`` bool and ``color (H, W, 3)`` uint8. ``index`` counts the depth
    messages of the recording from 0; ``stamp_ns`` is the depth header's stamp."""

    index: int
    stamp_ns: int
    depth: np.ndarray
    intrinsics: Intrinsics
    camera_pose: np.ndarray | None
    camera_frame: str
    mask: np.ndarray | None = None
    color: np.ndarray | None = None


@dataclass(frozen=True)
class SkippedFrame:
    """A depth message that could not become a frame, and why."""

    index: int
    stamp_ns: int
    reason: str


def _open(path: Path):
    from rosbags.highlevel import AnyReader

    if not path.exists():
        raise NotFoundError(f"recording {str(path)!r} does not exist")
    if path.is_file() and path.suffix not in (".bag", ".mcap", ".db3"):
        raise UnsupportedFormatError(
            f"recording {path.name!r}: expected a ROS 1 .bag, a ROS 2 bag folder, "
            "a .db3 or an .mcap file")
    try:
        reader = AnyReader([path])
        reader.open()
    except Exception as exc:  # rosbags raises many types (its own, struct, KeyError, ...)
        raise UnsupportedFormatError(
            f"recording {path.name!r} cannot be opened ({type(exc).__name__}: {exc})"
            f"{_diagnose(path)}") from None
    return reader


def _diagnose(path: Path) -> str:
    """Where a recording that does not open is broken: '; ' + a sentence, or ''."""
    files = sorted(path.glob("*.mcap")) + sorted(path.glob("*.bag")) if path.is_dir() else [path]
    for f in files:
        try:
            if f.suffix == ".bag":
                return _diagnose_bag(f)
            if f.suffix == ".mcap":
                return _diagnose_mcap(f)
        except OSError:
            return ""
    return ""


def _diagnose_bag(path: Path) -> str:
    """A ROS 1 bag's index position (its first record's header) against the file's size."""
    size = path.stat().st_size
    with path.open("rb") as f:
        if f.read(13) != b"#ROSBAG V2.0\n":
            return "; it is not a ROS 1 bag (v2.0)"
        head = f.read(4 + 4096)
    fields = head[4: 4 + int.from_bytes(head[:4], "little")]
    i = fields.find(b"index_pos=")
    if i < 0 or i + 18 > len(fields):
        return "; its header at byte offset 13 is damaged"
    index_pos = int.from_bytes(fields[i + 10: i + 18], "little")
    if index_pos == 0:
        return "; it was never closed (no index): `rosbag reindex` rebuilds it"
    if index_pos >= size:
        return (f"; it is truncated: its index at byte offset {index_pos} lies past the end "
                f"of the file ({size} bytes); `rosbag reindex` recovers the complete chunks")
    return f"; the index at byte offset {index_pos} is damaged (`rosbag reindex`)"


def _diagnose_mcap(path: Path) -> str:
    """The first MCAP record that does not read (stream order, chunks not decompressed)."""
    from mcap.exceptions import EndOfFile, McapError
    from mcap.stream_reader import StreamReader

    size = path.stat().st_size
    with path.open("rb") as f:
        reader = StreamReader(f, emit_chunks=True, record_size_limit=MAX_MESSAGE_BYTES)
        count, offset = 0, 0
        try:
            for _ in reader.records:
                count += 1
                offset = f.tell()
        except EndOfFile:
            return (f"; it is truncated: record {count + 1} at byte offset {offset} runs past "
                    f"the end of the file ({size} bytes); `mcap recover` salvages the "
                    "complete records")
        except (McapError, ValueError, KeyError) as exc:
            return (f"; record {count + 1} at byte offset {offset} is corrupt "
                    f"({type(exc).__name__}: {exc})")
    return ""


def verify_crcs(path: Path) -> None:
    """Check an MCAP recording's chunk CRCs in one streaming pass (a chunk at a time in
    memory); ``UnsupportedFormatError`` naming the record and its byte offset when one fails.

    rosbags does not check them, so a chunk damaged on disk would decode into wrong depth
    images without an error. rosbag2's and Foxglove's writers record the CRCs; a chunk written
    without one (CRC 0, as rosbags writes) cannot be checked. Other damage (a truncated file, a
    record that does not parse) is left to the reader, whose errors say where it is."""
    from mcap.exceptions import McapError
    from mcap.stream_reader import CRCValidationError, StreamReader

    files = sorted(path.glob("*.mcap")) if path.is_dir() else [path]
    for f in (f for f in files if f.suffix == ".mcap"):
        with f.open("rb") as fh:
            reader = StreamReader(fh, validate_crcs=True, record_size_limit=MAX_MESSAGE_BYTES)
            count = 0
            try:
                for _ in reader.records:
                    count += 1
            except CRCValidationError as exc:
                raise UnsupportedFormatError(
                    f"recording {f.name!r} is damaged: the chunk before byte offset "
                    f"{fh.tell()} (after record {count}) fails its CRC check ({exc})") from None
            except (McapError, ValueError, KeyError, OSError):
                pass  # not a CRC: the reader reports it, with where
            except Exception as exc:  # zstd / lz4 refuse a damaged compressed chunk
                raise UnsupportedFormatError(
                    f"recording {f.name!r} is damaged: the chunk before byte offset "
                    f"{fh.tell()} (after record {count}) does not decompress "
                    f"({type(exc).__name__}: {exc})") from None


def recording_topics(path: str | Path) -> dict[str, tuple[str, int]]:
    """``{topic: (message type, message count)}`` of a recording."""
    reader = _open(Path(path))
    try:
        return {t: (i.msgtype or "?", int(i.msgcount)) for t, i in sorted(reader.topics.items())}
    finally:
        reader.close()


def _listing(topics: dict) -> str:
    return "; ".join(f"{t} ({i.msgtype})" for t, i in sorted(topics.items())) or "none"


def _check_topics(reader, topics: FrameTopics) -> None:
    have = reader.topics
    wanted = [(topics.depth, IMAGE, "--depth-topic"), (topics.info, INFO, "--info-topic"),
              (topics.mask, IMAGE, "--mask-topic"), (topics.color, IMAGE, "--color-topic")]
    for name, types, option in wanted:
        if name is None:
            continue
        if name not in have:
            raise InvalidInputError(
                f"the recording has no topic {name!r} ({option}); its topics: {_listing(have)}")
        if have[name].msgtype not in types:
            raise InvalidInputError(
                f"topic {name!r} ({option}) holds {have[name].msgtype}, not {types[0]}")
    if topics.base_frame is not None and not any(t in have for t in TF_TOPICS):
        raise InvalidInputError(
            f"base frame {topics.base_frame!r} needs /tf or /tf_static, which the recording "
            f"lacks; its topics: {_listing(have)}")


def _offset(reader) -> str:
    """Where the reader stands in its file, for error messages (best effort)."""
    for r in getattr(reader, "readers", ()):
        for obj in (r, getattr(r, "storage", None)):
            bio = getattr(obj, "bio", None)
            if bio is not None and not getattr(bio, "closed", True):
                try:
                    return f"byte offset {bio.tell()}"
                except (OSError, ValueError):
                    pass
    return "offset unknown"


def _nearest(buf: deque, stamp: int, tolerance: int):
    """The buffered ``(stamp, value)`` nearest ``stamp`` within ``tolerance``, else None."""
    best = min(buf, key=lambda sv: abs(sv[0] - stamp), default=None)
    return best if best is not None and abs(best[0] - stamp) <= tolerance else None


class _Pairing:
    """The waiting depth messages and the recent partners, turned into frames."""

    def __init__(self, topics: FrameTopics, tolerance_ns: int, tf: TfTree) -> None:
        self.topics, self.tolerance, self.tf = topics, tolerance_ns, tf
        self.info: deque = deque(maxlen=PARTNERS)
        self.mask: deque = deque(maxlen=PARTNERS)
        self.color: deque = deque(maxlen=PARTNERS)

    def info_for(self, stamp: int) -> Intrinsics | None:
        near = _nearest(self.info, stamp, self.tolerance)
        if near is not None:
            return near[1]
        stamps = [s for s, _ in self.info]
        i = bisect.bisect_right(stamps, stamp)
        return self.info[i - 1][1] if i else (self.info[0][1] if self.info else None)

    def frame(self, index: int, stamp: int, msg) -> RecordedFrame | SkippedFrame:
        t = self.topics
        try:
            intr = self.info_for(stamp)
            if intr is None:
                return SkippedFrame(index, stamp, f"no CameraInfo on {t.info} before it")
            depth = m.depth_image(msg)
            intr = intr.with_size(depth.shape[1], depth.shape[0])
            mask = color = None
            if t.mask is not None:
                near = _nearest(self.mask, stamp, self.tolerance)
                if near is None:
                    return SkippedFrame(index, stamp, f"no mask on {t.mask} within "
                                        f"{self.tolerance * 1e-6:.0f} ms of its stamp")
                mask = m.mask_image(near[1])
                if mask.shape != depth.shape:
                    return SkippedFrame(index, stamp, f"mask {mask.shape} and depth "
                                        f"{depth.shape} differ in size")
            if t.color is not None:
                near = _nearest(self.color, stamp, self.tolerance)
                color = None if near is None else m.color_image(near[1])
            camera = frame_name(msg.header.frame_id)
            pose = None
            if t.base_frame is not None:
                pose = self.tf.lookup(t.base_frame, camera, stamp)
        except (InvalidInputError, UnsupportedFormatError) as exc:
            return SkippedFrame(index, stamp, str(exc))
        return RecordedFrame(index, stamp, depth, intr, pose, camera, mask, color)


def read_frames(path: str | Path, topics: FrameTopics, *, every: int = 1,
                start_s: float | None = None, end_s: float | None = None,
                tolerance_s: float = 0.02, latency_s: float = 0.5, verify: bool = True,
                ) -> Iterator[RecordedFrame | SkippedFrame]:
    """The recording's depth frames in order (every ``every``-th depth message, between
    ``start_s`` and ``end_s`` seconds after the recording's start), as frames or skips.

    ``InvalidInputError`` before anything is read when a topic is missing (the message lists
    the recording's topics); ``UnsupportedFormatError`` naming the message and offset when
    the file is broken part-way (frames before it have been yielded). ``verify``: an MCAP's
    chunk checksums are checked over the whole file first (``verify_crcs``); ``False`` skips
    that for a file already checked (a replay of the same recording).
    """
    if every < 1:
        raise InvalidInputError("every must be at least 1")
    if tolerance_s < 0 or latency_s < 0:
        raise InvalidInputError("tolerance and latency must be >= 0 seconds")
    path = Path(path)
    reader = _open(path)
    try:
        _check_topics(reader, topics)
        if verify:
            verify_crcs(path)  # before any frame: damage inside a chunk reads without an error
        t0 = int(reader.start_time)
        start = None if start_s is None else t0 + int(start_s * 1e9)
        end = None if end_s is None else t0 + int(end_s * 1e9)
        tolerance = int(tolerance_s * 1e9)
        tf = TfTree(tolerance_ns=tolerance)
        pairing = _Pairing(topics, tolerance, tf)
        wait = max(int(latency_s * 1e9), tolerance)
        names = {topics.depth, topics.info, topics.mask, topics.color, *TF_TOPICS} - {None}
        conns = [c for c in reader.connections if c.topic in names]
        pending: deque = deque()
        depth_index = -1
        count = 0
        stream = reader.messages(connections=conns)
        while True:
            try:
                item = next(stream, None)
            except Exception as exc:  # a broken chunk, record or index in the file
                raise UnsupportedFormatError(
                    f"recording {path.name!r} is broken after message {count} "
                    f"({_offset(reader)}): {type(exc).__name__}: {exc}") from None
            if item is None:
                break
            conn, log_time, raw = item
            count += 1
            if end is not None and log_time > end + wait:
                break
            where = (f"message {count} on {conn.topic} at t = "
                     f"{(log_time - t0) * 1e-9:.3f} s ({_offset(reader)})")
            if len(raw) > MAX_MESSAGE_BYTES:
                raise UnsupportedFormatError(
                    f"recording {path.name!r}: {where} is {len(raw)} bytes, over "
                    f"{MAX_MESSAGE_BYTES >> 20} MiB")
            if conn.topic == topics.depth:
                depth_index += 1
                if depth_index % every:
                    continue
            if (start is not None and log_time < start - wait
                    and conn.topic in (topics.depth, topics.mask, topics.color)):
                continue  # images long before --start: not even decoded
            try:
                msg = reader.deserialize(raw, conn.msgtype)
                _feed(conn.topic, msg, topics, pairing, tf, pending, depth_index, start, end)
            except (InvalidInputError, UnsupportedFormatError) as exc:
                if conn.topic == topics.depth:
                    yield SkippedFrame(depth_index, log_time, f"{where}: {exc}")
                    continue
                raise InvalidInputError(f"recording {path.name!r}: {where}: {exc}") from None
            except Exception as exc:  # a message that does not deserialise (struct, KeyError)
                raise UnsupportedFormatError(
                    f"recording {path.name!r}: {where} cannot be decoded "
                    f"({type(exc).__name__}: {exc})") from None
            while pending and (log_time - pending[0][1] > wait or len(pending) > MAX_PENDING):
                yield pairing.frame(*pending.popleft())
        while pending:
            yield pairing.frame(*pending.popleft())
    finally:
        reader.close()


def _feed(topic, msg, topics, pairing, tf, pending, depth_index, start, end) -> None:
    """One deserialised message into the tf tree, the partner buffers or the queue."""
    if topic in TF_TOPICS:
        for ts in msg.transforms:
            parent, child, stamp, T = m.transform_stamped(ts)
            tf.add(parent, child, stamp, T, static=topic == "/tf_static")
        return
    stamp = m.stamp_ns(msg.header)
    if topic == topics.depth:
        if (start is None or stamp >= start) and (end is None or stamp <= end):
            pending.append((depth_index, stamp, msg))
    elif topic == topics.info:
        pairing.info.append((stamp, m.camera_info_intrinsics(msg)))
    elif topic == topics.mask:
        pairing.mask.append((stamp, msg))
    elif topic == topics.color:
        pairing.color.append((stamp, msg))


def depth_message_count(path: str | Path, topic: str) -> int:
    """How many messages ``topic`` has (0 when it is missing), from the recording's index."""
    return recording_topics(path).get(topic, ("", 0))[1]

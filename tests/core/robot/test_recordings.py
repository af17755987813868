"""Recordings read without ROS: ROS 1 .bag, ROS 2 bags (sqlite3, MCAP) and a bare .mcap give
the same frames, camera poses equal to the ones the frames were rendered from (through a tf
tree with a moving edge), masks paired by stamp; broken files get clear errors."""

from __future__ import annotations

import dataclasses
import shutil

import numpy as np
import pytest
from _robot_bags import TOPICS as POSED
from _robot_bags import rewrite_with_crcs, scene, write_ros1_bag, write_ros2_bag
from shapespace.core.errors import InvalidInputError, UnsupportedFormatError
from shapespace.core.robot import recordings
from shapespace.core.robot.recordings import FrameTopics, SkippedFrame, read_frames

TOPICS = dataclasses.replace(POSED, mask="/camera/mask")


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("bags")
    from shapespace.core.perception.camera import make_intrinsics

    small = make_intrinsics(131.25, 131.25, 79.5, 59.5, 160, 120)  # quick to render
    sc = scene(3, intrinsics=small)
    out = {
        "ros1": write_ros1_bag(tmp / "r1.bag", sc, with_mask=True),
        "sqlite3": write_ros2_bag(tmp / "sq", sc, with_mask=True),
        "mcap": write_ros2_bag(tmp / "mc", sc, "mcap", with_mask=True),
    }
    bare = tmp / "bare.mcap"  # a plain MCAP file (as Foxglove or rosbag2 record one)
    shutil.copy(next((tmp / "mc").glob("*.mcap")), bare)
    out["bare"] = bare
    return sc, out


@pytest.mark.parametrize("kind", ["ros1", "sqlite3", "mcap", "bare"])
def test_frames_with_poses_and_masks(bags, kind):
    sc, paths = bags
    frames = list(read_frames(paths[kind], TOPICS))
    assert [f.index for f in frames] == [0, 1, 2]
    for f in frames:
        assert not isinstance(f, SkippedFrame), f.reason
        assert f.stamp_ns == sc.stamps[f.index] and f.camera_frame == "camera_depth_optical_frame"
        assert np.allclose(f.camera_pose, sc.poses[f.index], atol=1e-9)
        truth = sc.depths[f.index]
        assert np.array_equal(np.isnan(f.depth), np.isnan(truth))
        assert np.allclose(f.depth[~np.isnan(truth)], truth[~np.isnan(truth)], atol=1e-6)
        assert np.array_equal(f.mask, sc.masks[f.index])
        assert (f.intrinsics.fx, f.intrinsics.width) == (131.25, 160)


def test_every_start_end(bags):
    _, paths = bags
    assert [f.index for f in read_frames(paths["sqlite3"], TOPICS, every=2)] == [0, 2]
    got = read_frames(paths["sqlite3"], TOPICS, start_s=0.05, end_s=0.15)
    assert [f.index for f in got] == [1]


def test_missing_topic_lists_the_topics(bags):
    _, paths = bags
    bad = FrameTopics("/depth", "/camera/depth/camera_info", "base_link")
    with pytest.raises(InvalidInputError, match=r"no topic '/depth'.*/camera/depth/image_rect"):
        next(read_frames(paths["ros1"], bad))


def test_unknown_base_frame_skips_with_the_frames_it_has(bags):
    _, paths = bags
    frames = list(read_frames(paths["mcap"], FrameTopics(TOPICS.depth, TOPICS.info, "world")))
    assert all(isinstance(f, SkippedFrame) and "'world'" in f.reason and "arm_mount" in f.reason
               for f in frames) and len(frames) == 3


def test_truncated_and_corrupt_files(bags, tmp_path):
    _, paths = bags
    data = paths["ros1"].read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(UnsupportedFormatError,
                       match=rf"cut.bag.*truncated: its index at byte offset \d+ lies past "
                       rf"the end of the file \({len(data) // 2} bytes\)"):
        list(read_frames(cut, TOPICS))
    mc = paths["bare"].read_bytes()
    for name, blob, what in (
            ("cut.mcap", mc[: len(mc) // 2], r"truncated: record \d+ at byte offset \d+ runs"),
            ("junk.mcap", mc[:64] + bytes(range(256)) * 64 + mc[-200:],
             r"record \d+ at byte offset \d+ is corrupt")):
        (tmp_path / name).write_bytes(blob)
        with pytest.raises(UnsupportedFormatError, match=name + ".*" + what):
            list(read_frames(tmp_path / name, TOPICS))
    (tmp_path / "x.txt").write_text("hello")
    with pytest.raises(UnsupportedFormatError, match="expected a ROS 1"):
        list(read_frames(tmp_path / "x.txt", TOPICS))


def test_a_broken_chunk_mid_file_names_the_message_and_offset(bags, tmp_path):
    """Frames before the damage come out; then the error says after which message and at
    which byte offset reading stopped."""
    sc, _ = bags
    bag = write_ros1_bag(tmp_path / "z.bag", sc, lz4_chunks=50_000)
    data = bytearray(bag.read_bytes())
    i = int(len(data) * 0.7)
    data[i: i + 200] = bytes(200)
    bag.write_bytes(bytes(data))
    got = []
    with pytest.raises(UnsupportedFormatError,
                       match=r"z.bag' is broken after message \d+ \(byte offset \d+\)"):
        got.extend(read_frames(bag, POSED))
    assert len(got) < 3


@pytest.mark.parametrize("compression, fault", [("none", "fails its CRC check"),
                                                 ("zstd", "does not decompress")])
def test_damage_inside_an_mcap_chunk_is_refused_before_any_frame(bags, tmp_path, compression,
                                                                 fault):
    """Zeroed bytes inside a chunk (a disk or copy fault) still parse when the chunk is not
    compressed: without the CRC check they would come out as a wrong depth image. With the
    CRCs recorded (as rosbag2 and Foxglove write them) the recording is refused before its
    first frame, naming the offset; a compressed chunk that no longer decompresses likewise."""
    _, paths = bags
    good = rewrite_with_crcs(paths["bare"], tmp_path / "crc.mcap", compression)
    frames = list(read_frames(good, TOPICS))  # intact: the same frames as the original
    assert [f.index for f in frames] == [0, 1, 2]
    for a, b in zip(frames, read_frames(paths["bare"], TOPICS), strict=True):
        np.testing.assert_array_equal(a.depth, b.depth)  # NaN where b is NaN, equal elsewhere
    data = bytearray(good.read_bytes())
    i = int(len(data) * 0.6)  # inside an image's bytes, well inside a chunk
    data[i: i + 200] = bytes(200)
    bad = tmp_path / "damaged.mcap"
    bad.write_bytes(bytes(data))
    got = []
    with pytest.raises(UnsupportedFormatError,
                       match=r"damaged.mcap' is damaged: the chunk before byte offset \d+ "
                       r"\(after record \d+\) " + fault):
        got.extend(read_frames(bad, TOPICS))
    assert got == []
    # verify=False (a replay of a recording already checked): no whole-file pass first;
    # only the reader's own error when it reaches the damaged chunk
    with pytest.raises(UnsupportedFormatError, match="is broken after message"):
        list(read_frames(bad, TOPICS, verify=False))


def test_enormous_message_is_refused_by_its_size(bags, monkeypatch):
    """A message over the size bound is an error naming it and its offset (the bound is
    lowered here instead of writing 256 MiB)."""
    _, paths = bags
    monkeypatch.setattr(recordings, "MAX_MESSAGE_BYTES", 10_000)
    with pytest.raises(UnsupportedFormatError, match=r"message \d+ on /camera/.*offset"):
        list(read_frames(paths["ros1"], TOPICS))


def test_broken_image_is_a_skipped_frame(tmp_path):
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    hdr = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=0),
                                   frame_id="cam")
    img = T["sensor_msgs/msg/Image"](header=hdr, height=100000, width=100000,
                                     encoding="16UC1", is_bigendian=0, step=200000,
                                     data=np.zeros(8, np.uint8))
    info = T["sensor_msgs/msg/CameraInfo"](
        header=hdr, height=0, width=0, distortion_model="", d=np.zeros(0),
        k=np.array([500.0, 0, 320, 0, 500, 240, 0, 0, 1]), r=np.eye(3).ravel(),
        p=np.zeros(12), binning_x=0, binning_y=0, roi=T["sensor_msgs/msg/RegionOfInterest"](
            x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))
    with Writer(tmp_path / "b", version=9) as w:
        c = w.add_connection("/i", "sensor_msgs/msg/CameraInfo", typestore=ts)
        w.write(c, 1_000_000_000, ts.serialize_cdr(info, "sensor_msgs/msg/CameraInfo"))
        c = w.add_connection("/d", "sensor_msgs/msg/Image", typestore=ts)
        w.write(c, 1_000_000_001, ts.serialize_cdr(img, "sensor_msgs/msg/Image"))
    with pytest.raises(InvalidInputError, match="no topic '/x'"):
        list(read_frames(tmp_path / "b", FrameTopics("/d", "/x")))
    (frame,) = read_frames(tmp_path / "b", FrameTopics("/d", "/i"))
    assert isinstance(frame, SkippedFrame) and "100000x100000 is out of range" in frame.reason


def test_memory_stays_bounded_however_long_the_recording(tmp_path):
    """Reading 60 frames needs no more memory than reading 12 (frames leave as they come)."""
    import tracemalloc

    from _robot_bags import PERIOD, T0
    from shapespace.core.perception.camera import make_intrinsics

    base = scene(1, intrinsics=make_intrinsics(262.5, 262.5, 159.5, 119.5, 320, 240))
    peaks = []
    for n in (12, 60):
        sc = dataclasses.replace(base, stamps=[T0 + i * PERIOD for i in range(n)],
                                 poses=base.poses * n, depths=base.depths * n,
                                 masks=base.masks * n)
        bag = write_ros2_bag(tmp_path / f"b{n}", sc)
        tracemalloc.start()
        count = sum(1 for _ in read_frames(bag, POSED))
        peaks.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
        assert count == n
    frame_bytes = 320 * 240 * 8
    assert peaks[1] < peaks[0] + 4 * frame_bytes, peaks
    assert peaks[1] < 20 * frame_bytes, peaks  # a few frames in flight, not 60


def test_colour_is_paired_within_the_tolerance(tmp_path):
    """Colour 5 ms after the depth stamp: paired at 20 ms tolerance (BGR → RGB), not at 2."""
    from shapespace.core.perception.camera import make_intrinsics

    sc = scene(1, intrinsics=make_intrinsics(60, 60, 39.5, 29.5, 80, 60))
    bag = write_ros2_bag(tmp_path / "c", sc, with_color=True)
    topics = dataclasses.replace(POSED, color="/camera/color")
    (f,) = read_frames(bag, topics)
    assert f.color.shape == (60, 80, 3)
    assert (f.color[sc.masks[0]] == [0, 0, 200]).all()
    assert (f.color[~sc.masks[0]] == [90, 90, 90]).all()
    (f,) = read_frames(bag, topics, tolerance_s=0.002)
    assert f.color is None

"""``shapespace track`` end to end (the real CLI in a subprocess) on a ROS 2 and a ROS 1 bag:
one result per frame in the MCAP, the grasps in the base frame equal to ``shapespace
complete --depth --camera-pose`` on the same frame, near the instance's true grasps; the
file reads back with a second reader (rosbags); a bag without the topics gets the topics
it has and leaves no output."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from _robot_bags import scene, write_ros1_bag, write_ros2_bag
from shapespace.core.perception import depth_sim
from shapespace.core.transforms import quaternion_to_matrix

ARGS = ["--depth-topic", "/camera/depth/image_rect", "--info-topic",
        "/camera/depth/camera_info", "--base-frame", "base_link", "--no-progress"]


def _cli(*argv):
    return subprocess.run([sys.executable, "-m", "shapespace.app.cli", *argv],
                          capture_output=True, text=True, timeout=300)


def _read_results(path):
    """{topic: [(log_time, message)]} through the mcap reader and rosbags' CDR decoder."""
    from mcap.reader import make_reader
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    out: dict = {}
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        assert reader.get_header().profile == "ros2"
        for schema, channel, message in reader.iter_messages():
            assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            out.setdefault(channel.topic, []).append(
                (message.log_time, ts.deserialize_cdr(message.data, schema.name)))
    return out


@pytest.fixture(scope="module")
def tracked(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("track")
    sc = scene(3)
    runs = {}
    for name, bag in (("ros2", write_ros2_bag(tmp / "r2", sc)),
                      ("ros1", write_ros1_bag(tmp / "r1.bag", sc))):
        out = tmp / f"{name}.mcap"
        proc = _cli("track", "mug", str(bag), *ARGS, "--out", str(out))
        assert proc.returncode == 0, proc.stderr
        assert "3 frames fitted, 0 skipped" in proc.stdout
        runs[name] = _read_results(out)
    return tmp, sc, runs


@pytest.mark.slow
@pytest.mark.parametrize("name", ["ros2", "ros1"])
def test_one_result_per_frame_near_the_true_grasps(tracked, name):
    _, sc, runs = tracked
    res = runs[name]
    assert [t for t, _ in res["/shapespace/grasps"]] == sc.stamps
    assert len(res["/shapespace/completed"]) == len(res["/shapespace/verdict"]) == 3
    for (_, poses), (_, verdict), (_, cloud) in zip(
            res["/shapespace/grasps"], res["/shapespace/verdict"],
            res["/shapespace/completed"], strict=True):
        v = json.loads(verdict.data)
        assert poses.header.frame_id == cloud.header.frame_id == "base_link"
        assert len(v["poses"]) == len(poses.poses) and "suspect" in v
        handle = v["poses"].index("handle/grasp")
        p = poses.poses[handle].position
        true = next(q for q in sc.truth["handle"].poses if q.name == "grasp")
        expected = sc.obj_to_world[:3, :3] @ true.position + sc.obj_to_world[:3, 3]
        assert np.linalg.norm([p.x - expected[0], p.y - expected[1], p.z - expected[2]]) < 0.02
        pts = np.frombuffer(cloud.data.tobytes(), "<f4").reshape(-1, 3)
        assert cloud.width == len(pts) > 100
        assert abs(np.median(pts[:, 2]) - 0.05) < 0.05  # the mug stands on the table (z=0)
    (_, tfm), *_ = res["/tf"]
    assert tfm.transforms[0].child_frame_id == "camera_depth_optical_frame"


@pytest.mark.slow
def test_grasps_equal_complete_on_the_same_frame(tracked):
    tmp, sc, runs = tracked
    i = 1
    (tmp / "d.png").write_bytes(depth_sim.depth_png(sc.depths[i]))
    intr = sc.intrinsics
    (tmp / "cam.json").write_text(json.dumps(
        {"width": intr.width, "height": intr.height, "k": intr.matrix.ravel().tolist()}))
    (tmp / "pose.json").write_text(json.dumps({"matrix": sc.poses[i].tolist()}))
    proc = _cli("complete", "mug", "--depth", str(tmp / "d.png"), "--intrinsics",
                str(tmp / "cam.json"), "--camera-pose", str(tmp / "pose.json"), "--json")
    assert proc.returncode == 0, proc.stderr
    want = [p for g in json.loads(proc.stdout)["base"]["grasps"] for p in g["poses"]]
    _, got = runs["ros2"]["/shapespace/grasps"][i]
    assert len(got.poses) == len(want)
    for g, w in zip(got.poses, want, strict=True):
        o = g.orientation
        assert np.allclose([g.position.x, g.position.y, g.position.z], w["position"], atol=1e-6)
        R = quaternion_to_matrix(np.array([o.w, o.x, o.y, o.z]))
        assert np.allclose(R, quaternion_to_matrix(np.asarray(w["quaternion"])), atol=1e-6)


@pytest.mark.slow
def test_rosbags_reads_the_result_back(tracked):
    from rosbags.highlevel import AnyReader

    tmp, _, _ = tracked
    with AnyReader([tmp / "ros2.mcap"]) as reader:
        counts = {t: i.msgcount for t, i in reader.topics.items()}
        assert counts == {"/shapespace/grasps": 3, "/shapespace/completed": 3,
                          "/shapespace/verdict": 3, "/tf": 3}


def test_missing_topics_are_listed_and_nothing_is_written(tmp_path):
    from shapespace.core.perception.camera import make_intrinsics

    bag = write_ros2_bag(tmp_path / "b", scene(1, intrinsics=make_intrinsics(
        60, 60, 39.5, 29.5, 80, 60)))
    out = tmp_path / "o.mcap"
    proc = _cli("track", "mug", str(bag), "--depth-topic", "/depth", "--info-topic",
                "/camera/depth/camera_info", "--base-frame", "base_link", "--out", str(out))
    assert proc.returncode == 2
    assert "no topic '/depth'" in proc.stderr and "/camera/depth/image_rect" in proc.stderr
    assert list(tmp_path.iterdir()) == [bag]


def test_frames_without_a_pose_are_skipped_and_reported(tmp_path):
    from shapespace.core.perception.camera import make_intrinsics

    bag = write_ros2_bag(tmp_path / "b", scene(2, intrinsics=make_intrinsics(
        60, 60, 39.5, 29.5, 80, 60)))
    out = tmp_path / "o.mcap"
    proc = _cli("track", "mug", str(bag), *ARGS[:-3], "--base-frame", "world",
                "--out", str(out), "--no-progress")
    assert proc.returncode == 1  # nothing fitted: a run to look at, not a success
    assert proc.stderr.count("skipped") == 2 and "'world'" in proc.stderr
    assert "0 frames fitted, 2 skipped" in proc.stdout
    verdicts = [json.loads(m.data) for _, m in _read_results(out)["/shapespace/verdict"]]
    assert [v["index"] for v in verdicts] == [0, 1] and "'world'" in verdicts[0]["skipped"]


def test_realsense_without_camera_or_package_says_so(tmp_path):
    (tmp_path / "pose.json").write_text(json.dumps({"matrix": np.eye(4).tolist()}))
    out = tmp_path / "o.mcap"
    proc = _cli("track", "mug", "--realsense", "3", "--camera-pose",
                str(tmp_path / "pose.json"), "--base-frame", "base_link", "--out", str(out))
    assert proc.returncode == 2
    assert "pyrealsense2" in proc.stderr or "no RealSense camera" in proc.stderr
    assert not out.exists()
    proc = _cli("track", "mug", "--base-frame", "base_link", "--out", str(out))
    assert proc.returncode == 2 and "--depth-topic" in proc.stderr


@pytest.mark.slow
def test_foxglove_decoder_reads_the_result(tracked):
    """Foxglove's own ROS 2 decoder (mcap-ros2-support, a peer of rosbags) parses the
    schemas and messages: the same grasp positions as rosbags decoded."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    tmp, _, runs = tracked
    with open(tmp / "ros2.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        grasps = [d for _, c, _, d in reader.iter_decoded_messages(topics=["/shapespace/grasps"])]
    assert len(grasps) == 3
    for peer, (_, ours) in zip(grasps, runs["ros2"]["/shapespace/grasps"], strict=True):
        assert peer.header.frame_id == "base_link"
        assert [(p.position.x, p.orientation.w) for p in peer.poses] == [
            (p.position.x, p.orientation.w) for p in ours.poses]

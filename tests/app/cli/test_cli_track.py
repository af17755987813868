"""``shapespace track`` end to end (the real CLI in a subprocess) on a ROS 2 and a ROS 1 bag:
one result per frame in the MCAP, the grasps in the base frame equal to ``shapespace
complete --depth --camera-pose`` on the same frame, near the instance's true grasps; the
file reads back with a second reader (rosbags); a bag without the topics gets the topics
it has and leaves no output. The mesh marker decodes with Foxglove's own decoder and lies on
the completed shape; the observed cloud takes the colour image's colours; ``--out DIR/``
is a ROS 2 bag folder that rosbags' rosbag2 reader opens through its metadata.yaml;
``--warm`` agrees with the cold run."""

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
    ros2 = write_ros2_bag(tmp / "r2", sc, with_color=True)
    for name, bag, out, extra in (
            ("ros2", ros2, tmp / "ros2.mcap", ["--color-topic", "/camera/color"]),
            ("ros1", write_ros1_bag(tmp / "r1.bag", sc), tmp / "ros1bag", []),
            ("warm", ros2, tmp / "warm.mcap", ["--warm"])):
        target = str(out) if out.suffix == ".mcap" else f"{out}/"  # DIR/: a ROS 2 bag
        proc = _cli("track", "mug", str(bag), *ARGS, "--out", target, *extra)
        assert proc.returncode == 0, proc.stderr
        assert "3 frames fitted" in proc.stdout and ", 0 skipped" in proc.stdout
        runs[name] = _read_results(out / "ros1bag_0.mcap" if name == "ros1" else out)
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
                          "/shapespace/mesh": 3, "/shapespace/observed": 3,
                          "/shapespace/verdict": 3, "/tf": 3}


@pytest.mark.slow
def test_the_bag_folder_opens_as_a_ros2_bag(tracked):
    """``--out DIR/``: rosbags' rosbag2 Reader (the metadata.yaml path, as ``ros2 bag
    play DIR`` takes it) lists every topic with its type and count, CDR, and its messages
    are those of the MCAP inside; the metadata's times span the frames."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    tmp, sc, runs = tracked
    folder = tmp / "ros1bag"
    assert sorted(p.name for p in folder.iterdir()) == ["metadata.yaml", "ros1bag_0.mcap"]
    ts = get_typestore(Stores.ROS2_HUMBLE)
    with Reader(folder) as reader:
        assert reader.message_count == 18 and reader.start_time == sc.stamps[0]
        assert reader.end_time == sc.stamps[-1] + 1  # rosbags' end is exclusive
        types = {c.topic: (c.msgtype, c.msgcount, c.ext.serialization_format)
                 for c in reader.connections}
        assert types["/shapespace/mesh"] == ("visualization_msgs/msg/Marker", 3, "cdr")
        assert types["/tf"] == ("tf2_msgs/msg/TFMessage", 3, "cdr")
        assert len(types) == 6
        poses = [ts.deserialize_cdr(raw, c.msgtype) for c, _, raw in reader.messages()
                 if c.topic == "/shapespace/grasps"]
    ours = [m for _, m in runs["ros1"]["/shapespace/grasps"]]
    assert [p.poses[0].position.x for p in poses] == [p.poses[0].position.x for p in ours]


def test_an_existing_bag_folder_is_refused(tmp_path):
    (tmp_path / "out").mkdir()
    proc = _cli("track", "mug", str(tmp_path / "b"), *ARGS, "--out", f"{tmp_path / 'out'}/")
    assert proc.returncode == 2 and "exists" in proc.stderr
    proc = _cli("track", "mug", str(tmp_path / "b"), *ARGS, "--out", str(tmp_path / "o.txt"))
    assert proc.returncode == 2 and "folder ending in /" in proc.stderr


@pytest.mark.slow
def test_mesh_marker_is_the_completed_mesh(tracked):
    """Foxglove's decoder reads a TRIANGLE_LIST marker per frame in the base frame, whose
    triangles lie on the completed shape (each corner within 1 cm of the completed cloud,
    most much closer) and near the true mug (standing on the table, z from 0)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from scipy.spatial import cKDTree

    tmp, _, runs = tracked
    with open(tmp / "ros2.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        markers = [d for _, _, _, d in reader.iter_decoded_messages(topics=["/shapespace/mesh"])]
    assert len(markers) == 3
    for marker, (_, cloud) in zip(markers, runs["ros2"]["/shapespace/completed"], strict=True):
        assert marker.type == 11 and marker.action == 0 and marker.header.frame_id == "base_link"
        assert marker.scale.x == marker.pose.orientation.w == 1.0 and marker.color.a > 0.5
        corners = np.array([[p.x, p.y, p.z] for p in marker.points])
        assert len(corners) % 3 == 0 and len(corners) > 3000
        pts = np.frombuffer(cloud.data.tobytes(), "<f4").reshape(-1, 3)
        d = cKDTree(pts).query(corners)[0]
        assert d.max() < 0.01 and np.median(d) < 0.004
        assert -0.01 < corners[:, 2].min() < 0.01  # the mug's foot on the table


@pytest.mark.slow
def test_observed_cloud_takes_the_colour_image(tracked):
    """With ``--color-topic`` the observed points carry the colour image's pixels (the bag
    paints the rendered object blue, the rest grey): nearly all are the object's blue."""
    _, _, runs = tracked
    for _, cloud in runs["ros2"]["/shapespace/observed"]:
        assert [f.name for f in cloud.fields] == ["x", "y", "z", "rgb"]
        assert cloud.point_step == 16 and cloud.header.frame_id == "base_link"
        raw = np.frombuffer(cloud.data.tobytes(), "<u4").reshape(-1, 4)
        rgb = np.stack([(raw[:, 3] >> 16) & 255, (raw[:, 3] >> 8) & 255, raw[:, 3] & 255], 1)
        blue = np.all(rgb == [0, 0, 200], axis=1).mean()
        assert len(raw) > 100 and blue > 0.9
    _, plain = runs["ros1"]["/shapespace/observed"][0]  # no colour topic: x, y, z only
    assert [f.name for f in plain.fields] == ["x", "y", "z"]


@pytest.mark.slow
def test_warm_run_agrees_with_the_cold_one(tracked):
    _, _, runs = tracked
    for (_, c), (_, w) in zip(runs["ros2"]["/shapespace/grasps"],
                              runs["warm"]["/shapespace/grasps"], strict=True):
        a = np.array([[p.position.x, p.position.y, p.position.z] for p in c.poses])
        b = np.array([[p.position.x, p.position.y, p.position.z] for p in w.poses])
        assert np.abs(a - b).max() < 0.005
    verdicts = [(json.loads(c.data), json.loads(w.data)) for (_, c), (_, w) in zip(
        runs["ros2"]["/shapespace/verdict"], runs["warm"]["/shapespace/verdict"], strict=True)]
    assert [c["suspect"] for c, _ in verdicts] == [w["suspect"] for _, w in verdicts]
    assert [w["start"].split(" ")[0] for _, w in verdicts][0] == "cold"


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

"""The result MCAP: messages that read back with an independent reader, and atomic files."""

from __future__ import annotations

import json

import numpy as np
import pytest
from shapespace.core.data.grasps import Grasp, Pose
from shapespace.core.robot.results import FrameResult, ResultWriter


def _result(index=0):
    pose = Pose("grasp", np.array([0.1, 0.2, 0.3]), np.array([0.0, 1.0, 0.0, 0.0]))
    return FrameResult(index, 1_500_000_000 + index, "base_link", "cam", np.eye(4),
                       (Grasp("handle", (pose,)),), np.array([[0.0, 0.0, 0.5], [1, 2, 3]]),
                       False, (), 0.9, 0.1)


def test_messages_read_back(tmp_path):
    from mcap.reader import make_reader
    from rosbags.typesys import Stores, get_typestore

    path = tmp_path / "r.mcap"
    with ResultWriter(path, {"model": "mug"}) as w:
        w.write(_result())
        w.skip(1, 1_600_000_000, "no mask")
    ts = get_typestore(Stores.ROS2_HUMBLE)
    with open(path, "rb") as f:
        msgs = [(c.topic, ts.deserialize_cdr(m.data, s.name))
                for s, c, m in make_reader(f).iter_messages()]
    by = {}
    for topic, msg in msgs:
        by.setdefault(topic, []).append(msg)
    (pa,) = by["/shapespace/grasps"]
    q = pa.poses[0].orientation
    assert (pa.poses[0].position.x, q.w, q.x) == (0.1, 0.0, 1.0)  # [w, x, y, z] -> ROS x y z w
    (pc,) = by["/shapespace/completed"]
    assert np.array_equal(np.frombuffer(pc.data.tobytes(), "<f4").reshape(-1, 3),
                          np.array([[0, 0, 0.5], [1, 2, 3]], "f4"))
    verdicts = [json.loads(v.data) for v in by["/shapespace/verdict"]]
    assert verdicts[0]["poses"] == ["handle/grasp"] and verdicts[1]["skipped"] == "no mask"


def test_a_failed_run_leaves_nothing(tmp_path):
    path = tmp_path / "r.mcap"
    with pytest.raises(RuntimeError), ResultWriter(path) as w:
        w.write(_result())
        raise RuntimeError("interrupted")
    assert list(tmp_path.iterdir()) == []

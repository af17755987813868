"""``shapespace complete`` on several depth frames (``--depth``/``--camera-pose`` in pairs), and
the next view it proposes for a frame that hides the mug's handle."""

from __future__ import annotations

import json

import numpy as np
import pytest
from shapespace.app.cli import main
from shapespace.core.evaluation.grasp_cases import procedural_instances
from shapespace.core.perception import depth_sim
from shapespace.core.perception.camera import look_at


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("frames")
    (inst,) = procedural_instances("mug", 1, start=2)  # held out: never trained on
    placed, obj_to_world = depth_sim.place_on_table(inst.mesh)
    center = placed.bounds.mean(axis=0)
    (truth,) = [g for g in inst.grasps if g.name == "handle"]
    handle = obj_to_world[:3, :3] @ np.asarray(truth.poses[-1].position) + obj_to_world[:3, 3]
    az0 = np.arctan2(handle[1] - center[1], handle[0] - center[0])
    intr = depth_sim.KINECT
    (tmp / "cam.json").write_text(json.dumps(
        {"width": intr.width, "height": intr.height, "k": intr.matrix.ravel().tolist()}))
    for name, rel, seed in (("behind", np.pi, 0), ("side", np.pi / 2, 1)):
        a, e = az0 + rel, np.radians(30.0)
        eye = center + 0.7 * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
        pose = look_at(eye, center)
        f = depth_sim.render_frame(placed, pose, rng=np.random.default_rng(seed))
        (tmp / f"{name}.png").write_bytes(depth_sim.depth_png(f.depth))
        (tmp / f"{name}.json").write_text(json.dumps({"matrix": pose.tolist()}))
    return tmp, handle


def _run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(["complete", "mug", *argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_two_frames_in_pairs_give_the_handle_in_the_base_frame(frames, capsys):
    tmp, handle = frames
    code, out, _ = _run(capsys, "--depth", str(tmp / "behind.png"), "--camera-pose",
                        str(tmp / "behind.json"), "--depth", str(tmp / "side.png"),
                        "--camera-pose", str(tmp / "side.json"), "--intrinsics",
                        str(tmp / "cam.json"), "--json")
    assert code == 0
    res = json.loads(out)
    assert res["frame"] == "base" and res["frames"] == 2 and not res["ambiguous"]
    g = next(g for g in res["grasps"] if g["name"] == "handle")
    assert np.linalg.norm(np.asarray(g["poses"][-1]["position"]) - handle) < 0.010


def test_one_frame_that_hides_the_handle_proposes_a_next_view(frames, capsys):
    tmp, _ = frames
    code, out, _ = _run(capsys, "--depth", str(tmp / "behind.png"), "--camera-pose",
                        str(tmp / "behind.json"), "--intrinsics", str(tmp / "cam.json"),
                        "--json")
    assert code == 0
    res = json.loads(out)
    assert res["ambiguous"] and res["frames"] == 1
    T = np.asarray(res["next_view"]["camera_pose"])
    assert T.shape == (4, 4) and res["next_view"]["gain"] > 0
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
    code, out, _ = _run(capsys, "--depth", str(tmp / "behind.png"), "--camera-pose",
                        str(tmp / "behind.json"), "--intrinsics", str(tmp / "cam.json"))
    assert code == 0 and "next view" in out


def test_frames_must_come_in_pairs(frames, capsys):
    tmp, _ = frames
    code, _, err = _run(capsys, "--depth", str(tmp / "behind.png"), "--depth",
                        str(tmp / "side.png"), "--camera-pose", str(tmp / "side.json"),
                        "--intrinsics", str(tmp / "cam.json"))
    assert code == 2 and "pairs" in err
    code, _, err = _run(capsys, "--depth", str(tmp / "behind.png"), "--camera-pose",
                        str(tmp / "behind.json"), "--depth", str(tmp / "side.png"),
                        "--camera-pose", str(tmp / "side.json"), "--intrinsics",
                        str(tmp / "cam.json"), "--intrinsics", str(tmp / "cam.json"),
                        "--intrinsics", str(tmp / "cam.json"))
    assert code == 2 and "intrinsics" in err

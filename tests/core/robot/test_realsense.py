"""The RealSense device layer: without the package or a camera a clear error; raw depth units
become the recorded frames the rest of the path takes (fitted here like a bag's)."""

from __future__ import annotations

import numpy as np
import pytest
from _robot_bags import scene
from shapespace.core.perception.camera import make_intrinsics
from shapespace.core.robot.realsense import RealSenseError, frames_from_units, realsense_frames
from shapespace.core.robot.track import track

MODEL = __import__("pathlib").Path(__file__).resolve().parents[3] / "models" / "mug"


def test_no_package_or_no_camera_is_a_clear_error():
    with pytest.raises(RealSenseError, match="pyrealsense2|no RealSense camera"):
        next(realsense_frames(np.eye(4)))


def test_units_become_frames_that_track_fits():
    intr = make_intrinsics(262.5, 262.5, 159.5, 119.5, 320, 240)
    sc = scene(1, intrinsics=intr)
    units = np.where(np.isfinite(sc.depths[0]), np.round(sc.depths[0] * 1000), 0)
    frames = list(frames_from_units([units.astype(np.uint16)], 0.001, intr, sc.poses[0],
                                    clock=lambda: 42))
    (f,) = frames
    assert f.stamp_ns == 42 and np.isnan(f.depth[units == 0]).all()
    assert np.allclose(f.depth[units > 0], sc.depths[0][units > 0])
    summary = track(MODEL, frames, "base_link", keep=True)
    (res,) = summary.results
    handle = next(g for g in res.grasps if g.name == "handle")
    got = next(p for p in handle.poses if p.name == "grasp").position
    true = next(p for p in sc.truth["handle"].poses if p.name == "grasp")
    expected = sc.obj_to_world[:3, :3] @ true.position + sc.obj_to_world[:3, 3]
    assert np.linalg.norm(got - expected) < 0.02

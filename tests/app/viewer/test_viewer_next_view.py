"""The viewer's proposed next camera: the service's ``next_view`` (camera → base) placed in the
displayed frame (the current camera's), against poses composed by hand."""

from __future__ import annotations

import numpy as np
from shapespace.app.viewer.depth_upload import next_view_in_camera
from shapespace.core.perception.camera import look_at
from shapespace.core.transforms import quaternion_to_matrix


def test_next_view_is_drawn_relative_to_the_current_camera():
    now = look_at((0.7, 0.0, 0.3), (0.0, 0.0, 0.05))
    nxt = look_at((0.0, 0.7, 0.3), (0.0, 0.0, 0.05))  # a quarter turn round the object
    out = {"frame": "camera", "camera_pose": now.tolist(),
           "next_view": {"camera_pose": nxt.tolist(), "gain": 0.01}}
    q, p = next_view_in_camera(out)
    # the next camera's position seen from the current camera: R_nowᵀ (eye_next − eye_now)
    np.testing.assert_allclose(p, now[:3, :3].T @ (nxt[:3, 3] - now[:3, 3]), atol=1e-12)
    np.testing.assert_allclose(now[:3, :3] @ quaternion_to_matrix(q), nxt[:3, :3], atol=1e-9)
    # both look at the object's centre: the next one's optical axis hits the same point
    target = now[:3, :3].T @ (np.array([0.0, 0.0, 0.05]) - now[:3, 3])
    axis = quaternion_to_matrix(q)[:, 2]
    to_target = (target - p) / np.linalg.norm(target - p)
    np.testing.assert_allclose(axis, to_target, atol=1e-9)


def test_no_next_view_no_frustum():
    assert next_view_in_camera({"frame": "camera", "camera_pose": None, "next_view": None}) \
        is None
    pose = np.eye(4).tolist()
    assert next_view_in_camera({"frame": "camera", "camera_pose": pose}) is None
    assert next_view_in_camera({"frame": "base", "camera_pose": pose,
                                "next_view": {"camera_pose": pose}}) is None

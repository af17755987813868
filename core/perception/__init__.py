"""From a depth camera to a fit: intrinsics and back-projection, the object in the frame, the
free-space check, the fit in the robot's frames, and a simulator of depth sensors.

- ``camera``: intrinsics (ROS/OpenCV layouts), depth and mask files, back-projection,
  camera poses (``look_at``);
- ``segmentation``: the support plane (RANSAC) and the object on it;
- ``free_space``: how much of a completion stands where the camera saw through;
- ``depth``: depth frame -> observation -> upright fit -> grasps in camera and base frames
  (``complete_depth``);
- ``depth_sim``: synthetic Kinect-class and RealSense-class stereo frames for tests and
  benchmarks;
- ``frames``: several frames with their camera poses fitted as one observation in the base
  frame (``complete_frames``);
- ``next_view``: the view that would best settle a flagged fit (``propose_next_view``), and
  a fit's grasp doubt alone (``fit_grasp_doubt``).
"""

from __future__ import annotations

from shapespace.core.perception.camera import (
    Intrinsics,
    back_project,
    intrinsics_from_dict,
    intrinsics_from_matrix,
    label_pixels,
    look_at,
    make_intrinsics,
    parse_camera_pose,
    parse_intrinsics,
    project,
    read_depth,
    read_mask,
    read_rgb,
    to_frame,
    up_in_camera,
)
from shapespace.core.perception.depth import (
    DEPTH_PARAMS,
    DepthCompletion,
    DepthObservation,
    complete_depth,
    frame_noise,
    grasps_to_frame,
    infer_upright,
    observe_depth,
    resting_poses,
)
from shapespace.core.perception.frames import (
    Frame,
    FramesCompletion,
    FramesObservation,
    complete_frames,
    fuse_frames,
    observe_frames,
)
from shapespace.core.perception.free_space import free_space_violation
from shapespace.core.perception.next_view import (
    NextView,
    Reach,
    fit_grasp_doubt,
    next_view_of_depth,
    propose_next_view,
    propose_view,
)
from shapespace.core.perception.segmentation import (
    Plane,
    Segmentation,
    SegmentParams,
    fit_plane,
    segment,
)

__all__ = [
    "DEPTH_PARAMS",
    "DepthCompletion",
    "DepthObservation",
    "Frame",
    "FramesCompletion",
    "FramesObservation",
    "Intrinsics",
    "NextView",
    "Plane",
    "Reach",
    "SegmentParams",
    "Segmentation",
    "back_project",
    "complete_depth",
    "complete_frames",
    "fit_grasp_doubt",
    "fit_plane",
    "frame_noise",
    "free_space_violation",
    "fuse_frames",
    "grasps_to_frame",
    "infer_upright",
    "intrinsics_from_dict",
    "intrinsics_from_matrix",
    "label_pixels",
    "look_at",
    "make_intrinsics",
    "next_view_of_depth",
    "observe_depth",
    "observe_frames",
    "parse_camera_pose",
    "parse_intrinsics",
    "project",
    "propose_next_view",
    "propose_view",
    "read_depth",
    "read_mask", "read_rgb",
    "resting_poses",
    "segment",
    "to_frame",
    "up_in_camera",
]

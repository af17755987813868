"""Robot recordings in, results a robot stack can show out: ROS 1/2 bags and MCAP files read
without ROS, the camera pose from the tf tree, each frame completed in the base frame, the
results written as ROS 2 messages in MCAP; a thin live RealSense camera.

- ``tf_tree``: static and timed transforms, chained lookups at a stamp (slerp between
  samples);
- ``messages``: ROS images, CameraInfo and transforms to arrays; the result messages
  (PoseArray, PointCloud2, String, TFMessage) built for CDR;
- ``recordings``: a recording as a stream of depth frames paired with their CameraInfo,
  mask, colour and camera pose (memory bounded; clear errors for broken files);
- ``results``: the result MCAP, or a ROS 2 bag folder of it (atomic: finished or removed);
- ``track``: the loop: frames (read ahead in a thread) → ``complete_depth`` → results in
  frame order (worker processes optional; an opt-in warm start from an earlier frame);
- ``realsense``: live frames from an Intel RealSense camera (``pyrealsense2``, optional).
"""

from __future__ import annotations

from shapespace.core.robot.realsense import RealSenseError, realsense_frames
from shapespace.core.robot.recordings import (
    FrameTopics,
    RecordedFrame,
    SkippedFrame,
    read_frames,
    recording_topics,
)
from shapespace.core.robot.results import (
    TOPICS,
    FrameResult,
    ResultWriter,
    write_rosbag2_metadata,
)
from shapespace.core.robot.tf_tree import TfTree, interpolate, transform_matrix
from shapespace.core.robot.track import (
    TrackSummary,
    WarmStart,
    fit_frame,
    fit_or_reason,
    point_colors,
    prefetch,
    track,
)

__all__ = [
    "TOPICS",
    "FrameResult",
    "FrameTopics",
    "RealSenseError",
    "RecordedFrame",
    "ResultWriter",
    "SkippedFrame",
    "TfTree",
    "TrackSummary",
    "WarmStart",
    "fit_frame",
    "fit_or_reason",
    "interpolate",
    "point_colors",
    "prefetch",
    "read_frames",
    "realsense_frames",
    "recording_topics",
    "track",
    "transform_matrix",
    "write_rosbag2_metadata",
]

"""``shapespace track MODEL BAG --depth-topic T --info-topic T --base-frame F --out R.mcap``.

Every depth frame of a ROS 1 bag, ROS 2 bag (sqlite3 or MCAP storage) or MCAP file is
completed in the robot's base frame (its camera pose from ``/tf`` and ``/tf_static``), and
the results are written as ROS 2 messages to an MCAP file that Foxglove opens and
``ros2 bag play`` replays (core/robot/results.py lists the topics). Frames that cannot be
fitted are reported and skipped. ``--live`` also serves the results to Foxglove over a
WebSocket while the run goes.
"""

from __future__ import annotations

import argparse


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "track",
        help="complete every depth frame of a ROS bag / MCAP recording; results as MCAP",
        description="Fit MODEL to every depth frame of BAG (ROS 1 .bag, ROS 2 bag folder or "
        ".db3, .mcap) with the camera pose from the tf tree, and write the grasps "
        "(PoseArray), completed shapes (PointCloud2), verdicts (String, JSON) and /tf in the "
        "base frame to an MCAP file of ROS 2 messages.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("model", metavar="MODEL", help="model folder or shipped model name")
    p.add_argument("bag", metavar="BAG", nargs="?", help="the recording (or --realsense)")
    p.add_argument("--depth-topic", help="sensor_msgs/Image depth topic (16UC1 mm or 32FC1 m)")
    p.add_argument("--info-topic", help="sensor_msgs/CameraInfo topic")
    p.add_argument("--base-frame", required=True,
                   help="the tf frame the results are given in (e.g. base_link)")
    p.add_argument("--out", required=True, metavar="RESULTS.mcap|DIR/",
                   help="result file (.mcap), or a new folder (DIR/) written as a ROS 2 bag: "
                   "DIR/DIR_0.mcap + metadata.yaml, for `ros2 bag play DIR`")
    p.add_argument("--mask-topic", default=None, help="object mask Image topic (mono8)")
    p.add_argument("--color-topic", default=None, help="colour Image topic (rgb8/bgr8)")
    p.add_argument("--every", type=int, default=1, help="fit every N-th depth frame")
    p.add_argument("--start", type=float, default=None, metavar="S",
                   help="seconds after the recording's start to begin at")
    p.add_argument("--end", type=float, default=None, metavar="S",
                   help="seconds after the recording's start to stop at")
    p.add_argument("--tolerance", type=float, default=0.02, metavar="S",
                   help="how far apart (seconds) paired messages' stamps may be")
    p.add_argument("--workers", type=int, default=1,
                   help="processes fitting frames in parallel")
    p.add_argument("--starts", type=int, default=8, help="starting rotations per fit")
    p.add_argument("--warm", action="store_true",
                   help="warm-start each fit from an earlier frame's orientation in the base "
                   "frame (4 starts, 1 finalist; redone cold when the warm fit is suspect, "
                   "turns > 30 degrees or explains the frame worse)")
    p.add_argument("--live", type=int, default=None, metavar="PORT",
                   help="also serve the results to Foxglove on ws://127.0.0.1:PORT")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    r = p.add_argument_group("live camera (instead of BAG)")
    r.add_argument("--realsense", type=int, metavar="FRAMES", default=None,
                   help="fit FRAMES live frames of the first Intel RealSense camera "
                   "(pip install 'shapespace[realsense]')")
    r.add_argument("--camera-pose", metavar="FILE",
                   help="the camera's fixed pose in --base-frame (JSON: 4x4, or position + "
                   "quaternion [w, x, y, z]); needed with --realsense")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import os
    import sys
    from dataclasses import replace
    from pathlib import Path

    from shapespace.app.cli import resolve_model
    from shapespace.core.errors import InvalidInputError
    from shapespace.core.perception.depth import DEPTH_PARAMS
    from shapespace.core.robot.recordings import FrameTopics, read_frames, recording_topics
    from shapespace.core.robot.results import ResultWriter
    from shapespace.core.robot.track import WarmStart, track
    from tqdm import tqdm

    if args.starts < 1:
        raise InvalidInputError("--starts must be at least 1")
    bag = not args.out.endswith(".mcap")
    if bag and not args.out.endswith(("/", os.sep)):
        raise InvalidInputError("--out must name an .mcap file, or a folder ending in / "
                                "(a ROS 2 bag)")
    if bag and Path(args.out).exists():
        raise InvalidInputError(f"{args.out} exists: a ROS 2 bag folder is written new")
    model_path = resolve_model(args.model)
    if args.realsense is not None:
        frames, count, source = _realsense(args)
    else:
        if not args.bag or not args.depth_topic or not args.info_topic:
            raise InvalidInputError("give BAG with --depth-topic and --info-topic, or "
                                    "--realsense FRAMES with --camera-pose")
        topics = FrameTopics(args.depth_topic, args.info_topic, args.base_frame,
                             args.mask_topic, args.color_topic)
        count = recording_topics(args.bag).get(args.depth_topic, ("", 0))[1]
        count = -(-count // args.every)
        frames = read_frames(args.bag, topics, every=args.every, start_s=args.start,
                             end_s=args.end, tolerance_s=args.tolerance)
        source = Path(args.bag).name
    # the topics (or the camera) are checked, with a clear error, before the output exists
    first = next(frames, None)
    params = replace(DEPTH_PARAMS, starts=args.starts)
    live = None
    if args.live is not None:
        from shapespace.app.live.server import LiveResults

        live = LiveResults.start(port=args.live)
        print(f"live results on ws://127.0.0.1:{live.port} (Foxglove: open connection)")

    def chained():
        if first is not None:
            yield first
        yield from frames

    def skip(index: int, stamp_ns: int, reason: str) -> None:
        tqdm.write(f"frame {index}: skipped: {reason}", file=sys.stderr)
        writer.skip(index, stamp_ns, reason)
        if live is not None:
            live.skip(index, stamp_ns, reason)

    def sink(result) -> None:
        writer.write(result)
        if live is not None:
            live.publish(result)

    bar = tqdm(total=count or None, unit="frame", desc="track", disable=args.no_progress)
    meta = {"model": Path(model_path).name, "recording": source,
            "base_frame": args.base_frame, "depth_topic": args.depth_topic or ""}
    try:
        with ResultWriter(args.out, meta, bag=bag) as writer:
            summary = track(model_path, chained(), args.base_frame, sink=sink,
                            on_skip=skip, params=params, workers=args.workers,
                            progress=bar, warm=WarmStart() if args.warm else None)
    finally:
        bar.close()
        if live is not None:
            live.stop()
    fps = summary.frames / summary.seconds if summary.seconds > 0 else 0.0
    warm = (f" ({summary.warm} warm, {summary.fallbacks} redone cold)" if args.warm else "")
    print(f"{summary.fitted} frames fitted{warm}, {len(summary.skipped)} skipped, "
          f"{summary.seconds:.1f} s ({fps:.1f} frames/s) -> {args.out}")
    return 0 if summary.fitted or not summary.frames else 1


def _realsense(args: argparse.Namespace):
    """Live frames of a RealSense camera at a fixed pose: (frames, count, source name)."""
    from shapespace.app.cli import read_camera_pose
    from shapespace.core.errors import InvalidInputError
    from shapespace.core.robot.realsense import realsense_frames

    if args.bag:
        raise InvalidInputError("give either BAG or --realsense, not both")
    if args.realsense < 1:
        raise InvalidInputError("--realsense needs at least 1 frame")
    if not args.camera_pose:
        raise InvalidInputError("--realsense needs --camera-pose (a live camera has no tf)")
    frames = realsense_frames(read_camera_pose(args.camera_pose), count=args.realsense)
    return (f for i, f in enumerate(frames) if i % args.every == 0), args.realsense, "realsense"

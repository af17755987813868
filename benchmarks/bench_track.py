"""``shapespace track`` throughput: frames per second on 640×480 ROS 2 bags.

    python benchmarks/bench_track.py              # writes benchmarks/results/track.md
    python benchmarks/bench_track.py --frames 8   # fewer frames

A ROS 2 bag (sqlite3) of rendered Kinect-class 640×480 frames (core.perception.depth_sim:
noise, flying and missing pixels, 16UC1 mm) of a held-out mug seen by a camera moving on a
tf tree (tests/_robot_bags.py), tracked end to end by ``core.robot.track`` (bag reading in
its own thread, tf lookups, ``complete_depth``, the result MCAP with mesh marker and observed
cloud) cold and warm-started (``WarmStart``), each with 1 and with 2 fit worker processes, in
the same run. The goal is 8 frames/s on 2 cores. The reading alone (no fit) is timed too: the
part of a frame that does not parallelise. The warm runs' grasps are compared with the cold
run's (largest position difference over all frames and poses; verdicts).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _common import ROOT, markdown_table, write_result

sys.path.insert(0, str(ROOT / "tests"))

from _robot_bags import TOPICS, scene, write_ros2_bag  # noqa: E402
from shapespace.core.robot import ResultWriter, read_frames, track  # noqa: E402
from shapespace.core.robot.track import WarmStart  # noqa: E402

MODEL = ROOT / "models" / "mug"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=16)
    args = ap.parse_args()
    load = os.getloadavg()
    tmp = Path(tempfile.mkdtemp(prefix="bench_track."))
    t = time.perf_counter()
    bag = write_ros2_bag(tmp / "bag", scene(args.frames))
    print(f"rendered and wrote {args.frames} frames in {time.perf_counter() - t:.1f} s")
    t = time.perf_counter()
    n = sum(1 for _ in read_frames(bag, TOPICS))
    read_fps = n / (time.perf_counter() - t)
    rows = [("read only (no fit)", n, "-", "-", f"{read_fps:.1f}", "-", "-", "-")]
    fps, cold = {}, None
    worst = {}
    for warm in (None, WarmStart()):
        for workers in (1, 2):
            with ResultWriter(tmp / f"out{workers}.mcap") as writer:
                s = track(MODEL, read_frames(bag, TOPICS), "base_link", sink=writer.write,
                          params=None, workers=workers, keep=True, warm=warm)
            key = ("warm" if warm else "cold", workers)
            fps[key] = s.frames / s.seconds
            fit_ms = 1000 * float(np.median([r.seconds for r in s.results]))
            if warm is None and workers == 1:
                cold = s.results
            diff, same = _compare(cold, s.results)
            worst[key] = diff
            rows.append((f"track {key[0]}, {workers} worker(s)", s.fitted, len(s.skipped),
                         f"{s.warm}/{s.fallbacks}", f"{fps[key]:.1f}", f"{fit_ms:.0f}",
                         f"{1000 * diff:.2f}", "yes" if same else "no"))
            print(rows[-1])
    best = max(fps.values())
    text = "\n".join([
        "# Tracking a recording: frames per second",
        "",
        f"Command: `python benchmarks/bench_track.py --frames {args.frames}` on "
        f"{os.cpu_count()} cores (a shared machine: timings are noisy; load average "
        f"{load[0]:.1f} before the run, {os.getloadavg()[0]:.1f} after). 640×480 16UC1 "
        "frames of a held-out mug from a moving camera, ROS 2 bag (sqlite3), 8 starting "
        "rotations per cold fit (warm: 4 starts, 1 finalist, from an earlier frame's "
        "orientation in the base frame), results written to MCAP.",
        "",
        markdown_table(["run", "frames fitted", "skipped", "warm/redone cold", "frames/s",
                        "fit p50 ms", "max grasp Δ vs cold (mm)", "same verdicts"], rows),
        "",
        f"2 workers against 1 (cold) in the same run: {fps['cold', 2] / fps['cold', 1]:.2f}×; "
        f"warm against cold with 2 workers: {fps['warm', 2] / fps['cold', 2]:.2f}×. Goal 8 "
        f"frames/s on 2 cores: {'met' if best >= 8 else 'not met'} (best {best:.1f}). "
        "\"fit p50\" is the median time of one frame's fit inside its worker (segmentation, "
        "fit, warp, mesh): two workers cannot beat 2000 / p50 frames/s, less the reading "
        "(single-threaded BLAS in every worker).",
        "",
    ])
    print(write_result(ROOT / "benchmarks" / "results" / "track.md", text))


def _compare(cold, results) -> tuple[float, bool]:
    """Largest grasp position difference (metres) of ``results`` against the cold run's,
    and whether every frame's verdict (suspect) is the same."""
    diff, same = 0.0, True
    for a, b in zip(cold, results, strict=True):
        same &= a.suspect == b.suspect
        for g, h in zip(a.grasps, b.grasps, strict=True):
            for p, q in zip(g.poses, h.poses, strict=True):
                diff = max(diff, float(np.linalg.norm(np.asarray(p.position) - q.position)))
    return diff, same


if __name__ == "__main__":
    main()

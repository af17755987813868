"""Look again: a mug seen with its handle hidden, the proposed next view, and both frames fitted.

    flock /tmp/shapespace-heavy.lock python benchmarks/bench_look_again.py            # ~5 min
    flock /tmp/shapespace-heavy.lock python benchmarks/bench_look_again.py --mugs 2   # quicker
    flock /tmp/shapespace-heavy.lock python benchmarks/bench_look_again.py --trigger  # ~5 min

Held-out procedural mugs (seed 1000, indices 1..N, never trained on; and the YCB mug scan
with its hand-annotated handle when ../shared is there) stand on a table; a rendered
640×480 frame (``core.perception.depth_sim``, each sensor model there) sees each from the side
away from its handle (azimuth 180° ± 20° from the handle, elevations 25° and 45°, 0.7 m). The
first frame is completed (``core.perception.frames.complete_frames``, camera pose known); when
the fit proposes a next view (``result.next_view``: it is flagged, ambiguous or suspect, or
its grasps are in doubt, ``core.perception.next_view.grasp_doubt``), a second frame is
rendered from there and both frames are fitted together. The baseline takes its second frame
from a random view of the same reachable set (the current distance, 10–70° elevation, any
azimuth; one per case, seeded). A fit that proposes no view keeps its first frame in both
arms.

The handle pose is *right* when the warped handle grasp is within 15° and 10 mm of the
instance's own (``grasp_pose_error``, in the instance's frame). Also reported: the cost of a
two-frame fit against the one-frame fit of the same case (the ratio of the medians, same
run) and the proposal's time. Writes ``benchmarks/results/look_again.md``.

``--trigger``: what looking again costs where it is not needed. First frames of held-out mugs
from all round (azimuths ``ALL_AZIMUTHS`` from the handle, the same elevations), of the
benchmark's instances (seed 1000) and of others (seed 2000, never used to choose
``LOOK_DOUBT``): how many first fits are right, how many propose a view, how many of the right
ones that are not flagged propose one all the same (asked needlessly, for the doubt alone), and
how many wrong ones propose none (missed). Writes ``benchmarks/results/look_again_trigger.md``
and each view's error, flag and doubt to ``look_again_trigger.csv``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from _common import ROOT, write_result, write_table_report
from shapespace.core.evaluation.grasp_cases import (
    grasp_pose_error,
    procedural_instances,
    ycb_mug_instance,
)
from shapespace.core.perception import depth_sim
from shapespace.core.perception.camera import look_at
from shapespace.core.perception.depth import grasps_to_frame
from shapespace.core.perception.frames import Frame, complete_frames, frames_free_space
from shapespace.core.perception.next_view import LOOK_DOUBT, fit_grasp_doubt
from shapespace.core.space import load_model
from threadpoolctl import threadpool_limits
from tqdm import tqdm

YCB_MUG = ROOT.parent / "shared" / "data" / "ycb" / "mug_025.ply"
RIGHT_DEG, RIGHT_MM = 15.0, 10.0
AZIMUTHS = (160.0, 180.0, 200.0)  # from the handle's side: the body hides the handle
ELEVATIONS = (25.0, 45.0)
DISTANCE = 0.7
ALL_AZIMUTHS = (0.0, 45.0, 90.0, 135.0, 160.0, 180.0, 200.0, 225.0, 270.0, 315.0)
TRIGGER_SEEDS = (1000, 2000)


def sensors() -> dict:
    """The sensor models of ``depth_sim``: name → render(mesh, pose, rng) → DepthFrame."""
    out = {"kinect": lambda mesh, pose, rng: depth_sim.render_frame(mesh, pose, rng=rng)}
    stereo = getattr(depth_sim, "render_stereo_frame", None)
    if stereo is not None:
        out["stereo"] = lambda mesh, pose, rng: stereo([mesh], pose, rng=rng)
    return out


def _eye(center, azimuth_deg, elevation_deg, distance=DISTANCE):
    a, e = np.radians(azimuth_deg), np.radians(elevation_deg)
    return center + distance * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a),
                                         np.sin(e)])


def _error(done, world_to_obj, truth):
    (g,) = [g for g in grasps_to_frame(done.grasps, world_to_obj) if g.name == "handle"]
    return grasp_pose_error(g, truth)


def _right(err) -> bool:
    return err[0] <= RIGHT_MM and err[1] <= RIGHT_DEG


def _frame(f):
    return Frame(f.depth, f.intrinsics, f.camera_pose)


def _placed(inst):
    """The instance on the table: the placed mesh, instance → world, its centre, its handle
    grasp and the handle's azimuth (degrees) about the centre."""
    placed, obj_to_world = depth_sim.place_on_table(inst.mesh)
    center = placed.bounds.mean(axis=0)
    (truth,) = [g for g in inst.grasps if g.name == "handle"]
    handle = obj_to_world[:3, :3] @ np.asarray(truth.poses[-1].position) \
        + obj_to_world[:3, 3] - center
    return placed, obj_to_world, center, truth, float(np.degrees(np.arctan2(handle[1],
                                                                           handle[0])))


def _doubt(done) -> float:
    """The grasp doubt ``complete_frames`` compares with ``LOOK_DOUBT`` for the completion
    ``done`` (base frame, up +z), without the next view's search: the same hypotheses, the
    frames' free space and points."""
    obs = done.observation
    return fit_grasp_doubt(done.result, done.grasps, free_space=frames_free_space(
        obs.fused, obs.noise), observed=obs.points)


def run_trigger(model, instances, render, seed: int, rows: list) -> dict:
    """First frames from all round: counts of right fits, flagged ones, proposed views, views
    proposed for the doubt alone on right fits (needless), wrong fits with none (missed);
    each view's row (instance, azimuth, elevation, error mm, error °, flagged, doubt, looked)
    appended to ``rows``."""
    n = {"views": 0, "right": 0, "flagged": 0, "looked": 0, "right_unflagged": 0,
         "needless": 0, "wrong": 0, "missed": 0, "doubt_caught": 0}
    cases = [(i, a, e) for i in range(len(instances)) for a in ALL_AZIMUTHS for e in ELEVATIONS]
    for k, (i, rel_az, elev) in enumerate(tqdm(cases, desc="views")):
        placed, obj_to_world, center, truth, handle_az = _placed(instances[i])
        rng = np.random.default_rng([seed, k, 2])
        first = render(placed, look_at(_eye(center, handle_az + rel_az, elev), center), rng)
        one = complete_frames(model, [_frame(first)], next_view=False)
        doubt = _doubt(one)
        err = _error(one, np.linalg.inv(obj_to_world), truth)
        right = _right(err)
        flagged = bool(one.result.ambiguous or one.assessment.suspect)
        looked = flagged or doubt >= LOOK_DOUBT  # what next_view=None does
        rows.append([instances[i].name, rel_az, elev, f"{err[0]:.2f}", f"{err[1]:.2f}",
                     int(flagged), f"{doubt:.4f}", int(looked)])
        n["views"] += 1
        n["right"] += right
        n["flagged"] += flagged
        n["looked"] += looked
        n["right_unflagged"] += right and not flagged
        n["needless"] += right and not flagged and looked
        n["wrong"] += not right
        n["missed"] += not right and not looked
        n["doubt_caught"] += not right and not flagged and looked
    return n


def trigger_rows(sensor: str, seed: int, n_inst: int, n: dict) -> list[list[object]]:
    def part(a, b):
        return f"{a}/{b} ({a / b:.0%})" if b else "0/0"
    return [[sensor, f"{seed}{' + YCB' if seed == 1000 else ''}", n_inst, n["views"],
             part(n["right"], n["views"]), n["flagged"], n["looked"],
             part(n["needless"], n["right_unflagged"]), part(n["doubt_caught"], n["wrong"]),
             part(n["missed"], n["wrong"])]]


def run(model, instances, render, seed: int) -> list[dict]:
    rows = []
    cases = [(i, a, e) for i in range(len(instances)) for a in AZIMUTHS for e in ELEVATIONS]
    for n, (i, rel_az, elev) in enumerate(tqdm(cases, desc="cases")):
        inst = instances[i]
        placed, obj_to_world, center, truth, handle_az = _placed(inst)
        world_to_obj = np.linalg.inv(obj_to_world)
        rng = np.random.default_rng([seed, n])
        first = render(placed, look_at(_eye(center, handle_az + rel_az, elev), center), rng)
        t0 = time.perf_counter()
        one = complete_frames(model, [_frame(first)])
        t_one = time.perf_counter() - t0
        e1 = _error(one, world_to_obj, truth)
        row = {"instance": inst.name, "azimuth": rel_az, "elevation": elev,
               "flagged": one.next_view is not None,
               "doubt_only": one.next_view is not None and not (
                   one.result.ambiguous or one.assessment.suspect),
               "first": e1, "seconds_one": t_one,
               "proposed": e1, "random": e1, "seconds_two": np.nan, "propose_ms": np.nan,
               "next_azimuth": np.nan}
        if one.next_view is not None:
            nv = one.next_view
            row["propose_ms"] = 1000 * nv.seconds
            row["seconds_one"] = t_one - nv.seconds  # the fit alone
            row["next_azimuth"] = (nv.azimuth_deg - handle_az) % 360.0
            second = render(placed, nv.camera_pose, rng)
            t0 = time.perf_counter()
            two = complete_frames(model, [_frame(first), _frame(second)], next_view=False)
            row["seconds_two"] = time.perf_counter() - t0
            row["proposed"] = _error(two, world_to_obj, truth)
            # the baseline: a random view of the same reachable set
            pick = np.random.default_rng([seed, n, 1])
            dist = float(np.linalg.norm(first.camera_pose[:3, 3] - one.completed.mean(0)))
            c = one.completed.mean(0)
            eye = _eye(c, pick.uniform(0, 360), pick.uniform(10, 70), dist)
            other = render(placed, look_at(eye, c), rng)
            rand = complete_frames(model, [_frame(first), _frame(other)], next_view=False)
            row["random"] = _error(rand, world_to_obj, truth)
        rows.append(row)
    return rows


def _rate(rows, key) -> str:
    k = sum(_right(r[key]) for r in rows)
    return f"{k}/{len(rows)} ({k / max(len(rows), 1):.0%})"


def summary_rows(sensor: str, rows: list[dict]) -> list[list[object]]:
    flagged = [r for r in rows if r["flagged"]]
    two = np.array([r["seconds_two"] for r in flagged])
    one = np.array([r["seconds_one"] for r in flagged])
    prop = np.array([r["propose_ms"] for r in flagged])
    ratio = f"{np.median(two) / np.median(one):.2f}" if flagged else "–"
    def med(key):
        return (f"{np.median([r[key][0] for r in rows]):.0f} mm / "
               f"{np.median([r[key][1] for r in rows]):.0f}°")
    doubt = sum(r["doubt_only"] for r in rows)
    return [[sensor, len(rows), f"{len(flagged)} ({doubt} for the doubt alone)",
             _rate(rows, "first"), _rate(rows, "proposed"),
             _rate(rows, "random"), med("proposed"), med("random"), ratio,
             f"{np.median(prop):.0f} / {np.max(prop):.0f}" if flagged else "–"]]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mugs", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sensors", nargs="+", choices=sorted(sensors()), default=sorted(sensors()),
                    help="sensor models to render with (default: all of depth_sim's)")
    ap.add_argument("--ycb-mug", default=str(YCB_MUG),
                    help="the YCB mug scan (mug_025.ply), used when the file is there")
    ap.add_argument("--trigger", action="store_true",
                    help="instead: first frames from all round, of seeds 1000 and 2000: how "
                    "often a view is proposed needlessly (writes look_again_trigger.md)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    model = load_model(ROOT / "models" / "mug")
    if args.trigger:
        return main_trigger(model, args)
    args.out = args.out or str(ROOT / "benchmarks" / "results" / "look_again.md")
    instances = list(procedural_instances("mug", args.mugs))
    if Path(args.ycb_mug).is_file():
        instances.append(ycb_mug_instance(args.ycb_mug))
    table = []
    with threadpool_limits(1):
        for name, render in sensors().items():
            if name not in args.sensors:
                continue
            rows = run(model, instances, render, args.seed)
            for r in rows:
                print(name, r["instance"], r["azimuth"], r["elevation"], r["flagged"],
                      r["doubt_only"],
                      [f"{v:.0f}" for v in r["first"] + r["proposed"] + r["random"]],
                      f"next az {r['next_azimuth']:.0f}", flush=True)
            table += summary_rows(name, rows)
    text = write_table_report(
        args.out, "Look again: the next view of a mug whose handle is hidden",
        f"{len(instances)} held-out mugs ({', '.join(i.name for i in instances)}) × "
        f"{len(AZIMUTHS)} azimuths ({', '.join(f'{a:.0f}' for a in AZIMUTHS)}° from the "
        f"handle) × {len(ELEVATIONS)} elevations ({', '.join(f'{e:.0f}' for e in ELEVATIONS)}°) "
        f"at {DISTANCE} m, rendered 640×480 frames, camera pose known, one thread. *Right*: "
        f"handle grasp within {RIGHT_DEG:.0f}° and {RIGHT_MM:.0f} mm of the instance's. A fit "
        "that proposes no next view keeps its first frame; one that proposes a view (it is "
        "flagged, ambiguous or suspect, or its grasps are in doubt: *for the doubt alone* "
        "counts those that are not flagged) adds a second frame from "
        "the proposed view, or (baseline) from a random view of the same reachable set "
        "(current distance, 10–70° elevation, any azimuth). Cost: median two-frame fit over "
        "median one-frame fit of the cases that looked again; proposal time: median / max.",
        ["sensor", "cases", "looked again", "right, first frame", "right, + proposed view",
         "right, + random view", "median error, proposed", "median error, random",
         "two-frame / one-frame cost", "proposal ms"], table, "bench_look_again.py")
    print(text)
    return 0


def main_trigger(model, args) -> int:
    table, csv_rows = [], []
    with threadpool_limits(1):
        for name, render in sensors().items():
            if name not in args.sensors:
                continue
            for seed in TRIGGER_SEEDS:
                instances = list(procedural_instances("mug", args.mugs, seed=seed))
                if seed == 1000 and Path(args.ycb_mug).is_file():
                    instances.append(ycb_mug_instance(args.ycb_mug))
                rows: list = []
                n = run_trigger(model, instances, render, args.seed + seed, rows)
                csv_rows += [[name, seed, *r] for r in rows]
                print(name, seed, n, flush=True)
                table += trigger_rows(name, seed, len(instances), n)
    out = Path(args.out or str(ROOT / "benchmarks" / "results" / "look_again_trigger.md"))
    write_result(out.with_suffix(".csv"), "".join(
        ",".join(str(v) for v in r) + "\n" for r in [
            ["sensor", "seed", "instance", "azimuth", "elevation", "error_mm", "error_deg",
             "flagged", "doubt", "looked"], *csv_rows]))
    text = write_table_report(
        out,
        "Look again: when the first frame asks for a second",
        f"First frames of held-out mugs (procedural, seed 1000 — the look-again benchmark's, "
        f"with the YCB mug scan — and seed 2000, never used to choose the doubt threshold; "
        f"{args.mugs} each) from {len(ALL_AZIMUTHS)} azimuths all round "
        f"({', '.join(f'{a:.0f}' for a in ALL_AZIMUTHS)}° from the handle) × "
        f"{len(ELEVATIONS)} elevations ({', '.join(f'{e:.0f}' for e in ELEVATIONS)}°) at "
        f"{DISTANCE} m, rendered 640×480 frames, camera pose known. *Right*: handle grasp "
        f"within {RIGHT_DEG:.0f}° and {RIGHT_MM:.0f} mm. *Looked again*: the fit proposes a "
        "next view (flagged, or its grasps in doubt: `grasp_doubt` ≥ `LOOK_DOUBT`). "
        "*Asked needlessly*: right first fits that are not flagged but propose a view for "
        "the doubt alone. *Caught by the doubt*: wrong first fits that are not flagged but "
        "propose a view. *Missed*: wrong first fits that propose none.",
        ["sensor", "instance seed", "instances", "views", "right, first frame", "flagged",
         "looked again", "asked needlessly (of right, unflagged)",
         "caught by the doubt (of wrong)", "missed (of wrong)"], table, "bench_look_again.py "
        "--trigger")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

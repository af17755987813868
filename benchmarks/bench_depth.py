"""Depth frame → grasps: latency, accuracy and how well "probably wrong" is flagged.

    python benchmarks/bench_depth.py            # writes benchmarks/results/depth.md (+ .csv)
    python benchmarks/bench_depth.py --quick    # fewer frames
    python benchmarks/bench_depth.py --seed 3000   # held-out objects: results/depth_seed3000.md

Rendered Kinect-class frames (core.perception.depth_sim: 640×480, depth noise, flying and missing
pixels, 1 mm quantisation) of held-out instances (procedural mugs and drills at seed 1000,
never trained on, and the YCB mug scan when ../shared is there) on a table, seen from 8
azimuths × 3 elevations (top-down into the opening, high, side), upright and tilted by 20°.
Each frame goes through ``core.perception.depth.complete_depth`` (segmentation, upright fit,
warped grasps) with the camera pose known, and a subset with only the support plane.

A fit is *wrong* when its rotation is > 15° off the true pose or the completed surface is
> 10 mm RMS from the object's outer surface (both ways: the completed mesh against
``_common.true_surface``, a procedural object's overlapping parts unioned, by
``core.metrics.surface_distances``; as ``bench_real.py``). The former point metric (samples
of the raw parts → the nearest of the completed points, which counted a drill's inner faces
and the dots' spacing) is in the CSV beside it (``points_rms_mm``). The table reports how
often the result's ``suspect`` flag (see ``core.perception.depth``) is raised on wrong fits
(hit rate) and on right ones (false alarms). Latency is depth image in memory → grasps, one
thread.
"""

from __future__ import annotations

import argparse
import csv
import io
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from _common import (
    ROOT,
    completion_errors,
    markdown_table,
    reason_table,
    true_surface,
    write_result,
)
from shapespace.core.data.categories import CATEGORIES
from shapespace.core.perception import depth as perception
from shapespace.core.perception import depth_sim
from shapespace.core.perception.camera import look_at
from shapespace.core.space import load_model
from shapespace.core.transforms import axis_angle_to_matrix, quaternion_to_matrix, rotation_angle
from threadpoolctl import threadpool_limits
from tqdm import tqdm

YCB_MUG = ROOT.parent / "shared" / "data" / "ycb" / "mug_025.ply"
ELEVATIONS = {"top-down": 80.0, "high": 50.0, "side": 20.0}
WRONG_DEG = 15.0
WRONG_RMS = 0.010


def _objects(quick: bool, seed: int):
    import trimesh

    out = []
    for cat, n in (("mug", 2 if quick else 4), ("drill", 1 if quick else 2)):
        mod = CATEGORIES[cat]
        for i in range(1, n + 1):
            params = mod.sample_params(np.random.default_rng([seed, i]))
            out.append((cat, f"{cat}_{i}", mod.make_mesh(params)))
    if YCB_MUG.exists():
        out.append(("mug", "ycb_mug", trimesh.load(YCB_MUG, force="mesh")))
    return out


def _eye(azimuth_deg: float, elevation_deg: float, distance: float = 0.7) -> np.ndarray:
    a, e = np.radians(azimuth_deg), np.radians(elevation_deg)
    return distance * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])


def run(quick: bool, seed: int = 1000) -> list[dict]:
    models = {c: load_model(ROOT / "models" / c) for c in ("mug", "drill")}
    azimuths = range(0, 360, 90 if quick else 45)
    rows = []
    objects = _objects(quick, seed)
    total = len(objects) * len(azimuths) * len(ELEVATIONS) * 2
    bar = tqdm(total=total, desc="frames")
    for cat, name, mesh in objects:
        samples = mesh.sample(5000, seed=0) if "seed" in mesh.sample.__code__.co_varnames \
            else mesh.sample(5000)
        solid = true_surface(mesh)
        for tilted in (False, True):
            R = axis_angle_to_matrix(np.array([1.0, 0.3, 0.0]), np.radians(20)) if tilted \
                else np.eye(3)
            placed, obj_to_world = depth_sim.place_on_table(mesh, R)
            centre = placed.bounds.mean(axis=0)
            for az in azimuths:
                for elev_name, elev in ELEVATIONS.items():
                    rng = np.random.default_rng([az, int(elev), tilted, len(rows)])
                    pose = look_at(centre + _eye(az, elev), centre)
                    frame = depth_sim.render_frame(placed, pose, rng=rng)
                    for known in ("pose", "plane") if az % 90 == 0 else ("pose",):
                        rows.append(_one(models[cat], cat, name, frame, obj_to_world,
                                         (samples, solid), known, az, elev_name, tilted,
                                         bare_first=len(rows) % 2 == 1))
                    bar.update(1)
    bar.close()
    return rows


def _bare(model, frame, known) -> float:
    """Seconds for the same frame without the free-space yaw sweep (only the latency is
    kept): the sweep's cost measured in the same run, on the same machine state."""
    t = time.perf_counter()
    try:
        perception.complete_depth(model, frame.depth, frame.intrinsics,
                                  camera_pose=frame.camera_pose if known == "pose" else None,
                                  params=replace(perception.DEPTH_PARAMS, free_space=False))
    except Exception:  # noqa: BLE001 - the main call records failures
        pass
    return time.perf_counter() - t


def _one(model, cat, name, frame, obj_to_world, truth, known, az, elev_name, tilted,
         bare_first=False):
    """One frame's fit and its row; ``truth``: the raw parts' samples ``(N, 3)`` (the former
    point metric) and the outer surface (:func:`_common.true_surface`), object frame."""
    samples, solid = truth
    obj_to_cam = np.linalg.inv(frame.camera_pose) @ obj_to_world
    bare = _bare(model, frame, known) if bare_first else None  # alternate: no order bias
    t0 = time.perf_counter()
    try:
        done = perception.complete_depth(
            model, frame.depth, frame.intrinsics,
            camera_pose=frame.camera_pose if known == "pose" else None)
        error = ""
    except Exception as exc:  # a benchmark records failures rather than stopping
        done, error = None, f"{type(exc).__name__}: {exc}"
    seconds = time.perf_counter() - t0
    if bare is None:
        bare = _bare(model, frame, known)
    row = {"category": cat, "object": name, "azimuth": az, "elevation": elev_name,
           "tilted": tilted, "up_from": known, "seconds": seconds,
           "seconds_no_sweep": bare, "error": error}
    if done is None:
        row.update(rot_deg=np.nan, rms_mm=np.nan, points_rms_mm=np.nan, fit_quality=np.nan,
                   ambiguous=True, sweep=False, energy_gap=np.nan, suspect=True,
                   coverage=np.nan, free_space=np.nan, contact_mm=np.nan, points=0,
                   reasons="")
        return row
    res = done.result
    R = quaternion_to_matrix(res.rotation)
    surface, points_rms = completion_errors(model, res, samples, solid, obj_to_cam)
    row.update(
        rot_deg=float(np.degrees(rotation_angle(R.T @ obj_to_cam[:3, :3]))),
        rms_mm=1000 * surface.rms,
        points_rms_mm=1000 * points_rms,
        fit_quality=float(res.fit_quality), ambiguous=bool(res.ambiguous),
        energy_gap=np.nan if res.energy_gap is None else float(res.energy_gap),
        suspect=bool(done.assessment.suspect), coverage=float(done.assessment.coverage),
        free_space=float(done.assessment.free_space),
        contact_mm=np.nan if done.assessment.contact is None
        else float(1000 * done.assessment.contact),
        points=len(done.observation.points),
        sweep=any(n.startswith("free space:") for n in res.notes),
        reasons=" | ".join(done.assessment.reasons),
    )
    return row


def _wrong(r) -> bool:
    return not (r["rot_deg"] <= WRONG_DEG and r["rms_mm"] <= WRONG_RMS * 1000)


def summarise(rows: list[dict], seed: int = 1000) -> str:
    ok = [r for r in rows if not r["error"]]
    lat = np.array([r["seconds"] for r in ok]) * 1000
    out = ["# Depth frame → grasps (rendered Kinect-class frames)\n",
           f"Command: `python benchmarks/bench_depth.py --seed {seed}` (one thread). "
           f"{len(rows)} fits on {len({(r['object'], r['tilted']) for r in rows})} "
           "object placements; a fit is wrong when > 15° or its completed surface > 10 mm RMS "
           "(both ways) from the object's outer surface.\n"]
    bare = np.array([r["seconds_no_sweep"] for r in ok]) * 1000
    swept = [r for r in ok if r["sweep"]]
    out.append(f"Latency depth image → grasps: p50 {np.median(lat):.0f} ms, p95 "
               f"{np.percentile(lat, 95):.0f} ms (segmentation + fit + warp). The same frames "
               f"without the free-space yaw sweep, timed in the same run: p50 "
               f"{np.median(bare):.0f} ms, p95 {np.percentile(bare, 95):.0f} ms (the two alternate "
               f"which goes first); the sweep changed the pose on {len(swept)} of {len(ok)} "
               "frames.\n")
    header = ["subset", "fits", "wrong", "median rot °", "median surface RMS mm",
              "flag hits (wrong)", "false alarms (right)", "p50 ms"]
    table = []

    def line(label, sel):
        if not sel:
            return
        wrong = [r for r in sel if _wrong(r)]
        right = [r for r in sel if not _wrong(r)]
        hits = sum(r["suspect"] for r in wrong)
        fas = sum(r["suspect"] for r in right)
        table.append([
            label, len(sel), len(wrong),
            f"{np.nanmedian([r['rot_deg'] for r in sel]):.1f}",
            f"{np.nanmedian([r['rms_mm'] for r in sel]):.1f}",
            f"{hits}/{len(wrong)}" + (f" ({hits / len(wrong):.0%})" if wrong else ""),
            f"{fas}/{len(right)}" + (f" ({fas / len(right):.0%})" if right else ""),
            f"{1000 * np.median([r['seconds'] for r in sel]):.0f}",
        ])

    line("all", rows)
    for known in ("pose", "plane"):
        line(f"up from {known}", [r for r in rows if r["up_from"] == known])
    for elev in ELEVATIONS:
        line(f"{elev} views", [r for r in rows if r["elevation"] == elev])
    line("upright", [r for r in rows if not r["tilted"]])
    line("tilted 20°", [r for r in rows if r["tilted"]])
    for obj in sorted({r["object"] for r in rows}):
        line(obj, [r for r in rows if r["object"] == obj])
    out.append(markdown_table(header, table))
    out.append("\nWhich reasons flag which fits (a fit may give several):\n")
    out.append(reason_table(ok, _wrong))
    errors = [r for r in rows if r["error"]]
    if errors:
        out.append(f"\n{len(errors)} frames failed: " + "; ".join(
            sorted({r['error'][:80] for r in errors})) + "\n")
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--seed", type=int, default=1000,
                    help="seed of the procedural objects (1000: calibration set)")
    ap.add_argument("--out", default=None,
                    help="results page (default benchmarks/results/depth.md, or "
                         "depth_seed<SEED>.md for another --seed)")
    args = ap.parse_args()
    if args.out is None:  # another seed's page never overwrites the calibration page
        name = "depth.md" if args.seed == 1000 else f"depth_seed{args.seed}.md"
        args.out = str(ROOT / "benchmarks" / "results" / name)
    with threadpool_limits(1):
        rows = run(args.quick, args.seed)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
    write_result(Path(args.out).with_suffix(".csv"), buf.getvalue())
    text = summarise(rows, args.seed)
    write_result(args.out, text)
    print(text)


if __name__ == "__main__":
    main()

"""Real and real-like depth frames → grasps: handle on the handle, flags, lying objects, latency.

    python benchmarks/bench_real.py            # writes benchmarks/results/real.md (+ .csv)
    python benchmarks/bench_real.py --quick    # fewer rendered frames
    python benchmarks/bench_real.py --seed 2000 --drills 8
                          # the flags' calibration frames (other objects): results/real_seed2000.md
    python benchmarks/bench_real.py --timing-only  # latency alone: results/real_latency.md

Two sets of frames, each fitted with the shipped models (no camera pose: the up direction
comes from the support plane, as on a robot that does not know where its camera is):

- **real frames**: the frames in ``../shared/data/real`` (RealSense-class and textured-stereo
  mugs, hand-drawn object and handle boxes; skipped when absent) and those that
  ``scripts/fetch_real_frames.py`` extracted into ``--real-extra`` (default
  ``../shared/real_extra``, skipped when absent). Each frame with a published mask is
  fitted with it; every frame is fitted with only its object box, as a detector gives it
  (and with that box grown by 15 % each side). The handle grasp is *right* when the warped
  grasp point projects into the hand-drawn handle box.
- **rendered stereo frames** (``core.perception.depth_sim.render_stereo_frame``: RealSense
  D415-class noise, shadows, fattened edges, holes on dark and glossy objects, a wavy table)
  of held-out instances (procedural mugs and drills of seed 1000, never trained on, and the
  YCB mug scan when ``../shared`` is there) in clutter (a touching neighbour and one a few
  centimetres off: YCB cups, bowl, another procedural mug), standing upright or lying on
  their side as they would come to rest (a mug tipped over and rolled onto its handle, a
  drill on a flank: the lowest centre of mass), seen from 0.4–0.9 m. Fitted with the true
  mask and with the mask's box grown by 8 px. A fit is *wrong* when its rotation is > 15°
  off or the completed surface is > 10 mm RMS from the true one (both ways: the completed
  mesh, ``core.space.surface.completed_mesh``, against the object's outer surface,
  ``core.metrics.surface_distances`` with 4,000 area samples each); the handle grasp is
  right within 2 cm of the true one (views whose handle is visible: ≥ 40 px of it
  measured). The true surface is the object's outer surface (``_common.true_surface``: a
  drill's parts overlap, and a fifth of their area lies inside it). The former point
  metric (samples of the raw parts → the nearest of the 1,000 completed points) is in the
  CSV beside it (``points_rms_mm``): it had two floors of its own, the interior faces and
  the dots' spacing (a random 1,000-point sample of a drill's solid reads ~5 mm from it).

The table reports handle-on-handle rates, how often the ``suspect`` flag is raised on wrong
fits (every one should be) and on right ones (false alarms), lying objects right, and the
latency depth frame in memory → grasps (one thread).

``--timing-only`` measures that latency alone, on the real frames' fits (each with its mask,
box and grown box), ``--rounds`` times each, round-robin, one thread: per fit the median
and the fastest run, and over the fits the median of their medians and of their fastest
runs (a shared machine's load only ever adds time: the fastest run is the code's own cost,
the median what a busy machine gives). Each run is timed twice in a row, once with a depth
frame's parameters (``DEPTH_PARAMS``, what the product uses) and once with a cloud's
(``InferenceParams()``: 400 points on the fine level, the tighter stop), which go first in turn:
the baseline measured on the same machine state, and the ratio of each fit's medians.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import time
from collections.abc import Callable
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
from shapespace.core.fit.em_steps import augment_right, e_step_stats
from shapespace.core.fit.params import InferenceParams
from shapespace.core.perception import depth as perception
from shapespace.core.perception import depth_sim
from shapespace.core.perception.camera import intrinsics_from_dict, look_at, project
from shapespace.core.space import load_model
from shapespace.core.transforms import axis_angle_to_matrix, quaternion_to_matrix, rotation_angle
from threadpoolctl import threadpool_limits
from tqdm import tqdm

SHARED = next((p / "shared" / "data" for p in (ROOT, *ROOT.parents)
               if (p / "shared" / "data").is_dir()), ROOT.parent / "shared" / "data")
REAL = SHARED / "real"
YCB = SHARED / "ycb"
WRONG_DEG = 15.0
WRONG_RMS = 0.010
HANDLE_RIGHT = 0.02  # metres, rendered frames
HANDLE_VISIBLE_PX = 40


# ----------------------------------------------------------------------------- real frames


def real_frames(extra: Path | None) -> list[dict]:
    """Every real frame found: ``{name, category, depth, intrinsics, mask|None, bbox,
    handle_bbox|None, rgb|None}``; folders hold ``[<prefix>]depth.npy``, ``camera.json``,
    ``labels.json`` and optionally ``mask.png`` / ``rgb.png``."""
    from PIL import Image

    out = []
    roots = [REAL] + ([extra] if extra is not None else [])
    for root in roots:
        if not root.is_dir():
            continue
        for labels in sorted(root.rglob("*labels.json")):
            prefix = labels.name[: -len("labels.json")]
            folder = labels.parent
            depth_path = folder / f"{prefix}depth.npy"
            cam_path = folder / f"{prefix}camera.json"
            if not (depth_path.exists() and cam_path.exists()):
                continue
            lab = json.loads(labels.read_text())
            mask_path = folder / f"{prefix}mask.png"
            rgb_path = folder / f"{prefix}rgb.png"
            depth = np.load(depth_path, allow_pickle=False).astype(float)
            depth[~np.isfinite(depth) | (depth <= 0)] = np.nan
            out.append({
                "name": f"{folder.name}/{prefix.rstrip('_') or 'frame'}",
                "category": lab.get("category", "drill" if "drill" in lab.get("object", "")
                                    else "mug"),
                "depth": depth,
                "intrinsics": intrinsics_from_dict(json.loads(cam_path.read_text())),
                "mask": np.asarray(Image.open(mask_path)) > 0 if mask_path.exists() else None,
                "bbox": tuple(int(v) for v in lab["bbox_xyxy"]),
                "handle_bbox": lab.get("handle_bbox_xyxy"),
                "rgb": np.asarray(Image.open(rgb_path).convert("RGB")) if rgb_path.exists()
                else None,
            })
    return out


def _grown(bbox, frac: float, w: int, h: int) -> tuple[int, int, int, int]:
    u0, v0, u1, v1 = bbox
    du, dv = int(round(frac * (u1 - u0))), int(round(frac * (v1 - v0)))
    return (max(0, u0 - du), max(0, v0 - dv), min(w, u1 + du), min(h, v1 + dv))


def _handle_point(done) -> np.ndarray:
    g = next(g for g in done.grasps if g.name == "handle")
    return np.asarray(next(p for p in g.poses if p.name == "grasp").position, dtype=float)


def _timed(model, depth, intrinsics, **kw):
    t0 = time.perf_counter()
    try:
        done, error = perception.complete_depth(model, depth, intrinsics, **kw), ""
    except Exception as exc:  # a benchmark records failures rather than stopping
        done, error = None, f"{type(exc).__name__}: {exc}"
    return done, error, time.perf_counter() - t0


def _flag_fields(done) -> dict:
    a = done.assessment
    return {"suspect": bool(a.suspect), "reasons": " | ".join(a.reasons),
            "fit_quality": float(done.result.fit_quality), "scale": float(done.result.scale),
            "points": len(done.observation.points),
            "distance_m": float(np.median(done.observation.points[:, 2])),
            "energy_gap": done.result.energy_gap, "coverage": float(a.coverage),
            "free_space": a.free_space, "contact": a.contact,
            "notes": " | ".join(done.result.notes)}


def _real_jobs(frames) -> list[tuple[str, str, dict, dict]]:
    """``(frame, mode, frame dict, keywords)`` of every real fit (as :func:`run_real`)."""
    jobs = []
    for fr in frames:
        h, w = fr["depth"].shape
        modes = [("mask", {"mask": fr["mask"]})] if fr["mask"] is not None else []
        modes += [("bbox", {"bbox": fr["bbox"]}),
                  ("bbox+15%", {"bbox": _grown(fr["bbox"], 0.15, w, h)})]
        jobs += [(fr["name"], mode, fr, kw) for mode, kw in modes]
    return jobs


def run_real(models, frames) -> list[dict]:
    rows = []
    for _, mode, fr, kw in tqdm(_real_jobs(frames), desc="real fits"):
        done, error, seconds = _timed(models[fr["category"]], fr["depth"],
                                      fr["intrinsics"], **kw)
        row = {"set": "real", "object": fr["name"], "category": fr["category"],
               "pose": "upright", "mode": mode, "seconds": seconds, "error": error,
               "handle_visible": fr["handle_bbox"] is not None}
        if done is None:
            row.update(handle_right=False, wrong=True, suspect=True)
        else:
            row.update(_flag_fields(done))
            if fr["handle_bbox"] is not None:
                u, v = project(_handle_point(done)[None], fr["intrinsics"])[0]
                hb = fr["handle_bbox"]
                row["handle_right"] = bool(hb[0] <= u <= hb[2] and hb[1] <= v <= hb[3])
                row["wrong"] = not row["handle_right"]  # no true pose: the handle decides
            row.setdefault("handle_right", False)
            row.setdefault("wrong", False)
        rows.append(row)
    return rows


# ----------------------------------------------------------------------------- rendered


def _targets(quick: bool, seed: int, drills: int = 3):
    import trimesh

    out = []
    for cat, n in (("mug", 2 if quick else 3), ("drill", 1 if quick else drills)):
        mod = CATEGORIES[cat]
        for i in range(1, n + 1):
            p = mod.sample_params(np.random.default_rng([seed, i]))
            g = next(g for g in mod.ground_truth_grasps(p) if g.name == "handle")
            handle = np.asarray(next(q for q in g.poses if q.name == "grasp").position)
            out.append((cat, f"{cat}_{i}", mod.make_mesh(p), handle))
    ycb_mug = YCB / "mug_025.ply"
    if ycb_mug.exists():
        m = trimesh.load(ycb_mug, force="mesh")
        v = np.asarray(m.vertices)
        far = v[v[:, 0] > 0.8 * v[:, 0].max()]  # the handle's outer part (+x, canonical)
        out.append(("mug", "ycb_mug", m, far.mean(axis=0)))
    return out


def _distractors(seed: int):
    import trimesh

    out = [CATEGORIES["mug"].make_mesh(CATEGORIES["mug"].sample_params(
        np.random.default_rng([seed + 1000, 1])))]
    for name in ("cups/065-c.ply", "cups/065-g.ply", "bowl_024.ply"):
        if (YCB / name).exists():
            out.append(trimesh.load(YCB / name, force="mesh"))
    if len(out) == 1:
        out.append(trimesh.creation.box((0.06, 0.09, 0.12)))
    return out


def _lying(cat: str, mesh) -> np.ndarray:
    """On its side, as it would come to rest: a mug tipped over (a quarter turn about x) and
    rolled about its own axis, a drill turned 50–130° about its chuck axis (y) onto a flank;
    of those, the orientation whose centre of mass sits lowest above the table (the
    potential energy's minimum: where the object stops rolling)."""
    c = np.asarray(mesh.vertices).mean(axis=0)
    v = np.asarray(mesh.vertices) - c
    if cat == "drill":
        cands = [axis_angle_to_matrix(np.array([0.0, 1.0, 0.0]), np.radians(a))
                 for a in range(50, 131, 5)]
    else:
        tip = axis_angle_to_matrix(np.array([1.0, 0.0, 0.0]), np.radians(90.0))
        cands = [tip @ axis_angle_to_matrix(np.array([0.0, 0.0, 1.0]), np.radians(a))
                 for a in range(0, 360, 5)]
    return min(cands, key=lambda R: float(-(v @ R.T)[:, 2].min()))


def _radius(mesh) -> float:
    v = np.asarray(mesh.vertices)
    c = v.mean(axis=0)
    return float(np.max(np.hypot(v[:, 0] - c[0], v[:, 1] - c[1])))


def _scene(target, distractors, rng, lying: bool, cat: str):
    """Target at the origin (random yaw), a touching neighbour and one further off."""
    yaw = axis_angle_to_matrix(np.array([0.0, 0.0, 1.0]), rng.uniform(0, 2 * np.pi))
    R = yaw @ _lying(cat, target) if lying else yaw
    placed, T = depth_sim.place_on_table(target, R)
    r0 = _radius(placed)
    meshes, surfaces = [placed], [depth_sim.Surface(dark=float(rng.choice([0.0, 0.05, 0.15])),
                                                    glossy=bool(rng.random() < 0.5))]
    picks = rng.choice(len(distractors), 2, replace=False)
    angle = rng.uniform(0, 2 * np.pi)
    for k, gap in zip(picks, (rng.uniform(0.0, 0.004), rng.uniform(0.03, 0.08)), strict=True):
        d = distractors[k]
        dyaw = axis_angle_to_matrix(np.array([0.0, 0.0, 1.0]), rng.uniform(0, 2 * np.pi))
        probe, _ = depth_sim.place_on_table(d, dyaw)
        rd = _radius(probe)
        xy = (r0 + rd + gap) * np.array([np.cos(angle), np.sin(angle)]) + \
            placed.bounds.mean(axis=0)[:2]
        moved, _ = depth_sim.place_on_table(d, dyaw, xy=xy)
        meshes.append(moved)
        surfaces.append(depth_sim.Surface(dark=float(rng.choice([0.0, 0.1])), glossy=False))
        angle += rng.uniform(1.6, 3.0)
    return meshes, tuple(surfaces), T


def _views(quick: bool):
    n = 3 if quick else 5
    return [(az, elev, dist) for az, elev, dist in zip(
        np.linspace(0, 360, n, endpoint=False) + 20, (35, 55, 45, 65, 30)[:n],
        (0.45, 0.6, 0.75, 0.9, 0.55)[:n], strict=True)]


def _handle_visible(frame, handle_cam: np.ndarray) -> bool:
    uv = np.rint(project(handle_cam[None], frame.intrinsics)[0]).astype(int)
    h, w = frame.depth.shape
    r = 12
    u0, u1 = max(0, uv[0] - r), min(w, uv[0] + r + 1)
    v0, v1 = max(0, uv[1] - r), min(h, uv[1] + r + 1)
    if u0 >= u1 or v0 >= v1:
        return False
    patch = frame.depth[v0:v1, u0:u1]
    own = frame.object_mask[v0:v1, u0:u1] & np.isfinite(patch)
    return int((own & (np.abs(patch - handle_cam[2]) < 0.02)).sum()) >= HANDLE_VISIBLE_PX


def run_rendered(models, quick: bool, seed: int, drills: int = 3) -> list[dict]:
    rows = []
    targets, distractors = _targets(quick, seed, drills), _distractors(seed)
    views = _views(quick)
    bar = tqdm(total=len(targets) * 2 * len(views), desc="stereo frames")
    for ti, (cat, name, mesh, handle) in enumerate(targets):
        samples = mesh.sample(4000, seed=0) if "seed" in mesh.sample.__code__.co_varnames \
            else mesh.sample(4000)
        solid = true_surface(mesh)
        for lying in (False, True):
            rng = np.random.default_rng([seed, ti, lying])
            meshes, surfaces, obj_to_world = _scene(mesh, distractors, rng, lying, cat)
            centre = meshes[0].bounds.mean(axis=0)
            for az, elev, dist in views:
                a, e = np.radians(az), np.radians(elev)
                eye = centre + dist * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a),
                                                np.sin(e)])
                frame = depth_sim.render_stereo_frame(meshes, look_at(eye, centre), rng=rng,
                                                      surfaces=surfaces)
                bar.update(1)
                obj_to_cam = np.linalg.inv(frame.camera_pose) @ obj_to_world
                handle_cam = obj_to_cam[:3, :3] @ handle + obj_to_cam[:3, 3]
                seen = frame.object_mask & np.isfinite(frame.depth)
                if seen.sum() < 200:
                    continue
                vv, uu = np.nonzero(seen)
                h, w = seen.shape
                box = (max(0, uu.min() - 8), max(0, vv.min() - 8), min(w, uu.max() + 9),
                       min(h, vv.max() + 9))
                for mode, kw in (("mask", {"mask": seen}), ("bbox", {"bbox": box})):
                    done, error, seconds = _timed(models[cat], frame.depth, frame.intrinsics,
                                                  **kw)
                    row = {"set": "stereo", "object": name, "category": cat,
                           "pose": "lying" if lying else "upright", "mode": mode,
                           "seconds": seconds, "error": error, "azimuth": round(az),
                           "distance_m": dist,
                           "handle_visible": _handle_visible(frame, handle_cam)}
                    if done is None:
                        row.update(handle_right=False, wrong=True, suspect=True)
                        rows.append(row)
                        continue
                    row.update(_flag_fields(done))
                    res = done.result
                    rot = float(np.degrees(rotation_angle(
                        quaternion_to_matrix(res.rotation).T @ obj_to_cam[:3, :3])))
                    surface, points_rms = completion_errors(models[cat], res, samples, solid,
                                                            obj_to_cam)
                    rms = surface.rms
                    row.update(rot_deg=rot, rms_mm=1000 * rms,
                               missed_rms_mm=1000 * surface.true_to_completed_rms,
                               invented_rms_mm=1000 * surface.completed_to_true_rms,
                               points_rms_mm=1000 * points_rms,
                               wrong=not (rot <= WRONG_DEG and rms <= WRONG_RMS),
                               handle_right=bool(np.linalg.norm(_handle_point(done) - handle_cam)
                                                 <= HANDLE_RIGHT))
                    rows.append(row)
    bar.close()
    return rows


# ----------------------------------------------------------------------------- report


def _rate(k: int, n: int) -> str:
    return f"{k}/{n} ({k / n:.0%})" if n else "–"


def summarise(rows: list[dict], command: str) -> str:
    out = ["# Real and real-like depth frames → grasps\n",
           f"Command: `{command}` (one thread, no camera pose: up from the support plane). "
           "Wrong: rotation > 15° or the completed surface > 10 mm RMS (both ways) from the "
           "object's outer surface (rendered), the handle grasp outside the "
           "hand-drawn handle box (real). Handle right: inside the handle box (real), within "
           "2 cm of the true handle grasp (rendered), on views whose handle is visible.\n"]
    header = ["subset", "fits", "handle right (visible)", "wrong", "flagged wrong",
              "flagged right (false alarms)", "p50 ms", "p95 ms"]
    table = []

    def line(label, sel):
        if not sel:
            return
        vis = [r for r in sel if r.get("handle_visible")]
        wrong = [r for r in sel if r["wrong"]]
        right = [r for r in sel if not r["wrong"]]
        lat = 1000 * np.array([r["seconds"] for r in sel])
        table.append([label, len(sel), _rate(sum(r["handle_right"] for r in vis), len(vis)),
                      len(wrong), _rate(sum(r["suspect"] for r in wrong), len(wrong)),
                      _rate(sum(r["suspect"] for r in right), len(right)),
                      f"{np.median(lat):.0f}", f"{np.percentile(lat, 95):.0f}"])

    for s in ("real", "stereo"):
        for mode in ("mask", "bbox", "bbox+15%"):
            line(f"{s}, {mode}", [r for r in rows if r["set"] == s and r["mode"] == mode])
    st = [r for r in rows if r["set"] == "stereo"]
    for cat in ("mug", "drill"):
        for pose in ("upright", "lying"):
            line(f"stereo {cat}s {pose}", [r for r in st if r["category"] == cat
                                             and r["pose"] == pose])
    line("all", rows)
    out.append(markdown_table(header, table))
    lying_drills = [r for r in st if r["category"] == "drill" and r["pose"] == "lying"]
    if lying_drills:
        out.append(f"\nLying drills right (rotation ≤ 15° and surface RMS ≤ 10 mm): "
                   f"{_rate(sum(not r['wrong'] for r in lying_drills), len(lying_drills))}.\n")
    out.append("\nWhich reasons flag which fits (a fit may give several):\n")
    out.append(reason_table([r for r in rows if not r["error"]], lambda r: r["wrong"]))
    real = [r for r in rows if r["set"] == "real"]
    if real:
        out.append("\nReal frames one by one:\n")
        out.append(markdown_table(
            ["frame", "mode", "handle right", "suspect", "fit quality", "scale", "ms", "reasons"],
            [[r["object"], r["mode"], r.get("handle_right", "–"), r["suspect"],
              f"{r.get('fit_quality', float('nan')):.2f}", f"{r.get('scale', float('nan')):.2f}",
              f"{1000 * r['seconds']:.0f}", r.get("reasons", r["error"])[:120]]
             for r in real]))
    errors = [r for r in rows if r["error"]]
    if errors:
        out.append(f"\n{len(errors)} fits failed: " + "; ".join(
            sorted({r['error'][:100] for r in errors})) + "\n")
    return "\n".join(out)


REFERENCE_ESTEPS = 30  # the reference workload: this many fixed 350 x 350 E-steps


def _reference_workload() -> Callable[[], float]:
    """A fixed piece of the fit's own inner loop (``REFERENCE_ESTEPS`` E-steps of 350 model
    against 350 observed points, the fine level's size): a function that runs it and returns
    its seconds. Timed beside every fit, it shows how much this machine's state alone moves a
    timing over the same rounds (its work never changes)."""
    rng = np.random.default_rng(0)
    T = rng.normal(size=(350, 3))
    Y = T + rng.normal(scale=0.05, size=T.shape)
    Y_aug = augment_right(Y)

    def run() -> float:
        t0 = time.perf_counter()
        for _ in range(REFERENCE_ESTEPS):
            e_step_stats(T, Y, 0.01, 0.1, "cpd", Y_aug)
        return time.perf_counter() - t0
    return run


def run_timing(models, frames, rounds: int) -> list[dict]:
    """Seconds of every real fit, ``rounds`` times round-robin, with a depth frame's
    parameters and with a cloud's (alternating which goes first), and of the reference
    workload right after each pair: ``{object, mode, runs, cloud_runs, reference_runs}``."""
    jobs = _real_jobs(frames)
    configs = {"depth": perception.DEPTH_PARAMS, "cloud": InferenceParams()}
    runs: dict[str, list[list[float]]] = {c: [[] for _ in jobs] for c in configs}
    reference, ref_runs = _reference_workload(), [[] for _ in jobs]
    for r in tqdm(range(rounds), desc="timing rounds"):
        for k, (_, _, fr, kw) in enumerate(jobs):
            order = list(configs) if (r + k) % 2 == 0 else list(configs)[::-1]
            for c in order:
                t0 = time.perf_counter()
                perception.complete_depth(models[fr["category"]], fr["depth"],
                                          fr["intrinsics"], params=configs[c], **kw)
                runs[c][k].append(time.perf_counter() - t0)
            ref_runs[k].append(reference())
    return [{"object": name, "mode": mode, "runs": d, "cloud_runs": c, "reference_runs": ref}
            for (name, mode, _, _), d, c, ref in zip(jobs, runs["depth"], runs["cloud"],
                                                      ref_runs, strict=True)]


def summarise_timing(rows: list[dict], command: str) -> str:
    """The latency page: per fit the median and fastest run, over the fits the medians;
    beside them the same fits with a cloud's parameters, timed in the same rounds."""
    def ms(key: str, f) -> list[float]:
        return [1000 * float(f(r[key])) for r in rows]

    med, best = ms("runs", np.median), ms("runs", np.min)
    cmed, cbest = ms("cloud_runs", np.median), ms("cloud_runs", np.min)
    ratio = [m / c for m, c in zip(med, cmed, strict=True)]
    out = ["# Real depth frames → grasps: latency\n",
           f"Command: `{command}` (one thread, in process, depth frame in memory → grasps; "
           f"{len(rows[0]['runs']) if rows else 0} runs of each fit, round-robin; each run "
           "timed with a depth frame's parameters, `DEPTH_PARAMS`, and right before or after "
           "it, in turn, with a cloud's, `InferenceParams()`).\n"]
    out.append(markdown_table(
        ["parameters", "fits", "median over fits of each fit's median ms", "median over fits "
         "of each fit's fastest ms", "fastest ms (range over fits)", "goal"],
        [[name, len(rows), f"{np.median(m):.0f}" if rows else "–",
          f"{np.median(b):.0f}" if rows else "–",
          f"{min(b):.0f}–{max(b):.0f}" if rows else "–", goal]
         for name, m, b, goal in (("depth frame (DEPTH_PARAMS)", med, best, "p50 ≤ 100 ms"),
                                  ("cloud (InferenceParams())", cmed, cbest, "–"))]))
    if rows:
        out.append(f"\nDepth over cloud parameters, per fit (ratio of medians): median "
                   f"{np.median(ratio):.3f}, range {min(ratio):.3f}–{max(ratio):.3f}.\n")
        ref = 1000 * np.concatenate([r["reference_runs"] for r in rows])

        def spread(key: str) -> float:  # median over the fits of each one's median / fastest
            return float(np.median([np.median(r[key]) / np.min(r[key]) for r in rows]))
        out.append(
            f"\nThe machine's own spread over the same rounds: a fixed workload "
            f"({REFERENCE_ESTEPS} E-steps of 350 × 350 points, the fine level's inner loop; its "
            f"work never changes) timed after every pair of fits took median "
            f"{np.median(ref):.1f} ms, fastest {ref.min():.1f} ms, slowest {ref.max():.1f} ms. "
            f"Median / fastest of the runs beside each fit, median over the fits: the workload "
            f"{spread('reference_runs'):.2f}, the fits themselves (depth-frame parameters) "
            f"{spread('runs'):.2f}.\n")
    out.append("\nFit by fit:\n")
    out.append(markdown_table(
        ["frame", "mode", "median ms", "fastest ms", "cloud params median ms", "ratio"],
        [[r["object"], r["mode"], f"{m:.0f}", f"{b:.0f}", f"{c:.0f}", f"{q:.3f}"]
         for r, m, b, c, q in zip(rows, med, best, cmed, ratio, strict=True)]))
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--seed", type=int, default=1000, help="seed of the held-out instances")
    ap.add_argument("--drills", type=int, default=3,
                    help="procedural drills rendered (instances 1..N of the seed)")
    ap.add_argument("--real-extra", default=str(SHARED.parent / "real_extra"),
                    help="folder of frames written by scripts/fetch_real_frames.py")
    ap.add_argument("--no-rendered", action="store_true", help="only the real frames")
    ap.add_argument("--timing-only", action="store_true",
                    help="only the latency of the real frames' fits (writes real_latency.md)")
    ap.add_argument("--rounds", type=int, default=10,
                    help="runs of each fit (--timing-only; even, so that each parameter set "
                         "goes first equally often)")
    ap.add_argument("--out", default=None,
                    help="results page (default benchmarks/results/real.md, "
                         "real_seed<SEED>.md for another --seed, or real_latency.md with "
                         "--timing-only)")
    args = ap.parse_args()
    results = ROOT / "benchmarks" / "results"
    models = {c: load_model(ROOT / "models" / c) for c in ("mug", "drill")}
    extra = Path(args.real_extra)
    with threadpool_limits(1):
        frames = real_frames(extra if extra.is_dir() else None)
        if frames:  # warm up caches (k-d trees, imports) outside the timings
            perception.complete_depth(models[frames[0]["category"]], frames[0]["depth"],
                                      frames[0]["intrinsics"], bbox=frames[0]["bbox"])
        if args.timing_only:
            if not frames:
                raise SystemExit(f"no real frames under {REAL} or {extra}: nothing to time")
            rounds = max(2, args.rounds + args.rounds % 2)  # even: both orders equally often
            text = summarise_timing(run_timing(models, frames, rounds),
                                    f"python benchmarks/bench_real.py --timing-only "
                                    f"--rounds {rounds}")
            write_result(args.out or results / "real_latency.md", text)
            print(text)
            return
        rows = run_real(models, frames)
        if not args.no_rendered:
            rows += run_rendered(models, args.quick, args.seed, max(1, args.drills))
    keys = sorted({k for r in rows for k in r})
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys)
    w.writeheader()
    w.writerows(rows)
    # another seed's page never overwrites the main one
    out = Path(args.out or results / ("real.md" if args.seed == 1000
                                      else f"real_seed{args.seed}.md"))
    write_result(out.with_suffix(".csv"), buf.getvalue())
    command = "python benchmarks/bench_real.py" + (" --quick" if args.quick else "") + \
        (f" --seed {args.seed}" if args.seed != 1000 else "") + \
        (f" --drills {args.drills}" if args.drills != 3 else "") + \
        (" --no-rendered" if args.no_rendered else "")
    text = summarise(rows, command)
    write_result(out, text)
    print(text)


if __name__ == "__main__":
    main()

"""Benchmark of shape inference (CLS) against non-rigid CPD on held-out partial views.

    flock /tmp/shapespace-heavy.lock python benchmarks/bench_inference.py [--quick]

For each category with a shipped model (``models/mug``, ``models/drill``): held-out generated
instances (``--seed``, default 1000; index 0, the canonical parameters, is skipped), single
partial views from ``sampling.view_directions`` (voxel-downsampled to ≤ ``--max-points``), with
Gaussian noise and a rigid misalignment (random axis by ``--rotation`` rad about the view's
centroid, plus a random translation of ``--translation`` m). The ground truth (the noiseless
full view, and the instance's ground-truth grasps) gets the same rigid map.

Measured on exactly the same clouds:
* latency of ``core.fit.inference.infer`` (p50/p95, ms, multi-start included) and of
  ``core.registration.cpd.nonrigid_cpd`` (canonical -> view, β=1, λ=3, w=0.1), and their ratio;
* completion error (METHOD.md §5: mean over GT points of the squared NN distance, mm²);
* grasp transfer error of CLS (position mm, orientation degrees, per grasp: mean over all
  poses of the grasp, and of the grasp pose alone);
* the ``ambiguous`` flag, against whether the first grasp's region is in view;
* pose recovery over yaw misalignment about the up axis (0..180°): success = rotation error
  < 15° and RMS completion error < 10 mm.

Variants (``--variants``) run other ``InferenceParams`` on the same views (e.g. the "paper"
energy order, no latent prior). Prints a Markdown report and writes
``benchmarks/results/inference.md``.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from shapespace.core.data.categories import CATEGORIES, instance_params  # noqa: E402
from shapespace.core.data.sampling import (  # noqa: E402
    full_view,
    partial_view,
    random_axis_rotation,
    random_translation,
    view_directions,
    voxel_downsample,
)
from shapespace.core.evaluation.experiments import (  # noqa: E402
    Perturbation,
    apply_perturbation,
    transform_grasps,
)
from shapespace.core.fit.inference import InferenceParams, infer  # noqa: E402
from shapespace.core.grasping.warp import warp_poses  # noqa: E402
from shapespace.core.metrics import completion_error, grasp_errors  # noqa: E402
from shapespace.core.registration.cpd import nonrigid_cpd  # noqa: E402
from shapespace.core.space import canonical_shape, load_model  # noqa: E402
from shapespace.core.transforms import axis_angle_to_matrix, quaternion_to_matrix, rotation_angle  # noqa: E402

VARIANTS = {
    "default": {},
    "paper": {"energy": "paper"},
    "no-prior": {"prior": 0.0},
    "prior5": {"prior": 5.0},
    "prior10": {"prior": 10.0},
    "prior3": {"prior": 3.0},
    "prior30": {"prior": 30.0},
    "prior100": {"prior": 100.0},
    "no-scale": {"estimate_scale": False},
    "rotprior": {"rotation_prior": 20.0},
    "starts16": {"starts": 16},
    "fit250": {"fit_points": 250, "model_points": 250},
    "fit600": {"fit_points": 600, "model_points": 600},
    "coarse100": {"coarse_points": 100},
    "fast": {"coarse_points": 100, "fit_points": 300, "model_points": 300},
    "fit300": {"fit_points": 300, "model_points": 300},
    "starts15it": {"start_iterations": 15},
    "finalists1": {"finalists": 1},
    "no-retry": {"retry_quality": None},
    # the refinement keeps the canonical points hidden behind the observed surface (before)
    "no-occlusion": {"occlusion": False},
    "tol1e-4": {"tolerance": 1e-4},  # the convergence tolerance before the occlusion step
    "finalists3": {"finalists": 3},
    # no coarse-level refinement: the finalists go straight to the fine subsets, with the
    # tighter tolerance that needed (the schedule before; it had one finalist, 15 start its.)
    "single-level": {"coarse_iterations": 0, "tolerance": 1e-5},
}


def views_of(category: str, args, rng_seed: int):
    """Yield ``(instance, view, mesh-derived case dict)`` for the held-out instances."""
    module = CATEGORIES[category]
    dirs = view_directions(args.views)
    for i in range(1, args.instances + 1):
        params = instance_params(category, i, args.seed)
        mesh = module.make_mesh(params)
        gt = full_view(mesh, n_points=2000)
        grasps = module.ground_truth_grasps(params)
        if args.full_view:  # the full shape itself (one "view" per instance)
            yield i, 0, mesh, gt, gt, grasps, np.random.default_rng([rng_seed, i, 0])
            continue
        for v, d in enumerate(dirs):
            raw = partial_view(mesh, d)
            if len(raw) > args.max_points:
                raw = voxel_downsample(raw, args.max_points)
            yield i, v, mesh, raw, gt, grasps, np.random.default_rng([rng_seed, i, v])


def perturb(raw, gt, grasps, R, t, sigma, rng):
    pert = Perturbation("misalign", 0.0, rotation=R, translation=t, sigma=sigma)
    observed, center = apply_perturbation(raw, pert, rng)
    return observed, pert.rigid(gt, center), transform_grasps(grasps, pert, center)


def run_category(category: str, args) -> dict:
    folder = Path(args.models_dir) / category
    if not (folder / "model.json").exists():
        print(f"[{category}] no shipped model at {folder}: skipped", file=sys.stderr)
        return {}
    model = load_model(folder)
    canonical_m = canonical_shape(model)
    variants = {name: replace(InferenceParams(), **VARIANTS[name]) for name in args.variants}
    rows: dict[str, list[dict]] = {name: [] for name in variants}
    cpd_rows: list[dict] = []
    yaw_rows: list[dict] = []
    cases = list(views_of(category, args, 0))
    t_start = time.perf_counter()
    for k, (_i, _v, _mesh, raw, gt, grasps, rng) in enumerate(cases):
        R = random_axis_rotation(args.rotation, rng)
        t = random_translation(args.translation, rng)
        observed, gt_obs, grasps_obs = perturb(raw, gt, grasps, R, t, args.noise, rng)
        # is the first grasp's region in view? >= 10 raw points within 10 mm of the surface
        # patch nearest to the grasp (the grasp itself may sit inside a handle)
        anchor = np.asarray(grasps[0].poses[-1].position)
        reach = float(np.linalg.norm(gt - anchor, axis=1).min()) + 0.010
        visible = int((np.linalg.norm(raw - anchor, axis=1) < reach).sum()) >= 10
        for name, params in variants.items():
            res = infer(model, observed, params)
            warped = warp_poses(model, res.latent, model.grasps, res.rotation, res.translation,
                                res.scale)
            row = {
                "seconds": res.seconds,
                "error": completion_error(gt_obs, res.completed),
                "rot_err": math.degrees(
                    float(rotation_angle(quaternion_to_matrix(res.rotation).T @ R))),
                "fit_quality": res.fit_quality,
                "points": len(observed),
                "ambiguous": res.ambiguous,
                "visible": visible,
            }
            for g in grasps_obs:
                mine = [w for w in warped if w.name == g.name]
                if mine:
                    row[f"{g.name}_mm"], row[f"{g.name}_deg"] = grasp_errors(mine, [g])
                    row[f"{g.name}_last_mm"], _ = grasp_errors(mine, [g], last_only=True)
            rows[name].append(row)
        if not args.no_cpd:
            t0 = time.perf_counter()
            cpd = nonrigid_cpd(canonical_m, observed, beta=1.0, lam=3.0, w=0.1,
                               max_iterations=100)
            cpd_rows.append({"seconds": time.perf_counter() - t0,
                             "error": completion_error(gt_obs, np.asarray(cpd.deformed))})
        if args.progress:
            print(f"\r[{category}] view {k + 1}/{len(cases)}  {time.perf_counter() - t_start:.0f}s",
                  end="", file=sys.stderr, flush=True)
    if args.progress:
        print(file=sys.stderr)
    # yaw sweep on the first views of each instance (same noise, no other misalignment)
    for i, v, _mesh, raw, gt, grasps, _rng in cases:
        if v >= args.yaw_views:
            continue
        for yaw in args.yaw:
            R = axis_angle_to_matrix([0.0, 0.0, 1.0], math.radians(yaw))
            observed, gt_obs, _ = perturb(raw, gt, grasps, R, np.zeros(3), args.noise,
                                          np.random.default_rng([7, i, v]))
            res = infer(model, observed, variants.get("default", InferenceParams()))
            rot_err = math.degrees(float(rotation_angle(quaternion_to_matrix(res.rotation).T @ R)))
            err = completion_error(gt_obs, res.completed)
            yaw_rows.append({"yaw": yaw, "rot_err": rot_err, "error": err,
                             "ok": rot_err < 15.0 and math.sqrt(err) * 1000 < 10.0,
                             "start": res.start, "ambiguous": res.ambiguous})
    return {"model": model, "rows": rows, "cpd": cpd_rows, "yaw": yaw_rows, "cases": len(cases)}


def pct(values, q):
    return float(np.percentile(np.asarray(values, dtype=float), q))


def report(results: dict, args) -> str:
    views = "the full view" if args.full_view else f"{args.views} partial views"
    lines = [
        "# Inference benchmark (CLS vs non-rigid CPD)",
        "",
        f"Held-out instances: {args.instances} per category (seed {args.seed}, index 0 "
        f"skipped), {views} each (≤ {args.max_points} points), noise σ = "
        f"{1000 * args.noise:g} mm, misalignment: random axis {math.degrees(args.rotation):.1f}° "
        f"+ {1000 * args.translation:g} mm. CPD: canonical → view, β=1, λ=3, w=0.1, "
        "≤ 100 iterations. Error = mean over GT points of the squared NN distance (mm²).",
        "",
        "| category | method | M | latency p50 ms | p95 ms | completion err mm² (mean / "
        "median) | rot err ° (median) | fit quality | grasp errors mm / ° (median; in brackets: "
        "mm of the grasp pose alone) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for cat, r in results.items():
        if not r:
            continue
        M = r["model"].points
        for name, rows in r["rows"].items():
            ms = [1000 * x["seconds"] for x in rows]
            err = [1e6 * x["error"] for x in rows]
            grasp_names = sorted({k[:-8] for x in rows for k in x if k.endswith("_last_mm")})
            g = "; ".join(
                f"{n} {np.median([x[n + '_mm'] for x in rows]):.1f} / "
                f"{np.median([x[n + '_deg'] for x in rows]):.1f} "
                f"({np.median([x[n + '_last_mm'] for x in rows]):.1f})"
                for n in grasp_names
            )
            lines.append(
                f"| {cat} | CLS {name} | {M} | {pct(ms, 50):.0f} | {pct(ms, 95):.0f} | "
                f"{np.mean(err):.2f} / {np.median(err):.2f} | "
                f"{np.median([x['rot_err'] for x in rows]):.1f} | "
                f"{np.median([x['fit_quality'] for x in rows]):.2f} | {g} |"
            )
        if r["cpd"]:
            ms = [1000 * x["seconds"] for x in r["cpd"]]
            err = [1e6 * x["error"] for x in r["cpd"]]
            lines.append(
                f"| {cat} | CPD | {M} | {pct(ms, 50):.0f} | {pct(ms, 95):.0f} | "
                f"{np.mean(err):.2f} / {np.median(err):.2f} | – | – | – |"
            )
    lines += ["", "Speed-up (CPD p50 / CLS default p50) and error ratio (CPD mean / CLS mean):", ""]
    for cat, r in results.items():
        if r and r["cpd"] and "default" in r["rows"]:
            cls = r["rows"]["default"]
            speed = pct([x["seconds"] for x in r["cpd"]], 50) / pct(
                [x["seconds"] for x in cls], 50)
            ratio = np.mean([x["error"] for x in r["cpd"]]) / np.mean([x["error"] for x in cls])
            lines.append(f"- {cat}: {speed:.1f}x faster, CPD error / CLS error = {ratio:.2f}")
    lines += ["", "Grasp transfer success (default CLS; all poses of the grasp within 5 mm and "
              "10°), fraction of views:", ""]
    for cat, r in results.items():
        if r and "default" in r["rows"]:
            rows = r["rows"]["default"]
            names = sorted({k[:-8] for x in rows for k in x if k.endswith("_last_mm")})
            def ok(n: str, key: str, rows: list = rows) -> float:
                return float(np.mean([x[key] <= 5 and x[n + "_deg"] <= 10 for x in rows]))

            parts = [f"{n} {ok(n, n + '_mm'):.2f} (grasp pose alone {ok(n, n + '_last_mm'):.2f})"
                     for n in names]
            lines.append(f"- {cat}: " + ", ".join(parts))
    lines += ["", "Ambiguity flag (default CLS): views flagged `ambiguous`, split by whether the "
              "first grasp's region is in view (>= 10 points within 10 mm of its nearest "
              "surface patch); grasp errors (median mm / °, all poses; grasp pose alone in "
              "brackets) on the views *not* flagged:", ""]
    for cat, r in results.items():
        if r and "default" in r["rows"]:
            rows = r["rows"]["default"]
            hid = [x for x in rows if not x["visible"]]
            vis = [x for x in rows if x["visible"]]
            kept = [x for x in rows if not x["ambiguous"]]
            names = sorted({k[:-8] for x in rows for k in x if k.endswith("_last_mm")})
            g = "; ".join(
                f"{n} {np.median([x[n + '_mm'] for x in kept]):.1f} / "
                f"{np.median([x[n + '_deg'] for x in kept]):.1f} "
                f"({np.median([x[n + '_last_mm'] for x in kept]):.1f})"
                for n in names) if kept else "–"
            lines.append(
                f"- {cat}: flagged {sum(x['ambiguous'] for x in hid)} of {len(hid)} views with "
                f"the grasp region hidden, {sum(x['ambiguous'] for x in vis)} of {len(vis)} with "
                f"it in view; unflagged views ({len(kept)}): {g}")
    lines += ["", "Pose recovery over yaw about the up axis (success = rotation error < 15° and "
              "RMS completion error < 10 mm; in brackets: median rotation error °, views; success "
              "among the views not flagged `ambiguous`; failures that were flagged):", "",
              "| category | " + " | ".join(f"{y:g}°" for y in args.yaw) + " |",
              "|---|" + "---|" * len(args.yaw)]
    for cat, r in results.items():
        if r and r["yaw"]:
            cells = []
            for y in args.yaw:
                at = [x for x in r["yaw"] if x["yaw"] == y]
                ok = [x["ok"] for x in at]
                rot = np.median([x["rot_err"] for x in at])
                clear = [x["ok"] for x in at if not x["ambiguous"]]
                flagged = sum(x["ambiguous"] for x in at if not x["ok"])
                cells.append(f"{np.mean(ok):.2f} ({rot:.1f}°, {len(ok)}; unflagged "
                             f"{np.mean(clear) if clear else float('nan'):.2f}, failures "
                             f"flagged {flagged}/{len(ok) - sum(ok)})")
            lines.append(f"| {cat} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--categories", nargs="+", default=["mug", "drill"])
    ap.add_argument("--instances", type=int, default=6)
    ap.add_argument("--views", type=int, default=6)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--max-points", type=int, default=2000)
    ap.add_argument("--noise", type=float, default=0.002)
    ap.add_argument("--rotation", type=float, default=math.pi / 8)
    ap.add_argument("--translation", type=float, default=0.02)
    ap.add_argument("--yaw", type=float, nargs="+", default=[0, 30, 60, 100, 140, 180],
                    help="degrees; off the 45° start grid on purpose")
    ap.add_argument("--yaw-views", type=int, default=2, help="views per instance in the yaw sweep")
    ap.add_argument("--variants", nargs="+", default=["default", "paper", "no-prior"],
                    choices=sorted(VARIANTS))
    ap.add_argument("--no-cpd", action="store_true")
    ap.add_argument("--models-dir", default=str(ROOT / "models"))
    ap.add_argument("--quick", action="store_true", help="2 instances x 3 views")
    ap.add_argument("--full-view", action="store_true",
                    help="fit the (noisy, misaligned) full view instead of partial views")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "inference.md"))
    ap.add_argument("--no-progress", dest="progress", action="store_false")
    args = ap.parse_args(argv)
    if args.quick:
        args.instances, args.views, args.yaw_views = 2, 3, 1
    results = {cat: run_category(cat, args) for cat in args.categories}
    text = report(results, args)
    print(text)
    if args.out:
        from shapespace.core.data.io import atomic_write_text

        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(args.out, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""A folder turned, moved and half in millimetres, trained with alignment, against the same
folder trained as it was made (aligned).

For each set (procedural mugs; the YCB stacking cups of ../shared/data when present) the
training meshes are each turned by a random rotation, moved, and every second one scaled to
millimetres; ``align_instances`` brings them back and a model is trained on the result.
Measured: the alignment error (original → aligned rotation against the canonical's, degrees;
the up alone for instances symmetric about up) and the completion error (RMS mm, ground
truth → completion) on partial views of held-out instances, for both models. Both pick
their canonical with ``pose_free_canonical`` (``train``'s criterion on farthest-point samples:
the same instance whatever the folder's pose), as ``train --align`` does; the folder as made
is also trained with ``train``'s own search, whose pick moves with the folder's frame.

    flock /tmp/shapespace-heavy.lock python benchmarks/bench_align.py [--quick]

Writes ``benchmarks/results/align.md``.
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from _common import write_result
from shapespace.core.data.categories import CATEGORIES
from shapespace.core.data.io import load_mesh
from shapespace.core.data.sampling import full_view, partial_view, view_directions
from shapespace.core.fit import InferenceParams, infer
from shapespace.core.metrics import completion_error
from shapespace.core.space import AlignParams, TrainParams, align_instances, train
from shapespace.core.space.alignment import pose_free_canonical
from shapespace.core.transforms import random_rotation, rotation_angle

ROOT = Path(__file__).resolve().parents[1]
CUPS = [ROOT.parent / "shared" / "data" / "ycb" / "cups", Path("/work/shared/data/ycb/cups")]


def scramble(meshes: dict, rng: np.random.Generator):
    out, truth = {}, {}
    for i, (n, m) in enumerate(sorted(meshes.items())):
        t = np.eye(4)
        t[:3, :3] = random_rotation(rng)
        t[:3, 3] = rng.uniform(-0.5, 0.5, 3)
        mm = m.copy()
        mm.apply_transform(t)
        if i % 2:
            mm.apply_scale(1000.0)
        out[n], truth[n] = mm, t[:3, :3]
    return out, truth


def completion_rms(model, held: dict, views: int, rng) -> float:
    errs = []
    for m in held.values():
        gt = full_view(m, n_points=2000)
        for d in view_directions(views):
            view = partial_view(m, d + rng.normal(0, 0.05, 3))
            fit = infer(model, view, InferenceParams(starts=8))
            errs.append(completion_error(gt, fit.completed))
    return 1000.0 * math.sqrt(float(np.mean(errs)))


def run_set(label, train_meshes, held, args, rng):
    t0 = time.perf_counter()
    scrambled, truth = scramble(train_meshes, rng)
    n = int(args.points * 2.5)
    clean = {k: full_view(m, n_points=n) for k, m in train_meshes.items()}
    messy = {k: full_view(m, n_points=max(n, 1500)) for k, m in scrambled.items()}
    al = align_instances(messy, AlignParams(symmetric_yaw=args.symmetric_yaw))
    by = al.by_name()
    ref = by[al.canonical].rotation @ truth[al.canonical]
    rows = []
    for k in sorted(train_meshes):
        comp = by[k].rotation @ truth[k]
        full = math.degrees(rotation_angle(comp @ ref.T))
        up = math.degrees(math.acos(np.clip((comp.T @ [0, 0, 1]) @ (ref.T @ [0, 0, 1]), -1, 1)))
        rows.append((k, by[k].unit, by[k].symmetric, by[k].outlier, full, up))
    aligned = {k: by[k].apply(messy[k]) for k in al.kept()}
    params = TrainParams(points=args.points, workers=args.workers)
    # the folder as made, with train's own canonical search (its voxel grid is fixed to the
    # axes: the pick depends on the folder's frame) and with the pose-free choice
    m_auto = train(clean, params, name="clean", category=label, progress=False)
    c_clean, _ = pose_free_canonical(clean, params)
    c_align, _ = pose_free_canonical(aligned, params)
    if args.same_canonical:  # the canonical the folder as made chose: alignment alone compared
        c_align = m_auto.card["canonical_instance"]
    m_clean = (m_auto if c_clean == m_auto.card["canonical_instance"] else
               train(clean, replace(params, canonical=c_clean), name="clean", category=label,
                     progress=False))
    m_align = train(aligned, replace(params, canonical=c_align), name="aligned",
                    category=label, progress=False)
    print(f"{label}: canonical as made: {m_auto.card['canonical_instance']} (train auto), "
          f"{c_clean} (pose-free); scrambled + align: {c_align}", flush=True)
    e_auto = completion_rms(m_auto, held, args.views, np.random.default_rng(1))
    e_clean = (e_auto if m_clean is m_auto else
               completion_rms(m_clean, held, args.views, np.random.default_rng(1)))
    e_align = completion_rms(m_align, held, args.views, np.random.default_rng(1))
    canon = (m_auto.card["canonical_instance"], c_clean, c_align)
    return rows, (e_auto, e_clean, e_align), canon, al, time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="6 mugs, 2 held out, 2 views")
    ap.add_argument("--points", type=int, default=600)
    ap.add_argument("--views", type=int, default=4)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--symmetric-yaw", choices=("zero", "registered"), default="zero")
    ap.add_argument("--only", choices=("mugs", "cups"), default=None)
    ap.add_argument("--same-canonical", action="store_true",
                    help="train the aligned folder with the canonical the clean folder chose")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "align.md"))
    args = ap.parse_args()
    if args.quick:
        args.views = 2
    rng = np.random.default_rng(args.seed)
    mug = CATEGORIES["mug"]
    n_train, n_held = (6, 2) if args.quick else (12, 3)
    r0 = np.random.default_rng(0)
    train_mugs = {f"mug_{i:03d}": mug.make_mesh(mug.sample_params(r0)) for i in range(n_train)}
    r1 = np.random.default_rng(1000)
    held_mugs = {f"held_{i}": mug.make_mesh(mug.sample_params(r1)) for i in range(n_held)}
    sets = [] if args.only == "cups" else [("procedural mugs", train_mugs, held_mugs)]
    cups = next((p for p in CUPS if p.is_dir()), None)
    if cups is not None and args.only != "mugs":
        files = sorted(cups.glob("*.ply"))
        meshes = {f.stem: load_mesh(f) for f in files}
        names = sorted(meshes)
        held = names[-3:] if not args.quick else names[-2:]
        sets.append(("YCB cups", {k: meshes[k] for k in names if k not in held},
                     {k: meshes[k] for k in held}))
    lines = ["# Alignment of a scrambled folder", "",
             "`flock /tmp/shapespace-heavy.lock python benchmarks/bench_align.py"
             f"{' --quick' if args.quick else ''}"
             f"{' --symmetric-yaw registered' if args.symmetric_yaw != 'zero' else ''}"
             f"{f' --only {args.only}' if args.only else ''}"
             f"{' --same-canonical' if args.same_canonical else ''}`", "",
             "Training meshes turned at random, moved up to 0.5 m, every second one in mm; "
             f"M = {args.points}; completion error = RMS mm from the ground truth's full shape "
             f"to the completion, {args.views} partial views per held-out instance.", ""]
    for label, tr, held, in sets:
        rows, (e_auto, e_clean, e_align), canon, al, secs = run_set(label, tr, held, args, rng)
        asym = [r[4] for r in rows if not r[2]]
        lines += [f"## {label} ({len(tr)} training, {len(held)} held out; {secs:.0f} s)", "",
                  "| mesh | unit | symmetric | outlier | rotation error ° | up error ° |",
                  "|---|---|---|---|---|---|"]
        lines += [f"| {k} | {u} | {'yes' if s else 'no'} | {'yes' if o else 'no'} | "
                  f"{'–' if s else f'{f:.1f}'} | {up:.1f} |" for k, u, s, o, f, up in rows]
        ratio = e_align / e_clean
        lines += ["", f"- mixed units found: {al.mixed_units}; outliers: {al.outliers() or 'none'}",
                  f"- rotation error, instances not symmetric about up: max "
                  f"{max(asym) if asym else float('nan'):.1f}° (goal ≤ 5°); up error max "
                  f"{max(r[5] for r in rows):.1f}°",
                  f"- canonical: as made {canon[1]} (pose-free choice; train's own search "
                  f"{canon[0]}), scrambled + align {canon[2]}",
                  f"- completion error: aligned-by-hand model {e_clean:.2f} mm, scrambled + "
                  f"align {e_align:.2f} mm: **{ratio:.3f}×** (goal ≤ 1.15×); the aligned-by-"
                  f"hand model with train's own canonical search {e_auto:.2f} mm "
                  f"({e_align / e_auto:.3f}×)", ""]
        print("\n".join(lines[-(len(rows) + 9):]), flush=True)
    write_result(args.out, "\n".join(lines) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""A folder turned, moved and half in millimetres, trained with alignment, against the same
folder trained as it was made (aligned).

For each set (procedural mugs; the YCB stacking cups of ../shared/data when present) the
training meshes are each turned by a random rotation, moved, and every second one scaled to
millimetres; ``align_for_training`` (what ``train --align`` runs) brings them back and a model
is trained on the result.
Measured: the alignment error (original → aligned rotation against the canonical's, degrees,
for instances not symmetric about up; the up against the files' own +z, the category's up)
and the completion error (RMS mm, ground truth → completion) on the same partial views of
held-out instances, for both models. Several scrambles (``--seeds``) each give an aligned
model: the spread says how much of a ratio is the draw. Both pick
their canonical with ``pose_free_canonical`` (``train``'s criterion on farthest-point samples:
the same instance whatever the folder's pose), as ``train --align`` does; the folder as made
is also trained with ``train``'s own search, whose pick moves with the folder's frame.

    OPENBLAS_NUM_THREADS=1 flock /tmp/shapespace-heavy.lock python benchmarks/bench_align.py \
        [--quick] [--seeds 3] [--views 8]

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
from shapespace.core.space import AlignParams, TrainParams, align_for_training, train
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


def held_views(held: dict, views: int, rng) -> list[tuple[np.ndarray, list[np.ndarray]]]:
    """The held-out instances' ground truth ``(≈2000, 3)`` and ``views`` partial views each
    (directions jittered by ``rng``): built once, the same for every model."""
    out = []
    for m in held.values():
        gt = full_view(m, n_points=2000)
        out.append((gt, [partial_view(m, d + rng.normal(0, 0.05, 3))
                         for d in view_directions(views)]))
    return out


def completion_rms(model, cases: list[tuple[np.ndarray, list[np.ndarray]]]) -> float:
    """RMS mm from each ground truth to the completions of its views (``held_views``)."""
    errs = [completion_error(gt, infer(model, view, InferenceParams(starts=8)).completed)
            for gt, views in cases for view in views]
    return 1000.0 * math.sqrt(float(np.mean(errs)))


def align_set(train_meshes, args, params: TrainParams, rng):
    """One scramble of the training meshes, aligned as ``train --align`` does
    (``align_for_training``): the table rows, the aligned clouds, the alignment and the train
    params naming its pose-free canonical. The rotation error is against the canonical's (its
    yaw is arbitrary); the up error against the files' own +z (the up of the category's
    frame)."""
    scrambled, truth = scramble(train_meshes, rng)
    n = int(args.points * 2.5)
    messy = {k: full_view(m, n_points=max(n, 1500)) for k, m in scrambled.items()}
    al, aligned, chosen = align_for_training(
        messy, AlignParams(symmetric_yaw=args.symmetric_yaw), params)
    by = al.by_name()
    ref = by[al.canonical].rotation @ truth[al.canonical]
    rows = []
    for k in sorted(train_meshes):
        comp = by[k].rotation @ truth[k]
        full = math.degrees(rotation_angle(comp @ ref.T))
        up = math.degrees(math.acos(np.clip((comp @ [0, 0, 1])[2], -1, 1)))
        rows.append((k, by[k].unit, by[k].symmetric, by[k].outlier, full, up))
    return rows, aligned, al, chosen


def run_set(label, train_meshes, held, args, seeds):
    """The models of the folder as made (once) and of each seed's scramble, aligned."""
    t0 = time.perf_counter()
    n = int(args.points * 2.5)
    clean = {k: full_view(m, n_points=n) for k, m in train_meshes.items()}
    cases = held_views(held, args.views, np.random.default_rng(1))
    params = TrainParams(points=args.points, workers=args.workers)
    # the folder as made, with train's own canonical search (its voxel grid is fixed to the
    # axes: the pick depends on the folder's frame) and with the pose-free choice
    m_auto = train(clean, params, name="clean", category=label, progress=False)
    c_clean, _ = pose_free_canonical(clean, params)
    m_clean = (m_auto if c_clean == m_auto.card["canonical_instance"] else
               train(clean, replace(params, canonical=c_clean), name="clean", category=label,
                     progress=False))
    e_auto = completion_rms(m_auto, cases)
    e_clean = e_auto if m_clean is m_auto else completion_rms(m_clean, cases)
    runs = []
    for seed in seeds:
        rows, aligned, al, chosen = align_set(train_meshes, args, params,
                                              np.random.default_rng(seed))
        if args.same_canonical:  # the canonical the folder as made chose: alignment alone
            chosen = replace(chosen, canonical=m_auto.card["canonical_instance"])
        c_align = chosen.canonical
        m_align = train(aligned, chosen, name="aligned", category=label, progress=False)
        e_align = completion_rms(m_align, cases)
        print(f"{label}, scramble {seed}: canonical {c_align}, {e_align:.2f} mm "
              f"({e_align / e_clean:.3f}×)", flush=True)
        runs.append((seed, rows, al, c_align, e_align))
    canon = (m_auto.card["canonical_instance"], c_clean)
    return runs, (e_auto, e_clean), canon, time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="6 mugs, 2 held out, 2 views, 1 scramble")
    ap.add_argument("--points", type=int, default=600)
    ap.add_argument("--views", type=int, default=8, help="partial views per held-out instance")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seeds", type=int, default=3,
                    help="scrambles (seeds 0, 1, ...), each aligned and trained: the spread")
    ap.add_argument("--symmetric-yaw", choices=("zero", "registered"), default="zero")
    ap.add_argument("--only", choices=("mugs", "cups"), default=None)
    ap.add_argument("--same-canonical", action="store_true",
                    help="train the aligned folder with the canonical the clean folder chose")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "align.md"))
    args = ap.parse_args()
    if args.quick:
        args.views, args.seeds = 2, 1
    mug = CATEGORIES["mug"]
    n_train, n_held = (6, 2) if args.quick else (12, 3)
    r0 = np.random.default_rng(0)
    train_mugs = {f"mug_{i:03d}": mug.make_mesh(mug.sample_params(r0)) for i in range(n_train)}
    r1 = np.random.default_rng(1000)
    held_mugs = {f"held_{i}": mug.make_mesh(mug.sample_params(r1)) for i in range(n_held)}
    # (label, training, held out, round: every instance symmetric about up, no yaw to find)
    sets = [] if args.only == "cups" else [("procedural mugs", train_mugs, held_mugs, False)]
    cups = next((p for p in CUPS if p.is_dir()), None)
    if cups is not None and args.only != "mugs":
        files = sorted(cups.glob("*.ply"))
        meshes = {f.stem: load_mesh(f) for f in files}
        names = sorted(meshes)
        held = names[-3:] if not args.quick else names[-2:]
        sets.append(("YCB cups", {k: meshes[k] for k in names if k not in held},
                     {k: meshes[k] for k in held}, True))
    seeds = list(range(args.seeds))
    lines = ["# Alignment of a scrambled folder", "",
             "`OPENBLAS_NUM_THREADS=1 flock /tmp/shapespace-heavy.lock python "
             "benchmarks/bench_align.py"
             f"{' --quick' if args.quick else ''}"
             f"{f' --seeds {args.seeds}' if args.seeds != 3 else ''}"
             f"{f' --views {args.views}' if args.views != 8 and not args.quick else ''}"
             f"{' --symmetric-yaw registered' if args.symmetric_yaw != 'zero' else ''}"
             f"{f' --only {args.only}' if args.only else ''}"
             f"{' --same-canonical' if args.same_canonical else ''}`", "",
             f"Training meshes turned at random, moved up to 0.5 m, every second one in mm, "
             f"{len(seeds)} such scrambles (seeds {', '.join(map(str, seeds))}), each aligned "
             f"and trained; M = {args.points}; completion error = RMS mm from the ground "
             f"truth's full shape to the completion, {args.views} partial views per held-out "
             "instance (the same views for every model).", ""]
    for label, tr, held, round_set in sets:
        runs, (e_auto, e_clean), canon, secs = run_set(label, tr, held, args, seeds)
        _, rows, al, _, _ = runs[0]
        start = len(lines)
        lines += [f"## {label} ({len(tr)} training, {len(held)} held out; {secs:.0f} s)", "",
                  f"Scramble {seeds[0]}:", "",
                  "| mesh | unit | found symmetric | outlier | rotation error ° | up error ° |",
                  "|---|---|---|---|---|---|"]
        lines += [f"| {k} | {u} | {'yes' if s else 'no'} | {'yes' if o else 'no'} | "
                  f"{'–' if round_set else f'{f:.1f}'} | {up:.1f} |"
                  for k, u, s, o, f, up in rows]
        # the rotation error of the instances without a symmetry (the mugs: all of them,
        # whatever the alignment found); a round cup's yaw is arbitrary, found or not
        asym = [] if round_set else [r[4] for run in runs for r in run[1]]
        found = [r[2] for run in runs for r in run[1]]
        ups = [r[5] for run in runs for r in run[1]]
        ratios = [run[4] / e_clean for run in runs]
        lines += ["", f"- mixed units found: {al.mixed_units}; outliers: {al.outliers() or 'none'}",
                  f"- over all {len(runs)} scrambles: rotation error, instances not symmetric "
                  f"about up: max {max(asym) if asym else float('nan'):.1f}° (goal ≤ 5°"
                  f"{'; these cups have no handle: none' if round_set else ''}); up error "
                  f"(from the files' +z) max {max(ups):.1f}°; found symmetric about up: "
                  f"{sum(found)} of {len(found)}"
                  f"{' (the others keep the registration’s yaw)' if not all(found) else ''}",
                  f"- canonical: as made {canon[1]} (pose-free choice; train's own search "
                  f"{canon[0]}), scrambled + align "
                  f"{', '.join(run[3] for run in runs)}",
                  f"- completion error: aligned-by-hand model {e_clean:.2f} mm (with train's "
                  f"own canonical search {e_auto:.2f} mm); scrambled + align "
                  f"{', '.join(f'{run[4]:.2f}' for run in runs)} mm: "
                  f"{', '.join(f'{r:.3f}×' for r in ratios)}; **mean {np.mean(ratios):.3f}×, "
                  f"worst {max(ratios):.3f}×** (goal ≤ 1.15×)", ""]
        print("\n".join(lines[start:]), flush=True)
    write_result(args.out, "\n".join(lines) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Completed surfaces: accuracy to the true surface, and what warping a mesh adds to a fit.

    flock /tmp/shapespace-heavy.lock python benchmarks/bench_surface.py   # ~5 min
    ... bench_surface.py --model models/mug --model data/models/my_mug --no-speed --out x.md

Accuracy: the shipped mug model (or each ``--model`` folder, side by side in one run) on
partial views (``view_directions(6)[:3]``) of held-out procedural mugs (seed 1000, indices
1..``--mugs``) and of the real YCB mug scan
(``../shared/data/ycb/mug_025.ply``, when present) and of the real mug scans of ``--real DIR``
(default ``../shared_extra/mugs``, written by ``scripts/extract_real_mugs.py``; skipped when
absent), default ``InferenceParams``. For each fit,
the completed *mesh* (``core.space.surface.completed_mesh``) against the true mesh
(``core.metrics.surface_distances``: RMS and 95th percentile both ways, 4,000 area samples
each), beside the point metric (RMS of the true surface's samples to the nearest of the
M completed points). The model's floor: the same on a clean full view (``full_view``).
What the YCB scan's fill costs on the raw rows: the scan without its faces in ``YCB_FILLED``
(``scan_without_fill``) scored against the raw scan by the same metric (``reference``).

Speed: the canonical surface subdivided to ≥ 5,000 vertices; the per-fit cost of
``warp_surface`` (latent-linear maps, prepared once per model) against evaluating the field
at the vertices directly (``space.displacement``: kernel rows of every vertex, O(V M)) and
against a fit's own time. Writes ``benchmarks/results/surface.md``.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np
import trimesh
from _common import ROOT, markdown_table, write_result
from shapespace.core.data.categories import CATEGORIES, instance_params
from shapespace.core.data.sampling import full_view, partial_view, view_directions
from shapespace.core.fit.inference import infer
from shapespace.core.metrics import (
    SurfaceSamples,
    surface_samples,
)
from shapespace.core.space import displacement, load_model
from shapespace.core.space.surface import (
    CanonicalSurface,
    completed_mesh,
    surface_field,
    warp_surface,
)

YCB = ROOT.parent / "shared" / "data" / "ycb" / "mug_025.ply"
if not YCB.exists():
    YCB = ROOT.parents[1] / "shared" / "data" / "ycb" / "mug_025.ply"


REAL = ROOT.parent / "shared_extra" / "mugs"

# The YCB mug scan's lower cavity is not a mug's inner wall: below ~40 mm its one surface inside
# the outer wall bulges 15-20 mm into the cavity (r 20-26 mm at z 20-30 mm) with no inner wall
# behind it, over a 1.3 mm floor (above 40 mm the wall is 1.3 mm thick): the reconstruction
# filled the corner a scanner cannot see. Besides the plain figure, the YCB rows give the
# surface RMS with both surfaces' samples in this cylinder left out: r below, z between (m).
YCB_FILLED = (0.0385, 0.0045, 0.043)


def _real_scans(folder) -> list[tuple[str, str, trimesh.Trimesh]]:
    """The mug scans of ``folder`` (canonical frame, ``scripts/extract_real_mugs.py``); none
    when it is absent."""
    from pathlib import Path

    folder = Path(folder)
    if not folder.is_dir():
        return []
    return [(f"{p.stem} (GSO scan)", "real: GSO scans", trimesh.load(p, process=False))
            for p in sorted(folder.glob("*.ply"))]


def _cases(mugs: int, real=None) -> list[tuple[str, str, trimesh.Trimesh]]:
    out = []
    for i in range(1, mugs + 1):
        out.append((f"mug_{i:03d} (seed 1000)", "procedural",
                    CATEGORIES["mug"].make_mesh(instance_params("mug", i, 1000))))
    if YCB.exists():
        out.append(("YCB mug_025 (real scan)", "real: YCB scan",
                    trimesh.load(YCB, process=False)))
    return out + (_real_scans(real) if real is not None else [])


def _outside(points: np.ndarray, box) -> np.ndarray:
    """``(N,)`` True where ``points`` ``(N, 3)`` lie outside the cylinder ``box``."""
    r_max, z_lo, z_hi = box
    r = np.hypot(points[:, 0], points[:, 1])
    return ~((r < r_max) & (points[:, 2] > z_lo) & (points[:, 2] < z_hi))


def masked_rms(true_mesh, completed, box, samples: int = 4000, seed: int = 0) -> float:
    """Surface RMS both ways (the samples of ``surface_distances``) without the samples of
    either surface inside the cylinder ``box`` (``YCB_FILLED``)."""
    return _masked_rms(surface_samples(true_mesh, completed, samples, seed), box)


def _masked_rms(s: SurfaceSamples, box) -> float:
    """:func:`masked_rms` of samples already taken."""
    a = s.true_to_completed[_outside(s.true_points, box)]
    b = s.completed_to_true[_outside(s.completed_points, box)]
    return float(np.sqrt(0.5 * (np.mean(a * a) + np.mean(b * b))))


def scan_without_fill(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """The scan ``mesh`` without its faces whose centres lie in the cylinder ``YCB_FILLED``
    (its unreferenced vertices dropped; every other face kept, in order)."""
    out = mesh.copy()
    out.update_faces(_outside(mesh.triangles_center, YCB_FILLED))
    out.remove_unreferenced_vertices()
    return out


def reference(mesh: trimesh.Trimesh) -> str:
    """What the YCB scan's fill costs: :func:`scan_without_fill` scored as a completion
    against the raw scan ``mesh`` by the accuracy rows' metric, plain and with the filled
    cavity left out (``masked_rms``: about 0 when the mask and the removal agree)."""
    samples = surface_samples(mesh, scan_without_fill(mesh), samples=4000)
    d = samples.summary()
    row = ["YCB mug_025: the scan without its filled cavity",
           *(f"{1000 * v:.2f}" for v in (d.rms, d.true_to_completed_rms,
                                          d.true_to_completed_p95, d.completed_to_true_rms,
                                          d.completed_to_true_p95,
                                          _masked_rms(samples, YCB_FILLED)))]
    return markdown_table(
        ["completion (against the raw scan)", "surface RMS mm (both ways)",
         "true→completed RMS", "true→completed p95", "completed→true RMS",
         "completed→true p95", "surface RMS mm, filled cavity left out"], [row])


def _measure(model, mesh, observed, mask=None) -> dict:
    t0 = time.perf_counter()
    r = infer(model, observed)
    fit_s = time.perf_counter() - t0
    cm = completed_mesh(model, r)
    samples = surface_samples(mesh, cm.to_trimesh(), samples=4000)
    d = samples.summary()
    truth = samples.true_points  # 4,000 area samples of the true surface, seed 0
    from scipy.spatial import cKDTree

    pts_rms = float(np.sqrt(np.mean(cKDTree(r.completed).query(truth)[0] ** 2)))
    masked = None if mask is None else _masked_rms(samples, mask)
    return {"d": d, "points_rms": pts_rms, "fit_s": fit_s, "folded": cm.folded,
            "masked": masked}


def accuracy(model, mugs: int, real=None) -> tuple[str, dict]:
    rows, per_kind = [], {}
    for name, kind, mesh in _cases(mugs, real):
        views = [("full (floor)", full_view(mesh, n_points=3000))]
        views += [(f"partial {k}", partial_view(mesh, d))
                  for k, d in enumerate(view_directions(6)[:3])]
        mask = YCB_FILLED if kind == "real: YCB scan" else None
        for label, obs in views:
            m = _measure(model, mesh, obs, mask)
            d = m["d"]
            rows.append([name, label, f"{1000 * d.rms:.2f}",
                         f"{1000 * d.true_to_completed_rms:.2f}",
                         f"{1000 * d.true_to_completed_p95:.2f}",
                         f"{1000 * d.completed_to_true_rms:.2f}",
                         f"{1000 * d.completed_to_true_p95:.2f}", f"{1000 * m['points_rms']:.2f}",
                         "yes" if m["folded"] else "no",
                         "—" if m["masked"] is None else f"{1000 * m['masked']:.2f}"])
            view = "full" if label.startswith("full") else "partial"
            per_kind.setdefault((kind, view), []).append((d.rms, m["points_rms"]))
            if m["masked"] is not None:
                per_kind.setdefault((f"{kind}, filled cavity left out", view), []).append(
                    (m["masked"], m["points_rms"]))
            print(rows[-1], flush=True)
    table = markdown_table(
        ["instance", "view", "surface RMS mm (both ways)", "true→completed RMS",
         "true→completed p95", "completed→true RMS", "completed→true p95",
         "points RMS mm (true→M points)", "folded", "surface RMS mm, filled cavity left out"],
        rows)
    return table, per_kind


def speed(model, repeats: int) -> str:
    tm = trimesh.Trimesh(model.surface.vertices, model.surface.faces, process=False)
    while len(tm.vertices) < 5000:
        v, f = trimesh.remesh.subdivide(tm.vertices, tm.faces)
        tm = trimesh.Trimesh(v, f, process=False)
    big = replace(model, surface=CanonicalSurface(np.asarray(tm.vertices), np.asarray(tm.faces)))
    V = big.center + big.scale * big.surface.vertices
    t0 = time.perf_counter()
    surface_field(big)
    prep = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    xs = rng.normal(size=(repeats, big.q)) * big.latent_std
    q = np.array([0.9, 0.1, 0.3, 0.2])
    q /= np.linalg.norm(q)
    times, direct = [], []
    for x in xs:
        t0 = time.perf_counter()
        warp_surface(big, x, q, (0.1, 0.2, 0.3), 1.1)
        times.append(time.perf_counter() - t0)
    for x in xs[: max(3, repeats // 20)]:
        t0 = time.perf_counter()
        V + displacement(big, x, V)
        direct.append(time.perf_counter() - t0)
    mesh = CATEGORIES["mug"].make_mesh(instance_params("mug", 1, 1000))
    obs = partial_view(mesh, view_directions(6)[0])
    fits = []
    for _ in range(3):
        t0 = time.perf_counter()
        infer(model, obs)
        fits.append(time.perf_counter() - t0)
    w, dd, f = np.median(times), np.median(direct), np.median(fits)
    rows = [[f"{len(V)}", f"{len(tm.faces)}", f"{1000 * w:.2f}",
             f"{1000 * np.percentile(times, 95):.2f}",
             f"{1000 * dd:.1f}", f"{dd / w:.0f}×", f"{1000 * f:.0f}", f"{100 * w / f:.3f} %",
             f"{1000 * prep:.0f}"]]
    return markdown_table(
        ["vertices", "faces", "warp p50 ms (with fold checks)", "warp p95 ms",
         "direct field ms (V x M kernel)", "direct / warp", "fit p50 ms", "warp / fit",
         "prepare once ms"], rows)


def _model_label(folder) -> str:
    """The model folder as the page names it: relative to the checkout where it lies inside."""
    from pathlib import Path

    path = Path(folder).resolve()
    try:
        return str(path.relative_to(ROOT))
    except ValueError:
        return str(path)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mugs", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=200)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "surface.md"))
    ap.add_argument("--real", default=str(REAL),
                    help="folder of real mug scans in the canonical frame (skipped if absent)")
    ap.add_argument("--model", action="append", default=None,
                    help="mug model folder to measure (repeatable: side by side in one run; "
                    "default: the shipped models/mug)")
    ap.add_argument("--no-speed", action="store_true", help="accuracy only")
    args = ap.parse_args()
    folders = args.model or [str(ROOT / "models" / "mug")]
    models = [(f, load_model(f)) for f in folders]
    speed_table = None if args.no_speed else speed(models[0][1], args.repeats)
    if speed_table:
        print(speed_table, flush=True)
    ref_table = reference(trimesh.load(YCB, process=False)) if YCB.exists() else None
    med, tables, ycb_raw = [], [], {}
    for folder, model in models:
        table, per_kind = accuracy(model, args.mugs, args.real)
        if not ycb_raw:  # the first model's raw YCB medians, for the reference's prose
            ycb_raw = {view: float(np.median([a for a, _ in v]))
                       for (kind, view), v in per_kind.items() if kind == "real: YCB scan"}
        label = _model_label(folder)
        tables += [f"### {label}", "", table, ""] if len(models) > 1 else [table, ""]
        med += [[label, kind, view, f"{len(v)}", f"{1000 * np.median([a for a, _ in v]):.2f}",
                 f"{1000 * np.max([a for a, _ in v]):.2f}",
                 f"{1000 * np.median([b for _, b in v]):.2f}"]
                for (kind, view), v in sorted(per_kind.items())]
    fits_read = (f"; the {_model_label(folders[0])} fits above read "
                 f"{1000 * ycb_raw['full']:.2f} mm (full view) and "
                 f"{1000 * ycb_raw['partial']:.2f} mm (partial, median)"
                 if {"full", "partial"} <= ycb_raw.keys() else "")
    which = ("The shipped mug model's" if folders == [str(ROOT / "models" / "mug")]
             else "Each mug model's")
    text = "\n".join([
        "# Completed surfaces", "",
        f"{which} completed *mesh* (the closed canonical surface through the "
        "fitted field) against the true mesh, beside the point metric on its M = "
        f"{models[0][1].points} points; held-out procedural mugs (seed 1000), the real YCB mug "
        "scan and real Google Scanned Objects mug scans (when `--real` has them: "
        "`scripts/extract_real_mugs.py`, sources in its manifest). Surface RMS = sqrt of the "
        "mean of the two directions' squared RMS. The YCB scan's lower cavity is a "
        "reconstruction's fill, not a mug's wall (`YCB_FILLED` in the script says why); its "
        "'filled cavity left out' rows leave that cylinder's samples of both surfaces out.", "",
        markdown_table((["model"] if len(models) > 1 else [])
                       + ["instances", "view", "fits", "median surface RMS mm", "max mm",
                          "median points RMS mm"],
                       [row if len(models) > 1 else row[1:] for row in med]), "",
        *(["## What the scan's fill costs on the raw rows", "",
           "A completion that equals the YCB scan wherever the scan has a real surface and "
           "has nothing in its filled cavity: the scan with its faces whose centres lie in "
           "`YCB_FILLED` removed (`scan_without_fill`), scored against the raw scan like "
           "the fits above. What it misses is the fill alone, and that costs it this much on "
           "the raw 'real: YCB scan' rows. A completion with surface in or next to the cavity "
           "(a mug's own inner wall and floor lie a little nearer the fill than what the scan "
           f"keeps) can read a little less{fits_read}. With the cavity left out it reads "
           "about 0: the mask and the removal agree.", "",
           ref_table, ""] if ref_table else []),
        "## Every fit", "", *tables,
        *(["## Warping the surface (per fit)", "", speed_table, ""] if speed_table else []),
        "Command: `flock /tmp/shapespace-heavy.lock python benchmarks/bench_surface.py"
        + "".join(f" --model {f}" for f in (args.model or []))
        + (" --no-speed" if args.no_speed else "") + "` (this machine: 2 shared cores).", ""])
    write_result(args.out, text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

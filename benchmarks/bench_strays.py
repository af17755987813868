"""Stray points around a view: what they do to a fit, with and without ``core.fit.strays``.

    flock /tmp/shapespace-heavy.lock python benchmarks/bench_strays.py   # ~1 min

Held-out procedural mugs (seed 1000, indices 1..5), 3 partial views each
(``core.data.sampling.view_directions(6)[:3]``), plus strays drawn uniformly in a cube around the
view's centroid (share of the view's points, cube half-width), points within 1 cm of the
true surface redrawn. CLS with the shipped mug model, ``InferenceParams(strays=True)`` (the
default) against ``strays=False``. Reported: the completed shape's mean distance to the
true surface (mm; 5000 surface samples), the fit quality and the fit time. Writes
``benchmarks/results/strays.md``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from _common import ROOT, write_table_report
from scipy.spatial import cKDTree
from shapespace.core.data.categories import CATEGORIES, instance_params
from shapespace.core.data.sampling import partial_view, view_directions
from shapespace.core.fit.inference import infer
from shapespace.core.fit.params import InferenceParams
from shapespace.core.space import load_model

CONDITIONS = ((0.0, 0.0), (0.01, 0.5), (0.03, 0.5), (0.05, 0.3), (0.10, 0.15), (0.20, 0.15))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mugs", type=int, default=5)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "strays.md"))
    args = ap.parse_args()
    model = load_model(ROOT / "models" / "mug")
    views = []
    for i in range(1, args.mugs + 1):
        mesh = CATEGORIES["mug"].make_mesh(instance_params("mug", i, 1000))
        surface = cKDTree(mesh.sample(5000, seed=i))
        views += [(partial_view(mesh, d), surface) for d in view_directions(6)[:3]]
    rows = []
    for share, half in CONDITIONS:
        cells: dict[bool, list[tuple[float, float, float]]] = {True: [], False: []}
        for k, (view, surface) in enumerate(views):
            rng = np.random.default_rng(k)
            strays = np.zeros((0, 3))
            while len(strays) < int(share * len(view)):
                p = view.mean(0) + rng.uniform(-half, half, (64, 3))
                strays = np.vstack([strays, p[surface.query(p)[0] > 0.01]])
            observed = np.vstack([view, strays[: int(share * len(view))]])
            for on in (True, False):
                t0 = time.perf_counter()
                r = infer(model, observed, InferenceParams(strays=on))
                seconds = time.perf_counter() - t0
                err = 1000.0 * float(surface.query(r.completed)[0].mean())
                cells[on].append((err, float(r.fit_quality), seconds))
        label = "none" if share == 0 else f"{share:.0%} in ±{half * 100:.0f} cm"
        for on in (True, False):
            a = np.asarray(cells[on])
            rows.append([label, "left out (default)" if on else "kept (strays=False)",
                         f"{np.median(a[:, 0]):.1f}", f"{a[:, 0].max():.1f}",
                         f"{int((a[:, 0] > 10).sum())}/{len(a)}", f"{np.median(a[:, 1]):.2f}",
                         f"{np.median(a[:, 2]) * 1000:.0f}"])
            print(rows[-1], flush=True)
    text = write_table_report(
        args.out, "Stray points around a view",
        f"{len(views)} partial views of {args.mugs} held-out mugs (seed 1000), strays uniform "
        "in a cube about the view's centroid (not within 1 cm of the surface). Completion "
        "error: mean distance of the completed shape to the true surface.",
        ["strays", "core.fit.strays", "median error mm", "max mm", "> 10 mm",
         "median fit quality", "fit p50 ms"], rows, "bench_strays.py")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

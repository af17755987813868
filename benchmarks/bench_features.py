"""Which features should the shape-space PCA see? CPD weights W (the paper) or displacements G W.

    flock /tmp/shapespace-heavy.lock python benchmarks/bench_features.py [--quick]

Registers the shipped mug model's canonical (normalised frame, M points) to the 22 training
mugs (seed 0) and to held-out mugs (seed 1000, index >= 1) with the model's own CPD settings,
fits a shape space with each feature choice on the *same* training weights
(``core.space.fit_shape_space``), projects every held-out instance's CPD weights into it,
and compares the reconstruction with CPD's own deformed shape (RMS distance, mm) and with the
ground-truth cloud (mean squared GT -> reconstruction distance, mm²). Writes
``benchmarks/results/features.md``.
"""

from __future__ import annotations

import argparse
import tempfile
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np
from _common import ROOT, markdown_table, write_result
from scipy.spatial import cKDTree
from shapespace.core.data.categories import generate
from shapespace.core.data.io import load_mesh
from shapespace.core.data.sampling import full_view
from shapespace.core.registration.cpd import nonrigid_cpd
from shapespace.core.space import (
    TrainParams,
    deform,
    fit_shape_space,
    load_model,
    project,
    reduce_cloud,
)
from threadpoolctl import threadpool_limits


def _register(job: tuple) -> tuple[np.ndarray, np.ndarray]:
    """CPD weights ``(M, 3)`` of the canonical onto one mesh, and the target cloud (normalised)."""
    path, canonical, center, scale, beta, lam = job
    threadpool_limits(1, "blas")
    target = (reduce_cloud(full_view(load_mesh(path), 2000), int(1.5 * len(canonical))) - center)
    target /= scale
    r = nonrigid_cpd(canonical, target, beta=beta, lam=lam, w=0.0, max_iterations=150,
                     tolerance=1e-5, normalize=False)
    return r.weights, target


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--test", type=int, default=7, help="held-out instances")
    ap.add_argument("--quick", action="store_true", help="8 training, 3 held-out instances")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "features.md"))
    args = ap.parse_args()
    model = load_model(ROOT / "models" / "mug")
    n_train, n_test = (8, 3) if args.quick else (22, args.test)
    with tempfile.TemporaryDirectory() as tmp:
        train = [p for p in generate("mug", n_train, 0, Path(tmp) / "tr") if p.suffix == ".ply"]
        test = [p for p in generate("mug", n_test, 1000, Path(tmp) / "te", start=1)
                if p.suffix == ".ply"]
        job = (model.canonical, model.center, model.scale, model.beta, model.lam)
        with ProcessPoolExecutor(2) as ex:
            tr = list(ex.map(_register, [(p, *job) for p in train]))
            te = list(ex.map(_register, [(p, *job) for p in test]))
    w_train = np.stack([w for w, _ in tr])
    d2 = np.sum((model.canonical[:, None] - model.canonical[None]) ** 2, axis=-1)
    gram = np.exp(-d2 / (2 * model.beta**2))  # G (M, M), normalised frame

    def to_metres(points_n: np.ndarray) -> np.ndarray:
        return model.center + model.scale * points_n

    # CPD's own deformed canonical and the ground truth of each held-out instance (metres).
    cpd_shapes = [to_metres(model.canonical + gram @ w) for w, _ in te]
    truths = [to_metres(t) for _, t in te]
    base = TrainParams(points=model.points, beta=model.beta, lam=model.lam)
    rows = []
    for label, params in [
        ("weights, standardised (paper)", replace(base, features="weights")),
        ("displacement G·W (default)", replace(base, features="displacement")),
        ("weights, all components", replace(base, features="weights", components=n_train - 1)),
        ("displacement, all components",
         replace(base, features="displacement", components=n_train - 1)),
    ]:
        fitted = fit_shape_space(w_train, model.canonical, model.center, model.scale, params)
        rms, err = [], []
        for (w, _), cpd_shape, gt in zip(te, cpd_shapes, truths, strict=True):
            shape = deform(fitted, project(fitted, w))
            rms.append(np.sqrt(np.mean(np.sum((shape - cpd_shape) ** 2, axis=1))) * 1e3)
            err.append(np.mean(cKDTree(shape).query(gt)[0] ** 2) * 1e6)
        rows.append([label, fitted.q, f"{100 * fitted.explained_variance.sum():.1f}%",
                     f"{np.mean(rms):.2f}", f"{np.mean(err):.2f}"])
    cpd_err = np.mean([np.mean(cKDTree(c).query(g)[0] ** 2) * 1e6
                       for c, g in zip(cpd_shapes, truths, strict=True)])
    text = (
        "# Shape-space features: CPD weights W vs displacements G·W\n\n"
        f"Command: `python benchmarks/bench_features.py{' --quick' if args.quick else ''}`. "
        f"{n_train} training mugs (seed 0), {n_test} held-out (seed 1000), M = {model.points}, "
        f"β = {model.beta}, λ = {model.lam}. Held-out CPD weights projected into each space.\n\n"
        + markdown_table(["features", "q", "variance", "RMS to CPD shape mm",
                          "error GT→reconstruction mm²"], rows)
        + f"\n\nCPD itself (no projection): error GT→CPD shape {cpd_err:.2f} mm².\n"
    )
    print(text)
    write_result(args.out, text)


if __name__ == "__main__":
    main()

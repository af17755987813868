"""``shapespace cpd SOURCE TARGET``: register two point clouds with Coherent Point Drift."""

from __future__ import annotations

import argparse


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "cpd",
        help="register a source cloud onto a target cloud (non-rigid or rigid CPD)",
        description="Coherent Point Drift (Myronenko & Song 2010). Non-rigid by default; "
        "beta/lam act in the normalised frame (the source's centroid and RMS radius). "
        "Clouds: PLY, PCD, XYZ/TXT, NPY (2-column TXT is read as 2-D points).",
    )
    p.add_argument("source", help="the cloud that is moved (M points)")
    p.add_argument("target", help="the cloud it is registered onto (N points)")
    p.add_argument("--out", help="write the warped/transformed source here (format from the "
                   "extension)")
    p.add_argument("--rigid", action="store_true", help="rigid CPD instead of non-rigid")
    p.add_argument("--scale", action="store_true", help="rigid: also estimate a uniform scale")
    p.add_argument("--beta", type=float, default=1.0, help="kernel width β (default 1.0)")
    p.add_argument("--lam", type=float, default=3.0, help="regularisation λ (default 3.0)")
    p.add_argument("--w", type=float, default=0.0, help="outlier weight in [0, 1) (default 0)")
    p.add_argument("--max-iterations", type=int, default=100)
    p.add_argument("--tolerance", type=float, default=1e-5)
    p.add_argument("--method", choices=("accel", "auto", "dense", "fast"), default="accel",
                   help="non-rigid: accel (default: Z-order tiled float32 E-step, rank-100 "
                   "Nyström kernel, threads), auto (dense up to 1200 points, else fast: the "
                   "path training uses), dense (exact, as pycpd) or fast")
    p.add_argument("--threads", type=int, default=None,
                   help="threads for --method accel (default: every core available)")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    p.set_defaults(func=run)


def _read(path: str):
    """``(K, 3)`` via core.data.io; a 2-column text file gives ``(K, 2)`` (the 2-D CPD pairs)."""
    from pathlib import Path

    import numpy as np
    from shapespace.core.data.io import read_cloud
    from shapespace.core.errors import InvalidInputError

    try:
        return read_cloud(path)
    except InvalidInputError:
        if Path(path).suffix.lower() not in (".txt", ".xyz") or not Path(path).is_file():
            raise
        try:
            a = np.loadtxt(path, ndmin=2)
        except ValueError:
            raise InvalidInputError(f"{path}: not a readable point file") from None
        if a.ndim != 2 or a.shape[1] != 2:
            raise
        return a


def _write(path: str, points) -> None:
    from shapespace.core.data.io import atomic_write_text, write_cloud
    from shapespace.core.errors import InvalidInputError

    if points.shape[1] == 3:
        write_cloud(path, points)
        return
    if not path.lower().endswith((".txt", ".xyz")):
        raise InvalidInputError("2-D results can only be written as .txt/.xyz")
    atomic_write_text(path, "".join(f"{x:.17g} {y:.17g}\n" for x, y in points))


def run(args: argparse.Namespace) -> int:
    import json

    from shapespace.core.registration import cpd

    source = _read(args.source)
    target = _read(args.target)
    common = dict(w=args.w, max_iterations=args.max_iterations, tolerance=args.tolerance,
                  method=args.method)
    if args.rigid:
        # rigid CPD has no accelerated path: its auto (dense, truncated at size) instead
        common["method"] = "auto" if args.method == "accel" else args.method
        r = cpd.rigid_cpd(source, target, scale=args.scale, **common)
        moved = r.transformed
        summary = {"mode": "rigid", "rotation": r.rotation.tolist(),
                   "translation": r.translation.tolist(), "scale": r.scale}
    else:
        r = cpd.nonrigid_cpd(source, target, beta=args.beta, lam=args.lam,
                             threads=args.threads, **common)
        moved = r.deformed
        summary = {"mode": "nonrigid", "method": r.method, "rank": r.rank,
                   "coarse_iterations": r.coarse_iterations}
    if args.out:
        _write(args.out, moved)
    error = cpd.mean_nn_error(moved, target)
    summary.update(source_points=int(source.shape[0]), target_points=int(target.shape[0]),
                   iterations=r.iterations, converged=r.converged, sigma2=r.sigma2,
                   seconds=r.seconds, mean_nn_error=error)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(f"{summary['mode']} CPD: {r.iterations} iterations, sigma2 {r.sigma2:.4g}, "
              f"{r.seconds:.2f} s, mean NN error {error:.4g}"
              + (f"; wrote {args.out}" if args.out else ""))
    return 0

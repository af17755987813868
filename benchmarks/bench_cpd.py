"""Non-rigid CPD: shapespace (``core.cpd.nonrigid_cpd``) side by side with pycpd 2.0.

Pairs: generated mugs (the canonical mug's full view vs a sampled instance's, M = N = 1000,
2000, 4000 by default), the 8171-point bunny-x/bunny-y and the 23728-point face-x/face-y pairs
from ``../shared/data/cpd/`` (when present). Every pair is first normalised (the source's
centroid and RMS radius) and both libraries get the same normalised coordinates and the same
β, λ, w, tolerance and max iterations (shapespace with ``normalize=False``, as pycpd does not
normalise). Per pair: seconds of each, the speed ratio, iterations, the mean nearest-neighbour
error (warped source → target, normalised units) of both and shapespace's peak memory.

pycpd is O(M·N·D) in memory and O(M³) per iteration, so it is skipped above
``--skip-pycpd-above`` points. Run under the heavy lock, e.g.

    flock /tmp/shapespace-heavy.lock python benchmarks/bench_cpd.py

The Markdown table is printed and written to ``benchmarks/results/cpd.md``.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from shapespace.core.cpd import mean_nn_error, nonrigid_cpd  # noqa: E402

from benchmarks._common import (  # noqa: E402
    ROOT,
    fmt_ratio,
    fmt_seconds,
    markdown_table,
    measure,
    write_result,
)

SHARED_CPD = ROOT.parent / "shared" / "data" / "cpd"


@dataclass(frozen=True)
class Pair:
    name: str
    source: np.ndarray  # (M, 3), normalised
    target: np.ndarray  # (N, 3), normalised


def _normalise(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    c = source.mean(axis=0)
    s = float(np.sqrt(np.mean(np.sum((source - c) ** 2, axis=1))))
    return (source - c) / s, (target - c) / s


def _exact_size(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    from shapespace.core.sampling import voxel_downsample

    p = voxel_downsample(points, int(n * 1.03))  # a little above n: voxel counts are ≈ n
    if len(p) < n:
        p = points
    if len(p) > n:
        p = p[np.sort(rng.choice(len(p), n, replace=False))]
    return p


def mug_pairs(sizes: list[int], seed: int) -> list[Pair]:
    """Canonical mug vs one sampled mug, full views of exactly each size."""
    try:
        from shapespace.core.categories import mug
        from shapespace.core.sampling import full_view
    except ImportError as exc:
        print(f"note: mug pairs skipped (core.categories/core.sampling missing: {exc})")
        return []
    rng = np.random.default_rng(seed)
    meshes = (mug.make_mesh(mug.canonical_params()), mug.make_mesh(mug.sample_params(rng)))
    pairs = []
    for n in sizes:
        clouds = []
        for mesh in meshes:
            cloud = full_view(mesh, n_points=int(n * 1.25))
            if len(cloud) < n:  # the voxel filter came out short: sample denser
                cloud = full_view(mesh, n_points=int(n * 1.6))
            clouds.append(_exact_size(cloud, n, rng))
        if min(len(c) for c in clouds) < n:
            print(f"note: mug pair at {n} has {[len(c) for c in clouds]} points")
        pairs.append(Pair(f"mug {n}", *_normalise(clouds[0], clouds[1])))
    return pairs


def shared_pairs(names: list[str]) -> list[Pair]:
    pairs = []
    for name in names:
        x, y = SHARED_CPD / f"{name}-x.txt", SHARED_CPD / f"{name}-y.txt"
        if not (x.exists() and y.exists()):
            print(f"note: {name} pair skipped ({SHARED_CPD} not available)")
            continue
        # As in the libraries' own examples: Y (the "-y" file) moves onto X.
        source, target = np.loadtxt(y), np.loadtxt(x)
        pairs.append(Pair(f"{name}", *_normalise(source, target)))
    return pairs


def _goal(pair: Pair, t_ss: float, t_py: float | None, err_ss: float,
          err_py: float | None) -> str:
    """The goals: ≥ 25× pycpd at 4000 points within 5% error; the face in < 60 s."""
    M = len(pair.source)
    if M >= 4000 and t_py is not None and err_py:
        ok = t_py / t_ss >= 25 and abs(err_ss - err_py) <= 0.05 * err_py
        return (f"- {pair.name}: {t_py / t_ss:.1f}× pycpd, error {err_ss / err_py:.3f}× pycpd's "
                f"(goal ≥ 25×, within 5%): {'met' if ok else 'NOT met'}")
    if pair.name == "face":
        return f"- face: {t_ss:.1f} s (goal < 60 s): {'met' if t_ss < 60 else 'NOT met'}"
    return ""


def run_pycpd(pair: Pair, params: dict) -> tuple[np.ndarray, int]:
    from pycpd import DeformableRegistration

    reg = DeformableRegistration(X=pair.target, Y=pair.source, alpha=params["lam"],
                                 beta=params["beta"], w=params["w"],
                                 tolerance=params["tolerance"],
                                 max_iterations=params["max_iterations"])
    ty, _ = reg.register()
    return ty, reg.iteration


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="*", default=[1000, 2000, 4000])
    ap.add_argument("--shared", nargs="*", default=["bunny", "face"],
                    help="pairs from ../shared/data/cpd (NAME-x.txt, NAME-y.txt)")
    ap.add_argument("--skip-pycpd-above", type=int, default=4000,
                    help="run pycpd only when M and N are at most this")
    ap.add_argument("--beta", type=float, default=1.0)
    ap.add_argument("--lam", type=float, default=3.0)
    ap.add_argument("--w", type=float, default=0.0)
    ap.add_argument("--tolerance", type=float, default=1e-5)
    ap.add_argument("--max-iterations", type=int, default=100)
    ap.add_argument("--method", default="auto", choices=("auto", "dense", "fast"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "cpd.md"))
    args = ap.parse_args(argv)
    params = dict(beta=args.beta, lam=args.lam, w=args.w, tolerance=args.tolerance,
                  max_iterations=args.max_iterations)

    load_before = os.getloadavg()[0]
    pairs = mug_pairs(args.sizes, args.seed) + shared_pairs(args.shared)
    header = ["pair", "M", "N", "shapespace s", "pycpd s", "speed-up", "iterations (ss / pycpd)",
              "NN error ss", "NN error pycpd", "error ss / pycpd", "ss peak MiB",
              "process max RSS MiB", "ss path"]
    rows = []
    goals: list[str] = []
    for pair in pairs:
        M, N = len(pair.source), len(pair.target)
        print(f"{pair.name}: M={M} N={N} ...", flush=True)
        ss = measure(nonrigid_cpd, pair.source, pair.target, normalize=False,
                     method=args.method, **params)
        r = ss.value
        err_ss = mean_nn_error(r.deformed, pair.target)
        path = r.method + (f", rank {r.rank}" if r.method == "fast" else "")
        if r.coarse_iterations:
            path += f", {r.coarse_iterations} coarse it."
        t_py = err_py = it_py = None
        if max(M, N) <= args.skip_pycpd_above:
            py = measure(run_pycpd, pair, params, trace_memory=False)
            (ty, it_py), t_py = py.value, py.seconds
            err_py = mean_nn_error(ty, pair.target)
        print(f"  shapespace {ss.seconds:.2f} s ({r.iterations} it, error {err_ss:.5f}, "
              f"peak {ss.peak_mib:.0f} MiB)"
              + (f"; pycpd {t_py:.2f} s ({it_py} it, error {err_py:.5f})" if t_py else ""),
              flush=True)
        rows.append([
            pair.name, M, N, fmt_seconds(ss.seconds), fmt_seconds(t_py),
            fmt_ratio(ss.seconds, t_py),
            f"{r.iterations} / {it_py if it_py is not None else '–'}",
            f"{err_ss:.5f}", f"{err_py:.5f}" if err_py is not None else "–",
            f"{err_ss / err_py:.3f}" if err_py else "–", f"{ss.peak_mib:.0f}",
            f"{ss.max_rss_mib:.0f}", path,
        ])
        goals.append(_goal(pair, ss.seconds, t_py, err_ss, err_py))

    table = markdown_table(header, rows)
    text = (
        "# Non-rigid CPD: shapespace vs pycpd\n\n"
        f"Command: `python benchmarks/bench_cpd.py {' '.join(argv or sys.argv[1:])}`".rstrip()
        + f"\n\nParameters (normalised frame): β={args.beta}, λ={args.lam}, w={args.w}, "
        f"tolerance={args.tolerance} (|Δσ²|, pycpd's rule), max iterations "
        f"{args.max_iterations}; method={args.method}. Machine: {os.cpu_count()} CPUs "
        f"({platform.machine()}), shared with other jobs: 1-min load average "
        f"{load_before:.2f} at the start, {os.getloadavg()[0]:.2f} at the end. Python "
        f"{platform.python_version()}, numpy {np.__version__}. shapespace caps OpenBLAS at 1 "
        "thread during its calls (its default, `blas_threads=1`); pycpd runs with the default "
        "OpenBLAS threads. NN error = mean distance from each warped source point to its "
        "nearest target point (normalised units). Peak MiB = tracemalloc peak of numpy/Python "
        "allocations during the shapespace call; process max RSS = the benchmark process's "
        "peak resident memory so far (includes earlier rows).\n\n"
        + table + "\n" + "\n".join(g for g in goals if g) + "\n"
    )
    print()
    print(table)
    write_result(args.out, text)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

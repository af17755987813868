"""Non-rigid CPD: shapespace (``method="accel"``) against BCPD -A and pycpd, the same pairs.

Pairs: two procedural mugs (``shapespace generate mug --count 3 --seed 7``,
instances 1 → 2), surface samples of M = N points (``--sizes``); real pairs: two YCB stacking
cups (``../shared/data/ycb/cups/065-a.ply`` → ``065-b.ply``, ``--cup-points`` each) and the
23,728-point face pair (``../shared/data/cpd/face-y.txt`` → ``face-x.txt``). Every pair is put
in the source's frame (centroid, unit RMS radius); β = 1, λ = 3, w = 0, tolerance 1e-5,
at most 150 iterations for every method.

Per pair: shapespace in-process with 1 and 2 threads, the ``shapespace cpd`` CLI's wall time
(1 thread: a fresh process, reading and writing text files, as BCPD does), BCPD with its
acceleration ``-A`` (Nyström + KD-tree; ``-b1 -l3 -w0 -c1e-5 -n150 -un -r1``, a fresh process,
``OMP_NUM_THREADS``/``OPENBLAS_NUM_THREADS`` = 1 and 2), and pycpd where M·N allows
(``--pycpd-max``). NN error: mean distance from each warped source point to its nearest target.
The CLI's cold start is measured separately (a 91-point pair: wall time minus the time the
registration reports).

BCPD is found through ``--bcpd`` or ``$SHAPESPACE_BCPD`` (build it outside the repository with
``benchmarks/peers/build_bcpd.sh``); without it its columns say so. Run under the heavy lock:

    flock /tmp/shapespace-heavy.lock python benchmarks/bench_cpd.py
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from shapespace.core.registration.cpd import mean_nn_error, nonrigid_cpd  # noqa: E402

from benchmarks._common import ROOT, markdown_table, write_result  # noqa: E402

SHARED = ROOT.parent / "shared" / "data"
PARAMS = dict(beta=1.0, lam=3.0, w=0.0, tolerance=1e-5, max_iterations=150)


@dataclass(frozen=True)
class Pair:
    name: str
    source: np.ndarray  # (M, 3), source frame
    target: np.ndarray  # (N, 3)


def _frame(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    c = source.mean(axis=0)
    s = float(np.sqrt(np.mean(np.sum((source - c) ** 2, axis=1))))
    return (source - c) / s, (target - c) / s


def _surface(mesh, n: int, seed: int) -> np.ndarray:
    import trimesh

    return np.asarray(trimesh.sample.sample_surface(mesh, n, seed=seed)[0], dtype=float)


def mug_pairs(sizes: list[int], work: Path) -> list[Pair]:
    from shapespace.core.data.io import load_mesh

    out = work / "mugs"
    subprocess.run([sys.executable, "-m", "shapespace.app.cli", "generate", "mug", "--count",
                    "3", "--seed", "7", "--out", str(out), "--quiet"], check=True)
    a, b = load_mesh(out / "mug_001.ply"), load_mesh(out / "mug_002.ply")
    return [Pair(f"mug {n}", *_frame(_surface(a, n, 0), _surface(b, n, 1))) for n in sizes]


def real_pairs(cup_points: int) -> list[Pair]:
    from shapespace.core.data.io import load_mesh

    pairs = []
    cups = SHARED / "ycb" / "cups"
    if (cups / "065-a.ply").exists():
        a, b = load_mesh(cups / "065-a.ply"), load_mesh(cups / "065-b.ply")
        pairs.append(Pair(f"YCB cups a→b {cup_points}",
                          *_frame(_surface(a, cup_points, 0), _surface(b, cup_points, 1))))
    else:
        print(f"note: YCB cups skipped ({cups} not available)")
    face = SHARED / "cpd"
    if (face / "face-x.txt").exists():
        pairs.append(Pair("face", *_frame(np.loadtxt(face / "face-y.txt"),
                                          np.loadtxt(face / "face-x.txt"))))
    else:
        print(f"note: face pair skipped ({face} not available)")
    return pairs


def run_shapespace(pair: Pair, threads: int) -> tuple[float, float, int]:
    t = time.perf_counter()
    r = nonrigid_cpd(pair.source, pair.target, normalize=False, method="accel",
                     threads=threads, **PARAMS)
    return time.perf_counter() - t, mean_nn_error(r.deformed, pair.target), r.iterations


def run_cli(y: Path, x: Path, work: Path, threads: int = 1) -> tuple[float, dict]:
    out = work / "cli_out.txt"
    cmd = [sys.executable, "-m", "shapespace.app.cli", "cpd", str(y), str(x), "--out", str(out),
           "--method", "accel", "--threads", str(threads), "--beta", "1", "--lam", "3", "--w",
           "0", "--tolerance", "1e-5", "--max-iterations", "150", "--json"]
    t = time.perf_counter()
    done = subprocess.run(cmd, check=True, capture_output=True, text=True)
    return time.perf_counter() - t, json.loads(done.stdout)


def run_bcpd(bcpd: str, y: Path, x: Path, target: np.ndarray, work: Path, threads: int,
             timeout: float) -> tuple[float | None, float | None]:
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), OPENBLAS_NUM_THREADS=str(threads))
    prefix = work / f"bcpd{threads}_"
    cmd = [bcpd, "-x", str(x), "-y", str(y), "-b1", "-l3", "-w0", "-c1e-5", "-n150", "-A",
           "-un", "-r1", "-q", "-o", str(prefix)]
    t = time.perf_counter()
    try:
        subprocess.run(cmd, check=True, env=env, capture_output=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return None, None
    wall = time.perf_counter() - t
    return wall, mean_nn_error(np.loadtxt(f"{prefix}y.txt"), target)


def run_pycpd(pair: Pair) -> tuple[float, float]:
    from pycpd import DeformableRegistration

    reg = DeformableRegistration(X=pair.target, Y=pair.source, alpha=PARAMS["lam"],
                                 beta=PARAMS["beta"], w=PARAMS["w"],
                                 tolerance=PARAMS["tolerance"],
                                 max_iterations=PARAMS["max_iterations"])
    t = time.perf_counter()
    ty, _ = reg.register()
    return time.perf_counter() - t, mean_nn_error(ty, pair.target)


def cold_start(work: Path) -> tuple[float, float, float]:
    """(CLI ``cpd`` wall − its registration's seconds, ``--help`` wall, bare interpreter)."""
    fish = SHARED / "cpd" / "fish_source.txt"
    if fish.exists():
        y = fish
        x = SHARED / "cpd" / "fish_target.txt"
    else:
        rng = np.random.default_rng(0)
        y, x = work / "cy.txt", work / "cx.txt"
        np.savetxt(y, rng.normal(size=(91, 2)))
        np.savetxt(x, rng.normal(size=(91, 2)))
    best = [np.inf, np.inf, np.inf]
    for _ in range(3):
        wall, summary = run_cli(y, x, work)
        best[0] = min(best[0], wall - summary["seconds"])
        t = time.perf_counter()
        subprocess.run([sys.executable, "-m", "shapespace.app.cli", "--help"], check=True,
                       capture_output=True)
        best[1] = min(best[1], time.perf_counter() - t)
        t = time.perf_counter()
        subprocess.run([sys.executable, "-c", "pass"], check=True)
        best[2] = min(best[2], time.perf_counter() - t)
    return best[0], best[1], best[2]


def _s(v: float | None, limit: float | None = None) -> str:
    if v is None:
        return f"> {limit:.0f}" if limit else "–"
    return f"{v:.2f}" if v < 10 else f"{v:.1f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="*",
                    default=[1000, 2000, 4000, 8000, 16000, 32000])
    ap.add_argument("--cup-points", type=int, default=4000)
    ap.add_argument("--no-real", action="store_true", help="only the procedural mugs")
    ap.add_argument("--pycpd-max", type=int, default=2000, help="pycpd up to M = N = this")
    ap.add_argument("--bcpd", default=os.environ.get("SHAPESPACE_BCPD"),
                    help="BCPD binary (default $SHAPESPACE_BCPD)")
    ap.add_argument("--bcpd-timeout", type=float, default=150.0)
    ap.add_argument("--bcpd2-max", type=int, default=8000,
                    help="BCPD with 2 threads up to M = N = this")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "cpd.md"))
    args = ap.parse_args(argv)
    bcpd = args.bcpd if args.bcpd and Path(args.bcpd).is_file() else None
    notes = [] if bcpd else ["BCPD not found (--bcpd or $SHAPESPACE_BCPD): its columns are empty."]

    load_before = os.getloadavg()[0]
    work = Path(tempfile.mkdtemp(prefix="bench_cpd_"))
    cold = cold_start(work)
    print(f"cold start: cpd CLI {cold[0]:.2f} s, --help {cold[1]:.2f} s, python {cold[2]:.2f} s")
    pairs = mug_pairs(args.sizes, work) + ([] if args.no_real else real_pairs(args.cup_points))
    # the first columns keep the names scripts/readme_figures.py reads
    header = ["pair", "M", "shapespace s", "pycpd s", "speed-up", "NN error ss",
              "NN error pycpd", "NN error BCPD", "shapespace 2 threads s", "CLI wall s",
              "BCPD -A s", "BCPD -A 2 threads s", "ss / BCPD (1 thread)",
              "CLI / BCPD (1 thread)", "iterations"]
    rows = []
    for pair in pairs:
        M = len(pair.source)
        y, x = work / "Y.txt", work / "X.txt"
        np.savetxt(y, pair.source)
        np.savetxt(x, pair.target)
        print(f"{pair.name}: M={M} N={len(pair.target)} ...", flush=True)
        t1, err, its = run_shapespace(pair, 1)
        t2, _, _ = run_shapespace(pair, 2)
        wall, _ = run_cli(y, x, work)
        b1 = b2 = e_b = None
        if bcpd:
            b1, e_b = run_bcpd(bcpd, y, x, pair.target, work, 1, args.bcpd_timeout)
            if M <= args.bcpd2_max:
                b2, _ = run_bcpd(bcpd, y, x, pair.target, work, 2, args.bcpd_timeout)
        tp = e_p = None
        if max(M, len(pair.target)) <= args.pycpd_max:
            tp, e_p = run_pycpd(pair)
        cap = args.bcpd_timeout if bcpd else None

        def vs_bcpd(t: float, b1: float | None = b1, cap: float | None = cap) -> str:
            if b1:
                return f"{t / b1:.2f}"
            return f"< {t / cap:.2f}" if cap else "–"

        row = [pair.name, f"{M}" if M == len(pair.target) else f"{M} / {len(pair.target)}",
               _s(t1), _s(tp), f"{tp / t1:.0f}×" if tp else "–", f"{err:.4f}",
               f"{e_p:.4f}" if e_p else "–", f"{e_b:.4f}" if e_b else "–", _s(t2), _s(wall),
               _s(b1, cap), _s(b2, cap if M <= args.bcpd2_max else None), vs_bcpd(t1),
               vs_bcpd(wall), str(its)]
        print("  " + " | ".join(row), flush=True)
        rows.append(row)

    table = markdown_table(header, rows)
    text = (
        "# Non-rigid CPD: shapespace vs BCPD -A and pycpd\n\n"
        f"Command: `flock /tmp/shapespace-heavy.lock python benchmarks/bench_cpd.py "
        f"{' '.join(argv or sys.argv[1:])}`".rstrip() + "\n\n"
        "β = 1, λ = 3, w = 0, tolerance 1e-5, at most 150 iterations; pairs in the source's "
        "frame (centroid, unit RMS radius). shapespace: `method=\"accel\"`. BCPD: "
        "`bcpd -b1 -l3 -w0 -c1e-5 -n150 -A -un -r1` (github.com/ohirose/bcpd, built with "
        "`benchmarks/peers/build_bcpd.sh`), a fresh process each run, as the shapespace CLI. "
        f"Machine: {os.cpu_count()} CPUs ({platform.machine()}), shared with other jobs "
        f"(1-min load average {load_before:.2f} at the start, {os.getloadavg()[0]:.2f} at the "
        "end): compare within a row, not across runs. Python "
        f"{platform.python_version()}, numpy {np.__version__}.\n\n"
        f"CLI cold start (`shapespace cpd` on a 91-point pair: wall time minus the "
        f"registration's own seconds, best of 3): **{cold[0]:.2f} s**; `shapespace --help` "
        f"{cold[1]:.2f} s; a bare `python -c pass` {cold[2]:.2f} s.\n\n"
        + table + "\n" + "".join(f"\n{n}" for n in notes) + "\n"
    )
    print()
    print(table)
    write_result(args.out, text)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

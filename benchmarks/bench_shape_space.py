"""Speed of the latent shape space: training a category and latent -> shape.

    flock /tmp/shapespace-heavy.lock python benchmarks/bench_shape_space.py [--serial] [--auto]

Goals: training a 22-instance category at M = 1000 within 60 s on the 2-core
machine; latent -> shape + deformation at M = 2000 within 5 ms. Peers measured in the same
run: the direct evaluation ``C + G W(x)`` (kernel built per call, and with G cached) for the
latent -> shape path; training with one worker (``--serial``) for the parallel training.
``--auto`` also times the automatic canonical selection on the drill set (n(n-1) CPD runs).
Prints a Markdown table and writes ``benchmarks/results/shape_space.md``.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from shapespace.core import shape_space as ss  # noqa: E402


def _median_seconds(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def synthetic_model(m: int, n: int, rng: np.random.Generator) -> ss.ShapeModel:
    """A model with M = m points and q = n - 1 components from smooth random weights."""
    v = rng.standard_normal((m, 3))
    canonical = v / np.linalg.norm(v, axis=1, keepdims=True)
    modes = rng.standard_normal((n, m, 3)) * (0.7 ** np.arange(n))[:, None, None]
    weights = 0.05 * np.tensordot(rng.standard_normal((n, n)), modes, axes=1)
    params = ss.TrainParams(points=m, components=n - 1)
    return ss.fit_shape_space(weights, canonical, np.zeros(3), 0.05, params)


def bench_latent(rows: list, m: int = 2000, n: int = 22) -> None:
    rng = np.random.default_rng(0)
    model = synthetic_model(m, n, rng)
    x = ss.sample_latents(model, rng, 1)[0]

    def ours():
        ss.deform(model, x)
        ss.deformation(model, x)

    def direct():  # what a slider would cost without the precomputed basis
        w = ss.latent_to_weights(model, x)
        g = ss._kernel(model.canonical, model.canonical, model.beta)
        return model.center + model.scale * (model.canonical + g @ w)

    g_cached = ss._kernel(model.canonical, model.canonical, model.beta)

    def cached():
        w = ss.latent_to_weights(model, x)
        return model.center + model.scale * (model.canonical + g_cached @ w)

    np.testing.assert_allclose(ss.deform(model, x), direct(), atol=1e-10)
    t_ours = _median_seconds(ours, 2000)
    t_direct = _median_seconds(direct, 20)
    t_cached = _median_seconds(cached, 200)
    rows.append((f"latent -> shape + deformation, M = {m}, q = {model.q}",
                 f"{1e3 * t_ours:.3f} ms", "≤ 5 ms",
                 f"direct C + G W(x): {1e3 * t_direct:.1f} ms ({t_direct / t_ours:.0f}×); "
                 f"with G cached: {1e3 * t_cached:.2f} ms ({t_cached / t_ours:.0f}×)"))
    t_jac = _median_seconds(lambda: ss.field_jacobian(model, x, model.canonical[:50]), 50)
    rows.append((f"field_jacobian at 50 points, M = {m}", f"{1e3 * t_jac:.2f} ms", "—", ""))


def _mug_clouds(count: int, workers: int):
    from shapespace.app.cli.train import load_instances
    from shapespace.core.data.categories import generate

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        files = generate("mug", count, 0, Path(tmp))
        t_gen = time.perf_counter() - t0
        meshes = sorted(Path(f) for f in files if Path(f).suffix == ".ply")
        t1 = time.perf_counter()
        clouds, _ = load_instances(meshes, 1500, workers, progress=False)
        t_sample = time.perf_counter() - t1
    return clouds, t_gen, t_sample


def bench_training(rows: list, serial: bool) -> None:
    workers = os.cpu_count() or 1
    clouds, t_gen, t_sample = _mug_clouds(22, workers)
    params = ss.TrainParams(points=1000, canonical="mug_000", workers=workers)
    t0 = time.perf_counter()
    model = ss.train(clouds, params, name="mug", category="mug", progress=False)
    t_train = time.perf_counter() - t0
    peer = ""
    if serial:
        t1 = time.perf_counter()
        ss.train(clouds, ss.TrainParams(points=1000, canonical="mug_000", workers=1),
                 name="mug", category="mug", progress=False)
        t_serial = time.perf_counter() - t1
        peer = f"1 worker: {t_serial:.1f} s ({t_serial / t_train:.2f}× slower)"
    rows.append((f"train mug, 22 instances, M = 1000, {workers} workers (q = {model.q})",
                 f"{t_train:.1f} s", "≤ 60 s", peer))
    rows.append(("full_view sampling of the 22 meshes (1500 points)", f"{t_sample:.1f} s", "—",
                 f"generating the meshes: {t_gen:.1f} s"))
    t_load = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        ss.save_model(model, Path(tmp) / "mug")
        t_load = _median_seconds(lambda: ss.load_model(Path(tmp) / "mug"), 5)
    rows.append(("load_model (M = 1000; basis recomputed)", f"{1e3 * t_load:.0f} ms", "—", ""))


def bench_auto(rows: list) -> None:
    from shapespace.app.cli.train import load_instances
    from shapespace.core.data.categories import generate

    workers = os.cpu_count() or 1
    with tempfile.TemporaryDirectory() as tmp:
        files = generate("drill", 10, 0, Path(tmp))
        meshes = sorted(Path(f) for f in files if Path(f).suffix == ".ply")
        clouds, _ = load_instances(meshes, 1500, workers, progress=False)
    params = ss.TrainParams(points=1000, workers=workers)
    t0 = time.perf_counter()
    winner, energy = ss.select_canonical(clouds, params, progress=False)
    t = time.perf_counter() - t0
    ranked = sorted(energy, key=energy.get)
    margin = (energy[ranked[1]] - energy[winner]) / energy[ranked[1]]
    rows.append((f"auto canonical, drill, 10 instances (90 CPD runs at "
                 f"{params.selection_points} points, {params.selection_iterations} it.)",
                 f"{t:.1f} s", "—",
                 f"winner {winner}, runner-up {ranked[1]}, margin {100 * margin:.1f}%"))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--serial", action="store_true", help="also train with 1 worker")
    parser.add_argument("--auto", action="store_true", help="also time auto canonical choice")
    parser.add_argument("--no-training", action="store_true", help="latent timings only")
    args = parser.parse_args()
    rows: list[tuple[str, str, str, str]] = []
    bench_latent(rows)
    if not args.no_training:
        bench_training(rows, args.serial)
    if args.auto:
        bench_auto(rows)
    lines = [
        "# Shape space benchmarks",
        "",
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; "
        f"Python {platform.python_version()}, numpy {np.__version__}.",
        "Command: `flock /tmp/shapespace-heavy.lock python benchmarks/bench_shape_space.py"
        + (" --serial" if args.serial else "") + (" --auto" if args.auto else "")
        + (" --no-training" if args.no_training else "") + "`",
        "",
        "| what | time | goal | peer (same run) |",
        "|---|---|---|---|",
        *(f"| {a} | {b} | {c} | {d} |" for a, b, c, d in rows),
        "",
    ]
    text = "\n".join(lines)
    print(text)
    out = ROOT / "benchmarks" / "results" / "shape_space.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".md.tmp")
    tmp.write_text(text)
    os.replace(tmp, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Load test of the REST API: many concurrent clients calling ``complete`` on a real server.

    flock /tmp/shapespace-heavy.lock python benchmarks/bench_load.py [--quick]

Starts ``shapespace serve`` (uvicorn, loopback only, no viewer) in a subprocess on a free port
with ``--fits`` fit workers, then ``--clients`` concurrent ``httpx.AsyncClient`` tasks send
``--calls`` ``POST /models/<model>/complete`` requests in all, each a binary PLY of a generated
partial view (held-out instances of the category, noise and a rigid misalignment). Measured:
errors (any non-200 or a body without a fit), latency p50/p95/p99/max, throughput, the latency
of ``GET /health`` polled during the load, and the peak RSS of the server process and of the
server plus its fit workers (sampled from ``/proc``).

Peer, measured in the same run on the same views: ``core.fit.inference.infer`` called directly in
this process, one fit after another (no HTTP, no workers). The ratio of the server's throughput
to that sequential throughput shows what the worker pool gains and HTTP costs on this machine.
Both sides run BLAS single-threaded (one fit per core).

Prints Markdown and writes ``benchmarks/results/load.md``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy: one fit per core, peer and server alike

import argparse  # noqa: E402
import asyncio  # noqa: E402
import platform  # noqa: E402
import re  # noqa: E402
import signal  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks._common import markdown_table, write_result  # noqa: E402

# ----------------------------------------------------------------------------- inputs


def make_views(category: str, n: int, seed: int) -> list[np.ndarray]:
    """``n`` partial views of held-out instances: 1 mm noise, π/8 rotation, 2 cm shift."""
    from shapespace.core.data.categories import CATEGORIES, instance_params
    from shapespace.core.data.sampling import (
        add_noise,
        misalign,
        partial_view,
        random_axis_rotation,
        random_translation,
        view_directions,
        voxel_downsample,
    )

    module = CATEGORIES[category]
    rng = np.random.default_rng(seed)
    dirs = view_directions(6)
    views = []
    for i in range(n):
        mesh = module.make_mesh(instance_params(category, 1 + i // 2, seed))
        v = partial_view(mesh, dirs[i % len(dirs)])
        v = voxel_downsample(v, 2000)
        v = add_noise(v, 0.001, rng)
        views.append(
            misalign(v, random_axis_rotation(np.pi / 8, rng), random_translation(0.02, rng))
        )
    return views


def ensure_model(models: Path, name: str, category: str) -> tuple[Path, str]:
    """``models`` if it holds ``name``; else a small model trained into a temp folder."""
    if (models / name / "model.json").is_file():
        return models, f"shipped `{models / name}`"
    from shapespace.core.data.categories import CATEGORIES, instance_params
    from shapespace.core.data.sampling import full_view
    from shapespace.core.space import TrainParams, save_model, train

    print(f"{models / name} not found: training a small {category} model (8 instances)...")
    module = CATEGORIES[category]
    clouds = {
        f"{category}_{i:03d}": full_view(module.make_mesh(instance_params(category, i, 0)), 1000)
        for i in range(8)
    }
    model = train(
        clouds,
        TrainParams(points=300, canonical=f"{category}_000", workers=2),
        name=name,
        category=category,
    )
    out = Path(tempfile.mkdtemp(prefix="bench-load-models-"))
    save_model(model, out / name)
    return out, f"small {category} model trained for this run (8 instances, M=300)"


# ----------------------------------------------------------------------------- server


def start_server(models: Path, fits: int) -> tuple[subprocess.Popen, int]:
    cmd = [
        sys.executable,
        "-m",
        "shapespace.app.cli",
        "serve",
        "--models",
        str(models),
        "--host",
        "127.0.0.1",
        "--port",
        "0",
        "--no-viewer",
        "--fits",
        str(fits),
        "--queue-timeout",
        "900",
        "--fit-timeout",
        "120",
        "--log-level",
        "warning",
    ]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=ROOT
    )
    deadline = time.monotonic() + 120
    assert proc.stdout is not None
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        m = re.search(r"shapespace API:\s+http://127\.0\.0\.1:(\d+)/", line)
        if m:
            # keep draining the server's output so that it never blocks on a full pipe
            threading.Thread(target=proc.stdout.read, daemon=True).start()
            return proc, int(m.group(1))
    proc.kill()
    raise SystemExit("the server did not start")


def stop_server(proc: subprocess.Popen, timeout_s: float = 30.0) -> None:
    """Stop a :func:`start_server` process as Ctrl-C would (its graceful shutdown stops the
    fit workers too); killed when it has not ended within ``timeout_s``."""
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def rss_kib(pid: int) -> int:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return 0


def children(pid: int) -> list[int]:
    out: list[int] = []
    try:
        for task in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{task}/children") as f:
                out += [int(c) for c in f.read().split()]
    except OSError:
        pass
    return out


class RssSampler(threading.Thread):
    """Peak RSS of the server process alone and of it plus its children, every 50 ms."""

    def __init__(self, pid: int) -> None:
        super().__init__(daemon=True)
        self.pid = pid
        self.peak_server = 0
        self.peak_total = 0
        self.stop_flag = threading.Event()

    def run(self) -> None:
        while not self.stop_flag.is_set():
            own = rss_kib(self.pid)
            total = own + sum(rss_kib(c) for c in children(self.pid))
            self.peak_server = max(self.peak_server, own)
            self.peak_total = max(self.peak_total, total)
            time.sleep(0.05)


# ----------------------------------------------------------------------------- load


async def run_load(
    base: str, model: str, bodies: list[bytes], clients: int, calls: int, budget_s: float
) -> dict:
    import httpx

    url = f"{base}/models/{model}/complete"
    latencies: list[float] = []
    fit_seconds: list[float] = []
    qualities: list[float] = []
    errors: list[str] = []
    health: list[float] = []
    next_call = 0
    done = asyncio.Event()
    limits = httpx.Limits(max_connections=clients + 2, max_keepalive_connections=clients + 2)
    timeout = httpx.Timeout(budget_s)
    async with httpx.AsyncClient(limits=limits, timeout=timeout) as client:

        async def one_client() -> None:
            nonlocal next_call
            while next_call < calls:
                i = next_call
                next_call += 1
                t0 = time.perf_counter()
                try:
                    r = await client.post(
                        url,
                        content=bodies[i % len(bodies)],
                        headers={"content-type": "application/octet-stream"},
                    )
                    dt = time.perf_counter() - t0
                    if r.status_code != 200:
                        errors.append(f"{r.status_code}: {r.text[:200]}")
                        continue
                    out = r.json()
                    latencies.append(dt)
                    fit_seconds.append(float(out["seconds"]))
                    qualities.append(float(out["fit_quality"]))
                except Exception as exc:  # noqa: BLE001 - every failure is counted
                    errors.append(f"{type(exc).__name__}: {exc}")

        async def poll_health() -> None:
            while not done.is_set():
                t0 = time.perf_counter()
                r = await client.get(f"{base}/health")
                if r.status_code == 200:
                    health.append(time.perf_counter() - t0)
                await asyncio.sleep(0.25)

        poller = asyncio.create_task(poll_health())
        t0 = time.perf_counter()
        try:
            await asyncio.wait_for(
                asyncio.gather(*(one_client() for _ in range(clients))), timeout=budget_s
            )
        except TimeoutError:
            errors.append(f"budget of {budget_s:.0f} s exceeded")
        wall = time.perf_counter() - t0
        done.set()
        await poller
    return {
        "latencies": np.array(latencies),
        "fit_seconds": np.array(fit_seconds),
        "qualities": np.array(qualities),
        "errors": errors,
        "health": np.array(health),
        "wall": wall,
    }


async def warm_up(base: str, model: str, body: bytes, n: int) -> None:
    import httpx

    async with httpx.AsyncClient(timeout=300) as client:
        rs = await asyncio.gather(
            *(
                client.post(
                    f"{base}/models/{model}/complete",
                    content=body,
                    headers={"content-type": "application/octet-stream"},
                )
                for _ in range(n)
            )
        )
    bad = [r.status_code for r in rs if r.status_code != 200]
    if bad:
        raise SystemExit(f"warm-up failed: {bad} {rs[0].text[:300]}")


def pct(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q)) if a.size else float("nan")


# ----------------------------------------------------------------------------- main


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--models", type=Path, default=ROOT / "models")
    p.add_argument("--model", default="mug")
    p.add_argument("--category", default=None, help="category of the views (default: --model)")
    p.add_argument("--clients", type=int, default=50)
    p.add_argument("--calls", type=int, default=500)
    p.add_argument("--views", type=int, default=24, help="distinct partial views (cycled)")
    p.add_argument("--fits", type=int, default=2, help="server fit workers")
    p.add_argument("--peer", type=int, default=16, help="direct in-process fits for the peer")
    p.add_argument("--seed", type=int, default=2000)
    p.add_argument("--budget", type=float, default=1500.0, help="seconds for the whole load")
    p.add_argument("--quick", action="store_true", help="20 clients, 100 calls")
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "load.md")
    args = p.parse_args()
    if args.quick:
        args.clients, args.calls, args.views, args.peer = 20, 100, 8, 6
    category = args.category or args.model

    from shapespace.core.data.io import cloud_to_bytes
    from shapespace.core.fit.inference import infer
    from shapespace.core.space import load_model

    models, model_note = ensure_model(args.models, args.model, category)
    print(f"model: {model_note}")
    t0 = time.perf_counter()
    views = make_views(category, args.views, args.seed)
    bodies = [cloud_to_bytes(v, "ply") for v in views]
    print(
        f"{len(views)} views ({np.mean([len(v) for v in views]):.0f} points on average, "
        f"{np.mean([len(b) for b in bodies]) / 1024:.0f} KiB PLY) in "
        f"{time.perf_counter() - t0:.1f} s"
    )

    # peer: sequential direct fits in this process, same views, default parameters
    model = load_model(models / args.model)
    infer(model, views[0])  # warm-up (imports, caches)
    direct = []
    for v in views[: args.peer]:
        t = time.perf_counter()
        infer(model, v)
        direct.append(time.perf_counter() - t)
    direct = np.array(direct)
    print(f"direct fits: mean {direct.mean() * 1000:.0f} ms over {len(direct)}")

    proc, port = start_server(models, args.fits)
    base = f"http://127.0.0.1:{port}"
    sampler = RssSampler(proc.pid)
    try:
        asyncio.run(warm_up(base, args.model, bodies[0], args.fits))
        sampler.start()
        print(f"load: {args.clients} clients, {args.calls} calls against {base} ...", flush=True)
        res = asyncio.run(run_load(base, args.model, bodies, args.clients, args.calls, args.budget))
    finally:
        sampler.stop_flag.set()
        stop_server(proc)
        sampler.join(2)

    lat, ok = res["latencies"], len(res["latencies"])
    throughput = ok / res["wall"] if res["wall"] > 0 else float("nan")
    direct_tp = 1.0 / direct.mean()
    ms = 1000.0
    rows = [
        ["clients / calls", f"{args.clients} / {args.calls}"],
        ["successful / errors", f"{ok} / {len(res['errors'])}"],
        ["wall time", f"{res['wall']:.1f} s"],
        ["throughput (server)", f"{throughput:.2f} fits/s"],
        [
            "latency p50 / p95 / p99 / max",
            " / ".join(f"{pct(lat, q) * ms:.0f}" for q in (50, 95, 99, 100)) + " ms",
        ],
        [
            "fit time in worker p50 / p95",
            " / ".join(f"{pct(res['fit_seconds'], q) * ms:.0f}" for q in (50, 95)) + " ms",
        ],
        [
            "fit quality p50 (min)",
            f"{pct(res['qualities'], 50):.3f} ({pct(res['qualities'], 0):.3f})",
        ],
        [
            "GET /health during load p50 / p99 / max (n)",
            " / ".join(f"{pct(res['health'], q) * ms:.1f}" for q in (50, 99, 100))
            + f" ms ({len(res['health'])})",
        ],
        ["peak RSS server process", f"{sampler.peak_server / 1024:.0f} MiB"],
        [f"peak RSS server + {args.fits} fit workers", f"{sampler.peak_total / 1024:.0f} MiB"],
        [
            "peer: direct sequential `infer`, mean (n)",
            f"{direct.mean() * ms:.0f} ms ({len(direct)}) = {direct_tp:.2f} fits/s",
        ],
        ["throughput ratio server / direct sequential", f"{throughput / direct_tp:.2f}×"],
    ]
    cpu = platform.processor() or platform.machine()
    text = (
        "# Load test: `POST /models/{name}/complete`\n\n"
        f"`python benchmarks/bench_load.py{' --quick' if args.quick else ''}` — "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {os.cpu_count()} CPUs "
        f"({cpu}), Python {platform.python_version()}. Model: {model_note}. Server: "
        f"`shapespace serve --fits {args.fits}` (uvicorn, 127.0.0.1, no viewer); clients: "
        f"httpx.AsyncClient, binary PLY bodies of {len(views)} generated partial views "
        f"(held-out {category} instances, 1 mm noise, π/8 rotation, 2 cm shift), default "
        "inference options. Latency is per request at the client (queueing included).\n\n"
        + markdown_table(["measure", "value"], rows)
    )
    if res["errors"]:
        text += "\nErrors (first 5):\n\n" + "\n".join(f"- `{e}`" for e in res["errors"][:5]) + "\n"
    print()
    print(text)
    write_result(args.out, text)
    print(f"wrote {args.out}")
    return 0 if not res["errors"] else 1


if __name__ == "__main__":
    sys.exit(main())

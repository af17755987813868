"""Training on a Dask cluster against the local pool, and the canonical shortlist against the
full search. On demand, under the heavy lock:

    flock /tmp/shapespace-heavy.lock python benchmarks/bench_distributed.py selection
    flock /tmp/shapespace-heavy.lock python benchmarks/bench_distributed.py cluster --count 200

``selection``: the shipped training sets (scripts/build_models.py: mug 22 and drill 10
instances, seed 0, M = 1000; ``--extra mug:60`` adds larger sets), ``--canonical auto`` with
the full n(n-1) search and with the shortlist: the winners, runs and seconds.

``cluster``: ``--count`` procedural mugs (seed 0) trained with ``--canonical auto``
(shortlist search) on the local pool of 2 processes, then on a Dask cluster of a scheduler and
2 worker processes (``--nworkers 1 --nthreads 1`` each) on loopback: wall time, peak RSS per
worker (sampled every 0.1 s), whether the model arrays are identical; per-task times from
Dask's task stream, and from them the projected time on a 16-worker cluster and of the full
n(n-1) search. Writes JSON next to the printout with ``--json PATH``.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
print = functools.partial(print, flush=True)  # noqa: A001 - progress lines as they come
SAMPLE_POINTS = 1500  # full_view points per instance, as scripts/build_models.py (1.5 M)


def instances(category: str, count: int, seed: int, workers: int) -> dict[str, np.ndarray]:
    """``{name: (1500, 3)}`` clouds of ``count`` generated instances, as build_models samples."""
    from shapespace.app.cli.train import load_instances
    from shapespace.core.data.categories import generate

    with tempfile.TemporaryDirectory(prefix=f"bench-{category}-") as tmp:
        files = generate(category, count, seed, Path(tmp))
        meshes = sorted(Path(f) for f in files if Path(f).suffix == ".ply")
        clouds, _ = load_instances(meshes, SAMPLE_POINTS, workers, False)
    return clouds


def run_selection(args: argparse.Namespace) -> dict:
    from shapespace.core.space.training import TrainParams, choose_canonical

    sets = [("mug", 22), ("drill", 10)] + [
        (c, int(n)) for c, n in (e.split(":") for e in args.extra)
    ]
    out = {}
    for category, count in sets:
        clouds = instances(category, count, 0, args.workers)
        row = {}
        for search in ("full", "shortlist"):
            params = TrainParams(points=1000, selection=search, workers=args.workers)
            t0 = time.perf_counter()
            sel = choose_canonical(clouds, params, progress=False)
            row[search] = {
                "winner": sel.winner,
                "search": sel.search,
                "registrations": sel.registrations,
                "seconds": time.perf_counter() - t0,
                "shortlist": list(sel.shortlist),
                "energy": dict(sel.energy),
            }
        full, short = row["full"], row["shortlist"]
        ranked = sorted(full["energy"], key=full["energy"].get)
        row["same_winner"] = full["winner"] == short["winner"]
        row["full_rank_of_shortlist"] = sorted(ranked.index(k) + 1 for k in short["shortlist"])
        print(
            f"{category} {count}: full search {full['winner']} ({full['registrations']} runs, "
            f"{full['seconds']:.1f} s); {short['search']} {short['winner']} "
            f"({short['registrations']} runs, {short['seconds']:.1f} s); same winner: "
            f"{row['same_winner']}; shortlist's full-search ranks {row['full_rank_of_shortlist']}"
        )
        out[f"{category}_{count}"] = row
    return out


# --------------------------------------------------------------------------------------------
# cluster


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class PeakRSS:
    """Peak resident memory (bytes) of each process in the trees of ``roots``, sampled."""

    def __init__(self, roots, period: float = 0.1) -> None:
        import psutil

        self._roots = [psutil.Process(r) for r in roots]
        self._period = period
        self.peak: dict[int, int] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)

    def _loop(self) -> None:
        import psutil

        while not self._stop.is_set():
            for root in self._roots:
                try:
                    procs = [root, *root.children(recursive=True)]
                except psutil.Error:
                    continue
                for p in procs:
                    try:
                        rss = p.memory_info().rss
                    except psutil.Error:
                        continue
                    self.peak[p.pid] = max(self.peak.get(p.pid, 0), rss)
            self._stop.wait(self._period)

    def __enter__(self) -> PeakRSS:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()


def start_cluster(nworkers: int) -> tuple[str, list[subprocess.Popen]]:
    """A ``dask scheduler`` and ``nworkers`` ``dask worker`` processes on 127.0.0.1."""
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    bindir = Path(sys.executable).parent
    dask = str(bindir / "dask")
    procs = [subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", str(port),
                               "--no-dashboard"], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)]
    for _ in range(nworkers):
        procs.append(subprocess.Popen(
            [dask, "worker", address, "--nworkers", "1", "--nthreads", "1", "--host",
             "127.0.0.1", "--no-dashboard", "--memory-limit", "0"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
    from distributed import Client

    deadline = time.monotonic() + 60
    while True:
        try:
            with Client(address, timeout=5) as c:
                c.wait_for_workers(nworkers, timeout=60)
            break
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.5)
    return address, procs


def stop_cluster(procs: list[subprocess.Popen]) -> None:
    for p in reversed(procs):
        p.terminate()
    for p in procs:
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            p.kill()


def worker_peaks(peak: dict[int, int], exclude: set[int]) -> list[float]:
    """MiB of the largest processes (the workers), the bench process itself excluded."""
    return sorted((v / 2**20 for k, v in peak.items() if k not in exclude), reverse=True)


def run_cluster(args: argparse.Namespace) -> dict:
    from shapespace.core.executors import make_executor
    from shapespace.core.space.training import TrainParams, shortlist_sizes, train

    t0 = time.perf_counter()
    clouds = instances("mug", args.count, 0, 2)
    t_sample = time.perf_counter() - t0
    n = len(clouds)
    # q fixed as the shipped models (scripts/build_models.py): the variance rule fits all
    # n - 1 = 199 directions by PCA-EM in the client, serial and minutes long at n = 200
    params = TrainParams(points=args.points, canonical="auto", workers=2,
                         components=args.components)
    print(f"{n} mugs sampled in {t_sample:.1f} s (2 processes)")
    res: dict = {"count": n, "points": args.points, "sample_s": t_sample}

    # local pool, 2 processes
    with PeakRSS([os.getpid()]) as mem:
        t0 = time.perf_counter()
        local = train(clouds, replace(params, scheduler=""), name="m", category="mug",
                      progress=False)
        t_local = time.perf_counter() - t0
    peaks = worker_peaks(mem.peak, {os.getpid()})[:2]
    res["local"] = {"seconds": t_local, "worker_peak_mib": peaks}
    print(f"local pool, 2 processes: {t_local:.1f} s; worker peak RSS {peaks} MiB")

    # Dask cluster, 2 worker processes on loopback
    address, procs = start_cluster(2)
    try:
        with PeakRSS([p.pid for p in procs[1:]]) as mem:
            executor = make_executor(address)
            try:
                from distributed import get_task_stream

                t0 = time.perf_counter()
                with get_task_stream(client=executor.client) as ts:
                    dist = train(clouds, params, name="m", category="mug", progress=False,
                                 executor=executor)
                t_dask = time.perf_counter() - t0
                stream = ts.data
            finally:
                executor.shutdown()
        # workers run under nannies: keep the 2 largest processes of the worker trees
        peaks = worker_peaks(mem.peak, set())[:2]
    finally:
        stop_cluster(procs)
    res["dask"] = {"seconds": t_dask, "worker_peak_mib": peaks}
    same = all(
        np.array_equal(getattr(local, k), getattr(dist, k))
        for k in ("canonical", "components", "basis", "training_latents", "weights_mean")
    ) and local.card["canonical_instance"] == dist.card["canonical_instance"]
    res["identical"] = bool(same)
    print(f"dask, 2 workers on loopback: {t_dask:.1f} s; worker peak RSS {peaks} MiB; "
          f"model arrays identical to the local run: {same}")

    # per-task times, in start order: the sample pass (one task per candidate), the
    # shortlist's remaining pairs (one task per shortlisted candidate), the registrations;
    # each phase ends at a barrier
    sel = local.card["canonical_selection"]
    n_sel = int(sel["registrations"])
    k_ = len(sel.get("shortlist", ()))
    stream = sorted(stream, key=lambda t: min(x["start"] for x in t["startstops"]))
    d = np.asarray([sum(x["stop"] - x["start"] for x in t["startstops"]
                        if x.get("action") == "compute") for t in stream])
    if len(d) != 2 * n + k_:
        print(f"warning: {len(d)} task times for {2 * n + k_} tasks")
    phases = [d[:n], d[n:n + k_], d[n + k_:]]
    sel_t, reg_t = np.concatenate(phases[:2]), phases[2]
    s_, _ = shortlist_sizes(n, params)
    per_run = float(sel_t.sum() / n_sel)
    res["tasks"] = {
        "selection_runs": n_sel,
        "selection_tasks": int(len(sel_t)),
        "selection_per_run_s": per_run,
        "registration_mean_s": float(reg_t.mean()),
        "registration_max_s": float(reg_t.max()),
        "sum_s": float(d.sum()),
        "shortlist": [s_, k_],
    }
    other = t_dask - float(sum(max(p.sum() / 2, p.max(initial=0)) for p in phases))

    def projected(workers: int) -> float:
        return float(sum(max(p.sum() / workers, p.max(initial=0)) for p in phases if len(p)))

    res["projected_16_s"] = projected(16) + max(other, 0.0)
    full_runs = n * (n - 1)
    res["full_search"] = {
        "runs": full_runs,
        "projected_2_s": full_runs * per_run / 2,
        "projected_16_s": full_runs * per_run / 16,
    }
    res["serial_work_s"] = float(d.sum())
    res["outside_tasks_s"] = other
    print(
        f"tasks: {n_sel} selection runs in {len(sel_t)} tasks, {per_run * 1e3:.1f} ms per run; "
        f"{n} registrations, "
        f"mean {reg_t.mean():.2f} s, max {reg_t.max():.2f} s; all tasks {d.sum():.0f} s of "
        f"one worker; outside the tasks {other:.1f} s"
    )
    print(
        f"projected on 16 workers: {res['projected_16_s']:.0f} s; the full search "
        f"({full_runs} runs) would take {res['full_search']['projected_2_s']:.0f} s on 2 "
        f"workers, {res['full_search']['projected_16_s']:.0f} s on 16 (selection alone)"
    )
    return res


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="what", required=True)
    s = sub.add_parser("selection")
    s.add_argument("--workers", type=int, default=2)
    s.add_argument("--extra", nargs="*", default=[], metavar="CATEGORY:COUNT")
    c = sub.add_parser("cluster")
    c.add_argument("--count", type=int, default=200)
    c.add_argument("--points", type=int, default=1000)
    c.add_argument("--components", type=int, default=8, help="q (0: the variance rule)")
    for q in (s, c):
        q.add_argument("--json", default=None, help="also write the figures here")
    args = p.parse_args()
    if getattr(args, "components", None) == 0:
        args.components = None
    res = run_selection(args) if args.what == "selection" else run_cluster(args)
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1, default=float) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

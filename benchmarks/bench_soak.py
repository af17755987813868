"""Soak: a real ``shapespace serve`` under 50 concurrent good clients with the bad-input corpus
and the attacks the service must withstand mixed in, for a few minutes (run on demand; not a test).

Reports: good requests failed (goal 0), ``/health`` latency p50/p99/max (goal p99 <= 100 ms),
server RSS at start (after warm-up) / peak / end (goal: end within 20 % of start). Traffic goes
only to 127.0.0.1; everything is bounded in count and time and stops by itself.

    python benchmarks/bench_soak.py --duration 180      # writes benchmarks/results/soak.md
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import random
import re
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import psutil
from _common import ROOT, markdown_table, write_result


def start_server(models: Path, log: Path) -> tuple[subprocess.Popen, str]:
    fh = log.open("w")
    proc = subprocess.Popen(
        [sys.executable, "-m", "shapespace.app.cli", "serve", "--models", str(models),
         "--port", "0", "--no-viewer", "--fits", "2", "--log-level", "warning"],
        stdout=fh, stderr=subprocess.STDOUT,
    )
    t0 = time.monotonic()
    while time.monotonic() - t0 < 120:
        m = re.search(r"API:\s+(http://\S+?)/ ", log.read_text())
        if m:
            return proc, m.group(1)
        if proc.poll() is not None:
            raise SystemExit(log.read_text())
        time.sleep(0.2)
    proc.kill()
    raise SystemExit("the server did not start")


def pcd_bomb(n: int) -> bytes:
    from shapespace.core.data.formats import lzf_compress

    usize = n * 12
    comp = lzf_compress(b"\0" * usize)
    head = (f"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {n}\n"
            f"HEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary_compressed\n").encode()
    return head + struct.pack("<II", len(comp), usize) + comp


class Stats:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.good = 0
        self.failed: list[str] = []
        self.attacks: dict[str, int] = {}
        self.attack_status: dict[str, set] = {}
        self.health: list[float] = []

    def ok(self) -> None:
        with self.lock:
            self.good += 1

    def fail(self, what: str) -> None:
        with self.lock:
            self.failed.append(what[:200])

    def attack(self, name: str, status: object) -> None:
        with self.lock:
            self.attacks[name] = self.attacks.get(name, 0) + 1
            self.attack_status.setdefault(name, set()).add(status)


def good_client(url: str, stop: float, st: Stats, cloud: bytes, q: int, seed: int) -> None:
    rng = random.Random(seed)
    with httpx.Client(base_url=url, timeout=60) as c:
        while time.monotonic() < stop:
            kind = rng.random()
            try:
                if kind < 0.3:
                    r = c.get("/health")
                elif kind < 0.5:
                    r = c.get("/models")
                elif kind < 0.7:
                    r = c.post("/models/mug/shape", json={"latent": [rng.gauss(0, 0.5)
                                                                    for _ in range(q)]})
                elif kind < 0.8:
                    r = c.get("/models/mug/grasps")
                else:
                    r = c.post("/models/mug/complete", content=cloud,
                               params={"format": "ply", "starts": 4})
                if r.status_code == 200:
                    st.ok()
                else:
                    st.fail(f"{r.request.method} {r.request.url.path}: {r.status_code} {r.text}")
            except httpx.HTTPError as exc:
                st.fail(f"{type(exc).__name__}: {exc}")
            time.sleep(rng.uniform(0.05, 0.3))


def probe_health(url: str, stop: float) -> list[float]:
    """``/health`` every 0.1 s until ``stop`` (the system-wide monotonic clock): latencies in
    seconds, ``inf`` for a failed request."""
    latencies: list[float] = []
    with httpx.Client(base_url=url, timeout=30) as c:
        while time.monotonic() < stop:
            t0 = time.perf_counter()
            try:
                ok = c.get("/health").status_code == 200
            except httpx.HTTPError:
                ok = False
            latencies.append(time.perf_counter() - t0 if ok else float("inf"))
            time.sleep(0.1)
    return latencies


def health_probe(url: str, stop: float, st: Stats) -> None:
    """The probe as a thread among the load generator's clients (so also waiting for this
    process's GIL)."""
    latencies = probe_health(url, stop)
    with st.lock:
        st.health.extend(latencies)


def health_probe_process(url: str, stop: float, out: str) -> None:
    """The probe in a process of its own: what a monitor beside the load sees, without the
    load generator's threads competing with it for a GIL. Writes the latencies to ``out``
    as JSON (a failed request as 1e9 s)."""
    latencies = probe_health(url, stop)
    Path(out).write_text(json.dumps([v if np.isfinite(v) else 1e9 for v in latencies]))


def attacker(url: str, stop: float, st: Stats, seed: int, bombs: dict[str, bytes]) -> None:
    rng = random.Random(seed)
    host, port = url.split("//")[1].rsplit(":", 1)
    addr = (host, int(port))
    with httpx.Client(base_url=url, timeout=60) as c:
        while time.monotonic() < stop:
            name = rng.choice(list(ATTACKS))
            try:
                st.attack(name, ATTACKS[name](c, addr, bombs, rng))
            except (httpx.HTTPError, OSError) as exc:
                st.attack(name, type(exc).__name__)
            time.sleep(rng.uniform(0.05, 0.5))


def _slowloris(c, addr, bombs, rng):
    socks = []
    for _ in range(30):
        s = socket.create_connection(addr, timeout=30)
        s.sendall(b"GET /health HTTP/1.1\r\nHost: 127.0.0.1\r\nX-a: ")
        socks.append(s)
    closed = 0
    for s in socks:
        try:
            closed += s.recv(10) == b""
        except OSError:
            closed += 1
        s.close()
    return f"closed {closed}/30"


def _aborted_upload(c, addr, bombs, rng):
    s = socket.create_connection(addr, timeout=10)
    s.sendall(b"POST /models/mug/complete HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: "
              b"application/octet-stream\r\nContent-Length: 5000000\r\n\r\n" + b"1 2 3\n" * 20000)
    s.close()
    return "aborted"


def _raw(c, method, path, **kw):
    return c.request(method, path, **kw).status_code


ATTACKS = {
    "lzf bomb": lambda c, a, b, r: _raw(c, "POST", "/models/mug/complete", content=b["pcd"],
                                        params={"format": "pcd"}),
    "55 MB grasps JSON": lambda c, a, b, r: _raw(
        c, "PUT", "/models/mug/grasps", content=b["json"],
        headers={"content-type": "application/json"}),
    "300k-pose warp": lambda c, a, b, r: _raw(
        c, "POST", "/models/mug/warp", content=b["warp"],
        headers={"content-type": "application/json"}),
    "cross-site POST": lambda c, a, b, r: _raw(
        c, "POST", "/models", files=[("files", ("a.ply", b"ply\n")), ("files", ("b.ply", b"x"))],
        data={"name": "evil", "category": "mug"}, headers={"Origin": "http://evil.example"}),
    "rebinding Host": lambda c, a, b, r: _raw(c, "GET", "/models",
                                              headers={"Host": "attacker.example"}),
    "newline name": lambda c, a, b, r: _raw(
        c, "POST", "/models", files=[("files", ("a.ply", b"ply\n")), ("files", ("b.ply", b"x"))],
        data={"name": "evil\n", "category": "mug"}),
    "millimetre cloud": lambda c, a, b, r: _raw(c, "POST", "/models/mug/complete",
                                                content=b["mm"], params={"format": "ply"}),
    "unknown parameter": lambda c, a, b, r: _raw(c, "GET", "/models", params={"colour": "red"}),
    "random bytes": lambda c, a, b, r: _raw(c, "POST", "/models/mug/complete",
                                            content=r.randbytes(r.randint(1, 200_000))),
    "NaN JSON": lambda c, a, b, r: _raw(c, "POST", "/models/mug/shape",
                                        content=b'{"latent": [NaN]}',
                                        headers={"content-type": "application/json"}),
    "deep JSON": lambda c, a, b, r: _raw(c, "POST", "/models/mug/shape",
                                         content=b"[" * 100_000 + b"]" * 100_000,
                                         headers={"content-type": "application/json"}),
    "traversal": lambda c, a, b, r: _raw(c, "GET", "/models/..%2F..%2Fetc/grasps"),
    "slowloris x30": _slowloris,
    "aborted upload": _aborted_upload,
}


def rss_sampler(proc: psutil.Process, stop: threading.Event, out: list[int]) -> None:
    while not stop.is_set():
        try:
            out.append(proc.memory_info().rss)
        except psutil.Error:
            return
        time.sleep(0.5)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=180.0, help="seconds of traffic")
    ap.add_argument("--clients", type=int, default=50)
    ap.add_argument("--warmup", type=float, default=20.0,
                    help="seconds of good traffic before RSS 'start' is taken")
    ap.add_argument("--attackers", type=int, default=4)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "soak.md")
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="shapespace-soak-"))
    shutil.copytree(ROOT / "models", tmp / "models")  # the attacks may write grasps
    proc, url = start_server(tmp / "models", tmp / "serve.log")
    try:
        from shapespace.core.data.io import cloud_to_bytes

        with httpx.Client(base_url=url, timeout=60) as c:
            pts = np.asarray(c.get("/models/mug/canonical").json()["points"])
            q = len(c.get("/models/mug").json()["latent_std"])
            view = pts[pts[:, 0] > np.median(pts[:, 0])]  # one side: a partial view
            cloud = cloud_to_bytes(view, "ply")
            for _ in range(4):  # warm the fit workers
                c.post("/models/mug/complete", content=cloud, params={"format": "ply"})
        pose = {"name": "p", "position": [0.0, 0.0, 0.0], "quaternion": [1, 0, 0, 0]}
        bombs = {
            "pcd": pcd_bomb(1 << 23),
            "json": json.dumps({"version": 0, "grasps": [{"name": "g", "poses": [pose] * 64}]
                                * 9000}).encode(),
            "warp": json.dumps({"latent": [0.0] * q, "poses": [pose] * 300_000}).encode(),
            "mm": cloud_to_bytes(view * 1000.0, "ply"),
        }
        server = psutil.Process(proc.pid)
        rss_cold = server.memory_info().rss
        # warm-up: the same good traffic, no attacks, so that "start" is the steady state
        # (imports, caches and thread-pool arenas of a server that has served once), not a
        # cold process
        warm = Stats()
        warm_stop = time.monotonic() + args.warmup
        warmers = [threading.Thread(target=good_client, args=(url, warm_stop, warm, cloud, q, i))
                   for i in range(args.clients)]
        for t in warmers:
            t.start()
        for t in warmers:
            t.join(args.warmup + 120)
        time.sleep(5)
        rss_start = server.memory_info().rss
        samples: list[int] = []
        stop_rss = threading.Event()
        sampler = threading.Thread(target=rss_sampler, args=(server, stop_rss, samples))
        sampler.start()
        st = Stats()
        stop = time.monotonic() + args.duration
        threads = [threading.Thread(target=good_client, args=(url, stop, st, cloud, q, i))
                   for i in range(args.clients)]
        threads += [threading.Thread(target=attacker, args=(url, stop, st, 1000 + i, bombs))
                    for i in range(args.attackers)]
        threads.append(threading.Thread(target=health_probe, args=(url, stop, st)))
        probe_out = tmp / "probe.json"
        probe = multiprocessing.get_context("spawn").Process(
            target=health_probe_process, args=(url, stop, str(probe_out)))
        t0 = time.monotonic()
        probe.start()
        for t in threads:
            t.start()
        for t in threads:
            t.join(args.duration + 120)
        probe.join(60)
        elapsed = time.monotonic() - t0
        time.sleep(10)  # idle: what the server keeps
        stop_rss.set()
        sampler.join()
        rss_end = server.memory_info().rss
        h = np.asarray(st.health) * 1000
        hp = np.asarray(json.loads(probe_out.read_text()) if probe_out.exists() else [1e9]) * 1000
        mib = 1 / 2**20
        rows = [
            ["good requests", f"{st.good + len(st.failed)}", ""],
            ["good requests failed", f"{len(st.failed)}", "0"],
            ["attacks sent", f"{sum(st.attacks.values())}", ""],
            ["/health p50 / p99 / max (ms), probe process of its own",
             f"{np.percentile(hp, 50):.1f} / {np.percentile(hp, 99):.1f} / {hp.max():.1f}",
             "p99 <= 100"],
            ["/health p50 / p99 / max (ms), probe thread inside the load generator",
             f"{np.percentile(h, 50):.1f} / {np.percentile(h, 99):.1f} / {h.max():.1f}",
             "(also its GIL)"],
            ["server RSS cold / start (after warm-up) / peak / end (MiB)",
             f"{rss_cold * mib:.0f} / {rss_start * mib:.0f} / "
             f"{max(samples + [rss_end]) * mib:.0f} / {rss_end * mib:.0f}",
             "end within 20 % of start"],
        ]
        attacks = [[k, str(v), ", ".join(sorted(map(str, st.attack_status[k])))]
                   for k, v in sorted(st.attacks.items())]
        text = (
            f"# Soak: {args.clients} good clients + {args.attackers} attackers, "
            f"{elapsed:.0f} s\n\n"
            f"Command: `python benchmarks/bench_soak.py --duration {args.duration:g} "
            f"--warmup {args.warmup:g}`\n\n"
            + markdown_table(["figure", "value", "goal"], rows)
            + "\n\n## Attacks (count, statuses seen)\n\n"
            + markdown_table(["attack", "sent", "answers"], attacks)
            + ("\n\n## Failed good requests (first 10)\n\n" + "\n".join(
                f"- {f}" for f in st.failed[:10]) if st.failed else "")
            + "\n"
        )
        write_result(args.out, text)
        print(text)
        server_log = (tmp / "serve.log").read_text()
        lines, traces = len(server_log.splitlines()), server_log.count("Traceback")
        print(f"server log: {lines} lines, {traces} tracebacks")
        return 0
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())

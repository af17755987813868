"""Real depth frames over REST: what ``POST /models/{name}/complete-depth`` adds to a fit.

    python benchmarks/bench_rest_depth.py             # writes benchmarks/results/rest_depth.md
    python benchmarks/bench_rest_depth.py --rounds 4  # fewer runs of each fit

A robot pipeline sends its camera's frame to the service and waits for the grasps. This
starts a real server (``shapespace serve --fits 1 --no-viewer``, the shipped models) and, for
every real frame of ``benchmarks/bench_real.py`` (its mask, its box, its box grown by 15 %),
``--rounds`` times round-robin, times one client's request — the depth as float32 ``.npy``
metres, the intrinsics as JSON, the mask as PNG or the box as text, answered as JSON — and
right before or after it, in turn, the same fit in this process (``complete_depth`` on the
same float32 depth: the peer measured on the same machine state). Per fit: the request's
median at the client, the server's point fit (the answer's ``seconds``: ``infer`` alone), the
in-process median, and what the request adds (client median minus in-process median), and,
once after every fit, ``GET /health``, an upload the worker refuses and bench_real's fixed
workload (the machine's state over the same rounds). Every answer's
handle grasp is checked against the in-process one (the service fits with the same code and
parameters: the same grasp to rounding).

Needs the real frames (``../shared/data/real``, and ``../shared/real_extra`` when
``scripts/fetch_real_frames.py`` wrote it); exits with a message when there are none.
"""

from __future__ import annotations

import argparse
import io
import json
import time
from collections.abc import Callable

import numpy as np
from _common import ROOT, markdown_table, write_result
from bench_load import start_server, stop_server
from bench_real import SHARED, _handle_point, _real_jobs, _reference_workload, real_frames
from shapespace.core.perception import depth as perception
from shapespace.core.space import load_model
from threadpoolctl import threadpool_limits
from tqdm import tqdm

AGREE_M = 1e-6  # REST and in-process handle grasps agree within this (metres)


def _png(mask: np.ndarray) -> bytes:
    from PIL import Image

    png = io.BytesIO()
    Image.fromarray(mask.astype(np.uint8) * 255).save(png, format="PNG")
    return png.getvalue()


def _parts(fr: dict, kw: dict) -> tuple[dict, dict]:
    """The multipart ``files`` and ``data`` of one fit's request."""
    buf = io.BytesIO()
    np.save(buf, fr["depth32"], allow_pickle=False)
    files = {"depth": ("depth.npy", buf.getvalue(), "application/octet-stream")}
    k = fr["intrinsics"]
    data = {"intrinsics": json.dumps({"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy})}
    if "mask" in kw:
        files["mask"] = ("mask.png", _png(kw["mask"]), "image/png")
    else:
        data["bbox"] = json.dumps([int(v) for v in kw["bbox"]])
    return files, data


def _handle_of(answer: dict) -> np.ndarray:
    g = next(g for g in answer["grasps"] if g["name"] == "handle")
    return np.asarray(next(p for p in g["poses"] if p["name"] == "grasp")["position"])


def run(rounds: int) -> tuple[list[dict], dict[str, list[float]]]:
    """Per real fit ``{object, mode, rest, server, local, agree_m}`` (seconds lists), and the
    seconds of what is timed once a fit: ``{"health", "refused", "reference"}`` (two small
    requests, bench_real's fixed workload)."""
    import httpx

    frames = real_frames(SHARED.parent / "real_extra")  # a folder that is absent is skipped
    if not frames:
        raise SystemExit(f"no real frames under {SHARED / 'real'}: nothing to time")
    for fr in frames:  # what the request carries, and the in-process peer fits on the same
        fr["depth32"] = np.nan_to_num(fr["depth"], nan=0.0).astype(np.float32)
        fr["depth_in"] = np.where(fr["depth32"] > 0, fr["depth32"], np.nan).astype(float)
    jobs = _real_jobs(frames)
    models = {c: load_model(ROOT / "models" / c) for c in ("mug", "drill")}
    bodies = [_parts(fr, kw) for _, _, fr, kw in jobs]
    rows = [{"object": n, "mode": m, "rest": [], "server": [], "local": [], "agree_m": 0.0}
            for n, m, _, _ in jobs]
    # the same upload with an empty mask: refused in the worker before any fit
    refused = {**bodies[0][0], "mask": ("mask.png", _png(np.zeros(jobs[0][2]["depth"].shape,
                                                                   bool)), "image/png")}
    overheads: dict[str, list[float]] = {"health": [], "refused": [], "reference": []}
    reference = _reference_workload()
    proc, port = start_server(ROOT / "models", fits=1)
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=120.0) as client, \
                threadpool_limits(1):

            def rest(k: int) -> dict:
                _, _, fr, _ = jobs[k]
                files, data = bodies[k]
                t0 = time.perf_counter()
                r = client.post(f"/models/{fr['category']}/complete-depth", files=files,
                                data=data)
                seconds = time.perf_counter() - t0
                if r.status_code != 200:
                    raise SystemExit(f"{jobs[k][0]} {jobs[k][1]}: HTTP {r.status_code} "
                                     f"{r.text[:300]}")
                answer = r.json()
                rows[k]["rest"].append(seconds)
                rows[k]["server"].append(float(answer["seconds"]))
                return answer

            def local(k: int):
                _, _, fr, kw = jobs[k]
                t0 = time.perf_counter()
                done = perception.complete_depth(models[fr["category"]], fr["depth_in"],
                                                 fr["intrinsics"], **kw)
                rows[k]["local"].append(time.perf_counter() - t0)
                return done

            for k in range(len(jobs)):  # warm up both (imports, caches, the worker's model)
                rest(k), local(k)
                rows[k].update(rest=[], server=[], local=[])
            for r in tqdm(range(rounds), desc="rounds"):
                for k in range(len(jobs)):
                    if (r + k) % 2 == 0:
                        answer, done = rest(k), local(k)
                    else:
                        done, answer = local(k), rest(k)
                    rows[k]["agree_m"] = max(rows[k]["agree_m"], float(np.linalg.norm(
                        _handle_of(answer) - _handle_point(done))))
                    overheads["health"].append(_timed(client.get, "/health"))
                    overheads["refused"].append(_timed(
                        client.post, f"/models/{jobs[0][2]['category']}/complete-depth",
                        expect=422, detail="mask selects no pixel", files=refused,
                        data=bodies[0][1]))
                    overheads["reference"].append(reference())
    finally:
        stop_server(proc)
    return rows, overheads


def _timed(call: Callable, url: str, expect: int = 200, detail: str = "", **kw) -> float:
    """Seconds of one request ``call(url, **kw)`` answered with status ``expect`` (and, when
    given, ``detail`` in its answer)."""
    t0 = time.perf_counter()
    r = call(url, **kw)
    seconds = time.perf_counter() - t0
    if r.status_code != expect or detail not in r.text:
        raise SystemExit(f"{url}: HTTP {r.status_code} (expected {expect} {detail!r}) "
                         f"{r.text[:300]}")
    return seconds


def summarise(rows: list[dict], overheads: dict[str, list[float]], command: str) -> str:
    def med(r: dict, key: str) -> float:
        return 1000 * float(np.median(r[key]))

    body = [[r["object"], r["mode"], f"{med(r, 'rest'):.0f}", f"{med(r, 'server'):.0f}",
             f"{med(r, 'local'):.0f}", f"{med(r, 'rest') - med(r, 'local'):.0f}",
             f"{med(r, 'rest') / med(r, 'local'):.2f}",
             "yes" if r["agree_m"] <= AGREE_M else f"no ({1000 * r['agree_m']:.2f} mm)"]
            for r in rows]
    rest = [med(r, "rest") for r in rows]
    local = [med(r, "local") for r in rows]
    added = [a - b for a, b in zip(rest, local, strict=True)]
    out = ["# Real depth frames over REST: what `complete-depth` adds\n",
           f"Command: `{command}` — a real server (`shapespace serve --fits 1 --no-viewer`, "
           "shipped models, 127.0.0.1) and one client (httpx); every real fit "
           f"{len(rows[0]['rest'])} times round-robin, each request timed at the client "
           "(float32 `.npy` depth, JSON intrinsics, PNG mask or text box; JSON answer) and "
           "right before or after it, in turn, the same fit in this process on the same "
           "depth (one thread).\n",
           markdown_table(
               ["", "fits", "median over fits of each fit's median ms", "range ms"],
               [["request at the client", len(rows), f"{np.median(rest):.0f}",
                 f"{min(rest):.0f}–{max(rest):.0f}"],
                ["in process (peer, same rounds)", len(rows), f"{np.median(local):.0f}",
                 f"{min(local):.0f}–{max(local):.0f}"],
                ["added by the request", len(rows), f"{np.median(added):.0f}",
                 f"{min(added):.0f}–{max(added):.0f}"]]),
           f"\nOn the same kept-alive connection, once after every fit: `GET /health` median "
           f"{1000 * np.median(overheads['health']):.1f} ms; the first frame's upload with an "
           f"empty mask, refused inside the fit worker (422), median "
           f"{1000 * np.median(overheads['refused']):.1f} ms (upload, staging, the worker's "
           "hand-off, its model and depth read, without a fit). The machine's state over the "
           f"same rounds: bench_real's fixed workload (30 E-steps of 350 × 350 points) took "
           f"median {1000 * np.median(overheads['reference']):.1f} ms, fastest "
           f"{1000 * np.min(overheads['reference']):.1f} ms.\n",
           "\nFit by fit (the server's point fit is the answer's `seconds`: the fit of the "
           "segmented points alone — no segmentation, verdict or answer; the in-process column "
           "is the whole `complete_depth`):\n",
           markdown_table(["frame", "mode", "request ms", "server's point fit ms", "in process ms",
                           "added ms", "request / in process", "same handle grasp"], body)]
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=10, help="runs of each fit")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "rest_depth.md"))
    args = ap.parse_args()
    rounds = max(1, args.rounds)
    text = summarise(*run(rounds), "python benchmarks/bench_rest_depth.py"
                     + ("" if rounds == 10 else f" --rounds {rounds}"))
    write_result(args.out, text)
    print(text)


if __name__ == "__main__":
    main()

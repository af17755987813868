"""Viewer speed: slider key release → updated shape and grasps on screen.

Runs the browser test that measures it (``tests/app/viewer/test_viewer_explorer.py -k
slider_release``: the real ``shapespace serve`` app with its viewer, headless Chromium with
software WebGL, 30 slider steps timed in the page's own clock; the server-side part from the
viewer session's own timer) once on the shipped models and, with ``--points 2000``, once more
on a mug model trained at that many points from 8 generated instances (the model a larger
canonical gives), and writes ``benchmarks/results/viewer_speed.md``::

    flock /tmp/shapespace-heavy.lock python benchmarks/bench_viewer.py [--points 2000]

The goal (server side p50 ≤ 5 ms) is the part this project controls; the rest of the
on-screen time is the browser's software renderer, which depends on the machine.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from _common import ROOT, markdown_table, write_result

TEST = "tests/app/viewer/test_viewer_explorer.py"
ARTIFACTS = ROOT / "artifacts"


def _run_test(models: Path | None) -> dict:
    """One run of the speed test; its JSON record (``artifacts/viewer_speed_M<M>.json``)."""
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    if models is not None:
        env["SHAPESPACE_TEST_MODELS"] = str(models)
    before = {p: p.stat().st_mtime for p in ARTIFACTS.glob("viewer_speed_M*.json")}
    subprocess.run([sys.executable, "-m", "pytest", "-q", "-s", TEST, "-k", "slider_release",
                    "-p", "no:cacheprovider"], cwd=ROOT, env=env, check=True)
    fresh = [p for p in ARTIFACTS.glob("viewer_speed_M*.json")
             if before.get(p) != p.stat().st_mtime]
    if not fresh:
        raise SystemExit("the speed test wrote no artifacts/viewer_speed_M*.json")
    return json.loads(max(fresh, key=lambda p: p.stat().st_mtime).read_text())


def _trained_mug(points: int, work: Path) -> Path:
    """A mug model at ``points`` canonical points, trained from 8 generated instances."""
    cli = [sys.executable, "-m", "shapespace.app.cli"]
    meshes, models = work / "meshes", work / "models"
    subprocess.run(cli + ["generate", "mug", "--count", "8", "--seed", "0", "--out",
                          str(meshes), "--quiet"], check=True)
    subprocess.run(cli + ["train", str(meshes), "--out", str(models / "mug"), "--points",
                          str(points), "--quiet"], check=True)
    return models


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--points", type=int, nargs="*", default=[],
                        help="also measure a mug model trained at these canonical points")
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "viewer_speed.md"))
    args = parser.parse_args(argv)
    runs = [("shipped mug", _run_test(None))]
    for m in args.points:
        with tempfile.TemporaryDirectory() as tmp:
            runs.append((f"mug trained at M = {m} (8 generated instances)",
                         _run_test(_trained_mug(m, Path(tmp)))))
    rows = [[label, r["points"], f"{r['p50_ms']:.0f}", f"{r['p95_ms']:.0f}",
             f"{r['server_p50_ms']:.1f}", f"{r['server_p95_ms']:.1f}"] for label, r in runs]
    command = "flock /tmp/shapespace-heavy.lock python benchmarks/bench_viewer.py" + (
        " --points " + " ".join(map(str, args.points)) if args.points else "")
    text = "\n".join([
        "# Viewer speed: slider key release → shape and grasps on screen", "",
        f"Command: `{command}`", "",
        "Headless Chromium (software WebGL), the real `shapespace serve` app and viewer, 30 "
        "slider steps; on screen = the page's own clock from the key's release to the frame "
        "that shows the new shape; server side = deform, grasp warp, drawing and latent map "
        "in the viewer session. Goal: server side p50 ≤ 5 ms.", "",
        markdown_table(["model", "M", "on screen p50 ms", "p95 ms", "server side p50 ms",
                        "p95 ms"], rows)])
    write_result(args.out, text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())

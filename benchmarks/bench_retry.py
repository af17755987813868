"""Retry of poor yaw-start fits with tilted starts (``InferenceParams.retry_quality``).

    flock /tmp/shapespace-heavy.lock python benchmarks/bench_retry.py [--seed 2000]

Held-out (or, with the default seed 2000, validation) instances of the shipped models, the
views of ``bench_inference.py`` (6 instances x 6 partial views, or the full view with
``--full-view``), 2 mm noise and a random-axis rotation of each ``--angles`` (fractions of π).
Each cloud is fitted with and without the retry; printed per angle: mean completion error
(mm²), success (√E ≤ 10 % of the ground truth's RMS radius), p50 / mean latency and the share
of fits that were retried.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import bench_inference as B  # noqa: E402
from shapespace.core.data.sampling import random_axis_rotation  # noqa: E402
from shapespace.core.fit.inference import InferenceParams, infer  # noqa: E402
from shapespace.core.metrics import completion_error  # noqa: E402
from shapespace.core.space import load_model  # noqa: E402


def run(category: str, angle: float, args) -> list[str]:
    model = load_model(Path(args.models_dir) / category)
    views = argparse.Namespace(views=args.views, instances=args.instances, seed=args.seed,
                               full_view=args.full_view, max_points=2000)
    variants = {"no retry": InferenceParams(retry_quality=None), "retry": InferenceParams()}
    rows: dict[str, list[tuple]] = {name: [] for name in variants}
    for _i, _v, _mesh, raw, gt, grasps, rng in B.views_of(category, views, 0):
        R = random_axis_rotation(angle * math.pi, rng)
        observed, gt_obs, _ = B.perturb(raw, gt, grasps, R, np.zeros(3), args.noise, rng)
        radius = math.sqrt(((gt_obs - gt_obs.mean(0)) ** 2).sum(1).mean())
        for name, params in variants.items():
            res = infer(model, observed, params)
            err = completion_error(gt_obs, res.completed)
            rows[name].append((1e6 * err, math.sqrt(err) <= 0.1 * radius, res.seconds,
                               any("retried" in n for n in res.notes)))
    out = []
    kind = "full" if args.full_view else "partial"
    for name, r in rows.items():
        a = np.asarray(r, dtype=float)
        out.append(f"| {category} | {kind} | {angle:g}π | {name} | {a[:, 0].mean():.1f} | "
                   f"{a[:, 1].mean():.2f} | {1e3 * np.median(a[:, 2]):.0f} / "
                   f"{1e3 * a[:, 2].mean():.0f} | {a[:, 3].mean():.2f} |")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--categories", nargs="+", default=["mug", "drill"])
    ap.add_argument("--angles", type=float, nargs="+", default=[0.25, 0.375],
                    help="rotation angles as fractions of π")
    ap.add_argument("--seed", type=int, default=2000)
    ap.add_argument("--instances", type=int, default=6)
    ap.add_argument("--views", type=int, default=6)
    ap.add_argument("--noise", type=float, default=0.002)
    ap.add_argument("--full-view", action="store_true")
    ap.add_argument("--models-dir", default=str(ROOT / "models"))
    args = ap.parse_args(argv)
    print("| category | view | angle | fit | mean error mm² | success | p50 / mean ms | retried |")
    print("|---|---|---|---|---|---|---|---|")
    for category in args.categories:
        for angle in args.angles:
            for line in run(category, angle, args):
                print(line, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

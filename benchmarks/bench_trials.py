"""Grasps that hold: physics trials of transferred grasps on held-out instances.

    flock /tmp/shapespace-heavy.lock python benchmarks/bench_trials.py          # full
    flock /tmp/shapespace-heavy.lock python benchmarks/bench_trials.py --quick  # a minute

Runs ``core.evaluation.grasp_trials`` for the shipped ``mug`` model (procedural mugs at the held-out
seed 1000, indices 1.., and the YCB mug scan from ../shared when it is there, its handle
grasp annotated by hand) and the shipped ``drill`` model (procedural drills, seed 1000):
every partial view under the default conditions (clean, noise σ = 4 mm, translation 3 cm,
rotation 22.5°), six methods (CLS with and without an orientation prior among them), every
grasp of the model. Writes
``benchmarks/results/trials.md`` (the summary of both runs), ``trials.csv`` and
``trials.png``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from _common import ROOT, write_result
from shapespace.core.data.io import atomic_write_bytes
from shapespace.core.evaluation.grasp_report import (
    TIMING_COLUMNS,
    rows_to_csv,
    success_figure,
    summary_markdown,
)
from shapespace.core.evaluation.grasp_trials import (
    GraspTrialParams,
    grasp_trial_rows,
    procedural_instances,
    quick_grasp_params,
    run_info,
    ycb_mug_instance,
)
from shapespace.core.space import load_model

YCB_MUG = ROOT.parent / "shared" / "data" / "ycb" / "mug_025.ply"
RESULTS = ROOT / "benchmarks" / "results"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="1 mug, 1 drill, 2 views, 2 conditions")
    ap.add_argument("--mugs", type=int, default=5)
    ap.add_argument("--drills", type=int, default=5)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args()
    over = dict(workers=args.workers, seed=args.seed)
    params = quick_grasp_params(**over) if args.quick else GraspTrialParams(**over)
    n_mug, n_drill = (1, 1) if args.quick else (args.mugs, args.drills)
    rows, infos, t0 = [], [], time.perf_counter()
    for name, count in (("mug", n_mug), ("drill", n_drill)):
        model = load_model(ROOT / "models" / name)
        instances = procedural_instances(name, count)
        if name == "mug" and YCB_MUG.exists():
            instances += (ycb_mug_instance(YCB_MUG),)
        t = time.perf_counter()
        rows += grasp_trial_rows(model, instances, params)
        infos.append(run_info(model, instances, params, time.perf_counter() - t))
    info = dict(infos[0])
    info["models"] = [m for i in infos for m in i["models"]]
    info["instances"] = {k: v for i in infos for k, v in i["instances"].items()}
    info["seconds"] = time.perf_counter() - t0
    stem = "trials_quick" if args.quick else "trials"
    out = args.out
    write_result(out / f"{stem}.csv", rows_to_csv(rows))
    write_result(out / f"{stem}_timings.csv", rows_to_csv(rows, TIMING_COLUMNS))
    text = summary_markdown(rows, info, rows)
    text += (f"\nCommand: `flock /tmp/shapespace-heavy.lock python benchmarks/bench_trials.py"
             f"{' --quick' if args.quick else ''}` (this machine: 2 shared cores).\n")
    write_result(out / f"{stem}.md", text)
    atomic_write_bytes(out / f"{stem}.png", success_figure(rows))
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

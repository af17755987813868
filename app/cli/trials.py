"""``shapespace trials MODEL --out DIR``: physics trials of transferred grasps.

Held-out instances: by default procedural ones of the model's category at the held-out seed
(1000, indices 1..N; the shipped models trained on seed 0), or the meshes of ``--test-dir``
(with ``<mesh>.grasps.json``), plus the YCB mug scan with ``--ycb-mug PATH`` (its handle grasp
annotated by hand in ``core.evaluation.grasp_trials``) and real meshes with ``--real-mesh PATH``
(repeated; each with its ``<name>.grasps.json``, e.g. the scans of
``scripts/extract_real_mugs.py``).
"""

from __future__ import annotations

import argparse

CONDITION_HELP = ("conditions as KIND:LEVEL (KIND: none, noise [σ m], translation [m], "
                  "rotation [rad], occlusion [fraction kept], yaw [rad]); default: none:0 "
                  "noise:0.004 translation:0.03 rotation:0.3927")


def _condition(text: str) -> tuple[str, float]:
    kind, sep, level = text.partition(":")
    try:
        value = float(level) if sep else 0.0
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected KIND:LEVEL, e.g. noise:0.004"
                                         ) from None
    return kind, value


def _positive(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if n < 1:
        raise argparse.ArgumentTypeError("must be at least 1")
    return n


def add_parser(subparsers) -> None:
    from shapespace.core.evaluation.grasp_trials import GRASP_METHODS

    p = subparsers.add_parser(
        "trials",
        help="do transferred grasps hold? MuJoCo trials on held-out instances",
        description="Complete single partial views of held-out instances (under noise and "
        "misalignment), warp the model's grasps and try every one in MuJoCo on the true mesh: "
        "CLS, the ground-truth grasps, the rigid pose only, plain CPD and CLS on the full "
        "view. Writes trials.csv, timings.csv, run.json, summary.md and success.png into "
        "--out.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("model", help="model folder, or the name of a shipped model (mug, drill)")
    p.add_argument("--out", required=True, help="report folder (created)")
    p.add_argument("--test-dir", default=None,
                   help="held-out meshes with <mesh>.grasps.json (default: procedural "
                   "instances of the model's category at the held-out seed)")
    p.add_argument("--instances", type=_positive, default=None,
                   help="procedural instances (default 4, 1 with --quick), or at most this "
                   "many meshes of --test-dir")
    p.add_argument("--ycb-mug", default=None, metavar="PATH",
                   help="also the YCB mug scan (mug_025.ply) with its hand-annotated handle")
    p.add_argument("--real-mesh", action="append", default=None, metavar="PATH",
                   help="also this real mesh (canonical frame) with its <name>.grasps.json "
                   "beside it; repeat for several")
    p.add_argument("--views", type=_positive, default=None,
                   help="partial views per instance, 1-6 (default 6, 2 with --quick)")
    p.add_argument("--conditions", nargs="+", type=_condition, default=None,
                   metavar="KIND:LEVEL", help=CONDITION_HELP)
    p.add_argument("--methods", nargs="+", default=None, choices=GRASP_METHODS,
                   help="default: all")
    p.add_argument("--quick", action="store_true",
                   help="a small run: 1 instance, 2 views, clean and noise 4 mm")
    p.add_argument("--no-shake", action="store_true", help="hold without the shake")
    p.add_argument("--seed", type=int, default=0, help="seed of the perturbations")
    p.add_argument("--workers", type=_positive, default=None,
                   help="processes (default: all cores)")
    p.add_argument("--scheduler", default=None,
                   help="Dask scheduler tcp://HOST:PORT (default: $SHAPESPACE_SCHEDULER, "
                   "else local processes)")
    p.add_argument("--cache-dir", default=None, help="collision-hull cache folder")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from shapespace.app.cli import resolve_model
    from shapespace.core.data.categories import CATEGORIES
    from shapespace.core.errors import InvalidInputError
    from shapespace.core.evaluation.grasp_trials import (
        GraspTrialParams,
        folder_instances,
        mesh_instance,
        procedural_instances,
        quick_grasp_params,
        run_grasp_trials,
        ycb_mug_instance,
    )
    from shapespace.core.space import load_model

    model = load_model(resolve_model(args.model))
    over: dict = {"seed": args.seed, "workers": args.workers, "scheduler": args.scheduler,
                  "cache_dir": args.cache_dir, "progress": not args.no_progress}
    if args.views is not None:
        over["partial_views"] = args.views
    if args.conditions:
        over["conditions"] = tuple(args.conditions)
    if args.methods:
        over["methods"] = tuple(args.methods)
    params = quick_grasp_params(**over) if args.quick else GraspTrialParams(**over)
    if args.no_shake:
        params = replace(params, trial=replace(params.trial, shake=False))
    if args.test_dir:
        instances = folder_instances(args.test_dir)[: args.instances]
    elif model.category in CATEGORIES:
        count = args.instances or (1 if args.quick else 4)
        instances = procedural_instances(model.category, count)
    elif not (args.ycb_mug or args.real_mesh):
        raise InvalidInputError(f"model category {model.category!r} has no procedural "
                                "instances: pass --test-dir")
    else:
        instances = ()
    if args.ycb_mug:
        instances += (ycb_mug_instance(args.ycb_mug),)
    instances += tuple(mesh_instance(p) for p in args.real_mesh or ())
    report = run_grasp_trials(model, instances, params, args.out)
    ok = sum(int(r.get("success", 0)) for r in report.rows)
    print(f"{len(report.rows)} trials ({ok} lifted) on {len(instances)} instance(s) in "
          f"{report.seconds:.0f} s")
    print(f"wrote {report.csv_path}, {report.summary_path}, {report.figure_path}")
    return 0

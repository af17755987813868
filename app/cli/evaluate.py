"""``shapespace evaluate MODEL TEST_DIR --out REPORT_DIR``: the paper's experiments, CLS vs CPD."""

from __future__ import annotations

import argparse


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "evaluate",
        help="CLS against CPD on held-out meshes: noise, misalignment, partial views",
        description="Run the paper's experiments (METHOD.md §5) on the meshes in TEST_DIR: "
        "full and single-view partial views, clean and under noise, translation and rotation "
        "misalignment, occlusion and yaw sweeps, fitted by CLS and by plain CPD. Writes "
        "fits.csv, summary.md and PNG figures into --out.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("model", help="model folder, or the name of a shipped model (mug, drill)")
    p.add_argument("test_dir", help="folder of held-out meshes (optional <mesh>.grasps.json)")
    p.add_argument("--out", required=True, help="report folder (created)")
    p.add_argument(
        "--quick",
        action="store_true",
        help="a short run: 1 instance (the first held-out mesh by name; --instances N for "
        "more), full + 2 partial views, CLS and CPD, 1-2 levels per sweep",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the perturbations")
    p.add_argument("--workers", type=int, default=None,
                   help="local processes (default: all cores)")
    p.add_argument(
        "--scheduler",
        default=None,
        metavar="tcp://HOST:PORT",
        help="run the fits on this Dask distributed scheduler's workers (default: "
        "$SHAPESPACE_SCHEDULER if set, else the local processes; '' forces local); the same "
        "rows either way",
    )
    p.add_argument(
        "--methods", nargs="+", default=None, help="some of cls, cls-paper, cls-cpd, cpd, cpd+rigid"
    )
    p.add_argument("--instances", type=int, default=None, help="use at most this many meshes")
    p.add_argument("--partial-views", type=int, default=None, help="partial views per mesh")
    p.add_argument("--no-full", action="store_true", help="skip the full view")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from shapespace.app.cli import resolve_model
    from shapespace.core.errors import InvalidInputError
    from shapespace.core.evaluation.experiments import (
        EvalParams,
        held_out,
        mesh_files_in,
        quick_params,
    )
    from shapespace.core.evaluation.paper import evaluate
    from shapespace.core.space import load_model

    model = load_model(resolve_model(args.model))
    meshes, skipped = held_out(mesh_files_in(args.test_dir))
    for p in skipped:
        print(f"skipping {p.name}: the canonical instance (index 0), which every model trains on")
    if not meshes:
        raise InvalidInputError(f"{args.test_dir}: no held-out meshes left")
    over = {"seed": args.seed, "workers": args.workers, "progress": not args.no_progress,
            "scheduler": args.scheduler}
    if args.methods:
        over["methods"] = tuple(args.methods)
    if args.instances is not None:
        over["instances"] = args.instances
    if args.partial_views is not None:
        over["partial_views"] = args.partial_views
    if args.no_full:
        over["full_view"] = False
    params = quick_params(**over) if args.quick else EvalParams(**over)
    used = min(len(meshes), params.instances or len(meshes))
    print(f"{'quick run: ' if args.quick else ''}{used} of {len(meshes)} held-out instances"
          f"{' (--instances N for more)' if used < len(meshes) else ''}")
    report = evaluate(model, meshes, params, args.out)
    failed = sum(1 for r in report.rows if r.get("failed"))
    print(f"{len(report.rows)} fits ({failed} failed) in {report.seconds:.0f} s")
    print(f"wrote {report.csv_path}, {report.summary_path}")
    for f in report.figures:
        print(f"wrote {f}")
    return 0

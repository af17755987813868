"""``shapespace generate mug|drill --count N --seed S --out DIR``: procedural instances with
ground-truth grasps (``<category>_000.ply``, ``.grasps.json``, ``.params.json``)."""

from __future__ import annotations

import argparse

DEFAULT_COUNTS = {"mug": 22, "drill": 10}  # the paper's: canonical + 21 mugs, + 9 drills


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "generate",
        help="write procedural meshes of a category with ground-truth grasps",
        description="Write procedural instances of a category into DIR: <category>_000.ply "
        "(index 0 uses the canonical parameters), <category>_000.grasps.json and "
        "<category>_000.params.json. Deterministic for a seed.",
    )
    p.add_argument("category", choices=sorted(DEFAULT_COUNTS), help="object category")
    p.add_argument(
        "--count",
        type=int,
        default=None,
        help="number of instances (default: 22 mugs, 10 drills, as in the paper)",
    )
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument(
        "--start",
        type=int,
        default=0,
        help="first instance index (default 0, the canonical shape; 1 for a "
        "held-out set without it)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from core.categories import generate

    count = args.count if args.count is not None else DEFAULT_COUNTS[args.category]
    paths = generate(
        args.category, count, args.seed, args.out, progress=not args.quiet, start=args.start
    )
    print(
        f"wrote {len(paths)} {args.category} meshes with grasps to {args.out} "
        f"({paths[0].name} .. {paths[-1].name})"
    )
    return 0

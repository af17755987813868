"""``shapespace generate mug|drill --count N --seed S --out DIR [--views K]``: procedural
instances with ground-truth grasps (``<category>_000.ply``, ``.grasps.json``, ``.params.json``)
and, with ``--views``, single depth-camera views of each (``views/<category>_000_view0.ply``:
what ``shapespace complete`` and the API take; in a subfolder so that ``train`` and
``evaluate`` on DIR do not read them as instances)."""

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
    p.add_argument(
        "--views",
        type=int,
        default=0,
        metavar="K",
        help="also write K partial views of each instance (depth camera, around the object) "
        "into DIR/views/",
    )
    p.add_argument(
        "--noise", type=float, default=0.001, help="view noise σ in metres (default 0.001)"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from shapespace.core.data.categories import generate
    from shapespace.core.errors import InvalidInputError

    if not 0 <= args.views <= 64:
        raise InvalidInputError("--views must be in 0..64")
    if not 0 <= args.noise <= 0.05:
        raise InvalidInputError("--noise must be in [0, 0.05] metres")
    count = args.count if args.count is not None else DEFAULT_COUNTS[args.category]
    paths = generate(
        args.category, count, args.seed, args.out, progress=not args.quiet, start=args.start
    )
    print(
        f"wrote {len(paths)} {args.category} meshes with grasps to {args.out} "
        f"({paths[0].name} .. {paths[-1].name})"
    )
    if args.views:
        views = write_views(paths, args.views, args.noise, args.seed)
        print(f"wrote {len(views)} partial views to {views[0].parent} ({views[0].name} ..)")
    return 0


def write_views(meshes: list, k: int, noise: float, seed: int) -> list:
    """``k`` depth-camera views (``sampling.view_directions``) of each mesh file, with Gaussian
    noise, as ``views/<stem>_view<j>.ply`` beside the meshes; deterministic for ``seed``."""
    import numpy as np
    from shapespace.core.data.io import load_mesh, write_cloud
    from shapespace.core.data.sampling import add_noise, partial_view, view_directions

    out = []
    for i, path in enumerate(meshes):
        mesh = load_mesh(path)
        folder = path.parent / "views"
        folder.mkdir(exist_ok=True)
        for j, direction in enumerate(view_directions(k)):
            rng = np.random.default_rng([seed, i, j])
            cloud = add_noise(partial_view(mesh, direction), noise, rng)
            out.append(write_cloud(folder / f"{path.stem}_view{j}.ply", cloud))
    return out

"""``shapespace train MESH_DIR --out MODEL_DIR``: learn a category's latent shape space."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

from shapespace.app.cli.align import CLOUD_EXTENSIONS
from shapespace.app.cli.align import input_files as _input_files

MODEL_NAME = re.compile(r"^[a-z0-9][a-z0-9_-]{0,63}$")


def add_parser(subparsers) -> None:
    from shapespace.core.space import TrainParams

    p = subparsers.add_parser(
        "train",
        help="train a latent shape space from a folder of meshes or clouds of one category",
        description="Register a canonical instance to every instance with non-rigid CPD and "
        "learn the latent shape space (PCA-EM of the CPD weights). Inputs must be in the "
        "category's canonical frame, in metres.",
    )
    p.add_argument(
        "mesh_dir",
        metavar="MESH_DIR",
        help="folder of meshes (OBJ/PLY/STL/OFF/GLB) "
        "or clouds (PLY/PCD/XYZ/TXT/NPY) of one category",
    )
    p.add_argument("--out", required=True, metavar="MODEL_DIR", help="model folder to write")
    d = TrainParams()  # the defaults live in core
    p.add_argument("--points", type=int, default=d.points,
                   help=f"canonical points M (default {d.points})")
    p.add_argument("--beta", type=float, default=d.beta,
                   help=f"CPD kernel width, normalised frame (default {d.beta:g})")
    p.add_argument("--lam", type=float, default=d.lam,
                   help=f"CPD regularisation weight (default {d.lam:g})")
    p.add_argument("--w", type=float, default=d.w, help="CPD outlier weight in [0, 1)")
    group = p.add_mutually_exclusive_group()
    group.add_argument(
        "--variance",
        type=float,
        default=d.variance,
        help=f"keep the fewest components explaining this fraction (default {d.variance:g})",
    )
    group.add_argument(
        "--components", type=int, default=None, metavar="K", help="keep exactly K components"
    )
    p.add_argument(
        "--canonical",
        default="auto",
        metavar="NAME|auto",
        help="canonical instance (file name without extension), or 'auto'",
    )
    p.add_argument("--name", default=None, help="model name (default: the output folder's name)")
    p.add_argument(
        "--category",
        default=None,
        help="category (default: the common file-name prefix, else the model name)",
    )
    p.add_argument("--workers", type=int, default=None,
                   help="local processes (default: all cores)")
    p.add_argument(
        "--scheduler",
        default=None,
        metavar="tcp://HOST:PORT",
        help="run the CPD registrations on this Dask distributed scheduler's workers "
        "(default: $SHAPESPACE_SCHEDULER if set, else the local processes; '' forces local); "
        "the model is the same either way",
    )
    p.add_argument(
        "--selection",
        choices=("shortlist", "full"),
        default=d.selection,
        help="canonical search of --canonical auto: every candidate against a sample of "
        "targets, then all pairs for a shortlist (O(n^1.5) runs), or all n(n-1) pairs",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the PCA-EM initial guess")
    p.add_argument("--max-iterations", type=int, default=150, help="CPD iterations per instance")
    p.add_argument(
        "--features",
        choices=("displacement", "weights"),
        default="displacement",
        help="what the PCA sees: the displacement field G W (default; generalises better) or "
        "the paper's standardised CPD weights W",
    )
    p.add_argument("--align", action="store_true",
                   help="bring the folder into one frame first (units, up, yaw; as "
                   "`shapespace align`): the report and contact sheet go to MODEL_DIR/alignment/")
    from shapespace.app.cli.align import add_align_options

    add_align_options(p)
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def _load_instance(job: tuple[str, int]):
    """``(name, cloud (N, 3), how)`` for one input file (top level: runs in worker processes)."""
    path_str, n_points = job
    from shapespace.core.data.io import load_mesh, read_cloud
    from shapespace.core.data.sampling import full_view
    from shapespace.core.errors import InvalidInputError

    path = Path(path_str)
    ext = path.suffix.lower().lstrip(".")
    if ext in CLOUD_EXTENSIONS:
        return path.stem, read_cloud(path), "cloud"
    if ext == "ply":
        try:
            mesh = load_mesh(path)
        except InvalidInputError:  # no faces: a bare cloud
            return path.stem, read_cloud(path), "cloud"
    else:
        mesh = load_mesh(path)
    return path.stem, full_view(mesh, n_points=n_points), "mesh"


def load_instances(files: list[Path], n_points: int, workers: int, progress: bool):
    """``{name: (N, 3)}`` from input files; meshes sampled with ``full_view``."""
    from concurrent.futures import ProcessPoolExecutor

    from shapespace.core.errors import InvalidInputError
    from tqdm import tqdm

    jobs = [(str(f), n_points) for f in files]
    if workers > 1 and len(jobs) > 1:
        with ProcessPoolExecutor(max_workers=min(workers, len(jobs))) as pool:
            results = list(
                tqdm(
                    pool.map(_load_instance, jobs),
                    total=len(jobs),
                    desc="sampling",
                    unit="file",
                    disable=not progress,
                    leave=False,
                )
            )
    else:
        results = [
            _load_instance(j)
            for j in tqdm(jobs, desc="sampling", unit="file", disable=not progress, leave=False)
        ]
    clouds = {}
    for name, cloud, _ in results:
        if name in clouds:
            raise InvalidInputError(f"two input files are both named {name!r}")
        clouds[name] = cloud
    return clouds, {name: how for name, _, how in results}


def _category_guess(names: list[str]) -> str | None:
    prefixes = {re.sub(r"[_-]?\d+$", "", n) for n in names}
    if len(prefixes) == 1:
        prefix = prefixes.pop()
        return prefix or None
    return None


def run(args: argparse.Namespace) -> int:
    import os
    import time

    from shapespace.core.data.grasps import grasps_from_json
    from shapespace.core.errors import InvalidInputError, NotFoundError
    from shapespace.core.executors import resolve_scheduler
    from shapespace.core.space import TrainParams, save_model, train

    folder = Path(args.mesh_dir)
    if not folder.is_dir():
        raise NotFoundError(f"{folder}: no such folder")
    out = Path(args.out)
    name = args.name or out.name
    if not MODEL_NAME.match(name):
        raise InvalidInputError(
            f"model name {name!r}: use 1-64 lower-case letters, digits, '_' or '-' (use --name)"
        )
    files = _input_files(folder)
    if len(files) < 2:
        raise InvalidInputError(
            f"{folder}: needs at least 2 mesh or cloud files, found {len(files)}"
        )
    workers = args.workers if args.workers is not None else (os.cpu_count() or 1)
    if workers < 1:
        raise InvalidInputError("--workers must be at least 1")
    params = TrainParams(
        points=args.points,
        beta=args.beta,
        lam=args.lam,
        w=args.w,
        variance=args.variance,
        components=args.components,
        canonical=args.canonical,
        workers=workers,
        seed=args.seed,
        max_iterations=args.max_iterations,
        features=args.features,
        selection=args.selection,
        scheduler=args.scheduler,
    )
    scheduler = resolve_scheduler(args.scheduler)
    progress = not args.quiet
    t0 = time.perf_counter()
    n_sample = int(round(params.instance_points * params.points))
    clouds, kinds = load_instances(files, n_sample, workers, progress)
    t_sample = time.perf_counter() - t0
    print(
        f"read {len(clouds)} instances from {folder} "
        f"({sum(v == 'mesh' for v in kinds.values())} meshes sampled with full_view, "
        f"{sum(v == 'cloud' for v in kinds.values())} clouds) in {t_sample:.1f} s"
    )
    alignment = None
    if args.align:
        from shapespace.app.cli.align import align_params, load_overrides, print_summary
        from shapespace.core.space.alignment import align_for_training

        overrides, opath = load_overrides(folder, args.overrides)
        alignment, clouds, params = align_for_training(
            clouds, align_params(args), params, overrides=overrides,
            drop_outliers=args.drop_outliers, progress=progress)
        print_summary(alignment, args.drop_outliers)
        if args.canonical == "auto":  # chosen after aligning, the same whatever the files' pose
            print(f"canonical: {params.canonical} (train's criterion on the aligned folder, "
                  "farthest-point samples: the same choice whatever the files' pose and units)")
    else:
        from shapespace.core.space.alignment import folder_warnings

        for warning in folder_warnings(clouds):
            print(f"warning: {warning} — train --align brings the folder into one frame")
    category = args.category or _category_guess(list(clouds)) or name

    # The canonical instance's grasp annotations travel with it (``<name>.grasps.json``).
    def grasps_for(canonical: str):
        path = folder / f"{canonical}.grasps.json"
        if not path.is_file():
            return ()
        import json

        try:
            return grasps_from_json(json.loads(path.read_text(encoding="utf-8")))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise InvalidInputError(f"{path}: not valid JSON ({exc})") from None

    t1 = time.perf_counter()
    meshes = {f.stem: f for f in files if kinds.get(f.stem) == "mesh"}
    if alignment is not None and params.canonical in meshes:  # its surface, moved like its points
        from shapespace.core.data.io import load_mesh

        m = alignment.by_name()[params.canonical]
        meshes = {params.canonical: m.apply_mesh(load_mesh(meshes[params.canonical]))}
    model = train(clouds, params, name=name, category=category, progress=progress, log=print,
                  meshes=meshes)
    grasps = grasps_for(model.card["canonical_instance"])
    if alignment is not None and grasps:  # annotated in the file's frame: moved with it
        m = alignment.by_name()[model.card["canonical_instance"]]
        grasps = m.apply_grasps(grasps)
        print(f"the {len(grasps)} grasps of {m.name} moved into the aligned frame")
    t_train = time.perf_counter() - t1
    save_model(model, out, grasps=grasps)
    if alignment is not None:
        from shapespace.app.cli.align import write_outputs

        write_outputs(alignment, clouds, out / "alignment", args, folder, opath)
        print(f"alignment report and contact sheet: {out / 'alignment'}")
    card = model.card
    ve = card["variance_explained"]
    print(
        f"canonical {card['canonical_instance']}: M = {model.points} points; "
        f"q = {model.q} components explain {100 * ve['total']:.1f}% of the variance"
    )
    print(
        f"trained in {t_train:.1f} s (+ {t_sample:.1f} s sampling) "
        f"{f'on {scheduler}' if scheduler else f'with {workers} workers'}; "
        f"{len(grasps)} canonical grasps; wrote {out}"
    )
    return 0

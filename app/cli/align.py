"""``shapespace align DIR --out DIR``: a folder of meshes into one frame, in metres.

Units, up, yaw and outliers by ``core.space.alignment``; the aligned meshes (PLY), a report
(``alignment.md``, also printed), a contact sheet (``contact_sheet.png``) and the transforms
(``alignment.json``) are written to ``--out``. Corrections go in an overrides file (default
``DIR/align_overrides.json``) and are applied on the next run. ``train --align`` runs the
same steps (``add_align_options``, ``align_params``, ``core.space.align_for_training``)
before learning.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

OVERRIDES_FILE = "align_overrides.json"
MESH_EXTENSIONS = ("obj", "stl", "off", "glb", "gltf")
CLOUD_EXTENSIONS = ("pcd", "xyz", "txt", "npy")
# PLY may hold a mesh or a bare cloud; decided per file.


def input_files(folder: Path) -> list[Path]:
    """The mesh and cloud files of ``folder`` (sorted; hidden files left out)."""
    files = []
    for path in sorted(folder.iterdir()):
        if not path.is_file() or path.name.startswith("."):
            continue
        ext = path.suffix.lower().lstrip(".")
        if ext in MESH_EXTENSIONS + CLOUD_EXTENSIONS + ("ply",):
            files.append(path)
    return files


def add_align_options(p: argparse.ArgumentParser) -> None:
    """The options ``align`` and ``train --align`` share."""
    p.add_argument("--up", type=float, nargs=3, metavar=("X", "Y", "Z"), default=None,
                   help="the up direction of every file, in the files' frame (default: voted "
                   "from the meshes' resting poses and principal axes)")
    p.add_argument("--units", choices=("m", "cm", "mm", "in"), default=None,
                   help="the unit of every file (default: guessed per file from its size "
                   "against the others')")
    p.add_argument("--size", type=float, default=None, metavar="METRES",
                   help="typical length of an instance in metres (its longest extent), a hint "
                   "for the unit guess")
    p.add_argument("--overrides", default=None, metavar="FILE",
                   help=f"per-mesh corrections, JSON (default: DIR/{OVERRIDES_FILE} if it "
                   'exists): {"name": {"skip": true} | {"scale": 0.001} | {"up": [x, y, z]} | '
                   '{"rotation": [w, x, y, z]}}')
    p.add_argument("--drop-outliers", action="store_true",
                   help="leave out the instances that did not align (energy far above the "
                   "others'); without it they are kept with a warning")


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "align",
        help="bring a folder of meshes into one frame (units, up, yaw), with a report",
        description="Guess each file's unit from its size against the others', find up from "
        "the resting poses (voted across the folder), register each instance rigidly to the "
        "canonical from many starts (CPD), notice symmetry about up and instances that did not "
        "align. Writes the aligned meshes (PLY, metres), alignment.md, contact_sheet.png and "
        "alignment.json to --out.",
    )
    p.add_argument("mesh_dir", metavar="DIR", help="folder of meshes or clouds of one category")
    p.add_argument("--out", required=True, metavar="DIR", help="folder to write")
    p.add_argument("--canonical", default=None, metavar="NAME",
                   help="the reference instance (default: the most typical)")
    add_align_options(p)
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def repair(mesh: Any, name: str) -> tuple[Any, tuple[str, ...]]:
    """The mesh repaired on the way in, and what was done (hook: ``core.data.repair``).

    Uses ``shapespace.core.data.repair.repair_mesh`` where it is installed; without it the
    mesh is used as read.
    """
    try:
        from shapespace.core.data.repair import repair_mesh  # type: ignore[import-not-found]
    except ImportError:
        return mesh, ()
    import numpy as np

    # Units are the alignment's to find (against the folder, with the user's hints), not the
    # repair's: repair a copy brought to a metre-like size, then give it back its file units.
    diag = float(np.linalg.norm(np.ptp(np.asarray(mesh.vertices, dtype=float), axis=0)))
    if not diag > 0:
        return mesh, ()
    size = 0.2 / diag
    scaled = mesh.copy()
    scaled.apply_scale(size)
    fixed = repair_mesh(scaled, where=name)
    out = fixed.mesh.copy()
    out.apply_scale(1.0 / (size * fixed.unit_scale))
    notes = [n for n in fixed.notes if "millimetres" not in n]
    return out, tuple(f"{name}: {n}" for n in notes)


def load_overrides(folder: Path, path: str | None) -> tuple[dict, Path | None]:
    """The overrides file's content (``{}`` without one) and its path."""
    from shapespace.core.errors import InvalidInputError, NotFoundError

    p = Path(path) if path else folder / OVERRIDES_FILE
    if not p.is_file():
        if path:
            raise NotFoundError(f"{p}: no such overrides file")
        return {}, None
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InvalidInputError(f"{p}: not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise InvalidInputError(f"{p}: an object of mesh name → override")
    return data, p


def align_params(args: argparse.Namespace):
    """The ``AlignParams`` of the command line's ``--up``, ``--units`` and ``--size``."""
    from shapespace.core.space.alignment import AlignParams

    return AlignParams(up=tuple(args.up) if args.up else None, units=args.units,
                       size=args.size)


def align_clouds(clouds: dict, args: argparse.Namespace, folder: Path, canonical: str | None,
                 progress: bool):
    """``(Alignment, kept {name: aligned (N, 3)}, overrides path)`` of the folder's clouds."""
    from dataclasses import replace

    from shapespace.core.space.alignment import align_instances

    overrides, opath = load_overrides(folder, args.overrides)
    params = replace(align_params(args), canonical=canonical)
    al = align_instances(clouds, params, overrides=overrides, progress=progress)
    by = al.by_name()
    kept = {n: by[n].apply(clouds[n]) for n in al.kept(args.drop_outliers)}
    return al, kept, opath


def write_outputs(al, aligned: dict, out: Path, args: argparse.Namespace, folder: Path,
                  opath: Path | None) -> str:
    """``alignment.md``, ``contact_sheet.png`` and ``alignment.json`` in ``out``; the text."""
    from shapespace.core.space.alignment_report import write_outputs as write

    return write(al, aligned, out, drop_outliers=args.drop_outliers,
                 overrides_path=str(opath or folder / OVERRIDES_FILE))


def print_summary(al, drop_outliers: bool, log=print) -> None:
    """The warnings a person must read: mixed units, outliers."""
    for note in al.notes:
        log(f"note: {note}")
    bad = al.outliers()
    if bad:
        if drop_outliers:
            log(f"left out, did not align (--drop-outliers): {', '.join(bad)}")
        else:
            log(f"warning: did not align, kept: {', '.join(bad)} — look at the contact sheet; "
                "correct them in the overrides file or use --drop-outliers")


def run(args: argparse.Namespace) -> int:
    from shapespace.core.data.io import load_mesh, read_cloud
    from shapespace.core.data.sampling import full_view
    from shapespace.core.errors import InvalidInputError, NotFoundError
    from tqdm import tqdm

    folder = Path(args.mesh_dir)
    if not folder.is_dir():
        raise NotFoundError(f"{folder}: no such folder")
    out = Path(args.out)
    if out.resolve() == folder.resolve():
        raise InvalidInputError("--out must be another folder than DIR (the inputs are kept)")
    files = input_files(folder)
    if len(files) < 2:
        raise InvalidInputError(f"{folder}: needs at least 2 mesh or cloud files")
    meshes, clouds, repairs = {}, {}, []
    for f in tqdm(files, desc="reading", unit="file", disable=args.quiet, leave=False):
        try:
            mesh = load_mesh(f)
        except InvalidInputError:
            if f.suffix.lower() not in (".ply", ".pcd", ".xyz", ".txt", ".npy"):
                raise
            mesh = None
        if f.stem in clouds:
            raise InvalidInputError(f"two input files are both named {f.stem!r}")
        if mesh is None:
            clouds[f.stem] = read_cloud(f)
        else:
            mesh, notes = repair(mesh, f.stem)
            repairs += notes
            meshes[f.stem] = mesh
            clouds[f.stem] = full_view(mesh, n_points=1500)
    al, aligned, opath = align_clouds(clouds, args, folder, args.canonical, not args.quiet)
    out.mkdir(parents=True, exist_ok=True)
    from shapespace.core.data.io import atomic_write_bytes, write_cloud

    for name in aligned:
        m = al.by_name()[name]
        if name in meshes:
            mesh = m.apply_mesh(meshes[name])
            atomic_write_bytes(out / f"{name}.ply", mesh.export(file_type="ply"))
        else:
            write_cloud(out / f"{name}.ply", aligned[name])
    text = write_outputs(al, aligned, out, args, folder, opath)
    print(text)
    for note in repairs:
        print(f"repaired: {note}")
    print_summary(al, args.drop_outliers)
    print(f"wrote {len(aligned)} aligned instances, alignment.md, contact_sheet.png and "
          f"alignment.json to {out}")
    return 0

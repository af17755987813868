"""What the experiments run (METHOD.md §5): parameters, test views and their perturbed cases.

For each held-out test mesh: the full view and ``partial_views`` single-view partial views;
each view clean and under the sweeps

* ``noise``: i.i.d. Gaussian noise per coordinate. The paper's "noise factor" scales a standard
  normal sample; here it *is* the standard deviation σ in metres (0.002 m = 2 mm per axis).
* ``translation``: a uniformly random unit vector times the level (metres).
* ``rotation``: a uniformly random unit axis with the level as angle (radians), about the
  cloud's centroid.
* ``occlusion`` (beyond the paper): a random plane cuts the view; the level is the fraction of
  the view's points kept (1 = nothing removed).
* ``yaw`` (beyond the paper): a rotation about the up axis (z) by the level (radians, up to π).

Every perturbation is a rigid map ``x -> R (x - c) + c + t`` (``c`` = centroid of the clean
view) applied after the crop and noise; the ground truth — the noiseless full view of the test
mesh — and the ground-truth grasps get the same map, so errors are measured in the
observation's frame. One random stream per (instance, view, sweep), restarted for every level:
the same axis / direction / noise pattern at every level (common random numbers), so a curve
shows the effect of the level and not of a new random draw.

The methods fitted to every case and the measurements are in ``core.evaluation.fits``; the written
report in ``core.evaluation.report``; ``core.evaluation.paper`` runs the whole thing.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from shapespace.core.data.grasps import Grasp, grasps_from_json
from shapespace.core.errors import InvalidInputError
from shapespace.core.transforms import (
    axis_angle_to_matrix,
    matrix_to_quaternion,
    quaternion_to_matrix,
    random_unit_vector,
)

METHODS = ("cls", "cls-paper", "cls-cpd", "cls-so3", "cpd", "cpd+rigid")
SWEEPS = ("noise", "translation", "rotation", "occlusion", "yaw")
MESH_SUFFIXES = (".ply", ".obj", ".stl", ".off", ".glb", ".gltf")
PI = math.pi


# --------------------------------------------------------------------------------------------
# perturbations


@dataclass(frozen=True)
class Perturbation:
    """One perturbation of a view: crop, noise, then the rigid map ``R (x - c) + c + t``.

    ``kind`` is ``"none"`` or one of :data:`SWEEPS`; ``level`` its swept value; ``rotation``
    ``(3, 3)``, ``translation`` ``(3,)`` metres, ``sigma`` metres, ``keep`` the fraction of
    points the cutting plane keeps and ``cut_direction`` ``(3,)`` its normal (points with the
    largest projection are removed).
    """

    kind: str
    level: float
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))
    sigma: float = 0.0
    keep: float = 1.0
    cut_direction: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0]))

    def rigid(self, points: np.ndarray, center: np.ndarray) -> np.ndarray:
        """``R (x - c) + c + t`` for every row of ``points`` ``(N, 3)``."""
        p = np.asarray(points, dtype=float)
        return (p - center) @ self.rotation.T + center + self.translation


def make_perturbation(kind: str, level: float, rng: np.random.Generator) -> Perturbation:
    """The perturbation ``kind`` at ``level``; random parts (axis, direction) drawn from ``rng``."""
    from shapespace.core.data.sampling import random_axis_rotation, random_translation

    level = float(level)
    if kind == "none":
        return Perturbation("none", 0.0)
    if kind == "noise":
        if level < 0:
            raise InvalidInputError("noise level must be >= 0")
        return Perturbation(kind, level, sigma=level)
    if kind == "translation":
        return Perturbation(kind, level, translation=random_translation(level, rng))
    if kind == "rotation":
        return Perturbation(kind, level, rotation=random_axis_rotation(level, rng))
    if kind == "occlusion":
        if not 0.0 < level <= 1.0:
            raise InvalidInputError("occlusion level (fraction kept) must be in (0, 1]")
        return Perturbation(kind, level, keep=level, cut_direction=random_unit_vector(rng))
    if kind == "yaw":
        up = np.array([0.0, 0.0, 1.0])
        return Perturbation(kind, level, rotation=axis_angle_to_matrix(up, level))
    raise InvalidInputError(f"unknown perturbation {kind!r}; expected one of {SWEEPS}")


def crop_fraction(points: np.ndarray, keep: float, direction: np.ndarray) -> np.ndarray:
    """The ``ceil(keep · N)`` points of ``points`` ``(N, 3)`` with the smallest projection on
    ``direction``: a plane perpendicular to ``direction`` hides the rest."""
    p = np.asarray(points, dtype=float)
    if keep >= 1.0:
        return p.copy()
    n_keep = max(1, int(math.ceil(keep * len(p))))
    order = np.argsort(p @ np.asarray(direction, dtype=float), kind="stable")
    return p[np.sort(order[:n_keep])]


def apply_perturbation(
    points: np.ndarray, pert: Perturbation, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Perturbed copy of ``points`` ``(N, 3)`` and the rigid map's centre ``c`` ``(3,)``.

    Order: crop, noise (drawn from ``rng``), rigid map about the clean cloud's centroid.
    """
    from shapespace.core.data.sampling import add_noise

    p = np.asarray(points, dtype=float)
    center = p.mean(axis=0)
    out = crop_fraction(p, pert.keep, pert.cut_direction)
    out = add_noise(out, pert.sigma, rng)
    return pert.rigid(out, center), center


def transform_grasps(
    grasps: Sequence[Grasp], pert: Perturbation, center: np.ndarray
) -> tuple[Grasp, ...]:
    """Ground-truth grasps moved by the perturbation's rigid map (frames rotated by ``R``)."""
    R = pert.rotation
    out = []
    for g in grasps:
        poses = tuple(
            replace(
                p,
                position=pert.rigid(np.asarray(p.position)[None], center)[0],
                quaternion=matrix_to_quaternion(R @ quaternion_to_matrix(p.quaternion)),
            )
            for p in g.poses
        )
        out.append(Grasp(g.name, poses))
    return tuple(out)


# --------------------------------------------------------------------------------------------
# parameters


@dataclass(frozen=True)
class EvalParams:
    """What :func:`evaluate` runs.

    Sweep levels exclude the clean case, which every sweep shares (run once per view).
    ``noise``: σ in metres; ``translation``: metres; ``rotation``/``yaw``: radians;
    ``occlusion``: fraction of the view kept. ``max_points``: observed clouds are voxel-
    downsampled to about this many points (the same cloud for every method); ``gt_points``:
    size of the ground-truth full view. ``cpd_w``: CPD's outlier weight (CLS uses
    ``inference.w``); ``cpd_method``: ``core.registration.cpd`` path ("fast" matches "dense" to
    ~1e-8 relative here and is about 3x faster at M = 1000). ``success_fraction``: a fit "recovers
    the shape" when ``sqrt(error) ≤`` this fraction of the ground truth's RMS radius. ``workers``:
    processes (``None`` = ``os.cpu_count()``). ``scheduler``: run the fits on the Dask cluster at
    this ``tcp://HOST:PORT`` instead (``None``: ``$SHAPESPACE_SCHEDULER`` if set, else the local
    processes; ``""``: local), same rows either way (``core.executors``).
    """

    methods: tuple[str, ...] = ("cls", "cls-paper", "cls-so3", "cpd", "cpd+rigid")
    instances: int | None = None
    full_view: bool = True
    partial_views: int = 6
    noise: tuple[float, ...] = (0.002, 0.004, 0.006, 0.008)
    translation: tuple[float, ...] = (0.01, 0.02, 0.03, 0.04, 0.05)
    rotation: tuple[float, ...] = (PI / 16, PI / 8, 3 * PI / 16, PI / 4, 3 * PI / 8)
    occlusion: tuple[float, ...] = (0.8, 0.6, 0.4)
    yaw: tuple[float, ...] = (PI / 4, PI / 2, 3 * PI / 4, PI)
    max_points: int = 1000
    gt_points: int = 2000
    cpd_beta: float = 1.0
    cpd_lam: float = 3.0
    cpd_w: float = 0.1
    cpd_max_iterations: int = 100
    cpd_method: str = "fast"
    inference: Any = None  # core.fit.inference.InferenceParams; None = its defaults
    success_fraction: float = 0.1
    seed: int = 0
    workers: int | None = None
    progress: bool = True
    scheduler: str | None = None  # Dask tcp://HOST:PORT for the fits (None: $SHAPESPACE_SCHEDULER)

    def levels(self, sweep: str) -> tuple[float, ...]:
        return tuple(getattr(self, sweep))


def quick_params(**overrides: Any) -> EvalParams:
    """A run of about a minute: 1 instance, full + 2 partial views, 2 levels per sweep."""
    base = dict(
        methods=("cls", "cpd"),
        instances=1,
        partial_views=2,
        noise=(0.004,),
        translation=(0.03,),
        rotation=(PI / 8, 3 * PI / 8),
        occlusion=(0.6,),
        yaw=(PI / 2,),
        max_points=600,
        gt_points=1000,
        cpd_max_iterations=60,
    )
    base.update(overrides)
    return EvalParams(**base)


def default_methods(inference_params: Any = None) -> tuple[str, ...]:
    """``cls``, the other CLS energy order (``cls-paper`` / ``cls-cpd``), ``cpd``, ``cpd+rigid``."""
    from shapespace.core.fit.params import InferenceParams

    ip = inference_params or InferenceParams()
    other = "cls-paper" if ip.energy == "cpd" else "cls-cpd"
    return ("cls", other, "cpd", "cpd+rigid")


def validate_params(params: EvalParams) -> None:
    """``InvalidInputError`` for parameters :func:`core.evaluation.paper.evaluate` cannot run."""
    bad = [m for m in params.methods if m not in METHODS]
    if bad or not params.methods:
        raise InvalidInputError(f"unknown methods {bad}; expected some of {METHODS}")
    if len(set(params.methods)) != len(params.methods):
        raise InvalidInputError("methods must not repeat")
    if not params.full_view and params.partial_views < 1:
        raise InvalidInputError("no views: enable the full view or ask for partial views")
    if params.partial_views < 0 or params.max_points < 10 or params.gt_points < 10:
        raise InvalidInputError("partial_views >= 0, max_points and gt_points >= 10 required")
    if params.instances is not None and params.instances < 1:
        raise InvalidInputError("instances must be >= 1")
    if params.workers is not None and params.workers < 1:
        raise InvalidInputError("workers must be >= 1")
    from shapespace.core.executors import resolve_scheduler

    resolve_scheduler(params.scheduler)  # a bad address fails before any work
    for s in SWEEPS:
        vals = params.levels(s)
        if not all(math.isfinite(v) for v in vals):
            raise InvalidInputError(f"{s} levels must be finite")
    if any(not 0 < v <= 1 for v in params.occlusion):
        raise InvalidInputError("occlusion levels are fractions kept, in (0, 1]")
    if any(v < 0 for v in params.noise):
        raise InvalidInputError("noise levels must be >= 0")


# --------------------------------------------------------------------------------------------
# cases (the clouds every method sees)


@dataclass(frozen=True)
class Case:
    """One perturbed observation with its ground truth (both in the observation's frame)."""

    instance: str
    view: str
    perturbation: str
    level: float
    observed: np.ndarray  # (N, 3)
    gt: np.ndarray  # (K, 3)
    gt_grasps: tuple[Grasp, ...] = ()
    # the rigid map (rotation (3, 3), centre (3,), translation (3,)) that takes the instance's
    # mesh into the observation's frame, ``R (x - c) + c + t``: surface metrics need the mesh
    gt_pose: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None


def mesh_files_in(folder: str | os.PathLike) -> list[Path]:
    """Mesh files directly in ``folder`` (sorted); ``InvalidInputError`` if there is none."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InvalidInputError(f"{folder}: not a folder")
    found = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in MESH_SUFFIXES)
    if not found:
        raise InvalidInputError(f"{folder}: no mesh files ({', '.join(MESH_SUFFIXES)})")
    return found


def held_out(paths: Sequence[Path]) -> tuple[list[Path], list[Path]]:
    """Split mesh paths into (kept, skipped): a generated mesh whose ``<name>.params.json``
    says ``"index": 0`` is the category's canonical shape — in every training set, so not
    held out."""
    kept, skipped = [], []
    for p in paths:
        meta = p.with_name(p.stem + ".params.json")
        index = None
        if meta.exists():
            try:
                index = json.loads(meta.read_text(encoding="utf-8")).get("index")
            except (OSError, UnicodeDecodeError, json.JSONDecodeError, AttributeError):
                index = None
        (skipped if index == 0 else kept).append(p)
    return kept, skipped


def ground_truth_grasps(mesh_path: Path) -> tuple[Grasp, ...]:
    """The grasps of ``<name>.grasps.json`` beside the mesh (``()`` when there is none)."""
    path = mesh_path.with_name(mesh_path.stem + ".grasps.json")
    if not path.exists():
        return ()
    try:
        return grasps_from_json(json.loads(path.read_text(encoding="utf-8")))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InvalidInputError(f"{path}: unreadable grasp file ({exc})") from None


def _views(mesh, params: EvalParams) -> tuple[np.ndarray, list[tuple[str, np.ndarray]]]:
    """Ground truth ``(K, 3)`` and the named views, each at most ``max_points`` points."""
    from shapespace.core.data.sampling import (
        full_view,
        partial_view,
        view_directions,
        voxel_downsample,
    )

    gt = full_view(mesh, n_points=params.gt_points)

    def cap(p: np.ndarray) -> np.ndarray:
        return voxel_downsample(p, params.max_points) if len(p) > params.max_points else p

    views = []
    if params.full_view:
        views.append(("full", cap(gt)))
    k = params.partial_views
    if k:
        # the first k of the six directions, so a smaller run sees a subset of the same views
        dirs = view_directions(max(k, 6))[:k]
        for i, d in enumerate(dirs):
            views.append((f"partial_{i}", cap(partial_view(mesh, d))))
    return gt, views


def conditions(params: EvalParams) -> list[tuple[int, str, float]]:
    """``(sweep index, kind, level)``: the clean case (index -1) then every sweep level."""
    out = [(-1, "none", 0.0)]
    for si, s in enumerate(SWEEPS):
        out += [(si, s, float(v)) for v in params.levels(s)]
    return out


def make_cases(
    mesh_paths: Sequence[Path], params: EvalParams, progress: bool = False,
    meshes: Mapping[Path, Any] | None = None,
) -> list[Case]:
    """Every observation of the run (deterministic for ``params.seed``); ``meshes``: the
    files already loaded (``{path: trimesh.Trimesh}``), so a caller that needs them too reads
    each file once."""
    from shapespace.core.data.io import load_mesh
    from tqdm import tqdm

    cases = []
    for ii, path in enumerate(tqdm(mesh_paths, desc="views", disable=not progress)):
        mesh = meshes[path] if meshes is not None and path in meshes else load_mesh(path)
        gt, views = _views(mesh, params)
        grasps = ground_truth_grasps(path)
        for vi, (view, cloud) in enumerate(views):
            for si, kind, level in conditions(params):
                # one stream per (seed, instance, view, sweep), restarted for every level
                rng = np.random.default_rng([params.seed, ii, vi, si + 1])
                pert = make_perturbation(kind, level, rng)
                observed, center = apply_perturbation(cloud, pert, rng)
                cases.append(
                    Case(
                        instance=path.stem,
                        view=view,
                        perturbation=kind,
                        level=level,
                        observed=observed,
                        gt=pert.rigid(gt, center),
                        gt_grasps=transform_grasps(grasps, pert, center),
                        gt_pose=(np.asarray(pert.rotation, float), np.asarray(center, float),
                                 np.asarray(pert.translation, float)),
                    )
                )
    return cases

"""The paper's experiments (METHOD.md §5): CLS against plain CPD on perturbed views.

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

Methods, all on exactly the same clouds: ``cls`` (:func:`core.inference.infer` with default
parameters), ``cls-paper`` / ``cls-cpd`` (the other energy order), ``cls-so3`` (CLS with
starting rotations over SO(3), ``rotations="full"``, instead of about the up axis), ``cpd``
(plain non-rigid CPD of the canonical shape onto the observation, the paper's baseline,
β = 1, λ = 3 in the shared normalised frame) and ``cpd+rigid`` (rigid CPD with scale first,
then non-rigid CPD).

Metrics: the paper's error (mean over the ground truth of the squared distance to the nearest
predicted point, m²), symmetric Chamfer (sum of both directed mean squared distances, m²), the
grasp errors (mm, degrees) where the test mesh has ``<name>.grasps.json`` and the model has
grasps, and seconds per fit. CPD's grasps: positions through its displacement field, frames
through the field's Jacobian (central differences of ``warp``) and the nearest rotation — the
same rule ``warp_poses`` applies to CLS.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from shapespace.core.errors import InvalidInputError
from shapespace.core.grasps import Grasp, Pose, grasps_from_json
from shapespace.core.transforms import (
    axis_angle_to_matrix,
    matrix_to_quaternion,
    nearest_rotation,
    quaternion_angle,
    quaternion_to_matrix,
    random_unit_vector,
)

METHODS = ("cls", "cls-paper", "cls-cpd", "cls-so3", "cpd", "cpd+rigid")
SWEEPS = ("noise", "translation", "rotation", "occlusion", "yaw")
MESH_SUFFIXES = (".ply", ".obj", ".stl", ".off", ".glb", ".gltf")
PI = math.pi

CSV_COLUMNS = (
    "model", "instance", "method", "view", "view_type", "perturbation", "level",
    "error", "chamfer", "rms_mm", "success", "grasp_position_mm", "grasp_orientation_deg",
    "grasp_final_mm", "grasp_final_deg", "seconds", "observed_points", "start", "failed",
)  # fmt: skip

# Colours/styles of the paper's Fig. 7 (CLS dotted blue, CPD red) plus the variants.
STYLE = {
    "cls": dict(color="tab:blue", linestyle=":", marker="o", linewidth=2.2),
    "cls-paper": dict(color="tab:cyan", linestyle="-.", marker="^", linewidth=1.6),
    "cls-cpd": dict(color="tab:cyan", linestyle="-.", marker="^", linewidth=1.6),
    "cls-so3": dict(color="navy", linestyle=(0, (1, 3)), marker="v", linewidth=1.6),
    "cpd": dict(color="tab:red", linestyle="-", marker="s", linewidth=2.0),
    "cpd+rigid": dict(color="darkorange", linestyle="--", marker="D", linewidth=1.6),
}


# --------------------------------------------------------------------------------------------
# metrics


def _nn_squared(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Squared distance from every row of ``a`` ``(N, 3)`` to its nearest row of ``b``."""
    from scipy.spatial import cKDTree

    d, _ = cKDTree(b).query(a, k=1)
    return d * d


def _cloud(x: Any, where: str) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.ndim != 2 or a.shape[1] != 3 or len(a) == 0:
        raise InvalidInputError(f"{where}: expected a non-empty (N, 3) array")
    if not np.all(np.isfinite(a)):
        raise InvalidInputError(f"{where}: points must be finite")
    return a


def completion_error(gt: np.ndarray, predicted: np.ndarray) -> float:
    """The paper's error: ``(1/N) Σ_n min_m |gt_n - predicted_m|²`` (m² for metres).

    ``gt`` ``(N, 3)`` is the noiseless full ground-truth shape, ``predicted`` ``(M, 3)``.
    """
    return float(_nn_squared(_cloud(gt, "gt"), _cloud(predicted, "predicted")).mean())


def chamfer(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric Chamfer distance: mean squared NN distance a→b plus b→a (m² for metres)."""
    a, b = _cloud(a, "a"), _cloud(b, "b")
    return float(_nn_squared(a, b).mean() + _nn_squared(b, a).mean())


def grasp_errors(
    predicted: Sequence[Grasp],
    truth: Sequence[Grasp],
    *,
    orientation: bool = True,
    last_only: bool = False,
) -> tuple[float, float]:
    """Mean position error (mm) and mean orientation error (degrees) over matched poses.

    Grasps are matched by name, their poses by index (both must have the same number of
    poses); ``last_only`` uses only the last pose of each grasp (the grasp itself, after
    approach / pre-grasp poses). ``InvalidInputError`` if no grasp name is shared. With
    ``orientation=False`` the second value is ``nan``.
    """
    by_name = {g.name: g for g in truth}
    pos, ang = [], []
    for g in predicted:
        t = by_name.get(g.name)
        if t is None:
            continue
        if len(t.poses) != len(g.poses):
            raise InvalidInputError(
                f"grasp {g.name!r}: {len(g.poses)} predicted poses but {len(t.poses)} true"
            )
        pairs = list(zip(g.poses, t.poses, strict=True))
        for p, q in pairs[-1:] if last_only else pairs:
            pos.append(float(np.linalg.norm(np.asarray(p.position) - np.asarray(q.position))))
            if orientation:
                ang.append(float(quaternion_angle(p.quaternion, q.quaternion)))
    if not pos:
        raise InvalidInputError("no grasp name is shared by prediction and truth")
    deg = math.degrees(float(np.mean(ang))) if orientation else math.nan
    return 1000.0 * float(np.mean(pos)), deg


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
    from shapespace.core.sampling import random_axis_rotation, random_translation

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
    from shapespace.core.sampling import add_noise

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
    ``inference.w``); ``cpd_method``: ``core.cpd`` path ("fast" matches "dense" to ~1e-8
    relative here and is about 3x faster at M = 1000). ``success_fraction``: a fit "recovers
    the shape" when ``sqrt(error) ≤`` this fraction of the ground truth's RMS radius.
    ``workers``: processes (``None`` = ``os.cpu_count()``).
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
    inference: Any = None  # core.inference.InferenceParams; None = its defaults
    success_fraction: float = 0.1
    seed: int = 0
    workers: int | None = None
    progress: bool = True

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
    from shapespace.core.inference import InferenceParams

    ip = inference_params or InferenceParams()
    other = "cls-paper" if ip.energy == "cpd" else "cls-cpd"
    return ("cls", other, "cpd", "cpd+rigid")


def _validate(params: EvalParams) -> None:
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


def _ground_truth_grasps(mesh_path: Path) -> tuple[Grasp, ...]:
    path = mesh_path.with_name(mesh_path.stem + ".grasps.json")
    if not path.exists():
        return ()
    try:
        return grasps_from_json(json.loads(path.read_text(encoding="utf-8")))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InvalidInputError(f"{path}: unreadable grasp file ({exc})") from None


def _views(mesh, params: EvalParams) -> tuple[np.ndarray, list[tuple[str, np.ndarray]]]:
    """Ground truth ``(K, 3)`` and the named views, each at most ``max_points`` points."""
    from shapespace.core.sampling import full_view, partial_view, view_directions, voxel_downsample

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
    mesh_paths: Sequence[Path], params: EvalParams, progress: bool = False
) -> list[Case]:
    """Every observation of the run (deterministic for ``params.seed``)."""
    from shapespace.core.io import load_mesh
    from tqdm import tqdm

    cases = []
    for ii, path in enumerate(tqdm(mesh_paths, desc="views", disable=not progress)):
        mesh = load_mesh(path)
        gt, views = _views(mesh, params)
        grasps = _ground_truth_grasps(path)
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
                    )
                )
    return cases


# --------------------------------------------------------------------------------------------
# fitting


@dataclass(frozen=True)
class Fit:
    """A method's prediction: ``predicted`` ``(M, 3)`` and the warped model grasps."""

    predicted: np.ndarray
    grasps: tuple[Grasp, ...]
    orientation: bool  # whether the grasp frames are meaningful
    seconds: float
    start: str = ""


def field_jacobian_fd(warp: Callable[[np.ndarray], np.ndarray], points: np.ndarray, h: float):
    """Jacobians ``(K, 3, 3)`` of ``warp`` at ``points`` ``(K, 3)`` by central differences."""
    p = np.asarray(points, dtype=float)
    cols = []
    for i in range(3):
        e = np.zeros(3)
        e[i] = h
        cols.append((warp(p + e) - warp(p - e)) / (2 * h))
    return np.stack(cols, axis=-1)


def _warp_grasps(
    grasps: Sequence[Grasp],
    warp: Callable[[np.ndarray], np.ndarray],
    R: np.ndarray,
    s: float,
    t: np.ndarray,
    h: float,
) -> tuple[Grasp, ...]:
    """Grasps through ``x -> warp(s R x + t)``: frames by the Jacobian, then nearest rotation."""
    out = []
    for g in grasps:
        P = np.array([p.position for p in g.poses], dtype=float)
        Q = quaternion_to_matrix(np.array([p.quaternion for p in g.poses], dtype=float))
        pre = s * P @ R.T + t
        J = field_jacobian_fd(warp, pre, h) @ R  # scale does not change the nearest rotation
        frames = nearest_rotation(J @ Q)
        q = matrix_to_quaternion(frames)
        pos = warp(pre)
        poses = tuple(
            Pose(p.name, pos[k], q[k], dict(p.params)) for k, p in enumerate(g.poses)
        )
        out.append(Grasp(g.name, poses))
    return tuple(out)


@dataclass(frozen=True)
class _Context:
    model: Any
    canonical_m: np.ndarray  # (M, 3) metres
    params: EvalParams


def _inference_params(params: EvalParams, method: str):
    from shapespace.core.inference import InferenceParams

    base = params.inference or InferenceParams()
    if method == "cls-paper":
        return replace(base, energy="paper")
    if method == "cls-cpd":
        return replace(base, energy="cpd")
    if method == "cls-so3":
        return replace(base, rotations="full")
    return base


def fit(method: str, ctx: _Context, observed: np.ndarray) -> Fit:
    """Run ``method`` on ``observed`` ``(N, 3)`` metres."""
    model, p = ctx.model, ctx.params
    grasps = tuple(getattr(model, "grasps", ()) or ())
    h = 1e-3 * float(model.scale)  # finite-difference step: far below the field's scale β
    if method.startswith("cls"):
        from shapespace.core.inference import infer

        t0 = time.perf_counter()
        r = infer(model, observed, _inference_params(p, method))
        seconds = time.perf_counter() - t0
        warped: tuple[Grasp, ...] = ()
        if grasps:
            from shapespace.core.grasps import warp_poses

            warped = tuple(
                warp_poses(model, r.latent, grasps, rotation=r.rotation,
                           translation=r.translation, scale=r.scale)
            )
        return Fit(r.completed, warped, True, seconds, r.start)
    from shapespace.core.cpd import nonrigid_cpd, rigid_cpd

    t0 = time.perf_counter()
    source = ctx.canonical_m
    R, s, t = np.eye(3), 1.0, np.zeros(3)
    if method == "cpd+rigid":
        rig = rigid_cpd(source, observed, scale=True, w=p.cpd_w)
        R, s, t = np.asarray(rig.rotation), float(rig.scale), np.asarray(rig.translation)
        source = rig.transformed
    res = nonrigid_cpd(
        source, observed, beta=p.cpd_beta, lam=p.cpd_lam, w=p.cpd_w,
        max_iterations=p.cpd_max_iterations, normalize=True, method=p.cpd_method,
    )
    seconds = time.perf_counter() - t0
    warped = _warp_grasps(grasps, res.warp, R, s, t, h) if grasps else ()
    return Fit(np.asarray(res.deformed), warped, True, seconds)


def _row(ctx: _Context, case: Case, method: str) -> dict[str, Any]:
    """Fit ``case`` with ``method`` and measure it: one CSV row."""
    row: dict[str, Any] = {
        "model": ctx.model.name,
        "instance": case.instance,
        "method": method,
        "view": case.view,
        "view_type": "full" if case.view == "full" else "partial",
        "perturbation": case.perturbation,
        "level": case.level,
        "observed_points": len(case.observed),
    }
    try:
        f = fit(method, ctx, case.observed)
    except Exception as exc:  # noqa: BLE001 - one failed fit must not lose the whole run
        row.update({"failed": f"{type(exc).__name__}: {exc}"[:200]})
        return row
    err = completion_error(case.gt, f.predicted)
    radius = math.sqrt(float(((case.gt - case.gt.mean(0)) ** 2).sum(1).mean()))
    row.update(
        error=err,
        chamfer=chamfer(case.gt, f.predicted),
        rms_mm=1000.0 * math.sqrt(err),
        success=int(math.sqrt(err) <= ctx.params.success_fraction * radius),
        seconds=f.seconds,
        start=f.start,
    )
    truth_names = {g.name for g in case.gt_grasps}
    if f.grasps and truth_names & {g.name for g in f.grasps}:
        mm, deg = grasp_errors(f.grasps, case.gt_grasps, orientation=f.orientation)
        mm_last, deg_last = grasp_errors(
            f.grasps, case.gt_grasps, orientation=f.orientation, last_only=True
        )
        row.update(grasp_position_mm=mm, grasp_orientation_deg=deg, grasp_final_mm=mm_last,
                   grasp_final_deg=deg_last)
    return row


_WORKER: dict[str, _Context] = {}  # per worker process: the context set by the initializer


def _init_worker(ctx: _Context) -> None:
    _WORKER["ctx"] = ctx


def _run_task(task: tuple[int, Case, str]) -> tuple[int, dict[str, Any]]:
    i, case, method = task
    return i, _row(_WORKER["ctx"], case, method)


def run_fits(
    ctx: _Context, cases: Sequence[Case], methods: Sequence[str], workers: int, progress: bool
) -> list[dict[str, Any]]:
    """Every (case, method) fit, in parallel over ``workers`` processes; rows in task order."""
    from tqdm import tqdm

    k = len(methods)
    tasks = [(i * k + j, c, m) for i, c in enumerate(cases) for j, m in enumerate(methods)]
    rows: list[dict[str, Any] | None] = [None] * len(tasks)
    bar = tqdm(total=len(tasks), desc="fits", unit="fit", disable=not progress)
    if workers <= 1:
        for i, c, m in tasks:
            rows[i] = _row(ctx, c, m)
            bar.update()
    else:
        import multiprocessing as mp

        # one BLAS thread per worker: the processes are the parallelism (spawned children
        # read these at numpy import; restored afterwards)
        names = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
        saved = {k: os.environ.get(k) for k in names}
        os.environ.update({k: "1" for k in names})
        try:
            with ProcessPoolExecutor(
                max_workers=workers, mp_context=mp.get_context("spawn"),
                initializer=_init_worker, initargs=(ctx,),
            ) as pool:
                futures = [pool.submit(_run_task, t) for t in tasks]
                for fut in as_completed(futures):
                    i, row = fut.result()
                    rows[i] = row
                    bar.update()
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
    bar.close()
    return [r for r in rows if r is not None]


# --------------------------------------------------------------------------------------------
# outputs


def _fmt(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return "" if math.isnan(v) else repr(v)
    return str(v)


def rows_to_csv(rows: Sequence[Mapping[str, Any]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for r in rows:
        w.writerow([_fmt(r.get(c)) for c in CSV_COLUMNS])
    return buf.getvalue()


def _values(rows: Sequence[Mapping[str, Any]], key: str) -> np.ndarray:
    v = [r.get(key) for r in rows]
    a = np.array([x for x in v if isinstance(x, (int, float)) and not math.isnan(x)], float)
    return a


def _mean(rows: Sequence[Mapping[str, Any]], key: str, factor: float = 1.0) -> float:
    a = _values(rows, key)
    return float(a.mean() * factor) if len(a) else math.nan


def _median(rows: Sequence[Mapping[str, Any]], key: str, factor: float = 1.0) -> float:
    a = _values(rows, key)
    return float(np.median(a) * factor) if len(a) else math.nan


def _num(v: float, digits: int = 3) -> str:
    if v is None or not math.isfinite(v):
        return "–"
    if v == 0:
        return "0"
    if abs(v) >= 1000 or abs(v) < 0.01:
        return f"{v:.{digits - 1}e}"
    return f"{v:.{digits}g}"


def _level_label(kind: str, level: float) -> str:
    if kind == "none":
        return "clean"
    if kind == "noise":
        return f"σ={1000 * level:g} mm"
    if kind == "translation":
        return f"{1000 * level:g} mm"
    if kind in ("rotation", "yaw"):
        k = level / (PI / 16)
        if abs(k - round(k)) < 1e-9:
            n, d = int(round(k)), 16
            g = math.gcd(n, d)
            n, d = n // g, d // g
            return "0" if n == 0 else (f"{'' if n == 1 else n}π" + ("" if d == 1 else f"/{d}"))
        return f"{math.degrees(level):.1f}°"
    if kind == "occlusion":
        return f"{100 * level:g}% kept"
    return f"{level:g}"


def _select(rows, **kw) -> list[Mapping[str, Any]]:
    return [r for r in rows if all(r.get(k) == v for k, v in kw.items())]


def _kept_rate(rows: Sequence[Mapping[str, Any]], sel: Sequence[Mapping[str, Any]]) -> float:
    """Fraction of ``sel`` whose error is at most twice that of the clean fit of the same
    instance, view and method."""
    clean = {
        (r["instance"], r["view"], r["method"]): r.get("error")
        for r in rows
        if r.get("perturbation") == "none"
    }
    ok = []
    for r in sel:
        e0, e = clean.get((r["instance"], r["view"], r["method"])), r.get("error")
        if isinstance(e0, float) and isinstance(e, float):
            ok.append(e <= 2.0 * e0)
    return float(np.mean(ok)) if ok else math.nan


def _group_table(
    rows: Sequence[Mapping[str, Any]], view_types: Sequence[str],
    groups: Sequence[tuple[str, str]], methods: Sequence[str],
    cell: Callable[[list[Mapping[str, Any]]], str],
) -> list[str]:
    """Markdown lines of a view × condition-group table, one column per method; ``cell``
    formats the rows of one (view, group, method)."""
    lines = ["| view | condition | " + " | ".join(methods) + " |",
             "|" + "---|" * (2 + len(methods))]
    for vt in view_types:
        for label, kind in groups:
            cells = [cell(_select(rows, view_type=vt, perturbation=kind, method=m))
                     for m in methods]
            lines.append(f"| {vt} | {label} | " + " | ".join(cells) + " |")
    return lines


def summary_markdown(
    rows: Sequence[Mapping[str, Any]], params: EvalParams, info: Mapping[str, Any]
) -> str:
    """The Markdown report: headline, goals, per-sweep tables, grasps, timing."""
    methods = [m for m in params.methods]
    mm2 = 1e6  # m² -> mm²
    view_types = [v for v in ("full", "partial") if _select(rows, view_type=v)]
    L: list[str] = []
    L.append(f"# Evaluation: model `{info.get('model')}`\n")
    L.append(
        f"Test instances ({len(info.get('instances', []))}): "
        f"{', '.join(info.get('instances', []))}. Views: "
        f"{'full + ' if params.full_view else ''}{params.partial_views} partial. "
        f"Fits: {len(rows)} ({sum(1 for r in rows if r.get('failed'))} failed). "
        f"Methods: {', '.join(methods)}. Seed {params.seed}; wall time "
        f"{info.get('seconds', 0):.0f} s on {info.get('workers')} worker(s).\n"
    )
    L.append(
        "Error = the paper's E (mean over the noiseless full ground truth of the squared "
        "distance to the nearest predicted point), shown in **mm²** (1 mm² = 1e-6 m²; "
        "√E is an RMS distance in mm). Noise level = per-coordinate standard deviation σ "
        "in metres (the paper's \"noise factor\"). Success (\"recovers the shape\") = √E ≤ "
        f"{100 * params.success_fraction:g}% of the ground truth's RMS radius. CPD: "
        f"β={params.cpd_beta:g}, λ={params.cpd_lam:g}, w={params.cpd_w:g}, in the shared "
        "normalised frame (source centroid, RMS radius), canonical shape in metres as source; "
        "`cpd+rigid`: rigid CPD with scale first.\n"
    )
    floor = info.get("floor") or {}
    vals = [v for v, _ in floor.values() if isinstance(v, float) and math.isfinite(v)]
    if floor:
        rad = float(np.mean([r for _, r in floor.values()]))
        L.append(
            (f"Sampling floor: a perfect prediction of M = {info.get('points')} points still "
             f"scores E ≈ {_num(float(np.mean(vals)) * mm2)} mm² (mean over instances: the "
             "ground truth against itself voxel-downsampled to M points). " if vals else "")
            + f"Ground-truth RMS radius: {_num(rad * 1000)} mm, so success means √E ≤ "
            f"{_num(rad * 1000 * params.success_fraction)} mm.\n"
        )

    # headline
    L.append("## Headline: mean error (mm²) [median] per condition group\n")
    groups = [("clean", "none")] + [(s, s) for s in SWEEPS if params.levels(s)]
    hdr = "| view | condition | " + " | ".join(methods)
    has_ratio = "cls" in methods and "cpd" in methods
    hdr += " | CLS/CPD (mean) |" if has_ratio else " |"
    L.append(hdr)
    L.append("|" + "---|" * (2 + len(methods) + (1 if has_ratio else 0)))
    for vt in view_types:
        for label, kind in groups:
            cells = []
            means = {}
            for m in methods:
                sel = _select(rows, view_type=vt, perturbation=kind, method=m)
                means[m] = _mean(sel, "error", mm2)
                cells.append(f"{_num(means[m])} [{_num(_median(sel, 'error', mm2))}]")
            line = f"| {vt} | {label} | " + " | ".join(cells)
            if has_ratio:
                ratio = means["cls"] / means["cpd"] if means["cpd"] > 0 else math.nan
                line += f" | {_num(ratio, 2)} |"
            else:
                line += " |"
            L.append(line)
    L.append("")

    L.append(
        "Symmetric Chamfer (mm², mean): unlike E it also charges predicted points far from "
        "the object (a handle on the wrong side, say), which E from the ground truth hardly "
        "sees when the true handle is small.\n"
    )
    L += _group_table(rows, view_types, groups, methods,
                      lambda sel: _num(_mean(sel, "chamfer", mm2)))
    L.append("")

    # all fits of a view type, and success rates
    L.append("## Over all conditions: mean error (mm²), success rate, seconds per fit\n")
    L.append("| view | method | mean error | median error | success | grasp pos. (mm) | "
             "grasp orient. (°) | final pose (mm / °) | final pose, median (mm / °) | "
             "s/fit (mean) |")
    L.append("|---|---|---|---|---|---|---|---|---|---|")
    for vt in view_types:
        for m in methods:
            sel = _select(rows, view_type=vt, method=m)
            L.append(
                f"| {vt} | {m} | {_num(_mean(sel, 'error', mm2))} | "
                f"{_num(_median(sel, 'error', mm2))} | {_num(_mean(sel, 'success'), 2)} | "
                f"{_num(_mean(sel, 'grasp_position_mm'))} | "
                f"{_num(_mean(sel, 'grasp_orientation_deg'))} | "
                f"{_num(_mean(sel, 'grasp_final_mm'))} / {_num(_mean(sel, 'grasp_final_deg'))} | "
                f"{_num(_median(sel, 'grasp_final_mm'))} / "
                f"{_num(_median(sel, 'grasp_final_deg'))} | {_num(_mean(sel, 'seconds'))} |"
            )
    L.append("")

    # goals
    if has_ratio:
        L.append("## Goals\n")
        part = _select(rows, view_type="partial")
        if part:
            c = _mean(_select(part, method="cls"), "error")
            p = _mean(_select(part, method="cpd"), "error")
            cc = _mean(_select(part, method="cls", perturbation="none"), "error")
            pc = _mean(_select(part, method="cpd", perturbation="none"), "error")
            L.append(
                f"- Partial views, all conditions: CLS/CPD mean error = {_num(c / p, 2)} "
                f"(goal ≤ 0.5: {'met' if c <= 0.5 * p else 'not met'}); clean partial views "
                f"only: {_num(cc / pc, 2)}."
            )
        full_clean = _select(rows, view_type="full", perturbation="none")
        if full_clean:
            c = _mean(_select(full_clean, method="cls"), "error")
            p = _mean(_select(full_clean, method="cpd"), "error")
            L.append(
                f"- Clean full views (the paper: CPD wins): CLS {_num(c * mm2)} mm² vs CPD "
                f"{_num(p * mm2)} mm² (CLS/CPD = {_num(c / p, 2)})."
            )
        for kind in ("rotation", "yaw"):
            if not _select(rows, perturbation=kind):
                continue
            L.append(
                f"- {kind.capitalize()} misalignment per angle: success rate (√E ≤ "
                f"{100 * params.success_fraction:g}% of the RMS radius) ‖ rate of fits that "
                "keep their quality (E ≤ 2 × the same method's E on the same view unrotated):"
            )
            L.append("")
            L.append("| view | angle | " + " | ".join(methods) + " |")
            L.append("|" + "---|" * (2 + len(methods)))
            for vt in view_types:
                for lv in params.levels(kind):
                    cells = []
                    for m in methods:
                        sel = _select(rows, view_type=vt, method=m, perturbation=kind,
                                      level=float(lv))
                        cells.append(f"{_num(_mean(sel, 'success'), 2)} ‖ "
                                     f"{_num(_kept_rate(rows, sel), 2)}")
                    L.append(f"| {vt} | {_level_label(kind, lv)} | " + " | ".join(cells) + " |")
            L.append("")
        L.append("")

    # per sweep
    L.append("## Mean error (mm²) per sweep level\n")
    for s in SWEEPS:
        levels = params.levels(s)
        if not levels:
            continue
        L.append(f"### {s}\n")
        cols = [(vt, m) for vt in view_types for m in methods]
        L.append("| level | " + " | ".join(f"{vt}: {m}" for vt, m in cols) + " |")
        L.append("|" + "---|" * (1 + len(cols)))
        for kind, lv in [("none", 0.0)] + [(s, float(v)) for v in levels]:
            cells = [
                _num(_mean(_select(rows, view_type=vt, method=m, perturbation=kind, level=lv),
                           "error", mm2))
                for vt, m in cols
            ]
            L.append(f"| {_level_label(kind, lv)} | " + " | ".join(cells) + " |")
        L.append("")

    # grasps per condition group
    if any(r.get("grasp_position_mm") is not None for r in rows):
        L.append(
            "## Grasp transfer errors per condition group\n\nMean position error (mm) / "
            "orientation error (°), over all poses of every grasp (approach and pre-grasp "
            "poses included) and, after the bar, over the final grasp pose of each grasp only. "
            "CLS: `warp_poses` with the fit's latent and transform; CPD: its displacement "
            "field (`NonrigidResult.warp`), frames through the field's Jacobian (central "
            "differences) and the nearest rotation, after the rigid step for `cpd+rigid`.\n"
        )
        L += _group_table(
            rows, view_types, groups, methods,
            lambda sel: (f"{_num(_mean(sel, 'grasp_position_mm'))} / "
                         f"{_num(_mean(sel, 'grasp_orientation_deg'))} ‖ "
                         f"{_num(_mean(sel, 'grasp_final_mm'))} / "
                         f"{_num(_mean(sel, 'grasp_final_deg'))}"))
        L.append("")
        ref = info.get("grasp_reference") or {}
        if ref:
            L.append(
                "Reference without shape adaptation (the model's canonical grasps placed at "
                "the true pose, against each instance's ground truth), all poses ‖ final "
                "pose:\n"
            )
            L.append("| instance | position (mm) | orientation (°) | final position (mm) | "
                     "final orientation (°) |")
            L.append("|---|---|---|---|---|")
            for name, (a, b, c, d) in ref.items():
                L.append(f"| {name} | {_num(a)} | {_num(b)} | {_num(c)} | {_num(d)} |")
            vals = np.array(list(ref.values()))
            L.append("| mean | " + " | ".join(_num(float(v)) for v in vals.mean(0)) + " |")
            L.append("")

    failed = [r for r in rows if r.get("failed")]
    if failed:
        L.append("## Failed fits\n")
        for r in failed[:20]:
            L.append(f"- {r['instance']} {r['view']} {r['perturbation']} {r['level']:g} "
                     f"{r['method']}: {r['failed']}")
        L.append("")
    return "\n".join(L)


_SWEEP_AXIS = {
    "noise": ("noise σ (mm)", lambda v: 1000 * v, 0.0),
    "translation": ("translation (mm)", lambda v: 1000 * v, 0.0),
    "rotation": ("rotation angle (°)", math.degrees, 0.0),
    "occlusion": ("fraction of the view kept (%)", lambda v: 100 * v, 1.0),
    "yaw": ("rotation about the up axis (°)", math.degrees, 0.0),
}


def _plain_log_labels(ax) -> None:
    """Log y axis labelled 20, 50, 100 (not 2×10¹); minor labels only on short ranges."""
    from matplotlib.ticker import FuncFormatter, NullFormatter

    fmt = FuncFormatter(lambda v, _pos: f"{v:g}")
    ax.yaxis.set_major_formatter(fmt)
    lo, hi = ax.get_ylim()
    short = lo > 0 and hi / lo < 30
    ax.yaxis.set_minor_formatter(fmt if short else NullFormatter())


def _figure(rows, params: EvalParams, sweeps: Sequence[str], title: str) -> bytes:
    """A grid: rows = full / partial views, columns = ``sweeps``; mean error vs level."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    view_types = [v for v in ("full", "partial") if _select(rows, view_type=v)]
    fig, axes = plt.subplots(
        len(view_types), len(sweeps), figsize=(4.2 * len(sweeps), 3.4 * len(view_types)),
        squeeze=False,
    )
    for r, vt in enumerate(view_types):
        for c, s in enumerate(sweeps):
            ax = axes[r][c]
            label, conv, clean_level = _SWEEP_AXIS[s]
            levels = [("none", 0.0, clean_level)] + [(s, float(v), float(v))
                                                      for v in params.levels(s)]
            levels.sort(key=lambda t: conv(t[2]))
            for m in params.methods:
                xs, ys = [], []
                for kind, lv, xv in levels:
                    e = _mean(_select(rows, view_type=vt, method=m, perturbation=kind, level=lv),
                              "error", 1e6)
                    if math.isfinite(e) and e > 0:
                        xs.append(conv(xv))
                        ys.append(e)
                if xs:
                    ax.plot(xs, ys, label=m, markersize=4, **STYLE[m])
            ax.set_yscale("log")
            _plain_log_labels(ax)
            ax.set_xlabel(label)
            ax.set_ylabel("mean error E (mm²)")
            ax.set_title(f"{'full' if vt == 'full' else 'partial'} views: {s}")
            ax.grid(True, which="both", alpha=0.3)
            if s == "occlusion":
                ax.invert_xaxis()
            if r == 0 and c == 0:
                ax.legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()


# --------------------------------------------------------------------------------------------
# the run


def _floors(cases: Sequence[Case], m_points: int) -> dict[str, tuple[float | None, float]]:
    """Per instance: E of its ground truth against itself downsampled to ``m_points`` (what a
    perfect M-point prediction scores), and the ground truth's RMS radius (metres)."""
    from shapespace.core.sampling import voxel_downsample

    out = {}
    for c in cases:
        if c.instance in out or c.perturbation != "none":
            continue
        # no floor to measure when the ground truth is not denser than the prediction
        floor = (
            completion_error(c.gt, voxel_downsample(c.gt, m_points))
            if len(c.gt) > m_points else None
        )
        radius = math.sqrt(float(((c.gt - c.gt.mean(0)) ** 2).sum(1).mean()))
        out[c.instance] = (floor, radius)
    return out


def _grasp_reference(model, paths: Sequence[Path]) -> dict[str, tuple[float, ...]]:
    """Per instance: errors of the unwarped canonical grasps against its ground truth."""
    mine = tuple(getattr(model, "grasps", ()) or ())
    out = {}
    for p in paths:
        truth = _ground_truth_grasps(p)
        if mine and {g.name for g in mine} & {g.name for g in truth}:
            out[p.stem] = grasp_errors(mine, truth) + grasp_errors(mine, truth, last_only=True)
    return out


@dataclass(frozen=True)
class EvalReport:
    """What :func:`evaluate` wrote: rows (dicts with :data:`CSV_COLUMNS` keys) and paths."""

    rows: tuple[Mapping[str, Any], ...]
    csv_path: Path
    summary_path: Path
    figures: tuple[Path, ...]
    seconds: float


def evaluate(
    model,
    test_meshes: Sequence[str | os.PathLike],
    params: EvalParams = EvalParams(),
    out_dir: str | os.PathLike = "reports",
) -> EvalReport:
    """Run the experiments on ``test_meshes`` and write ``fits.csv``, ``summary.md`` and
    ``fig7_sweeps.png`` / ``beyond_occlusion_yaw.png`` into ``out_dir``."""
    from shapespace.core.io import atomic_write_text
    from shapespace.core.shape_space import canonical_shape

    _validate(params)
    t0 = time.perf_counter()
    paths = [Path(p) for p in test_meshes]
    if not paths:
        raise InvalidInputError("no test meshes")
    paths = sorted(paths)[: params.instances] if params.instances else sorted(paths)
    workers = params.workers or os.cpu_count() or 1
    out = Path(out_dir)
    cases = make_cases(paths, params, progress=params.progress)
    ctx = _Context(model=model, canonical_m=canonical_shape(model), params=params)
    rows = run_fits(ctx, cases, params.methods, workers, params.progress)
    seconds = time.perf_counter() - t0
    info = {
        "model": model.name,
        "instances": [p.stem for p in paths],
        "seconds": seconds,
        "workers": workers,
        "grasp_reference": _grasp_reference(model, paths),
        "floor": _floors(cases, model.points),
        "points": model.points,
    }
    csv_path = atomic_write_text(out / "fits.csv", rows_to_csv(rows))
    run = {"params": _params_to_json(params), "info": info}
    atomic_write_text(out / "run.json", json.dumps(run, indent=1) + "\n")
    summary_path, figs = write_report(rows, params, info, out)
    return EvalReport(tuple(rows), Path(csv_path), summary_path, figs, seconds)


def write_report(
    rows: Sequence[Mapping[str, Any]], params: EvalParams, info: Mapping[str, Any], out: Path
) -> tuple[Path, tuple[Path, ...]]:
    """``summary.md`` and the PNG figures of ``rows`` into ``out``."""
    from shapespace.core.io import atomic_write_bytes, atomic_write_text

    out = Path(out)
    summary_path = atomic_write_text(out / "summary.md", summary_markdown(rows, params, info))
    figs = []
    main = [s for s in ("noise", "translation", "rotation") if params.levels(s)]
    extra = [s for s in ("occlusion", "yaw") if params.levels(s)]
    name_ = info.get("model", "")
    for name, sweeps, title in (
        ("fig7_sweeps.png", main, f"{name_}: CLS vs CPD (paper Fig. 7)"),
        ("beyond_occlusion_yaw.png", extra, f"{name_}: occlusion and yaw"),
    ):
        if sweeps:
            figs.append(atomic_write_bytes(out / name, _figure(rows, params, sweeps, title)))
    return Path(summary_path), tuple(Path(f) for f in figs)


def _params_to_json(params: EvalParams) -> dict[str, Any]:
    d = {f: getattr(params, f) for f in EvalParams.__dataclass_fields__}
    d["inference"] = None if params.inference is None else repr(params.inference)
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


_FLOAT_COLUMNS = ("level", "error", "chamfer", "rms_mm", "grasp_position_mm",
                  "grasp_orientation_deg", "grasp_final_mm", "grasp_final_deg", "seconds")


def rows_from_csv(text: str) -> list[dict[str, Any]]:
    """Rows of a ``fits.csv`` with numbers parsed (empty cells are left out)."""
    rows = []
    for r in csv.DictReader(io.StringIO(text)):
        row: dict[str, Any] = {}
        for k, v in r.items():
            if v == "":
                continue
            if k in _FLOAT_COLUMNS:
                row[k] = float(v)
            elif k in ("success", "observed_points"):
                row[k] = int(v)
            else:
                row[k] = v
        rows.append(row)
    return rows


def rewrite_report(out_dir: str | os.PathLike) -> EvalReport:
    """Redo ``summary.md`` and the figures of a finished run from its ``fits.csv`` and
    ``run.json`` (no fitting), e.g. after a change of the report's layout."""
    out = Path(out_dir)
    try:
        rows = rows_from_csv((out / "fits.csv").read_text(encoding="utf-8"))
        run = json.loads((out / "run.json").read_text(encoding="utf-8"))
        fields = dict(run["params"])
        fields["inference"] = None  # only the fits need it
        params = EvalParams(**{k: tuple(v) if isinstance(v, list) else v
                               for k, v in fields.items()})
        info = run["info"]
    except (OSError, KeyError, TypeError, ValueError) as exc:
        raise InvalidInputError(f"{out}: not a finished evaluation ({exc})") from None
    summary_path, figs = write_report(rows, params, info, out)
    return EvalReport(tuple(rows), out / "fits.csv", summary_path, figs,
                      float(info.get("seconds", 0.0)))

"""Trials: every method fitted to every case and measured, in parallel; one CSV row each.

Methods, all on exactly the same clouds: ``cls`` (:func:`core.fit.inference.infer` with default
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
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from shapespace.core.data.grasps import Grasp, Pose
from shapespace.core.evaluation.experiments import Case, EvalParams, ground_truth_grasps
from shapespace.core.metrics import chamfer, completion_error, grasp_errors, rms_radius
from shapespace.core.transforms import matrix_to_quaternion, nearest_rotation, quaternion_to_matrix


@dataclass(frozen=True)
class Fit:
    """A method's prediction: ``predicted`` ``(M, 3)`` and the warped model grasps."""

    predicted: np.ndarray
    grasps: tuple[Grasp, ...]
    orientation: bool  # whether the grasp frames are meaningful
    seconds: float
    start: str = ""
    surface: Any = None  # core.space.surface.CompletedMesh (CLS with a model that has one)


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
class TrialContext:
    """What every trial shares (sent once to each worker process)."""

    model: Any
    canonical_m: np.ndarray  # (M, 3) metres
    params: EvalParams
    # instance -> (vertices (V, 3), faces (F, 3)) of its mesh in its own frame: the true
    # surface of the surface metrics (empty: no surface metrics)
    meshes: Mapping[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)


def _inference_params(params: EvalParams, method: str):
    from shapespace.core.fit.params import InferenceParams

    base = params.inference or InferenceParams()
    if method == "cls-paper":
        return replace(base, energy="paper")
    if method == "cls-cpd":
        return replace(base, energy="cpd")
    if method == "cls-so3":
        return replace(base, rotations="full")
    return base


def fit(method: str, ctx: TrialContext, observed: np.ndarray) -> Fit:
    """Run ``method`` on ``observed`` ``(N, 3)`` metres."""
    model, p = ctx.model, ctx.params
    grasps = tuple(getattr(model, "grasps", ()) or ())
    h = 1e-3 * float(model.scale)  # finite-difference step: far below the field's scale β
    if method.startswith("cls"):
        from shapespace.core.fit.inference import infer

        t0 = time.perf_counter()
        r = infer(model, observed, _inference_params(p, method))
        seconds = time.perf_counter() - t0
        warped: tuple[Grasp, ...] = ()
        if grasps:
            from shapespace.core.grasping.warp import warp_poses

            warped = tuple(
                warp_poses(model, r.latent, grasps, rotation=r.rotation,
                           translation=r.translation, scale=r.scale)
            )
        surface = None
        if getattr(model, "surface", None) is not None and ctx.meshes:
            from shapespace.core.space.surface import completed_mesh

            surface = completed_mesh(model, r)
        return Fit(r.completed, warped, True, seconds, r.start, surface)
    from shapespace.core.registration.cpd import nonrigid_cpd, rigid_cpd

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


def _row(ctx: TrialContext, case: Case, method: str) -> dict[str, Any]:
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
    radius = rms_radius(case.gt)
    row.update(
        error=err,
        chamfer=chamfer(case.gt, f.predicted),
        rms_mm=1000.0 * math.sqrt(err),
        success=int(math.sqrt(err) <= ctx.params.success_fraction * radius),
        seconds=f.seconds,
        start=f.start,
    )
    row.update(_surface_columns(ctx, case, f))
    truth_names = {g.name for g in case.gt_grasps}
    if f.grasps and truth_names & {g.name for g in f.grasps}:
        mm, deg = grasp_errors(f.grasps, case.gt_grasps, orientation=f.orientation)
        mm_last, deg_last = grasp_errors(
            f.grasps, case.gt_grasps, orientation=f.orientation, last_only=True
        )
        row.update(grasp_position_mm=mm, grasp_orientation_deg=deg, grasp_final_mm=mm_last,
                   grasp_final_deg=deg_last)
    return row


SURFACE_SAMPLES = 2000  # area samples of each surface per row


def _surface_columns(ctx: TrialContext, case: Case, f: Fit) -> dict[str, float]:
    """True ↔ completed surface distances (mm) of a fit that has a completed mesh and a case
    whose mesh is known; ``{}`` otherwise (CPD rows, points-only models)."""
    mesh = ctx.meshes.get(case.instance)
    if f.surface is None or mesh is None or case.gt_pose is None:
        return {}
    import trimesh
    from shapespace.core.metrics import surface_distances

    R, c, t = case.gt_pose
    true = trimesh.Trimesh((np.asarray(mesh[0]) - c) @ R.T + c + t, mesh[1], process=False)
    d = surface_distances(true, f.surface.to_trimesh(), samples=SURFACE_SAMPLES)
    return {
        "surface_rms_mm": 1000.0 * d.rms,
        "surface_t2c_rms_mm": 1000.0 * d.true_to_completed_rms,
        "surface_t2c_p95_mm": 1000.0 * d.true_to_completed_p95,
        "surface_c2t_rms_mm": 1000.0 * d.completed_to_true_rms,
        "surface_c2t_p95_mm": 1000.0 * d.completed_to_true_p95,
        "surface_folded": int(f.surface.folded),
    }


_WORKER: dict[str, TrialContext] = {}  # per worker process: the context set by the initializer


def _init_worker(ctx: TrialContext) -> None:
    _WORKER["ctx"] = ctx


def _run_task(task: tuple[int, Case, str]) -> tuple[int, dict[str, Any]]:
    i, case, method = task
    return i, _row(_WORKER["ctx"], case, method)


def run_fits(
    ctx: TrialContext, cases: Sequence[Case], methods: Sequence[str], workers: int, progress: bool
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
# references for the report


def sampling_floors(cases: Sequence[Case], m_points: int) -> dict[str, tuple[float | None, float]]:
    """Per instance: E of its ground truth against itself downsampled to ``m_points`` (what a
    perfect M-point prediction scores), and the ground truth's RMS radius (metres)."""
    from shapespace.core.data.sampling import voxel_downsample

    out = {}
    for c in cases:
        if c.instance in out or c.perturbation != "none":
            continue
        # no floor to measure when the ground truth is not denser than the prediction
        floor = (
            completion_error(c.gt, voxel_downsample(c.gt, m_points))
            if len(c.gt) > m_points else None
        )
        radius = rms_radius(c.gt)
        out[c.instance] = (floor, radius)
    return out


def grasp_reference(model, paths: Sequence[Path]) -> dict[str, tuple[float, ...]]:
    """Per instance: errors of the unwarped canonical grasps against its ground truth."""
    mine = tuple(getattr(model, "grasps", ()) or ())
    out = {}
    for p in paths:
        truth = ground_truth_grasps(p)
        if mine and {g.name for g in mine} & {g.name for g in truth}:
            out[p.stem] = grasp_errors(mine, truth) + grasp_errors(mine, truth, last_only=True)
    return out

"""Grasps that hold: transferred grasps executed in MuJoCo on held-out instances.

For every held-out instance (procedural mugs / drills at a seed never trained on, real scans
with annotated grasps) and every single partial view of it under the paper's noise and
misalignment (``core.evaluation.experiments``' perturbations, one random stream per (instance, view,
condition)), each method predicts the model's grasps in the observation's frame, and every
grasp is tried on the **true** mesh (``core.grasping.physics.run_trial``). Methods, on the same
views:

* ``cls``: CLS (``core.fit.inference.infer``) on the partial view, given where its camera was
  (``GraspCase.viewpoint``: an ambiguous view's pose is then chosen by free space), grasps
  warped through the fitted latent and pose (``core.grasping.warp.warp_poses``): the product;
* ``cls-prior``: the same, told that the object stands roughly in the model's canonical
  orientation (``InferenceParams.rotation_prior = ORIENTATION_PRIOR``), as the paper's experiments
  assume (its misalignments start from the canonical pose): on a view that hides the
  handle, the free arc's yaw nearest to the canonical one instead of the arc's middle;
* ``truth``: the instance's ground-truth grasps: the upper bound the gripper model allows;
* ``rigid``: the canonical grasps moved by the same CLS fit's rigid pose only (``s R x + t``,
  no deformation): what the latent adds;
* ``cpd``: plain non-rigid CPD of the canonical shape onto the view, grasps through its
  displacement field (``core.evaluation.fits.fit("cpd")``): the paper's baseline;
* ``cls-full``: CLS on the full view of the instance under the same condition (same rigid
  map and noise level);
* ``cls-look-again``: ``cls``, and when its fit is flagged (ambiguous or suspect) or leaves
  its grasps in doubt (``core.perception.next_view.grasp_doubt``) a second partial view
  from the view ``core.perception.next_view`` proposes (the current distance, 10–70°
  elevation, all around), both fitted as one observation with their own viewpoints;
* ``cls-refined``: ``cls``'s grasps refined on its completed mesh (the model's closed
  canonical surface through the fitted field, ``core.space.surface.warp_surface``) by
  ``core.grasping.refine``: centred on the part between the fingers, opened to its width
  plus a margin, backed off along the approach until the gripper is free (an infeasible grasp
  is tried as warped); a model without a surface makes these rows ``fit_failed``;
* ``rigid-refined``: ``rigid``'s grasps refined the same way on the canonical surface under
  the same rigid pose (no deformation): what the latent adds once both are refined.

Frames. A case's observation is ``T(x) = R (x - c) + c + t`` of the instance's own (upright)
frame. The true mesh is placed in the observation's frame by ``T``; the perturbation is a
misalignment of the sensor, not a tilt of the object, so gravity and the table stay the
world's. The trial therefore runs in the mesh's own frame (table under it, gravity -z) with
the predicted grasps mapped by ``T⁻¹``: the same physics as the mesh moved by ``T`` and
gravity turned with it. ``truth`` grasps live in that frame already and do not depend on the
view: they are tried once per instance and the outcome is repeated in every case's row.

Determinism: every fit and trial runs in a worker process with one BLAS thread
(``core.executors``), MuJoCo is deterministic, the rows are keyed by task: the same seed
gives the same ``trials.csv`` on any number of workers (timings go to ``timings.csv``).

The write-up (CSV, ``summary.md``, figure) is ``core.evaluation.grasp_report``. For a single
trial from a front end see :func:`trial_for_view`.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from shapespace.core.data.grasps import Grasp
from shapespace.core.errors import InvalidInputError
from shapespace.core.evaluation.experiments import EvalParams
from shapespace.core.evaluation.grasp_cases import (
    CONDITION_KINDS,
    DEFAULT_CONDITIONS,
    GRASP_METHODS,
    HELD_OUT_SEED,
    YCB_MUG_HANDLE,
    GraspCase,
    GraspTrialParams,
    Instance,
    folder_instances,
    grasp_pose_error,
    homogeneous_inverse,
    make_grasp_cases,
    mesh_instance,
    pose_opening,
    procedural_instances,
    quick_grasp_params,
    rigid_grasps,
    second_view,
    travel_opening,
    validate_grasp_params,
    ycb_mug_instance,
)
from shapespace.core.fit.params import ORIENTATION_PRIOR
from shapespace.core.grasping.physics import TrialParams, TrialResult, run_trial
from shapespace.core.transforms import quaternion_to_matrix

__all__ = [
    "CONDITION_KINDS", "DEFAULT_CONDITIONS", "GRASP_METHODS", "HELD_OUT_SEED", "VIEW_METHODS",
    "YCB_MUG_HANDLE", "GraspCase", "GraspTrialParams", "GraspTrialReport", "Instance",
    "Prediction", "folder_instances", "grasp_pose_error", "grasp_trial_rows",
    "homogeneous_inverse", "make_grasp_cases", "mesh_instance", "pose_opening", "predict_grasps",
    "handle_in_view", "procedural_instances", "quick_grasp_params", "refine_on_surface",
    "rigid_grasps",
    "run_grasp_trials",
    "run_info", "stands", "travel_opening", "trial_for_view", "validate_grasp_params",
    "ycb_mug_instance",
]  # fmt: skip

VIEW_METHODS = ("cls", "rigid", "cpd", "truth", "cls-refined", "rigid-refined")  # trial_for_view


# --------------------------------------------------------------------------------------------
# methods


@dataclass(frozen=True)
class Prediction:
    """A method's grasps in the observation's frame and what the report keeps of its fit."""

    grasps: tuple[Grasp, ...]
    seconds: float
    fit_quality: float | None = None
    ambiguous: bool | None = None


def _cls(model, observed: np.ndarray, fit: EvalParams,
         viewpoint: np.ndarray | None = None,
         rotation_prior: float | None = None, refined: tuple[str, ...] = (),
         ) -> tuple[Prediction | None, ...]:
    """One CLS fit (with the sensor's ``viewpoint`` ``(3,)`` when known, and
    ``rotation_prior`` instead of the fit's own when given): its warped grasps (``cls``) and
    the canonical grasps under its pose only (``rigid``); with ``refined`` naming ``"cls"``
    and/or ``"rigid"`` also those refined on the model's surface (``cls-refined``,
    ``rigid-refined``: :func:`refine_on_surface`; ``None`` for one not named: refining costs
    tens of ms, so only what is asked for is done)."""
    from shapespace.core.fit.inference import infer
    from shapespace.core.fit.params import InferenceParams
    from shapespace.core.grasping.warp import warp_poses

    t0 = time.perf_counter()
    params = fit.inference or InferenceParams()
    if viewpoint is not None:
        params = replace(params, viewpoint=tuple(float(v) for v in np.reshape(viewpoint, 3)))
    if rotation_prior is not None:
        params = replace(params, rotation_prior=rotation_prior)
    r = infer(model, observed, params)
    canonical = tuple(model.grasps or ())
    warped = tuple(warp_poses(model, r.latent, canonical, rotation=r.rotation,
                              translation=r.translation, scale=r.scale))
    seconds = time.perf_counter() - t0
    rigid = rigid_grasps(canonical, quaternion_to_matrix(np.asarray(r.rotation)),
                         r.translation, r.scale)
    q, amb = float(r.fit_quality), bool(r.ambiguous)
    out = (Prediction(warped, seconds, q, amb), Prediction(rigid, seconds, q, amb))
    if not refined:
        return out
    done: dict[str, Prediction] = {}
    for key, grasps, deformed in (("cls", warped, True), ("rigid", rigid, False)):
        if key in refined:
            t1 = time.perf_counter()
            g = refine_on_surface(model, grasps, r, deformed=deformed)
            done[key] = Prediction(g, seconds + time.perf_counter() - t1, q, amb)
    return (*out, done.get("cls"), done.get("rigid"))


def refine_on_surface(model, grasps: Sequence[Grasp], fit, deformed: bool = True,
                      ) -> tuple[Grasp, ...]:
    """``grasps`` (observation frame) refined (``core.grasping.refine``) on the model's closed
    surface placed by ``fit`` (``latent``, ``rotation``, ``translation``, ``scale``): deformed
    by its latent (the completed mesh), or with ``deformed=False`` the canonical surface under
    its rigid pose only. ``InvalidInputError`` for a model with points only."""
    from shapespace.core.grasping.refine import refine_for_fit, refine_grasps
    from shapespace.core.space.surface import surface_field

    if deformed:
        return refine_for_fit(model, grasps, fit.latent, fit.rotation, fit.translation,
                              fit.scale).grasps
    f = surface_field(model)  # InvalidInputError for a points-only model
    R = quaternion_to_matrix(np.asarray(fit.rotation, float))
    V = float(fit.scale) * f.vertices @ R.T + np.asarray(fit.translation, float)
    return refine_grasps(trimesh.Trimesh(V, f.faces, process=False), grasps).grasps


def _cls_look_again(model, inst: Instance, case: GraspCase, p: GraspTrialParams) -> Prediction:
    """``cls`` on the case's view; when flagged or its grasps in doubt (``grasp_doubt`` ≥
    ``LOOK_DOUBT``), the proposed next view's cloud too, both fitted as one observation."""
    from shapespace.core.data.sampling import silhouette_violation
    from shapespace.core.fit.confidence import assess
    from shapespace.core.fit.inference import infer
    from shapespace.core.fit.params import InferenceParams
    from shapespace.core.grasping.warp import warp_poses
    from shapespace.core.perception.camera import look_at
    from shapespace.core.perception.depth_sim import KINECT
    from shapespace.core.perception.next_view import propose_next_view

    t0 = time.perf_counter()
    params = p.fit.inference or InferenceParams()
    vp = np.asarray(case.viewpoint, dtype=float)
    r = infer(model, case.observed, replace(params, viewpoint=tuple(float(v) for v in vp)))
    flagged = r.ambiguous or assess(r, case.observed, float(model.scale)).suspect
    up = case.to_observation[:3, :3] @ np.array([0.0, 0.0, 1.0])  # the world's, seen
    def warped(r):
        return tuple(warp_poses(model, r.latent, tuple(model.grasps or ()), rotation=r.rotation,
                                translation=r.translation, scale=r.scale))

    first = warped(r)
    nv = propose_next_view(
        r, look_at(vp, np.asarray(r.completed).mean(0), up), KINECT, up=up,
        free_space=lambda c: silhouette_violation(c, case.observed, vp),
        observed=case.observed, grasps=first, always=bool(flagged))
    if nv is not None:
        cloud, eye = second_view(inst, case, nv.camera_pose[:3, 3], p)
        r = infer(model, np.vstack([case.observed, cloud]), replace(params, viewpoints=(
            tuple(vp), tuple(eye))), point_views=np.repeat([0, 1], [len(case.observed),
                                                                     len(cloud)]))
        first = warped(r)
    return Prediction(first, time.perf_counter() - t0, float(r.fit_quality), bool(r.ambiguous))


def _cpd(model, observed: np.ndarray, fit: EvalParams, canonical_m=None) -> Prediction:
    from shapespace.core.evaluation.fits import TrialContext
    from shapespace.core.evaluation.fits import fit as fit_method
    from shapespace.core.space import canonical_shape

    src = canonical_m if canonical_m is not None else canonical_shape(model)
    f = fit_method("cpd", TrialContext(model=model, canonical_m=src, params=fit), observed)
    return Prediction(tuple(f.grasps), float(f.seconds))


def predict_grasps(
    method: str, model, observed: np.ndarray, fit: EvalParams | None = None,
    viewpoint: np.ndarray | None = None,
) -> Prediction:
    """The model's grasps placed on ``observed`` ``(N, 3)`` metres by ``method`` (``cls``,
    ``rigid`` or ``cpd``), in the observation's frame; ``viewpoint`` ``(3,)``: where the
    sensor was (CLS then rules out poses that put the shape where it saw nothing)."""
    fit = fit or EvalParams()
    if method in ("cls", "rigid"):
        cls, rigid = _cls(model, observed, fit, viewpoint)
        return cls if method == "cls" else rigid
    if method in ("cls-refined", "rigid-refined"):
        base = method.removesuffix("-refined")
        _, _, cls, rigid = _cls(model, observed, fit, viewpoint, refined=(base,))
        return cls if base == "cls" else rigid
    if method == "cpd":
        return _cpd(model, observed, fit)
    raise InvalidInputError(f"method {method!r}: expected one of cls, rigid, cpd, cls-refined, "
                            "rigid-refined")


def trial_for_view(
    model,
    mesh: trimesh.Trimesh,
    observed: np.ndarray,
    grasp_name: str,
    method: str = "cls",
    *,
    to_observation: np.ndarray | None = None,
    truth: Sequence[Grasp] = (),
    params: TrialParams = TrialParams(shake=True),  # noqa: B008 - frozen
    fit: EvalParams | None = None,
    cache_dir: str | os.PathLike | None = None,
    hulls: list[trimesh.Trimesh] | None = None,
    viewpoint: np.ndarray | None = None,
) -> TrialResult:
    """One trial, as a front end asks for it: fit ``model`` to ``observed`` ``(N, 3)`` with
    ``method`` (``cls``, ``rigid``, ``cpd``; ``truth`` tries the grasp of that name in
    ``truth``, given in ``mesh``'s frame), and try its grasp ``grasp_name`` on ``mesh``.

    ``to_observation`` ``(4, 4)``: the rigid map of ``mesh``'s frame into the observation's
    (default identity: a view simulated from ``mesh`` itself). The trial and its recorded
    trajectory are in ``mesh``'s frame (table under the mesh, gravity -z). Raises
    ``InvalidInputError`` for a bad mesh, cloud or matrix, an unknown method, or a grasp the
    model (or ``truth``) does not have. The grasps themselves: :func:`predict_grasps`
    (``viewpoint`` ``(3,)``: the sensor's position in the observation's frame, for CLS).
    """
    if method not in VIEW_METHODS:
        raise InvalidInputError(f"method {method!r}: expected one of {VIEW_METHODS}")
    T = np.eye(4) if to_observation is None else np.asarray(to_observation, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not np.allclose(
            T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6) or not np.allclose(
            T[3], [0, 0, 0, 1]) or np.linalg.det(T[:3, :3]) < 0:
        raise InvalidInputError("to_observation must be a rigid 4x4 matrix")
    if method == "truth":
        found = [g for g in truth if g.name == grasp_name]
        if not found:
            raise InvalidInputError(f"no ground-truth grasp {grasp_name!r}")
        return run_trial(mesh, found[0], params, cache_dir=cache_dir, hulls=hulls)
    if grasp_name not in {g.name for g in (model.grasps or ())}:
        raise InvalidInputError(f"model {model.name!r} has no grasp {grasp_name!r}")
    pred = predict_grasps(method, model, observed, fit, viewpoint)
    inv = homogeneous_inverse(T)
    (g,) = [g for g in rigid_grasps(pred.grasps, inv[:3, :3], inv[:3, 3]) if g.name == grasp_name]
    return run_trial(mesh, g, params, cache_dir=cache_dir, hulls=hulls)


# --------------------------------------------------------------------------------------------
# the run (tasks run in worker processes: module-level functions)


@dataclass(frozen=True)
class _Shared:
    model: Any
    canonical_m: np.ndarray
    params: GraspTrialParams


def _outcome(mesh, grasp: Grasp, trial: TrialParams, hulls) -> dict[str, Any]:
    try:
        r = run_trial(mesh, grasp, trial, hulls=hulls)
    except InvalidInputError as exc:
        return {"success": 0, "cause": "error", "detail": str(exc)[:200]}
    return {"success": int(r.success), "cause": r.cause, "detail": r.detail,
            "lifted": r.lifted, "grip_opening": r.grip_opening, "sim_seconds": r.seconds}


def _hulls_task(mesh: trimesh.Trimesh, cache_dir: str | None) -> list[trimesh.Trimesh]:
    from shapespace.core.grasping.physics import collision_hulls

    return collision_hulls(mesh, cache_dir)


STAND_DEGREES = 10.0  # an object left alone that tilts more than this does not stand


def stands(mesh: trimesh.Trimesh, trial: TrialParams, hulls=None,
           cache_dir: str | os.PathLike | None = None) -> tuple[bool, float]:
    """Whether ``mesh`` stands on the table by itself, and its largest tilt (degrees) in a
    trial whose hand stays 0.5 m above it (a top-heavy object falls over on its own: the
    hand then "pushes" it without touching it, which is no test of a grasp)."""
    from shapespace.core.data.categories.geometry import approach_grasp

    top = np.asarray(mesh.bounds[1], dtype=float)
    far = approach_grasp("far", np.array([0.0, 0.0, top[2] + 0.5]), np.array([0.0, 0.0, -1.0]),
                         np.array([1.0, 0.0, 0.0]), 0.01)
    # left alone for the settling phase (1.5 s: a top-heavy drill is down in 0.7 s); only
    # the settling is watched for a push, so the fall is not cut short
    r = run_trial(mesh, far, replace(trial, shake=False, hold_time=0.0, settle_time=1.5),
                  hulls=hulls, cache_dir=cache_dir)
    w = np.clip(np.abs(r.object_quat[:, 0]), 0.0, 1.0)
    tilt = float(np.degrees(2.0 * np.arccos(w)).max())
    return tilt <= STAND_DEGREES, tilt


def _stand_task(shared: _Shared, inst: Instance, hulls) -> tuple[bool, float]:
    return stands(inst.mesh, shared.params.trial, hulls)


def _truth_task(shared: _Shared, inst: Instance, hulls) -> dict[str, dict[str, Any]]:
    return {g.name: _outcome(inst.mesh, g, shared.params.trial, hulls) for g in inst.grasps}


def _case_task(shared: _Shared, inst: Instance, hulls, case: GraspCase) -> list[dict[str, Any]]:
    """Every method but ``truth`` on one case: rows (one per method and model grasp)."""
    p, model = shared.params, shared.model
    preds: dict[str, Prediction | str] = {}
    wanted = set(p.methods) - {"truth"}
    refined = tuple(m.removesuffix("-refined") for m in ("cls-refined", "rigid-refined")
                    if m in wanted)
    for key, run in (("cls", lambda: _cls(model, case.observed, p.fit, case.viewpoint,
                                          refined=refined)),
                     ("cls-prior", lambda: _cls(model, case.observed, p.fit, case.viewpoint,
                                                ORIENTATION_PRIOR)),
                     ("cls-full", lambda: _cls(model, case.full, p.fit)),
                     ("cls-look-again", lambda: (_cls_look_again(model, inst, case, p),)),
                     ("cpd", lambda: _cpd(model, case.observed, p.fit, shared.canonical_m))):
        names = {"cls": ("cls", "rigid", "cls-refined", "rigid-refined")}.get(key, (key,))
        if not wanted & set(names):
            continue
        try:
            out = run()
        except Exception as exc:  # noqa: BLE001 - one failed fit must not lose the run
            for n in names:
                preds[n] = f"{type(exc).__name__}: {exc}"[:200]
            continue
        if key == "cls":
            preds["cls"], preds["rigid"] = out[:2]
            for n, pred in zip(("cls-refined", "rigid-refined"), out[2:], strict=False):
                if pred is not None:
                    preds[n] = pred
        else:
            preds[key] = out if key == "cpd" else out[0]
    truth = {g.name: g for g in inst.grasps}
    seen = handle_in_view(case, truth.get("handle"))
    rows = []
    for method in (m for m in p.methods if m != "truth"):
        pred = preds[method]
        for g in model.grasps or ():
            row: dict[str, Any] = {"method": method, "grasp": g.name, "handle_in_view": seen}
            if isinstance(pred, str):
                row.update(success=0, cause="fit_failed", detail=pred)
                rows.append(row)
                continue
            (obs_g,) = [x for x in pred.grasps if x.name == g.name]
            (mesh_g,) = case.to_mesh([obs_g])
            row.update(_outcome(inst.mesh, mesh_g, p.trial, hulls))
            row.update(fit_seconds=pred.seconds, fit_quality=pred.fit_quality,
                       ambiguous=None if pred.ambiguous is None else int(pred.ambiguous))
            row["travel_opening_mm"] = 1000.0 * travel_opening(mesh_g)
            if g.name in truth:
                mm, deg = grasp_pose_error(mesh_g, truth[g.name])
                row.update(position_mm=mm, orientation_deg=deg,
                           truth_width_mm=1000.0 * pose_opening(truth[g.name].poses[-1]))
            rows.append(row)
    return rows


HANDLE_VIEW_RADIUS = 0.015  # m around the true handle grasp's point
HANDLE_VIEW_POINTS = 5


def handle_in_view(case: GraspCase, handle: Grasp | None) -> int | None:
    """1 when the case's partial view shows the handle (at least ``HANDLE_VIEW_POINTS``
    observed points within ``HANDLE_VIEW_RADIUS`` of the true handle grasp's point, which
    lies on the handle's centreline), 0 when not, ``None`` without a true handle grasp."""
    if handle is None:
        return None
    p = np.asarray(handle.poses[-1].position, float)
    T = case.to_observation
    q = T[:3, :3] @ p + T[:3, 3]
    near = np.linalg.norm(np.asarray(case.observed, float) - q, axis=1) < HANDLE_VIEW_RADIUS
    return int(np.count_nonzero(near) >= HANDLE_VIEW_POINTS)


@dataclass(frozen=True)
class GraspTrialReport:
    """What :func:`run_grasp_trials` wrote: the rows and the files."""

    rows: tuple[dict[str, Any], ...]
    csv_path: Path
    summary_path: Path
    figure_path: Path
    seconds: float


def _executor(scheduler: str | None, workers: int):
    """``core.executors.make_executor``, but local workers are *spawned*: forking a process
    that already ran threaded code (BLAS pools, MuJoCo, a test runner) can deadlock the child
    on an inherited lock (seen here: a forked worker hung on a futex under pytest)."""
    from shapespace.core.executors import make_executor, resolve_scheduler, single_threaded_blas

    if resolve_scheduler(scheduler) is not None:
        return make_executor(scheduler, workers)
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    return ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                               initializer=single_threaded_blas)


def grasp_trial_rows(
    model, instances: Sequence[Instance], params: GraspTrialParams
) -> list[dict[str, Any]]:
    """Every trial of the run as rows (see ``core.evaluation.grasp_report.CSV_COLUMNS``), in a
    fixed order: instance, view, condition, method, grasp."""
    from shapespace.core.executors import run_keyed
    from shapespace.core.space import canonical_shape

    validate_grasp_params(params)
    if not instances:
        raise InvalidInputError("no instances")
    if not tuple(model.grasps or ()):
        raise InvalidInputError(f"model {model.name!r} has no grasps to try")
    names = [i.name for i in instances]
    if len(set(names)) != len(names):
        raise InvalidInputError("instance names must be distinct")
    cases = make_grasp_cases(instances, params)
    shared = _Shared(model, canonical_shape(model), params)
    n = params.workers or os.cpu_count() or 1
    executor = _executor(params.scheduler, max(1, min(n, len(cases))))
    try:
        hulls = run_keyed(_hulls_task, {i: (inst.mesh, params.cache_dir)
                                        for i, inst in enumerate(instances)},
                          executor=executor, desc="hulls", unit="mesh",
                          progress=params.progress)
        standing = run_keyed(_stand_task, {i: (inst, hulls[i]) for i, inst in
                                           enumerate(instances)},
                             executor=executor, shared=shared, desc="stand", unit="mesh",
                             progress=params.progress)
        truth = (run_keyed(_truth_task, {i: (inst, hulls[i]) for i, inst in enumerate(instances)},
                           executor=executor, shared=shared, desc="truth", unit="mesh",
                           progress=params.progress)
                 if "truth" in params.methods else {})
        done = run_keyed(_case_task, {k: (instances[c.instance], hulls[c.instance], c)
                                      for k, c in enumerate(cases)},
                         executor=executor, shared=shared, desc="trials", unit="view",
                         progress=params.progress)
    finally:
        executor.shutdown(wait=True, cancel_futures=True)
    rows = []
    for k, c in enumerate(cases):
        inst = instances[c.instance]
        key = {"model": model.name, "instance": inst.name, "view": c.view,
               "perturbation": c.perturbation, "level": c.level,
               "stands": int(standing[c.instance][0])}
        by_method: dict[str, list[dict[str, Any]]] = {}
        for r in done[k]:
            by_method.setdefault(r["method"], []).append(r)
        if "truth" in params.methods:
            seen = done[k][0].get("handle_in_view") if done[k] else None
            by_method["truth"] = [{"method": "truth", "grasp": g, "handle_in_view": seen, **o}
                                  for g, o in truth[c.instance].items()]
        for m in params.methods:
            rows += [{**key, **r} for r in by_method.get(m, [])]
    return rows


def run_grasp_trials(
    model,
    instances: Sequence[Instance],
    params: GraspTrialParams = GraspTrialParams(),  # noqa: B008 - frozen
    out_dir: str | os.PathLike = "reports/trials",
) -> GraspTrialReport:
    """Run the experiment and write ``trials.csv``, ``timings.csv``, ``run.json``,
    ``summary.md`` and ``success.png`` into ``out_dir``."""
    from shapespace.core.data.io import atomic_write_text
    from shapespace.core.evaluation import grasp_report as rep

    t0 = time.perf_counter()
    rows = grasp_trial_rows(model, instances, params)
    seconds = time.perf_counter() - t0
    out = Path(out_dir)
    csv_path = atomic_write_text(out / "trials.csv", rep.rows_to_csv(rows))
    atomic_write_text(out / "timings.csv", rep.rows_to_csv(rows, rep.TIMING_COLUMNS))
    info = run_info(model, instances, params, seconds)
    atomic_write_text(out / "run.json", json.dumps(info, indent=1) + "\n")
    summary, figure = rep.write_report(rows, info, out)
    return GraspTrialReport(tuple(rows), Path(csv_path), summary, figure, seconds)


def run_info(model, instances: Sequence[Instance], params: GraspTrialParams,
             seconds: float) -> dict[str, Any]:
    """What the report says about the run (JSON-ready)."""
    trial = {f: getattr(params.trial, f) for f in params.trial.__dataclass_fields__}
    fit = replace(params.fit, inference=None)
    return {
        "models": [model.name],
        "instances": {i.name: i.source for i in instances},
        "methods": list(params.methods),
        "partial_views": params.partial_views,
        "conditions": [list(c) for c in params.conditions],
        "max_points": params.max_points,
        "seed": params.seed,
        "workers": params.workers or os.cpu_count() or 1,
        "scheduler": params.scheduler,
        "seconds": seconds,
        "trial": trial,
        "cpd": {k: getattr(fit, k) for k in ("cpd_beta", "cpd_lam", "cpd_w",
                                             "cpd_max_iterations", "cpd_method")},
        "inference": repr(params.fit.inference) if params.fit.inference else "defaults",
    }

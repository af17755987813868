"""Grasps that hold (issue 15): transferred grasps executed in MuJoCo on held-out instances.

For every held-out instance (procedural mugs / drills at a seed never trained on, real scans
with annotated grasps) and every single partial view of it under the paper's noise and
misalignment (``core.experiments``' perturbations, one random stream per (instance, view,
condition)), each method predicts the model's grasps in the observation's frame, and every
grasp is tried on the **true** mesh (``core.physics.run_trial``). Methods, on the same views:

* ``cls``: CLS (``core.inference.infer``) on the partial view, grasps warped through the
  fitted latent and pose (``core.grasps.warp_poses``): the product;
* ``truth``: the instance's ground-truth grasps: the upper bound the gripper model allows;
* ``rigid``: the canonical grasps moved by the same CLS fit's rigid pose only (``s R x + t``,
  no deformation): what the latent adds;
* ``cpd``: plain non-rigid CPD of the canonical shape onto the view, grasps through its
  displacement field (``core.trials.fit("cpd")``): the paper's baseline;
* ``cls-full``: CLS on the full view of the instance under the same condition (same rigid
  map and noise level).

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

The write-up (CSV, ``summary.md``, figure) is ``core.grasp_trials_report``. For a single
trial from a front end see :func:`trial_for_view`.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from shapespace.core.errors import InvalidInputError
from shapespace.core.experiments import PI, EvalParams, apply_perturbation, make_perturbation
from shapespace.core.grasps import Grasp, Pose
from shapespace.core.physics import TrialParams, TrialResult, run_trial
from shapespace.core.transforms import matrix_to_quaternion, quaternion_to_matrix

GRASP_METHODS = ("cls", "truth", "rigid", "cpd", "cls-full")
VIEW_METHODS = ("cls", "rigid", "cpd", "truth")  # what trial_for_view accepts
CONDITION_KINDS = ("none", "noise", "translation", "rotation", "occlusion", "yaw")
DEFAULT_CONDITIONS = (("none", 0.0), ("noise", 0.004), ("translation", 0.03),
                      ("rotation", PI / 8))
HELD_OUT_SEED = 1000  # scripts/build_models.py: shipped models trained on seed 0

# The YCB mug scan (mug_025.ply) has no annotated grasps; its handle grasp is annotated here
# by hand from the scan's geometry (the same one tests/test_physics.py lifts): the handle
# points to +x, its tube's centreline at x = 0.066 m, y = -0.0032 m, 13.5 mm wide along y;
# grasped at mid height (z = 0.045 m) from outside (+x), fingers closing along y.
YCB_MUG_HANDLE = dict(position=(0.066, -0.0032, 0.045), approach=(-1.0, 0.0, 0.0),
                      closing=(0.0, 1.0, 0.0), width=0.0135)


# --------------------------------------------------------------------------------------------
# instances


@dataclass(frozen=True)
class Instance:
    """A held-out object: its true ``mesh`` (metres, upright, own frame), its ground-truth
    ``grasps`` in that frame and where it comes from (``source``, for the report)."""

    name: str
    mesh: trimesh.Trimesh
    grasps: tuple[Grasp, ...]
    source: str


def procedural_instances(
    category: str, count: int, seed: int = HELD_OUT_SEED, start: int = 1
) -> tuple[Instance, ...]:
    """Instances ``start .. start + count - 1`` of ``category`` at ``seed`` (in memory, the
    same meshes ``core.categories.generate`` writes). Index 0 is the canonical shape, in
    every training set: ``InvalidInputError`` for ``start < 1``."""
    from shapespace.core.categories import get_category, instance_params

    module = get_category(category)
    if not isinstance(count, int) or not 1 <= count <= 999 or not 1 <= start <= 1000 - count:
        raise InvalidInputError("count >= 1 and start >= 1 (index 0 is the canonical shape) "
                                "with start + count <= 1000")
    out = []
    for i in range(start, start + count):
        p = instance_params(category, i, seed)
        out.append(Instance(f"{category}_{i:03d}", module.make_mesh(p),
                            tuple(module.ground_truth_grasps(p)),
                            f"core.categories {category} seed {seed} index {i}"))
    return tuple(out)


def ycb_mug_instance(path: str | os.PathLike) -> Instance:
    """The YCB mug scan at ``path`` with its hand-annotated handle grasp
    (:data:`YCB_MUG_HANDLE`)."""
    from shapespace.core.categories._geometry import approach_grasp
    from shapespace.core.io import load_mesh

    a = YCB_MUG_HANDLE
    g = approach_grasp("handle", np.array(a["position"]), np.array(a["approach"]),
                       np.array(a["closing"]), float(a["width"]))
    return Instance("ycb_mug", load_mesh(path), (g,),
                    f"YCB scan {Path(path).name}, handle grasp annotated by hand")


def folder_instances(folder: str | os.PathLike) -> tuple[Instance, ...]:
    """The meshes of ``folder`` with their ``<name>.grasps.json``; canonical instances
    (``"index": 0`` in ``<name>.params.json``) are left out."""
    from shapespace.core.experiments import ground_truth_grasps, held_out, mesh_files_in
    from shapespace.core.io import load_mesh

    kept, _ = held_out(mesh_files_in(folder))
    if not kept:
        raise InvalidInputError(f"{folder}: no held-out meshes (only canonical instances)")
    return tuple(Instance(p.stem, load_mesh(p), ground_truth_grasps(p), f"file {p.name}")
                 for p in kept)


# --------------------------------------------------------------------------------------------
# parameters


@dataclass(frozen=True)
class GraspTrialParams:
    """What :func:`run_grasp_trials` runs.

    ``partial_views``: the first k of ``core.sampling.view_directions(6)`` (side and high
    views, never from below). ``conditions``: ``(kind, level)`` pairs of
    ``core.experiments.make_perturbation`` (noise σ and translation in metres, rotations in
    radians). ``fit``: the CPD settings and ``inference`` (CLS) parameters of the
    evaluation; ``trial``: the physics. ``max_points``: every observation is voxel-
    downsampled to about this many points; ``full_points``: the full view's samples.
    ``workers``/``scheduler``: ``core.executors.make_executor``. ``cache_dir``: the hull
    cache (``None``: ``core.physics.default_cache_dir()``).
    """

    methods: tuple[str, ...] = GRASP_METHODS
    partial_views: int = 6
    conditions: tuple[tuple[str, float], ...] = DEFAULT_CONDITIONS
    max_points: int = 1000
    full_points: int = 2000
    fit: EvalParams = field(default_factory=EvalParams)
    trial: TrialParams = field(default_factory=lambda: TrialParams(shake=True))
    seed: int = 0
    workers: int | None = None
    scheduler: str | None = None
    cache_dir: str | None = None
    progress: bool = True


def quick_grasp_params(**overrides: Any) -> GraspTrialParams:
    """A small run for tests and ``--quick``: 2 partial views, clean and one noise level."""
    base: dict[str, Any] = dict(partial_views=2, conditions=(("none", 0.0), ("noise", 0.004)),
                                max_points=600, full_points=1000)
    base.update(overrides)
    return GraspTrialParams(**base)


def validate_grasp_params(p: GraspTrialParams) -> None:
    """``InvalidInputError`` for parameters :func:`run_grasp_trials` cannot run."""
    if not isinstance(p, GraspTrialParams):
        raise InvalidInputError("params must be a GraspTrialParams")
    bad = [m for m in p.methods if m not in GRASP_METHODS]
    if bad or not p.methods or len(set(p.methods)) != len(p.methods):
        raise InvalidInputError(f"methods: distinct names among {GRASP_METHODS} (got {bad})")
    if not isinstance(p.partial_views, int) or not 1 <= p.partial_views <= 6:
        raise InvalidInputError("partial_views must be an integer in 1..6")
    if not p.conditions or len(set(p.conditions)) != len(p.conditions):
        raise InvalidInputError("conditions: at least one, none repeated")
    for kind, level in p.conditions:
        if kind not in CONDITION_KINDS:
            raise InvalidInputError(f"condition {kind!r}: expected one of {CONDITION_KINDS}")
        if not isinstance(level, (int, float)) or not math.isfinite(level):
            raise InvalidInputError(f"condition {kind}: level must be a finite number")
        make_perturbation(kind, level, np.random.default_rng(0))  # its own range checks
    if p.max_points < 10 or p.full_points < 10:
        raise InvalidInputError("max_points and full_points must be >= 10")
    if p.workers is not None and p.workers < 1:
        raise InvalidInputError("workers must be >= 1")
    if not isinstance(p.trial, TrialParams) or not isinstance(p.fit, EvalParams):
        raise InvalidInputError("trial must be a TrialParams and fit an EvalParams")


# --------------------------------------------------------------------------------------------
# frames


def rigid_grasps(
    grasps: Sequence[Grasp], rotation: np.ndarray, translation: np.ndarray, scale: float = 1.0
) -> tuple[Grasp, ...]:
    """Grasps through ``x -> s R x + t`` (``rotation`` ``(3, 3)``, ``translation`` ``(3,)``):
    frames ``R F``, ``opening``/``width`` parameters times ``s``."""
    R = np.asarray(rotation, dtype=float).reshape(3, 3)
    t = np.asarray(translation, dtype=float).reshape(3)
    s = float(scale)
    out = []
    for g in grasps:
        poses = []
        for p in g.poses:
            params = {k: (v * s if ("opening" in k or "width" in k) else v)
                      for k, v in dict(p.params).items()}
            poses.append(Pose(p.name, s * R @ np.asarray(p.position, float) + t,
                              matrix_to_quaternion(R @ quaternion_to_matrix(p.quaternion)),
                              params))
        out.append(Grasp(g.name, tuple(poses)))
    return tuple(out)


def homogeneous_inverse(T: np.ndarray) -> np.ndarray:
    """The inverse ``(4, 4)`` of a rigid ``T`` ``(4, 4)`` (rotation part orthonormal)."""
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def grasp_pose_error(predicted: Grasp, truth: Grasp) -> tuple[float, float]:
    """Position (mm) and orientation (degrees) error of the grasp pose (each grasp's last
    pose); the angle is the smaller one under the jaw's 180° symmetry about its approach."""
    p, q = predicted.poses[-1], truth.poses[-1]
    mm = 1000.0 * float(np.linalg.norm(np.asarray(p.position) - np.asarray(q.position)))
    Fp, Fq = quaternion_to_matrix(p.quaternion), quaternion_to_matrix(q.quaternion)
    flip = np.diag([-1.0, -1.0, 1.0])  # the same jaw after half a turn about z

    def angle(A: np.ndarray) -> float:
        c = (np.trace(A.T @ Fq) - 1.0) / 2.0
        return math.degrees(math.acos(min(1.0, max(-1.0, c))))

    return mm, min(angle(Fp), angle(Fp @ flip))


# --------------------------------------------------------------------------------------------
# cases


@dataclass(frozen=True)
class GraspCase:
    """One observation: ``observed`` ``(N, 3)`` (a partial view) and ``full`` ``(K, 3)`` (the
    full view under the same condition), both ``T(x) = R (x - c) + c + t`` of the instance's
    frame; ``to_observation`` is ``T`` ``(4, 4)``."""

    instance: int  # index into the run's instances
    view: str
    perturbation: str
    level: float
    observed: np.ndarray
    full: np.ndarray
    to_observation: np.ndarray

    def to_mesh(self, grasps: Sequence[Grasp]) -> tuple[Grasp, ...]:
        """Grasps of the observation's frame in the instance's frame (``T⁻¹``)."""
        inv = homogeneous_inverse(self.to_observation)
        return rigid_grasps(grasps, inv[:3, :3], inv[:3, 3])


def make_grasp_cases(instances: Sequence[Instance], params: GraspTrialParams) -> list[GraspCase]:
    """Every case of the run, deterministic for ``params.seed``: per (instance, view,
    condition) one stream ``default_rng([seed, instance, view, condition])`` draws the
    perturbation and the partial view's noise, a second (``…, 1``) the full view's noise."""
    from shapespace.core.sampling import add_noise, full_view, partial_view, view_directions
    from shapespace.core.sampling import voxel_downsample as vd

    def cap(p: np.ndarray, n: int) -> np.ndarray:
        return vd(p, n) if len(p) > n else p

    cases = []
    for ii, inst in enumerate(instances):
        full = cap(full_view(inst.mesh, n_points=params.full_points), params.max_points)
        for vi, d in enumerate(view_directions(6)[: params.partial_views]):
            cloud = cap(partial_view(inst.mesh, d), params.max_points)
            if len(cloud) < 10:
                raise InvalidInputError(f"{inst.name}: partial view {vi} sees < 10 points")
            for ci, (kind, level) in enumerate(params.conditions):
                rng = np.random.default_rng([params.seed, ii, vi, ci])
                pert = make_perturbation(kind, level, rng)
                observed, center = apply_perturbation(cloud, pert, rng)
                noisy = add_noise(full, pert.sigma, np.random.default_rng([params.seed, ii, vi,
                                                                           ci, 1]))
                T = np.eye(4)
                T[:3, :3] = pert.rotation
                T[:3, 3] = center - pert.rotation @ center + pert.translation
                cases.append(GraspCase(ii, f"partial_{vi}", kind, float(level), observed,
                                       pert.rigid(noisy, center), T))
    return cases


# --------------------------------------------------------------------------------------------
# methods


@dataclass(frozen=True)
class Prediction:
    """A method's grasps in the observation's frame and what the report keeps of its fit."""

    grasps: tuple[Grasp, ...]
    seconds: float
    fit_quality: float | None = None
    ambiguous: bool | None = None


def _cls(model, observed: np.ndarray, fit: EvalParams) -> tuple[Prediction, Prediction]:
    """One CLS fit: its warped grasps (``cls``) and the canonical grasps under its pose only
    (``rigid``)."""
    from shapespace.core.grasps import warp_poses
    from shapespace.core.inference import infer
    from shapespace.core.inference_params import InferenceParams

    t0 = time.perf_counter()
    r = infer(model, observed, fit.inference or InferenceParams())
    canonical = tuple(model.grasps or ())
    warped = tuple(warp_poses(model, r.latent, canonical, rotation=r.rotation,
                              translation=r.translation, scale=r.scale))
    seconds = time.perf_counter() - t0
    rigid = rigid_grasps(canonical, quaternion_to_matrix(np.asarray(r.rotation)),
                         r.translation, r.scale)
    q, amb = float(r.fit_quality), bool(r.ambiguous)
    return Prediction(warped, seconds, q, amb), Prediction(rigid, seconds, q, amb)


def _cpd(model, observed: np.ndarray, fit: EvalParams, canonical_m=None) -> Prediction:
    from shapespace.core.shape_space import canonical_shape
    from shapespace.core.trials import TrialContext
    from shapespace.core.trials import fit as fit_method

    src = canonical_m if canonical_m is not None else canonical_shape(model)
    f = fit_method("cpd", TrialContext(model=model, canonical_m=src, params=fit), observed)
    return Prediction(tuple(f.grasps), float(f.seconds))


def predict_grasps(
    method: str, model, observed: np.ndarray, fit: EvalParams | None = None
) -> Prediction:
    """The model's grasps placed on ``observed`` ``(N, 3)`` metres by ``method`` (``cls``,
    ``rigid`` or ``cpd``), in the observation's frame."""
    fit = fit or EvalParams()
    if method in ("cls", "rigid"):
        cls, rigid = _cls(model, observed, fit)
        return cls if method == "cls" else rigid
    if method == "cpd":
        return _cpd(model, observed, fit)
    raise InvalidInputError(f"method {method!r}: expected one of cls, rigid, cpd")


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
) -> TrialResult:
    """One trial, as a front end asks for it: fit ``model`` to ``observed`` ``(N, 3)`` with
    ``method`` (``cls``, ``rigid``, ``cpd``; ``truth`` tries the grasp of that name in
    ``truth``, given in ``mesh``'s frame), and try its grasp ``grasp_name`` on ``mesh``.

    ``to_observation`` ``(4, 4)``: the rigid map of ``mesh``'s frame into the observation's
    (default identity: a view simulated from ``mesh`` itself). The trial and its recorded
    trajectory are in ``mesh``'s frame (table under the mesh, gravity -z). Raises
    ``InvalidInputError`` (bad mesh, unknown grasp or method) or ``NotFoundError``-free
    ``InvalidInputError`` for a grasp the model does not have.
    """
    if method not in VIEW_METHODS:
        raise InvalidInputError(f"method {method!r}: expected one of {VIEW_METHODS}")
    T = np.eye(4) if to_observation is None else np.asarray(to_observation, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not np.allclose(
            T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6) or not np.allclose(
            T[3], [0, 0, 0, 1]):
        raise InvalidInputError("to_observation must be a rigid 4x4 matrix")
    if method == "truth":
        found = [g for g in truth if g.name == grasp_name]
        if not found:
            raise InvalidInputError(f"no ground-truth grasp {grasp_name!r}")
        return run_trial(mesh, found[0], params, cache_dir=cache_dir, hulls=hulls)
    if grasp_name not in {g.name for g in (model.grasps or ())}:
        raise InvalidInputError(f"model {model.name!r} has no grasp {grasp_name!r}")
    pred = predict_grasps(method, model, observed, fit)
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
    from shapespace.core.physics import collision_hulls

    return collision_hulls(mesh, cache_dir)


def _truth_task(shared: _Shared, inst: Instance, hulls) -> dict[str, dict[str, Any]]:
    return {g.name: _outcome(inst.mesh, g, shared.params.trial, hulls) for g in inst.grasps}


def _case_task(shared: _Shared, inst: Instance, hulls, case: GraspCase) -> list[dict[str, Any]]:
    """Every method but ``truth`` on one case: rows (one per method and model grasp)."""
    p, model = shared.params, shared.model
    preds: dict[str, Prediction | str] = {}
    wanted = set(p.methods) - {"truth"}
    for key, run in (("cls", lambda: _cls(model, case.observed, p.fit)),
                     ("cls-full", lambda: _cls(model, case.full, p.fit)),
                     ("cpd", lambda: _cpd(model, case.observed, p.fit, shared.canonical_m))):
        names = {"cls": ("cls", "rigid"), "cls-full": ("cls-full",), "cpd": ("cpd",)}[key]
        if not wanted & set(names):
            continue
        try:
            out = run()
        except Exception as exc:  # noqa: BLE001 - one failed fit must not lose the run
            for n in names:
                preds[n] = f"{type(exc).__name__}: {exc}"[:200]
            continue
        if key == "cls":
            preds["cls"], preds["rigid"] = out
        else:
            preds[key] = out[0] if key == "cls-full" else out
    truth = {g.name: g for g in inst.grasps}
    rows = []
    for method in (m for m in p.methods if m != "truth"):
        pred = preds[method]
        for g in model.grasps or ():
            row: dict[str, Any] = {"method": method, "grasp": g.name}
            if isinstance(pred, str):
                row.update(success=0, cause="fit_failed", detail=pred)
                rows.append(row)
                continue
            (obs_g,) = [x for x in pred.grasps if x.name == g.name]
            (mesh_g,) = case.to_mesh([obs_g])
            row.update(_outcome(inst.mesh, mesh_g, p.trial, hulls))
            row.update(fit_seconds=pred.seconds, fit_quality=pred.fit_quality,
                       ambiguous=None if pred.ambiguous is None else int(pred.ambiguous))
            if g.name in truth:
                mm, deg = grasp_pose_error(mesh_g, truth[g.name])
                row.update(position_mm=mm, orientation_deg=deg)
            rows.append(row)
    return rows


@dataclass(frozen=True)
class GraspTrialReport:
    """What :func:`run_grasp_trials` wrote: the rows and the files."""

    rows: tuple[dict[str, Any], ...]
    csv_path: Path
    summary_path: Path
    figure_path: Path
    seconds: float


def grasp_trial_rows(
    model, instances: Sequence[Instance], params: GraspTrialParams
) -> list[dict[str, Any]]:
    """Every trial of the run as rows (see ``core.grasp_trials_report.CSV_COLUMNS``), in a
    fixed order: instance, view, condition, method, grasp."""
    from shapespace.core.executors import make_executor, run_keyed
    from shapespace.core.shape_space import canonical_shape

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
    executor = make_executor(params.scheduler, max(1, min(n, len(cases))))
    try:
        hulls = run_keyed(_hulls_task, {i: (inst.mesh, params.cache_dir)
                                        for i, inst in enumerate(instances)},
                          executor=executor, desc="hulls", unit="mesh",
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
               "perturbation": c.perturbation, "level": c.level}
        by_method: dict[str, list[dict[str, Any]]] = {}
        for r in done[k]:
            by_method.setdefault(r["method"], []).append(r)
        if "truth" in params.methods:
            by_method["truth"] = [{"method": "truth", "grasp": g, **o}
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
    from shapespace.core import grasp_trials_report as rep
    from shapespace.core.io import atomic_write_text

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

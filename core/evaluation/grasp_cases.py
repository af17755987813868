"""What the grasp trials (``core.evaluation.grasp_trials``) observe: held-out instances, parameters,
cases.

* instances: procedural ones of a category at the held-out seed (never trained on), the YCB
  mug scan with its hand-annotated handle grasp, real meshes with their grasp files, or the
  meshes of a folder;
* :class:`GraspTrialParams`: views, conditions, fit and physics settings of a run;
* frames: rigid maps of grasps (``x -> s R x + t``), their inverse, grasp-pose errors;
* :class:`GraspCase`: one partial view of an instance (and its full view) under one condition
  of ``core.evaluation.experiments``' perturbations, with the rigid map ``T`` of the instance's
  frame into the observation's.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from shapespace.core.data.grasps import Grasp, Pose
from shapespace.core.errors import InvalidInputError
from shapespace.core.evaluation.experiments import (
    PI,
    EvalParams,
    apply_perturbation,
    make_perturbation,
)
from shapespace.core.grasping.physics import TrialParams
from shapespace.core.transforms import matrix_to_quaternion, quaternion_to_matrix

GRASP_METHODS = ("cls", "cls-prior", "truth", "rigid", "cpd", "cls-full", "cls-look-again",
                 "cls-refined", "rigid-refined")
CONDITION_KINDS = ("none", "noise", "translation", "rotation", "occlusion", "yaw")
DEFAULT_CONDITIONS = (("none", 0.0), ("noise", 0.004), ("translation", 0.03),
                      ("rotation", PI / 8))
HELD_OUT_SEED = 1000  # scripts/build_models.py: shipped models trained on seed 0

# The YCB mug scan (mug_025.ply) has no annotated grasps; its handle grasp is annotated here
# by hand from the scan's geometry (the same one tests/core/grasping/test_physics.py lifts):
# the handle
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
    same meshes ``core.data.categories.generate`` writes). Index 0 is the canonical shape, in
    every training set: ``InvalidInputError`` for ``start < 1``."""
    from shapespace.core.data.categories import get_category, instance_params

    module = get_category(category)
    if not isinstance(count, int) or not 1 <= count <= 999 or not 1 <= start <= 1000 - count:
        raise InvalidInputError("count >= 1 and start >= 1 (index 0 is the canonical shape) "
                                "with start + count <= 1000")
    out = []
    for i in range(start, start + count):
        p = instance_params(category, i, seed)
        out.append(Instance(f"{category}_{i:03d}", module.make_mesh(p),
                            tuple(module.ground_truth_grasps(p)),
                            f"core.data.categories {category} seed {seed} index {i}"))
    return tuple(out)


def ycb_mug_instance(path: str | os.PathLike) -> Instance:
    """The YCB mug scan at ``path`` with its hand-annotated handle grasp
    (:data:`YCB_MUG_HANDLE`)."""
    from shapespace.core.data.categories.geometry import approach_grasp
    from shapespace.core.data.io import load_mesh

    a = YCB_MUG_HANDLE
    g = approach_grasp("handle", np.array(a["position"]), np.array(a["approach"]),
                       np.array(a["closing"]), float(a["width"]))
    return _solid(Instance("ycb_mug", load_mesh(path), (g,),
                           f"YCB scan {Path(path).name}, handle grasp annotated by hand"))


def mesh_instance(path: str | os.PathLike) -> Instance:
    """One real-world mesh at ``path`` (in the category's canonical frame) with its
    ``<name>.grasps.json`` beside it (e.g. the scans ``scripts/extract_real_mugs.py`` writes,
    grasps annotated from the geometry by ``core.evaluation.real_mugs``), made solid like the
    others; ``InvalidInputError`` when it has no grasp file."""
    from shapespace.core.evaluation.experiments import ground_truth_grasps

    p = Path(path)
    if not p.is_file():
        raise InvalidInputError(f"real mesh {str(p)!r}: no such file")
    grasps = ground_truth_grasps(p)
    if not grasps:
        raise InvalidInputError(f"{p.name}: no {p.stem}.grasps.json beside it")
    return _file_instance(p, f"real mesh {p.name}", grasps)


def folder_instances(folder: str | os.PathLike) -> tuple[Instance, ...]:
    """The meshes of ``folder`` with their ``<name>.grasps.json``; canonical instances
    (``"index": 0`` in ``<name>.params.json``) are left out."""
    from shapespace.core.evaluation.experiments import held_out, mesh_files_in

    kept, _ = held_out(mesh_files_in(folder))
    if not kept:
        raise InvalidInputError(f"{folder}: no held-out meshes (only canonical instances)")
    return tuple(_file_instance(p, f"file {p.name}") for p in kept)


def _file_instance(p: Path, source: str, grasps: tuple[Grasp, ...] | None = None) -> Instance:
    """The mesh file ``p`` as a solid instance named by its stem, with ``grasps`` (``None``:
    its ``<name>.grasps.json``, read after the mesh)."""
    from shapespace.core.data.io import load_mesh
    from shapespace.core.evaluation.experiments import ground_truth_grasps

    mesh = load_mesh(p)
    return _solid(Instance(p.stem, mesh, ground_truth_grasps(p) if grasps is None else grasps,
                           source))


def _solid(inst: Instance) -> Instance:
    """``inst`` with its mesh made one closed solid (``core.data.repair``): real-world meshes
    (open, double-walled, in parts, millimetres) are repaired, not refused; what was done goes
    into ``source``. A mesh the physics accepts as it is stays as it is (same hulls, same
    outcomes as before)."""
    from dataclasses import replace

    from shapespace.core.data.repair import repair_mesh
    from shapespace.core.errors import InvalidInputError
    from shapespace.core.grasping.physics.collision import prepare_mesh

    try:
        prepare_mesh(inst.mesh, inst.name)
        return inst
    except InvalidInputError:
        pass
    r = repair_mesh(inst.mesh, where=inst.name)
    return replace(inst, mesh=r.mesh, source=f"{inst.source} ({'; '.join(r.notes)})")


# --------------------------------------------------------------------------------------------
# parameters


@dataclass(frozen=True)
class GraspTrialParams:
    """What :func:`run_grasp_trials` runs.

    ``partial_views``: the first k of ``core.data.sampling.view_directions(6)`` (side and high
    views, never from below). ``conditions``: ``(kind, level)`` pairs of
    ``core.evaluation.experiments.make_perturbation`` (noise σ and translation in metres, rotations
    in radians). ``fit``: the CPD settings and ``inference`` (CLS) parameters of the evaluation;
    ``trial``: the physics. ``max_points``: every observation is voxel- downsampled to about this
    many points; ``full_points``: the full view's samples. ``workers``/``scheduler``:
    ``core.executors.make_executor``. ``cache_dir``: the hull cache (``None``:
    ``core.grasping.physics.default_cache_dir()``).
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


def pose_opening(pose: Pose) -> float:
    """A pose's ``opening`` parameter (m; the widest jaw where it has none)."""
    from shapespace.core.grasping.physics import MAX_OPENING

    return float(dict(pose.params).get("opening", MAX_OPENING))


def travel_opening(grasp: Grasp) -> float:
    """The narrowest ``opening`` (m) of the poses the hand travels with before the grasp
    pose (``run_trial`` adds its ``clearance``); the grasp pose's own for a one-pose grasp."""
    poses = grasp.poses[:-1] or grasp.poses
    return min(pose_opening(p) for p in poses)


# --------------------------------------------------------------------------------------------
# cases


@dataclass(frozen=True)
class GraspCase:
    """One observation: ``observed`` ``(N, 3)`` (a partial view) and ``full`` ``(K, 3)`` (the
    full view under the same condition), both ``T(x) = R (x - c) + c + t`` of the instance's
    frame; ``to_observation`` is ``T`` ``(4, 4)``; ``viewpoint`` ``(3,)`` where the partial
    view's camera was, in the observation's frame (the sensor moves with its cloud)."""

    instance: int  # index into the run's instances
    view: str
    perturbation: str
    level: float
    observed: np.ndarray
    full: np.ndarray
    to_observation: np.ndarray
    viewpoint: np.ndarray

    def to_mesh(self, grasps: Sequence[Grasp]) -> tuple[Grasp, ...]:
        """Grasps of the observation's frame in the instance's frame (``T⁻¹``)."""
        inv = homogeneous_inverse(self.to_observation)
        return rigid_grasps(grasps, inv[:3, :3], inv[:3, 3])


def make_grasp_cases(instances: Sequence[Instance], params: GraspTrialParams) -> list[GraspCase]:
    """Every case of the run, deterministic for ``params.seed``: per (instance, view,
    condition) one stream ``default_rng([seed, instance, view, condition])`` draws the
    perturbation and the partial view's noise, a second (``…, 1``) the full view's noise."""
    from shapespace.core.data.sampling import (
        add_noise,
        full_view,
        partial_view,
        view_directions,
        view_eye,
    )
    from shapespace.core.data.sampling import voxel_downsample as vd

    def cap(p: np.ndarray, n: int) -> np.ndarray:
        return vd(p, n) if len(p) > n else p

    cases = []
    for ii, inst in enumerate(instances):
        full = cap(full_view(inst.mesh, n_points=params.full_points), params.max_points)
        for vi, d in enumerate(view_directions(6)[: params.partial_views]):
            cloud = cap(partial_view(inst.mesh, d), params.max_points)
            eye = view_eye(inst.mesh, d)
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
                                       pert.rigid(noisy, center), T, T[:3, :3] @ eye + T[:3, 3]))
    return cases


def second_view(inst: Instance, case: GraspCase, eye: np.ndarray, params: GraspTrialParams,
                seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The partial view the camera gets from ``eye`` ``(3,)`` (the observation's frame),
    looking at the instance as the case's own view does (same renderer, same noise level,
    moved by the case's ``T``): ``(N, 3)`` in the observation's frame and the camera's
    actual position there ``(3,)``."""
    from shapespace.core.data.sampling import add_noise, partial_view, view_eye
    from shapespace.core.data.sampling import voxel_downsample as vd

    T = case.to_observation
    inv = homogeneous_inverse(T)
    e_mesh = inv[:3, :3] @ np.asarray(eye, dtype=float) + inv[:3, 3]
    d = e_mesh - np.asarray(inst.mesh.centroid, dtype=float)
    cloud = partial_view(inst.mesh, d)
    if len(cloud) > params.max_points:
        cloud = vd(cloud, params.max_points)
    sigma = case.level if case.perturbation == "noise" else 0.0
    cloud = add_noise(cloud, sigma, np.random.default_rng([params.seed, case.instance, seed]))
    actual = view_eye(inst.mesh, d)
    return cloud @ T[:3, :3].T + T[:3, 3], T[:3, :3] @ actual + T[:3, 3]

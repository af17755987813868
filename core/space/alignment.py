"""A folder of instances brought into one frame before learning: units, up, yaw, outliers.

Real collections come turned every way and in mixed units; ``train`` needs every instance
upright in the category's frame, in metres. ``align_instances`` takes the instance clouds
``{name: (N, 3)}`` in their files' own units and frames and finds, per instance, the
similarity ``x_aligned = s R x + t`` that puts it in the folder's common frame:

1. **units** — each cloud's length (extent along its first principal axis, rotation-free)
   against the others': each gets the unit (m, cm, mm, in) that brings it nearest one common
   metric size (``units`` fixes the unit of all, ``size`` the typical length in metres); a
   folder whose files needed different units is *mixed* and said so;
2. **up** — candidates from the resting poses of the cloud's convex hull (the faces it can
   stand on, weighted by the solid angle they subtend from the centre of mass:
   ``core.data.stable_poses``, shared with the fit) and the ± principal
   axes; the axis the cloud turns onto itself about; which way up from the closed end
   (``closed_end``: a container's floor is on its axis, its opening empty) and, less, the
   steadier side; then the folder votes: each instance takes the sign whose upright
   height/radius profile is nearest the folder's median profile (``up`` given: the same
   for all);
3. **the rest** — each instance registered rigidly to the canonical (the most typical
   instance, or a named one) by rigid CPD from ``yaw_starts`` rotations about up, each also
   upside down; the energy (RMS nearest-neighbour distance both ways, in units of the
   canonical's RMS radius) picks the start. An instance whose energy stays flat when turned
   about up is *symmetric* (a cup without a handle): its yaw is kept at 0 (only its up is
   used);
4. **outliers** — energies above median + k·MAD (and 1.5× the median) are named.

``overrides`` (per instance ``{"skip": true}``, ``{"scale": s}``, ``{"up": [x, y, z]}``,
``{"rotation": 3×3 or [w, x, y, z]}``) replace what would be estimated. The report and the
contact sheet are written by ``core.space.alignment_report``.

Why this module is long: the four steps share the same small geometry (upright rotations,
turns about up, profiles, hulls) and each is a few short functions; split apart, every
piece would import the others' private helpers.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from shapespace.core.errors import InvalidInputError
from shapespace.core.registration import rigid_cpd
from shapespace.core.space.params import TrainParams
from shapespace.core.space.registrations import reduce_cloud
from shapespace.core.transforms import quaternion_to_matrix, upright_rotation

__all__ = [
    "AlignParams",
    "Alignment",
    "MeshAlignment",
    "UNITS",
    "align_for_training",
    "align_instances",
    "check_overrides",
    "closed_end",
    "folder_warnings",
    "pose_free_canonical",
]

UNITS: dict[str, float] = {"m": 1.0, "cm": 0.01, "mm": 0.001, "in": 0.0254}
_TYPICAL_LENGTH = 0.15  # m: a hand-held object, the tie-break of an unhinted folder
_FLIP = np.diag([1.0, -1.0, -1.0])  # 180° about x: upside down
_CLEAR_AXIS = 0.8  # _turn_score below it: a body axis (mugs, cups ≤ 0.7; drills ≥ 0.9: none)


@dataclass(frozen=True)
class AlignParams:
    """How a folder is aligned.

    ``up``: the up direction of every file, their own frame (default: voted); ``units``: the
    unit of every file (``m``/``cm``/``mm``/``in``; default: guessed per file); ``size``: the
    typical length in metres (default: from the files); ``canonical``: the reference
    instance (default: the most typical); ``yaw_starts``: rigid-CPD starts about up (each also
    upside down); ``points``: points per cloud in the registrations; ``symmetry``: relative
    rise of the energy over yaw below which an instance counts as symmetric about up;
    ``outlier_k``: MADs above the median energy that make an outlier; ``symmetric_yaw``:
    what an instance symmetric about up keeps, ``"zero"`` (no turn about up) or
    ``"registered"`` (the registration's turn: arbitrary, but it lines up a scan's details).
    """

    up: tuple[float, float, float] | None = None
    units: str | None = None
    size: float | None = None
    canonical: str | None = None
    yaw_starts: int = 8
    points: int = 300
    max_iterations: int = 80
    symmetry: float = 0.20
    outlier_k: float = 3.0
    symmetric_yaw: str = "zero"


@dataclass(frozen=True, eq=False)
class MeshAlignment:
    """What was done to one instance: ``x_aligned = scale · rotation · x + translation``.

    ``rotation (3, 3)``, ``translation (3,)`` metres; ``up (3,)`` the instance's up in its own
    frame; ``yaw_deg`` the turn about up the registration chose (0 for a symmetric one);
    ``energy`` the registration's RMS nearest-neighbour distance to the canonical in units of
    its RMS radius (``nan`` for a skipped one; 0 for the canonical).
    """

    name: str
    scale: float
    unit: str
    rotation: np.ndarray
    translation: np.ndarray
    up: np.ndarray
    up_source: str
    yaw_deg: float
    energy: float
    symmetric: bool
    flipped: bool
    outlier: bool = False
    skipped: bool = False
    notes: tuple[str, ...] = ()

    def apply(self, points: np.ndarray) -> np.ndarray:
        """The aligned ``(K, 3)`` of ``points (K, 3)`` in the file's units."""
        p = np.asarray(points, dtype=np.float64)
        return self.scale * p @ self.rotation.T + self.translation

    def apply_grasps(self, grasps: Any) -> tuple:
        """``grasps`` (``core.data.grasps.Grasp``, in the file's frame and units) in the
        aligned frame: positions mapped like points, orientations turned by ``rotation``,
        length parameters (``opening``, ``width``, ...) times ``scale``."""
        from dataclasses import replace

        from shapespace.core.data.grasps import Grasp, is_length_param
        from shapespace.core.transforms import matrix_to_quaternion

        out = []
        for g in grasps:
            poses = tuple(
                replace(p, position=self.apply(np.asarray(p.position)[None])[0],
                        quaternion=matrix_to_quaternion(
                            self.rotation @ quaternion_to_matrix(p.quaternion)),
                        params={k: float(v) * self.scale if is_length_param(k) else v
                                for k, v in p.params.items()})
                for p in g.poses)
            out.append(Grasp(g.name, poses))
        return tuple(out)

    def matrix(self) -> np.ndarray:
        """The 4×4 similarity (``scale · rotation`` and ``translation``)."""
        m = np.eye(4)
        m[:3, :3] = self.scale * self.rotation
        m[:3, 3] = self.translation
        return m

    def apply_mesh(self, mesh: Any) -> Any:
        """A copy of ``mesh`` (a ``trimesh.Trimesh`` in the file's frame and units) moved into
        the aligned frame by :meth:`matrix`, like its points."""
        out = mesh.copy()
        out.apply_transform(self.matrix())
        return out


@dataclass(frozen=True, eq=False)
class Alignment:
    """A folder's alignment: one ``MeshAlignment`` per instance, sorted by name."""

    meshes: tuple[MeshAlignment, ...]
    canonical: str
    mixed_units: bool
    energy_threshold: float
    notes: tuple[str, ...] = field(default=())

    def by_name(self) -> dict[str, MeshAlignment]:
        return {m.name: m for m in self.meshes}

    def kept(self, drop_outliers: bool = False) -> list[str]:
        """Names to learn from: not skipped, and not outliers when ``drop_outliers``."""
        return [m.name for m in self.meshes
                if not m.skipped and not (drop_outliers and m.outlier)]

    def outliers(self) -> list[str]:
        return [m.name for m in self.meshes if m.outlier]


# --------------------------------------------------------------------------------------------
# small geometry


def _rot_z(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _principal_axes(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues (descending) and axes (rows) of the cloud's covariance."""
    c = points - points.mean(axis=0)
    vals, vecs = np.linalg.eigh(c.T @ c / len(c))
    order = np.argsort(vals)[::-1]
    return vals[order], vecs[:, order].T


def _length(points: np.ndarray) -> float:
    """Extent along the first principal axis (rotation-free, input units)."""
    _, axes = _principal_axes(points)
    h = points @ axes[0]
    return float(h.max() - h.min())


def resting_ups(points: np.ndarray, max_poses: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """Up directions ``(K, 3)`` of the poses the cloud can rest in, and their weights ``(K,)``.

    The stable faces of the convex hull (``core.data.stable_poses.stable_faces``, weighted by
    the solid angle each subtends from the centre of mass) with the settings of a sampled,
    thin-walled body: the centre of mass a thin shell's (the points' mean: a mug's bottom
    weighs it down), the hull's triangles grouped within 10° (a sampled foot is many nearly
    coplanar triangles), the foot the hull vertices within 2 % of the extent of the support
    plane; the first ``max_poses`` faces (seeds by solid angle) kept, weights summing to 1.
    """
    from shapespace.core.data.stable_poses import stable_faces

    p = np.asarray(points, dtype=np.float64)
    ups, shares = stable_faces(p, centre=p.mean(axis=0), tolerance_deg=10.0, contact=0.02)
    ups, shares = ups[:max_poses], shares[:max_poses]
    if not len(ups):  # nothing stands (degenerate hull): the longest principal axis
        return _principal_axes(p)[1][:1], np.ones(1)
    return ups, shares / shares.sum()


def _profile(points: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Yaw-free upright profile: a normalised 2-D histogram of (height, radius) ``(40,)``."""
    c = points - points.mean(axis=0)
    r0 = math.sqrt(float(np.mean(np.sum(c * c, axis=1)))) or 1.0
    h = c @ up / r0
    rad = np.linalg.norm(c - np.outer(c @ up, up), axis=1) / r0
    hist, _, _ = np.histogram2d(h, rad, bins=(10, 4), range=((-2.0, 2.0), (0.0, 2.0)))
    return hist.ravel() / len(points)


# --------------------------------------------------------------------------------------------
# the steps


def _guess_units(lengths: np.ndarray, units: str | None, size: float | None):
    """Per instance ``(unit names, factors)`` and the common metric length."""
    names = list(UNITS)
    factors = np.array([UNITS[u] for u in names])
    if units is not None:
        if units not in UNITS:
            raise InvalidInputError(f"units {units!r}: use one of {', '.join(UNITS)}")
        return [units] * len(lengths), np.full(len(lengths), UNITS[units]), float(
            np.median(lengths) * UNITS[units])
    metric = np.outer(lengths, factors)  # (n, U)
    if size is not None:
        candidates = [float(size)]
    else:
        candidates = [float(v) for v in metric.ravel() if 0.005 <= v <= 5.0] or [_TYPICAL_LENGTH]
    best = None
    for ref in candidates:
        dev = np.abs(np.log(metric / ref))  # (n, U)
        choice = np.argmin(dev, axis=1)
        cost = float(dev[np.arange(len(lengths)), choice].sum())
        agree = int(np.sum(dev[np.arange(len(lengths)), choice] < math.log(1.5)))
        # most files agreeing, then the smallest spread, then the more typical size
        key = (-agree, round(cost, 6), abs(math.log(ref / _TYPICAL_LENGTH)))
        if best is None or key < best[0]:
            best = (key, ref, choice)
    assert best is not None
    _, ref, choice = best
    chosen = [names[i] for i in choice]
    return chosen, factors[choice], float(np.median(lengths * factors[choice]))


def _turn_score(points: np.ndarray, up: np.ndarray) -> float:
    """How well most of the cloud maps onto itself turned about ``up`` (by 72°, 144°, 216°,
    288°: off a voxel grid's right angles): the median distance, slid in the plane first, in
    units of the cloud's median point spacing. About 1 about the axis of a cup, a mug's body,
    a bottle (only the sampling differs); large about a side (most points move)."""
    from scipy.spatial import cKDTree

    q = (points - points.mean(axis=0)) @ upright_rotation(up).T
    tree = cKDTree(q)
    spacing = float(np.median(tree.query(q, k=2)[0][:, 1])) or 1.0
    out = []
    for k in (1, 2, 3, 4):
        r = q @ _rot_z(k * 2 * math.pi / 5).T
        for _ in range(4):
            _, idx = tree.query(r)
            shift = np.median(q[idx] - r, axis=0)
            shift[2] = 0.0
            r = r + shift
        out.append(float(np.median(tree.query(r)[0])) / spacing)
    return float(np.mean(out))


CLOSED_END_EVIDENCE = 0.5  # |closed_end| at or below this says nothing of which end is open


def closed_end(points: np.ndarray, up: np.ndarray, axial: float = 0.35) -> float:
    """Which end of ``points (N, 3)`` along ``up`` is closed: +1 the lower one, −1 the upper.

    The points near the body axis (the vertical through the median x, y, within ``axial``
    of the median radius) are a container's floor, inside and out; an open end has none.
    Returned: (those in the lowest 30 % of the height − those in the highest 30 %) / all of
    them; +1 for a cup, mug or bowl standing on its base (every YCB cup, the YCB mug and
    bowl, procedural mugs), −1 upside down, near 0 for a shape closed at both ends (a box,
    a closed can; the YCB pitcher with its lid: −0.37) or with nothing on its axis (a
    tube). A stacking cup rests more stably on its wide rim than on its small foot ring:
    this, not stability, says which way up it belongs.
    """
    q = np.asarray(points, dtype=np.float64) @ upright_rotation(up).T
    xy = q[:, :2] - np.median(q[:, :2], axis=0)
    rad = np.linalg.norm(xy, axis=1)
    near = rad < axial * (float(np.median(rad)) or 1.0)
    if not near.any():
        return 0.0
    z = q[:, 2]
    h = (z[near] - z.min()) / (float(np.ptp(z)) or 1.0)
    return float((np.sum(h < 0.3) - np.sum(h > 0.7)) / near.sum())


def _vote_ups(clouds: list[np.ndarray], rounds: int = 3) -> list[tuple[np.ndarray, str]]:
    """Each cloud's up ``(3,)`` and where it came from, voted across the folder.

    Candidates: the resting poses and the ± principal axes. The axis: the candidate about
    which most of the cloud turns onto itself (``_turn_score``, the stability weight breaking
    ties). The sign: each instance's evidence is its closed end down (``closed_end``, a
    container's floor) and, half as much, the more stable side; then the folder votes —
    each takes the sign whose upright profile is nearer the folder's median profile, less
    its evidence. (Stability alone stood every YCB stacking cup on its rim: a model learnt
    upside down.)
    """
    picks = []
    for p in clouds:
        ups, w = resting_ups(p)
        _, axes = _principal_axes(p)
        cu = np.concatenate([ups, axes])
        cw = np.concatenate([w, np.zeros(3)])
        src = ["resting pose"] * len(ups) + ["principal axis"] * 3
        score = np.array([_turn_score(p, u) for u in cu]) - 0.05 * cw
        k = int(np.argmin(score))
        u = cu[k]
        # stability of each sign: the resting poses within 15° of it
        stab = [float(w[ups @ sgn_u > math.cos(math.radians(15.0))].sum())
                for sgn_u in (u, -u)]
        prof = np.array([_profile(p, u), _profile(p, -u)])
        closed = closed_end(p, u)  # counted only when one end is clearly open
        closed = math.copysign(max(0.0, 2.0 * (abs(closed) - CLOSED_END_EVIDENCE)), closed)
        evidence = 0.5 * np.array(stab) + np.array([closed, -closed])
        picks.append((u, src[k], evidence, prof))
    sign = [0 if ev[0] >= ev[1] else 1 for _, _, ev, _ in picks]
    for _ in range(rounds):
        median = np.median([pk[3][sg] for pk, sg in zip(picks, sign, strict=True)], axis=0)
        new = [int(np.argmin(np.abs(pk[3] - median).sum(axis=1) - pk[2])) for pk in picks]
        if new == sign:
            break
        sign = new
    return [((u if sg == 0 else -u), src) for (u, src, _, _), sg in zip(picks, sign, strict=True)]


def _energy(moved: np.ndarray, target: np.ndarray, radius: float) -> float:
    """RMS nearest-neighbour distance both ways (half the symmetric Chamfer distance, its
    root), in units of ``radius``."""
    from shapespace.core.metrics import chamfer

    return float(math.sqrt(0.5 * chamfer(moved, target)) / radius)


def yaw_symmetry(points: np.ndarray, steps: int = 12) -> float:
    """How far ``points (N, 3)`` (upright) are from symmetric about a vertical axis.

    The cloud turned about the vertical through its centroid by each of ``steps - 1`` angles
    and slid in x, y onto itself (a few robust steps: a scan's centroid is off its axis), the
    98th percentile of the turned points' distances to the cloud, the largest over the angles,
    in units of the cloud's RMS radius: ≤ 0.22 for the YCB stacking cups, ≥ 0.23 for
    procedural mugs (their handles land in empty space; the YCB mug 0.66).
    """
    from scipy.spatial import cKDTree

    p = points - points.mean(axis=0)
    tree = cKDTree(p)
    rms = math.sqrt(float(np.mean(np.sum(p * p, axis=1)))) or 1.0
    worst = 0.0
    for k in range(1, steps):
        r = p @ _rot_z(2 * math.pi * k / steps).T
        for _ in range(6):
            _, idx = tree.query(r)
            shift = np.median(p[idx] - r, axis=0)
            shift[2] = 0.0
            r = r + shift
        d, _ = tree.query(r)
        worst = max(worst, float(np.percentile(d, 98)) / rms)
    return worst


def _upright_dense(points: Any, scale: float, rot: np.ndarray, n: int) -> np.ndarray:
    """``n`` points of the cloud in metres, turned upright: the symmetry test needs them
    denser than the registrations (a small handle is ~2 point spacings at 300 points)."""
    p = scale * reduce_cloud(np.asarray(points, dtype=np.float64), n)
    return (p - p.mean(axis=0)) @ rot.T


def _match_proportions(p: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """``p (N, 3)`` upright, centred, stretched to ``ref``'s radial RMS and height.

    Instances of a category differ in proportions (a wide mug, a tall one); compared as they
    are, a squat mug upside down can fit a tall canonical better than upright. Matched in
    radius and height first, the registration compares how they are built, not sized.
    """
    def stats(q: np.ndarray) -> tuple[float, float]:
        return (math.sqrt(float(np.mean(q[:, 0] ** 2 + q[:, 1] ** 2))) or 1.0,
                float(np.ptp(q[:, 2])) or 1.0)

    (a1, b1), (a0, b0) = stats(p), stats(ref)
    out = p * np.array([a0 / a1, a0 / a1, b0 / b1])
    return out - out.mean(axis=0)


def _register(src: np.ndarray, tgt: np.ndarray, dense: tuple[np.ndarray, np.ndarray],
              radius: float, params: AlignParams):
    """Best rotation ``(3, 3)`` of the upright ``src`` onto ``tgt`` (both centred), its
    energy and whether the upside-down start won.

    Every start on the reduced clouds; the best one refined on the ``dense`` pair
    ``(source, target)``, which also gives the energy.
    """
    starts = [_rot_z(2 * math.pi * k / params.yaw_starts) @ f
              for f in (np.eye(3), _FLIP) for k in range(params.yaw_starts)]
    best = None
    for k, r0 in enumerate(starts):
        turned = _match_proportions(src @ r0.T, tgt)
        res = rigid_cpd(turned, tgt, scale=True, max_iterations=params.max_iterations)
        r, s, t = res.rotation, res.scale, res.translation
        moved = s * turned @ r.T + t
        e = _energy(moved, tgt, radius)
        if best is None or e < best[0]:
            best = (e, r @ r0, s, moved, k >= params.yaw_starts)
    assert best is not None
    _, rot, _s, _moved, flipped = best
    turned = _match_proportions(dense[0] @ rot.T, dense[1])
    res = rigid_cpd(turned, dense[1], scale=True, max_iterations=params.max_iterations)
    e = _energy(res.apply(turned), dense[1], radius)
    return res.rotation @ rot, e, flipped


def _as_rotation(value: Any, where: str) -> np.ndarray:
    a = np.asarray(value, dtype=np.float64)
    if a.shape == (4,):
        return quaternion_to_matrix(a)
    if a.shape == (3, 3) and np.allclose(a @ a.T, np.eye(3), atol=1e-4) and np.linalg.det(a) > 0:
        return a
    raise InvalidInputError(f"{where}: a rotation is [w, x, y, z] or a 3×3 rotation matrix")


def check_overrides(overrides: Mapping[str, Any], names: list[str]) -> dict[str, dict]:
    """The overrides ``{name: {skip, scale, up, rotation}}`` checked against the instance
    ``names`` (``InvalidInputError`` naming the first bad one); ups normalised, rotations as
    3×3 matrices."""
    if not isinstance(overrides, Mapping):
        raise InvalidInputError("overrides: an object {instance name: {skip, scale, up, "
                                "rotation}}")
    out = {}
    for name, o in overrides.items():
        if name not in names:
            raise InvalidInputError(f"override for {name!r}: no such instance")
        if not isinstance(o, Mapping) or not set(o) <= {"skip", "scale", "up", "rotation"}:
            raise InvalidInputError(
                f"override for {name!r}: an object with skip, scale, up and/or rotation")
        o = dict(o)
        if "scale" in o and not (isinstance(o["scale"], int | float) and o["scale"] > 0):
            raise InvalidInputError(f"override for {name!r}: scale must be a positive number")
        if "up" in o:
            u = np.asarray(o["up"], dtype=np.float64)
            if u.shape != (3,) or not np.linalg.norm(u) > 0:
                raise InvalidInputError(f"override for {name!r}: up is [x, y, z]")
            o["up"] = u / np.linalg.norm(u)
        if "rotation" in o:
            o["rotation"] = _as_rotation(o["rotation"], f"override for {name!r}")
        out[name] = o
    return out


def _finish_frame(rot: np.ndarray, scale: float, p: np.ndarray) -> np.ndarray:
    """Translation putting ``scale · rot · p`` on the floor (z = 0), centroid's x, y at 0."""
    q = scale * p @ rot.T
    return -np.array([q[:, 0].mean(), q[:, 1].mean(), q[:, 2].min()])


def align_instances(
    clouds: Mapping[str, Any],
    params: AlignParams = AlignParams(),  # noqa: B008 - frozen
    overrides: Mapping[str, Any] | None = None,
    progress: bool = False,
) -> Alignment:
    """Align a folder's instance clouds ``{name: (N, 3)}`` (their files' units and frames)."""
    from tqdm import tqdm

    names = sorted(clouds)
    if len(names) < 2:
        raise InvalidInputError("alignment needs at least 2 instances")
    ov = check_overrides(overrides or {}, names)
    live = [n for n in names if not ov.get(n, {}).get("skip")]
    if len(live) < 2:
        raise InvalidInputError("alignment needs at least 2 instances that are not skipped")
    if params.canonical is not None and params.canonical not in live:
        raise InvalidInputError(f"canonical {params.canonical!r} is not among the instances")
    if params.yaw_starts < 1 or params.points < 20:
        raise InvalidInputError("yaw_starts must be >= 1 and points >= 20")
    pts = {n: reduce_cloud(np.asarray(clouds[n], dtype=np.float64), params.points) for n in live}
    notes: list[str] = []

    lengths = np.array([_length(pts[n]) for n in live])
    unit, factor, common = _guess_units(lengths, params.units, params.size)
    units = dict(zip(live, unit, strict=True))
    scales = dict(zip(live, (float(f) for f in factor), strict=True))
    for n in live:
        if "scale" in ov.get(n, {}):
            scales[n], units[n] = float(ov[n]["scale"]), "override"
    used = sorted({u for u in units.values() if u != "override"})
    mixed = len(used) > 1
    if mixed:
        counts = ", ".join(f"{sum(v == u for v in units.values())} in {u}" for u in used)
        notes.append(f"mixed units: {counts}")
    metric = {n: scales[n] * pts[n] for n in live}
    for n in live:
        ratio = _length(metric[n]) / common
        if ratio > 3.0 or ratio < 1 / 3.0:
            notes.append(f"{n}: {ratio:.2g}× the folder's typical length after units")

    if params.up is not None:
        gu = np.asarray(params.up, dtype=np.float64)
        if gu.shape != (3,) or not np.linalg.norm(gu) > 0:
            raise InvalidInputError("up must be three numbers, not all zero")
        ups = {n: (gu / np.linalg.norm(gu), "given") for n in live}
    else:
        ups = dict(zip(live, _vote_ups([metric[n] for n in live]), strict=True))
    for n in live:
        if "up" in ov.get(n, {}):
            ups[n] = (ov[n]["up"], "override")
    upright = {n: upright_rotation(ups[n][0]) for n in live}
    centred = {n: (metric[n] - metric[n].mean(axis=0)) @ upright[n].T for n in live}

    dense = {n: _upright_dense(clouds[n], scales[n], upright[n], max(3 * params.points, 1000))
             for n in live}
    sym_score = {n: yaw_symmetry(dense[n]) for n in live}
    symmetric = {n: sym_score[n] < params.symmetry for n in live}
    if params.canonical is not None:
        canonical = params.canonical
    else:  # the most typical: its upright profile nearest the folder's median
        prof = {n: _profile(centred[n], np.array([0.0, 0.0, 1.0])) for n in live}
        median = np.median(list(prof.values()), axis=0)
        pool = [n for n in live if not symmetric[n]]
        if len(pool) * 2 < len(live):  # most are symmetric: any will do
            pool = live
        canonical = min(pool, key=lambda n: float(np.abs(prof[n] - median).sum()))
    tgt = centred[canonical]
    radius = math.sqrt(float(np.mean(np.sum(tgt * tgt, axis=1))))

    out: dict[str, MeshAlignment] = {}
    for n in tqdm(live, desc="aligning", unit="mesh", disable=not progress, leave=False):
        o = ov.get(n, {})
        mnotes: list[str] = []
        if "rotation" in o:
            rot = o["rotation"]
            moved = (metric[n] - metric[n].mean(axis=0)) @ rot.T
            e = _energy(moved - moved.mean(0) + tgt.mean(0), tgt, radius)
            yaw, flipped, src = 0.0, False, "override"
            sym = bool(sym_score[n] < params.symmetry)
            up = rot.T @ np.array([0.0, 0.0, 1.0])
            mnotes.append("rotation from the override file")
        else:
            up, src = ups[n]
            if n == canonical:
                r, e, flipped = np.eye(3), 0.0, False
            else:
                r, e, flipped = _register(centred[n], tgt, (dense[n], dense[canonical]), radius,
                                          params)
            sym = symmetric[n] or symmetric[canonical]
            if sym and params.symmetric_yaw == "zero":  # no yaw to find: its up, yaw 0
                up_reg = (r @ upright[n]).T @ np.array([0.0, 0.0, 1.0])
                rot = upright_rotation(up_reg)
                yaw = 0.0
                mnotes.append("symmetric about up: yaw kept at 0" if symmetric[n] else
                              "the canonical is symmetric about up: yaw kept at 0")
            else:
                rot = r @ upright[n]
                yaw = math.degrees(math.atan2(r[1, 0], r[0, 0]))
                if sym:
                    mnotes.append("symmetric about up: yaw as registered (arbitrary)")
            up = rot.T @ np.array([0.0, 0.0, 1.0])
            if flipped:
                mnotes.append("turned upside down by the registration")
        t = _finish_frame(rot, scales[n], pts[n])
        out[n] = MeshAlignment(
            name=n, scale=scales[n], unit=units[n], rotation=rot, translation=t, up=up,
            up_source=src, yaw_deg=float(yaw), energy=float(e), symmetric=sym,
            flipped=bool(flipped), notes=tuple(mnotes))

    energies = np.array([out[n].energy for n in live if n != canonical])
    med = float(np.median(energies))
    mad = float(np.median(np.abs(energies - med))) * 1.4826
    threshold = max(med + params.outlier_k * mad, 1.5 * med)
    for n in live:
        if n != canonical and out[n].energy > threshold:
            m = out[n]
            out[n] = MeshAlignment(**{**m.__dict__, "outlier": True,
                                      "notes": m.notes + ("did not align: energy far above "
                                                          "the others'",)})
    for n in names:
        if n not in out:
            out[n] = MeshAlignment(
                name=n, scale=float("nan"), unit="-", rotation=np.eye(3),
                translation=np.zeros(3), up=np.array([0.0, 0.0, 1.0]), up_source="-",
                yaw_deg=0.0, energy=float("nan"), symmetric=False, flipped=False, skipped=True,
                notes=("skipped by the override file",))
    return Alignment(meshes=tuple(out[n] for n in names), canonical=canonical,
                     mixed_units=mixed, energy_threshold=float(threshold), notes=tuple(notes))


def _fps(points: np.ndarray, n: int) -> np.ndarray:
    """``n`` points of ``points (N, 3)`` by farthest-point sampling from the point nearest the
    centroid: turning or scaling the cloud turns or scales the sample (no grid)."""
    from shapespace.core.data.sampling import farthest_point_indices

    p = np.asarray(points, dtype=np.float64)
    if len(p) <= n:
        return p.copy()
    start = int(np.argmin(np.sum((p - p.mean(axis=0)) ** 2, axis=1)))
    return p[np.sort(farthest_point_indices(p, n, start=start))]


def pose_free_canonical(
    clouds: Mapping[str, Any],
    params: TrainParams = TrainParams(),  # noqa: B008 - frozen
    progress: bool = False,
) -> tuple[str, dict[str, float]]:
    """The canonical ``train`` would choose, chosen the same whatever the folder's frame.

    ``train``'s criterion (``core.space.canonical.choose_canonical``: the instance whose
    reduced registrations explain the others best) on clouds ``{name: (N, 3)}`` in one frame,
    each first reduced to ``params.selection_points`` points by farthest-point sampling. The
    voxel grid ``train`` reduces with is fixed to the axes, so its choice moves when the whole
    folder turns (the YCB cups as made: 065-b; the same cups turned 30° about up: 065-d);
    farthest-point samples turn with the shape, and the choice stays. Returns the winner and
    the total energy of each fully searched candidate.
    """
    from shapespace.core.space.canonical import choose_canonical

    n = min(params.selection_points, params.points)
    small = {k: _fps(v, n) for k, v in clouds.items()}
    sel = choose_canonical(small, params, progress=progress)
    return sel.winner, dict(sel.energy)


def align_for_training(
    clouds: Mapping[str, Any],
    params: AlignParams,
    train_params: TrainParams,
    overrides: Mapping[str, Any] | None = None,
    drop_outliers: bool = False,
    progress: bool = False,
) -> tuple[Alignment, dict[str, np.ndarray], TrainParams]:
    """What ``train --align`` learns from (the CLI and the REST service alike):
    ``(alignment, {name: aligned (N, 3)} of the kept instances, train params)``.

    ``clouds`` ``{name: (N, 3)}`` in their files' units and frames are aligned
    (``align_instances``; a canonical named in ``train_params`` is the alignment's reference
    too, ``params.canonical`` is then ignored); outliers are left out with ``drop_outliers``.
    With ``train_params.canonical == "auto"`` the canonical is chosen after aligning by
    ``pose_free_canonical`` (the same whatever the files' pose and units) and the returned
    params name it. A named canonical left out by the alignment is an ``InvalidInputError``.
    """
    from dataclasses import replace

    named = train_params.canonical
    params = replace(params, canonical=None if named == "auto" else named)
    al = align_instances(clouds, params, overrides=overrides, progress=progress)
    by = al.by_name()
    kept = {n: by[n].apply(clouds[n]) for n in al.kept(drop_outliers)}
    if named != "auto" and named not in kept:
        raise InvalidInputError(f"canonical {named!r} was left out by the alignment")
    if named == "auto":
        chosen, _ = pose_free_canonical(kept, train_params, progress=progress)
        train_params = replace(train_params, canonical=chosen)
    return al, kept, train_params


def folder_warnings(clouds: Mapping[str, Any], points: int = 200) -> list[str]:
    """What says a folder is not in one frame: sizes > 3× apart, body axes > 30° apart.

    A body axis is the one most of an instance turns onto itself about (a cup's, a mug's,
    a bottle's); instances without one (a drill) are not compared, nor are flips.

    ``clouds`` ``{name: (N, 3)}`` as ``train`` would learn them. Each warning names the
    instances; empty when the folder looks aligned.
    """
    names = sorted(clouds)
    pts = {n: reduce_cloud(np.asarray(clouds[n], dtype=np.float64), points) for n in names}
    lengths = np.array([_length(pts[n]) for n in names])
    med = float(np.median(lengths))
    warnings = []
    off = [f"{n} ({v / med:.2g}×)" for n, v in zip(names, lengths, strict=True)
           if v > 3 * med or v < med / 3]
    if off:
        warnings.append("sizes disagree by more than 3× the folder's median (units?): "
                        + ", ".join(off))
    # the body axis of each instance that has one (most of it turns onto itself about it),
    # compared without its sign: an aligned folder's axes agree up to a flip the vote fixes
    axes = {}
    for n in names:
        ups, _ = resting_ups(pts[n])
        cand = np.concatenate([ups, _principal_axes(pts[n])[1]])
        score = [_turn_score(pts[n], u) for u in cand]
        k = int(np.argmin(score))
        if score[k] < _CLEAR_AXIS:
            axes[n] = cand[k]
    if len(axes) >= 2:
        stack = np.array(list(axes.values()))
        _, vecs = np.linalg.eigh(stack.T @ stack)
        ref = vecs[:, -1]  # the mean axis, sign-free
        bad = [f"{n} ({math.degrees(math.acos(min(1.0, abs(float(u @ ref))))):.0f}°)"
               for n, u in axes.items() if abs(float(u @ ref)) < math.cos(math.radians(30.0))]
        if bad:
            warnings.append("body axes disagree with the folder's (angle from it): "
                            + ", ".join(bad))
    return warnings

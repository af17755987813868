"""Grasps refined on a closed surface: warped grasps checked against the completed mesh with
the gripper's geometry, centred on the part, opened to its width, backed off until free.

For each grasp (its ``grasp`` pose: the last pose named ``"grasp"``, else the last pose;
frame columns x = closing, y = finger width, z = approach, origin = the tool centre point,
as in :mod:`shapespace.core.data.grasps`), in this order:

1. **contacts**: the line through the tool centre point along the closing axis is cut with
   the solid (exact line-triangle intersections; inside = winding number > 0, so a closed
   mesh needs no inside test). The inside interval nearest to the tool centre point (within
   ``max_shift``) is the part between the fingers: its two ends are the contacts (on the
   surface), its length the local ``width``. Where the line misses, lines further along
   the pads are tried (``levels``, hand-frame z; nearest first).
2. **centre and opening**: the grasp moves along its closing axis to the middle of the
   contacts; the ``opening`` of its grasp pose becomes ``width + margin``; the other poses
   keep their opening's difference to the grasp pose's.
3. **back-off**: the gripper (palm, pads and fingers: the boxes of ``gripper.xml``, fingers
   at the jaw the trial uses: a pose's ``opening`` + ``clearance``) is moved back along
   -approach by the smallest ``d >= 0`` at which (a) the jaw at the grasp pose's opening is
   free of the solid and (b) the jaw at the travel opening (the widest of the poses before
   it) is free over the last ``sweep`` metres of the approach, ``[d, d + sweep]``. Each box
   against each triangle forbids an open interval of ``d``, exact in closed form (the
   triangle clipped to the box's footprint across the approach: its extent along the
   approach), and a box whose centre lies inside the solid forbids the centre line's inside
   intervals; touching is free. Every pose of the grasp moves by the same shift.
4. Where the back-off leaves the contact line beyond the pads' reach, the contacts are found
   again within the pads and steps 2-3 repeat (at most ``rounds`` times).

A grasp is **feasible** when contacts were found, ``width + margin`` fits the jaw
(``MAX_OPENING``), and the back-off is at most ``max_backoff``; an infeasible grasp is
returned unchanged, with the reason. The table is not part of the check (the trials put it
under the object's lowest point; no mug or drill grasp approaches it). The report of each
grasp (:class:`GraspRefinement`) says what changed: back-off and shift (metres), opening
before/after, width, contacts ``(2, 3)``.

Cost: O(F) per box per grasp (F faces), vectorised; a 3,000-face completed mug and its two
grasps take milliseconds.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields
from functools import cache
from typing import Any

import numpy as np
from shapespace.core.data.grasps import Grasp, Pose
from shapespace.core.errors import InvalidInputError
from shapespace.core.grasping.physics.gripper import MAX_OPENING
from shapespace.core.transforms import matrix_to_quaternion, quaternion_to_matrix

MAX_FACES = 500_000
_EPS = 1e-12


@dataclass(frozen=True)
class RefineParams:
    """Settings of :func:`refine_grasps` (metres).

    ``margin``: added to the measured width for the grasp pose's opening; ``clearance``: what
    the jaw opens beyond a pose's opening while it travels (the trial's
    ``TrialParams.clearance``); ``sweep``: how much of the approach behind the grasp pose must
    be free at the travel opening; ``max_backoff``: a larger back-off makes the grasp
    infeasible; ``max_shift``: how far from the tool centre point the part between the
    fingers may lie; ``levels``: hand-frame z of the contact lines tried when the one through
    the tool centre point misses (within the pads: ``[-0.035, 0.012]``); ``rounds``: of
    contacts → centre → back-off."""

    margin: float = 0.002
    clearance: float = 0.01
    sweep: float = 0.10
    max_backoff: float = 0.04
    max_shift: float = 0.02
    levels: tuple[float, ...] = (0.0, 0.004, -0.004, 0.008, -0.008, 0.011, -0.015, -0.025)
    rounds: int = 3

    def validated(self) -> RefineParams:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "levels":
                if not v or not all(isinstance(z, (int, float)) and math.isfinite(z)
                                    and -0.035 <= z <= 0.012 for z in v):
                    raise InvalidInputError("levels: hand-frame z within the pads, "
                                            "[-0.035, 0.012] m")
            elif f.name == "rounds":
                if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 10:
                    raise InvalidInputError("rounds must be an integer in [1, 10]")
            elif isinstance(v, bool) or not isinstance(v, (int, float)) or not (
                    math.isfinite(v) and 0 <= v <= 1.0):
                raise InvalidInputError(f"{f.name} must be a number in [0, 1] m")
        return self


@dataclass(frozen=True)
class GraspRefinement:
    """What refinement did to one grasp. ``grasp``: the refined grasp (the input unchanged
    when not ``feasible``); ``backoff``: metres moved back along -approach; ``shift``: metres
    moved along the closing axis (centring); ``opening_before`` / ``opening_after``: the grasp
    pose's opening; ``width``: the part between the contacts (``None``: none found);
    ``contacts`` ``(2, 3)`` on the surface (``(0, 3)`` when none), mesh frame; ``reason``:
    why not feasible (empty when feasible)."""

    name: str
    grasp: Grasp
    feasible: bool
    backoff: float
    shift: float
    opening_before: float
    opening_after: float
    width: float | None
    contacts: np.ndarray
    reason: str = ""

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready, without the grasp itself (it is among the result's grasps)."""
        return {"name": self.name, "feasible": bool(self.feasible),
                "backoff": float(self.backoff), "shift": float(self.shift),
                "opening_before": float(self.opening_before),
                "opening_after": float(self.opening_after),
                "width": None if self.width is None else float(self.width),
                "contacts": np.asarray(self.contacts, float).tolist(), "reason": self.reason}


@dataclass(frozen=True)
class RefinedGrasps:
    """The refined grasps (in the input's order) and the report of each."""

    grasps: tuple[Grasp, ...]
    reports: tuple[GraspRefinement, ...]


# ------------------------------------------------------------------------------ geometry


@cache
def _hand_boxes() -> tuple[tuple[np.ndarray, np.ndarray, int], ...]:
    """``(centre (3,), half size (3,), side)`` of each gripper box in the hand frame with the
    jaw closed; ``side`` -1 (left finger: moves by -opening/2 along x), +1 (right), 0 (palm)."""
    from shapespace.core.grasping.physics.gripper import gripper_boxes

    side = {"hand": 0, "finger_left": -1, "finger_right": 1}
    return tuple((b.position.astype(float), b.half_size.astype(float), side[b.body])
                 for b in gripper_boxes())


def gripper_boxes_at(opening: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """``(centre (3,), half size (3,))`` of every gripper box in the hand frame with the jaw
    ``opening`` metres wide (each pad's inner face at ±opening/2)."""
    return [(c + np.array([s * 0.5 * opening, 0.0, 0.0]), h) for c, h, s in _hand_boxes()]


def _signed_volume(V: np.ndarray, F: np.ndarray) -> float:
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def line_intervals(V: np.ndarray, F: np.ndarray, origin: np.ndarray,
                   direction: np.ndarray) -> np.ndarray:
    """The intervals ``(K, 2)`` of ``s`` where ``origin + s direction`` lies inside the closed
    mesh ``(V (N, 3), F (K, 3))`` (outward faces; ``direction`` unit): exact line-triangle
    crossings (Möller-Trumbore), entering +1 / leaving -1, inside where the running sum > 0.
    """
    # only the triangles whose shadow across the line holds its point can be crossed
    u = np.cross(direction, [1.0, 0.0, 0.0] if abs(direction[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    w = np.cross(direction, u)
    pu, pw = (V - origin) @ u, (V - origin) @ w
    tu, tw = pu[F], pw[F]
    tol = 1e-9
    near = ((tu.min(1) <= tol) & (tu.max(1) >= -tol) & (tw.min(1) <= tol)
            & (tw.max(1) >= -tol))
    F = F[near]
    if not len(F):
        return np.zeros((0, 2))
    A, B, C = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    e1, e2 = B - A, C - A
    p = np.cross(direction, e2)
    det = np.einsum("ij,ij->i", e1, p)
    ok = np.abs(det) > _EPS
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    tv = origin - A
    u = np.einsum("ij,ij->i", tv, p) * inv
    q = np.cross(tv, e1)
    v = (q @ direction) * inv
    s = np.einsum("ij,ij->i", e2, q) * inv
    tol = 1e-12
    hit = ok & (u >= -tol) & (v >= -tol) & (u + v <= 1 + tol)
    if not np.any(hit):
        return np.zeros((0, 2))
    # det > 0 <=> direction . (e1 x e2) < 0: entering an outward face
    ts, sign = s[hit], np.where(det[hit] > 0, 1, -1)
    order = np.lexsort((sign, ts))
    ts, sign = ts[order], sign[order]
    keep = np.ones(len(ts), bool)  # a crossing through an edge or vertex is counted once
    keep[1:] = ~((np.diff(ts) < 1e-10) & (sign[1:] == sign[:-1]))
    ts, sign = ts[keep], sign[keep]
    wind = np.cumsum(sign)
    out, start = [], None
    for t, w in zip(ts, wind, strict=True):
        if w > 0 and start is None:
            start = t
        elif w <= 0 and start is not None:
            if t - start > 1e-12:
                out.append((start, t))
            start = None
    return np.asarray(out, float).reshape(-1, 2)


def _triangle_extent(T: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, ...]:
    """``(zmin (F,), zmax (F,), overlaps (F,))``: the z range of each triangle ``T``
    ``(F, 3, 3)`` clipped to the prism ``lo[0] <= x <= hi[0]``, ``lo[1] <= y <= hi[1]``
    (the extremes of a linear z over a convex polygon are at its vertices: the triangle's
    corners inside, its edges' crossings of the prism's sides, the prism's edges inside it)."""
    F = len(T)
    cands, valid = [], []
    x, y, z = T[..., 0], T[..., 1], T[..., 2]
    inside = (x >= lo[0]) & (x <= hi[0]) & (y >= lo[1]) & (y <= hi[1])
    cands.append(z)
    valid.append(inside)
    P, Q = T, T[:, [1, 2, 0]]
    for axis, other in ((0, 1), (1, 0)):
        d = Q[..., axis] - P[..., axis]
        safe = np.where(np.abs(d) > _EPS, d, 1.0)
        for bound in (lo[axis], hi[axis]):
            t = (bound - P[..., axis]) / safe
            w = P[..., other] + t * (Q[..., other] - P[..., other])
            ok = (np.abs(d) > _EPS) & (t >= 0) & (t <= 1) & (w >= lo[other]) & (w <= hi[other])
            cands.append(P[..., 2] + t * (Q[..., 2] - P[..., 2]))
            valid.append(ok)
    a, b, c = T[:, 0], T[:, 1], T[:, 2]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    flat = np.abs(area) > _EPS
    sa = np.where(flat, area, 1.0)
    for cx, cy in ((lo[0], lo[1]), (lo[0], hi[1]), (hi[0], lo[1]), (hi[0], hi[1])):
        l1 = ((c[:, 0] - b[:, 0]) * (cy - b[:, 1]) - (c[:, 1] - b[:, 1]) * (cx - b[:, 0])) / sa
        l2 = ((a[:, 0] - c[:, 0]) * (cy - c[:, 1]) - (a[:, 1] - c[:, 1]) * (cx - c[:, 0])) / sa
        l3 = 1.0 - l1 - l2
        ok = flat & (l1 >= -1e-12) & (l2 >= -1e-12) & (l3 >= -1e-12)
        cands.append((l1 * a[:, 2] + l2 * b[:, 2] + l3 * c[:, 2])[:, None])
        valid.append(ok[:, None])
    zc = np.concatenate([np.broadcast_to(c_, (F, c_.shape[1])) for c_ in cands], axis=1)
    vc = np.concatenate([np.broadcast_to(v_, (F, v_.shape[1])) for v_ in valid], axis=1)
    zmin = np.where(vc, zc, np.inf).min(axis=1)
    zmax = np.where(vc, zc, -np.inf).max(axis=1)
    return zmin, zmax, vc.any(axis=1)


def forbidden_backoffs(V: np.ndarray, F: np.ndarray, origin: np.ndarray, frame: np.ndarray,
                       opening: float) -> np.ndarray:
    """The open intervals ``(K, 2)`` of back-off ``d`` (metres along -approach) at which the
    gripper with its jaw ``opening`` wide, hand frame ``frame`` ``(3, 3)`` at ``origin``
    ``(3,)`` minus ``d`` times its z axis, overlaps the closed mesh ``(V, F)`` (exact)."""
    H = (V - origin) @ frame  # vertices in the hand frame
    T = H[F]
    tmin, tmax = T.min(axis=1), T.max(axis=1)  # (K, 3) each triangle's box
    ez = np.array([0.0, 0.0, 1.0])
    out = []
    for c, h in gripper_boxes_at(opening):
        lo, hi = c - h, c + h
        sel = ((tmax[:, 0] >= lo[0]) & (tmin[:, 0] <= hi[0]) & (tmax[:, 1] >= lo[1])
               & (tmin[:, 1] <= hi[1]))
        if np.any(sel):
            zmin, zmax, ok = _triangle_extent(T[sel], lo, hi)
            out.append(np.stack([lo[2] - zmax[ok], hi[2] - zmin[ok]], axis=1))
        # a box inside the solid touches no triangle: its centre's line says so (only the
        # triangles across that line can cut it)
        on = sel & (tmin[:, 0] <= c[0]) & (tmax[:, 0] >= c[0]) & (tmin[:, 1] <= c[1]) & (
            tmax[:, 1] >= c[1])
        inside = line_intervals(H, F[on], c, ez) if np.any(on) else np.zeros((0, 2))
        if len(inside):
            out.append(np.stack([-inside[:, 1], -inside[:, 0]], axis=1))
    return np.concatenate(out) if out else np.zeros((0, 2))


def smallest_backoff(grasp_blocks: np.ndarray, travel_blocks: np.ndarray,
                     sweep: float) -> float:
    """The smallest ``d >= 0`` outside every open interval of ``grasp_blocks`` ``(K, 2)``
    with ``[d, d + sweep]`` meeting none of ``travel_blocks`` ``(L, 2)``."""
    ends = np.concatenate([[0.0], grasp_blocks[:, 1], travel_blocks[:, 1]])
    cand = np.unique(ends[ends >= 0])
    g = grasp_blocks[grasp_blocks[:, 1] > 0]
    t = travel_blocks[travel_blocks[:, 1] > 0]
    tol = 1e-12
    blocked = np.zeros(len(cand), bool)
    if len(g):
        blocked |= np.any((g[None, :, 0] < cand[:, None] - tol)
                          & (g[None, :, 1] > cand[:, None] + tol), axis=1)
    if len(t):
        blocked |= np.any((t[None, :, 0] < cand[:, None] + sweep - tol)
                          & (t[None, :, 1] > cand[:, None] + tol), axis=1)
    free = cand[~blocked]
    return float(free[0]) if len(free) else math.inf


# ------------------------------------------------------------------------------ grasps


def _grasp_index(grasp: Grasp) -> int:
    names = [p.name for p in grasp.poses]
    return len(names) - 1 - names[::-1].index("grasp") if "grasp" in names else len(names) - 1


def _contacts(V, F, p, Rf, levels, max_shift):
    """``(a, b, level)`` of the part between the fingers: on the first line ``p + level z +
    s x`` (``levels`` in order; hand frame ``Rf`` at ``p``) that meets the solid within
    ``max_shift`` of ``s = 0``, the inside interval ``[a, b]`` of ``s`` nearest to 0; or
    ``None``."""
    x, z = Rf[:, 0], Rf[:, 2]
    for lev in levels:
        iv = line_intervals(V, F, p + lev * z, x)
        if not len(iv):
            continue
        gap = np.maximum(0.0, np.maximum(iv[:, 0], -iv[:, 1]))
        k = int(np.argmin(gap))
        if gap[k] <= max_shift:
            return float(iv[k, 0]), float(iv[k, 1]), float(lev)
    return None


def refine_grasp(V: np.ndarray, F: np.ndarray, grasp: Grasp,
                 params: RefineParams = RefineParams()) -> GraspRefinement:
    """One grasp (mesh frame) refined on the closed mesh ``(V (N, 3), F (K, 3))``; see the
    module docstring."""
    k = _grasp_index(grasp)
    pose = grasp.poses[k]
    Rf = quaternion_to_matrix(np.asarray(pose.quaternion, float))
    p0 = np.asarray(pose.position, float)
    before = float(pose.params.get("opening", MAX_OPENING)) if pose.params else MAX_OPENING
    travel0 = max([float(q.params.get("opening", MAX_OPENING)) if q.params else MAX_OPENING
                   for q in grasp.poses[: k + 1]])
    x, z = Rf[:, 0], Rf[:, 2]
    none = np.zeros((0, 3))

    def fail(reason, width=None, contacts=none, d=0.0, shift=0.0):
        return GraspRefinement(grasp.name, grasp, False, float(d), float(shift), before,
                               before, width, contacts, reason)

    found = _contacts(V, F, p0, Rf, params.levels, params.max_shift)
    if found is None:
        return fail("no part of the surface lies between the fingers")
    p, settled = p0, False
    for _ in range(params.rounds):
        a, b, level = found  # on the line p + level z + s x
        centre, width = 0.5 * (a + b), b - a
        p = p + centre * x
        contacts = p + np.outer([a - centre, b - centre], x) + level * z
        opening = width + params.margin
        if opening > MAX_OPENING:
            return fail(f"the part is {width * 1000:.1f} mm wide: more than the jaw opens "
                        f"({MAX_OPENING * 1000:.0f} mm) with the margin", width, contacts)
        grasp_jaw = min(MAX_OPENING, opening + params.clearance)
        travel = max(grasp_jaw, min(MAX_OPENING, travel0 + opening - before + params.clearance))
        d = smallest_backoff(forbidden_backoffs(V, F, p, Rf, grasp_jaw),
                             forbidden_backoffs(V, F, p, Rf, travel), params.sweep)
        shift = float((p - p0) @ x)
        if not math.isfinite(d):
            return fail("the gripper is not free anywhere along its approach", width,
                        contacts, shift=shift)
        if d > params.max_backoff:
            return fail(f"the gripper is free only {d * 1000:.1f} mm back, more than "
                        f"{params.max_backoff * 1000:.0f} mm", width, contacts, d, shift)
        if -0.035 - d <= level <= 0.012 - d + 1e-12:  # the pads reach the contact line
            settled = True
            break
        again = _contacts(V, F, p - d * z, Rf, params.levels, params.max_shift)
        if again is None:
            return fail("after backing off, the pads reach no part of the surface", width,
                        contacts, d, shift)
        found = (again[0], again[1], again[2] - d)
    if not settled:
        return fail("the contacts and the back-off did not settle", width, contacts, d, shift)
    move = shift * x - d * z
    delta = opening - before
    new_poses = []
    for j, q in enumerate(grasp.poses):
        params_q = dict(q.params)
        if j == k:
            params_q["opening"] = float(opening)
        elif "opening" in params_q:
            params_q["opening"] = float(min(MAX_OPENING, max(0.0, params_q["opening"] + delta)))
        new_poses.append(Pose(q.name, np.asarray(q.position, float) + move,
                              np.asarray(q.quaternion, float).copy(), params_q))
    return GraspRefinement(grasp.name, Grasp(grasp.name, tuple(new_poses)), True, float(d),
                           shift, before, float(opening), float(width), contacts, "")


def mesh_arrays(mesh: Any, where: str = "mesh") -> tuple[np.ndarray, np.ndarray]:
    """``(V (N, 3), F (K, 3))`` of a triangle mesh (a ``trimesh.Trimesh`` or anything with
    ``vertices``/``faces``, e.g. a completed mesh), checked, faces turned outward."""
    import trimesh
    from shapespace.core.data.io import triangle_mesh_arrays

    if not isinstance(mesh, trimesh.Trimesh):
        if not (hasattr(mesh, "vertices") and hasattr(mesh, "faces")):
            raise InvalidInputError(f"{where}: expected a triangle mesh")
        mesh = trimesh.Trimesh(np.asarray(mesh.vertices, float),
                               np.asarray(mesh.faces, np.int64), process=False)
    V, F = triangle_mesh_arrays(mesh, where, MAX_FACES)
    if _signed_volume(V, F) < 0:
        F = F[:, ::-1]
    return V, F


def refine_grasps(mesh: Any, grasps: Sequence[Grasp],
                  params: RefineParams = RefineParams()) -> RefinedGrasps:
    """``grasps`` (the mesh's frame, metres) refined on the closed ``mesh`` (module docstring):
    the refined grasps and what changed in each."""
    if not isinstance(params, RefineParams):
        raise InvalidInputError("params must be a RefineParams")
    params = params.validated()
    V, F = mesh_arrays(mesh)
    reports = []
    for g in grasps:
        if not isinstance(g, Grasp) or not g.poses:
            raise InvalidInputError("grasps: expected Grasps with at least one pose")
        reports.append(refine_grasp(V, F, g, params))
    return RefinedGrasps(tuple(r.grasp for r in reports), tuple(reports))


def refine_for_fit(model: Any, grasps: Sequence[Grasp], latent: np.ndarray,
                   rotation: np.ndarray = (1.0, 0.0, 0.0, 0.0),
                   translation: np.ndarray = (0.0, 0.0, 0.0), scale: float = 1.0,
                   params: RefineParams = RefineParams()) -> RefinedGrasps:
    """``grasps`` (the fit's frame) refined on the fit's completed mesh: the model's closed
    canonical surface through the field of ``latent`` ``(q,)`` and the pose ``s R x + t``
    (``core.space.surface.warp_surface``). ``InvalidInputError`` for a model with points
    only."""
    from shapespace.core.space.surface import require_surface, warp_surface

    require_surface(model)  # before any work
    mesh = warp_surface(model, np.asarray(latent, float), np.asarray(rotation, float),
                        np.asarray(translation, float), float(scale))
    return refine_grasps(mesh, grasps, params)


def refine_answer(model: Any, answer: dict[str, Any], camera_pose: np.ndarray | None = None,
                  params: RefineParams = RefineParams()) -> dict[str, Any]:
    """A completion's JSON answer (the one result schema) with its ``grasps`` refined on its
    completed mesh (:func:`refine_for_fit`, in the answer's frame) and ``refinement``: the
    report of each grasp. ``base.grasps`` follow: through ``camera_pose`` ``(4, 4)`` (camera
    -> base) when given, else (an answer in the base frame) the same grasps. The
    alternatives keep their warped grasps."""
    from shapespace.core.data.grasps import grasps_from_json, grasps_to_json

    grasps = grasps_from_json({"grasps": answer.get("grasps") or []})
    done = refine_for_fit(model, grasps, answer["latent"], answer["rotation"],
                          answer["translation"], answer["scale"], params)
    out = {**answer, "grasps": grasps_to_json(done.grasps),
           "refinement": [r.to_dict() for r in done.reports]}
    base = answer.get("base")
    if base is not None:
        if camera_pose is None:
            moved = out["grasps"]
        else:
            T = np.asarray(camera_pose, float)
            R, t = T[:3, :3], T[:3, 3]
            moved = grasps_to_json(tuple(
                Grasp(g.name, tuple(Pose(q.name, R @ np.asarray(q.position) + t,
                                         matrix_to_quaternion(R @ quaternion_to_matrix(
                                             np.asarray(q.quaternion))), dict(q.params))
                                    for q in g.poses)) for g in done.grasps))
        out["base"] = {**base, "grasps": moved}
    return out


__all__ = [
    "GraspRefinement",
    "RefineParams",
    "RefinedGrasps",
    "forbidden_backoffs",
    "gripper_boxes_at",
    "line_intervals",
    "mesh_arrays",
    "refine_answer",
    "refine_for_fit",
    "refine_grasp",
    "refine_grasps",
    "smallest_backoff",
]


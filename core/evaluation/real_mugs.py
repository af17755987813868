"""Real mug meshes for the experiments: the canonical frame, and grasps annotated from the
geometry.

A scanned mug comes in its own frame. The experiments want the canonical one of
``core.data.categories.mug`` (and of the YCB scan in ``../shared/data``): metres, z up, opening
at +z, bottom at z = 0, body axis through the origin, handle towards +x. Its ground-truth
grasps follow the procedural mugs' definitions (``core.data.categories.mug.ground_truth_grasps``)
measured on the mesh by ray casts, so that the same geometric rule gives the same grasp on a
procedural mug (the tests check it against the closed form):

* ``handle``: on the handle's outermost arc at the handle's mid height, in the middle of the
  tube (between the last two surface crossings of a ray from the axis along +x), approached
  from +x, fingers closing along y on the tube's width (the two crossings of a ray along y);
* ``rim``: opposite the handle (-x), 8 mm below the top of the rim, in the middle of the wall
  (the first two crossings of a ray from the axis along -x), approached from above, fingers
  closing radially on the wall's thickness.

:func:`canonical_mug_transform` finds the frame: the body axis (a least-squares circle through
the wall samples between 20 % and 80 % of the height, the handle's azimuths left out), the
handle's azimuth (where the samples reach farthest beyond the body's radius), the bottom, and
whether the opening faces +z (``core.space.alignment.closed_end``: the floor lies on the axis).
The input must stand upright along ±z (as scans and asset meshes do); a mug lying on its side
is refused, not guessed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from shapespace.core.data.grasps import Grasp
from shapespace.core.errors import InvalidInputError

__all__ = ["MugFrame", "annotate_mug_grasps", "canonical_mug_transform", "to_canonical_mug"]

RIM_DEPTH = 0.008  # m below the rim's top, as the procedural rim grasp
_BINS = 72  # azimuth bins of the handle search


@dataclass(frozen=True)
class MugFrame:
    """Where a mug stands: ``transform`` ``(4, 4)`` maps its mesh into the canonical frame;
    ``body_radius`` (m) the body's outer radius at mid height; ``handle_azimuth`` (radians, about
    the body's axis in the input frame, measured after the half turn when ``flipped``, so its
    sign is reversed then) where the handle pointed; ``flipped`` whether the mesh stood upside
    down."""

    transform: np.ndarray
    body_radius: float
    handle_azimuth: float
    flipped: bool


def _samples(mesh, n: int = 20000) -> np.ndarray:
    from shapespace.core.metrics import sample_surface

    return np.asarray(sample_surface(mesh, n, seed=0), dtype=float)


def _circle_fit(xy: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares (Kåsa) circle through ``xy`` ``(N, 2)``: centre ``(2,)``, radius."""
    A = np.column_stack([2 * xy, np.ones(len(xy))])
    b = (xy**2).sum(axis=1)
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    c = sol[:2]
    return c, float(math.sqrt(max(sol[2] + c @ c, 0.0)))


def _body_and_handle(P: np.ndarray) -> tuple[np.ndarray, float, float, np.ndarray]:
    """Body axis ``(2,)``, outer radius, handle azimuth and the handle's samples' mask, for
    samples ``P`` ``(N, 3)`` of an upright mug (bottom at its lowest z)."""
    z0, z1 = P[:, 2].min(), P[:, 2].max()
    h = z1 - z0
    band = (P[:, 2] > z0 + 0.2 * h) & (P[:, 2] < z0 + 0.8 * h)
    c = np.median(P[band, :2], axis=0)
    for _ in range(3):
        d = P[:, :2] - c
        r = np.linalg.norm(d, axis=1)
        az = np.arctan2(d[:, 1], d[:, 0])
        bins = ((az + math.pi) / (2 * math.pi) * _BINS).astype(int) % _BINS
        reach = np.zeros(_BINS)
        np.maximum.at(reach, bins[band], r[band])
        radius = float(np.median(reach[reach > 0]))
        beyond = max(0.006, 0.12 * radius)
        handle_bins = reach > radius + beyond
        wall = band & ~handle_bins[bins] & (r > 0.6 * radius) & (r < radius + beyond)
        if wall.sum() < 50:
            raise InvalidInputError("mug: too few wall samples to find the body's axis")
        c, _ = _circle_fit(P[wall, :2])
    d = P[:, :2] - c
    r = np.linalg.norm(d, axis=1)
    handle = r > radius + beyond
    if handle.sum() < 20:
        raise InvalidInputError("mug: no handle found (nothing reaches beyond the body)")
    v = d[handle].mean(axis=0)
    return c, radius, float(math.atan2(v[1], v[0])), handle


def canonical_mug_transform(mesh) -> MugFrame:
    """The rigid map of an upright mug's ``mesh`` (metres, standing along ±z) into the canonical
    frame; ``InvalidInputError`` when it does not stand along z or has no handle."""
    P = _samples(mesh)
    ext = P.max(axis=0) - P.min(axis=0)
    if ext[2] <= 0 or ext[2] < 0.3 * max(ext[0], ext[1]):
        raise InvalidInputError("mug: it does not stand along z (too flat); stand it upright")
    from shapespace.core.space.alignment import CLOSED_END_EVIDENCE, closed_end

    # which end is open: the alignment's own test (a container's floor lies on its axis);
    # turned over only on clear evidence that the top is the closed end
    flipped = False
    if closed_end(P, np.array([0.0, 0.0, 1.0])) < -CLOSED_END_EVIDENCE:
        flipped = True
        F = np.diag([1.0, -1.0, -1.0])  # half a turn about x
        P = P @ F.T
    else:
        F = np.eye(3)
    c, radius, az, _ = _body_and_handle(P)
    Rz = np.array([[math.cos(-az), -math.sin(-az), 0.0], [math.sin(-az), math.cos(-az), 0.0],
                   [0.0, 0.0, 1.0]])
    R = Rz @ F
    t = -Rz @ np.array([c[0], c[1], P[:, 2].min()])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return MugFrame(T, radius, az, flipped)


def _crossings(mesh, origin, direction) -> np.ndarray:
    """Distances along the unit ``direction`` from ``origin`` where the ray crosses the
    surface, sorted, near duplicates (a crossing on a shared edge) merged."""
    from trimesh.ray.ray_triangle import RayMeshIntersector

    o = np.asarray(origin, dtype=float).reshape(1, 3)
    d = np.asarray(direction, dtype=float).reshape(1, 3)
    loc, _, _ = RayMeshIntersector(mesh).intersects_location(o, d, multiple_hits=True)
    t = np.sort((np.asarray(loc) - o) @ d[0]) if len(loc) else np.zeros(0)
    t = t[t > 0]
    if len(t) > 1:
        t = t[np.concatenate([[True], np.diff(t) > 2e-4])]
    return t


def to_canonical_mug(mesh):
    """A copy of ``mesh`` in the canonical frame, with its :class:`MugFrame`."""
    frame = canonical_mug_transform(mesh)
    out = mesh.copy()
    out.apply_transform(frame.transform)
    return out, frame


def annotate_mug_grasps(mesh) -> tuple[Grasp, Grasp]:
    """``(handle, rim)`` grasps of a mug ``mesh`` in the canonical frame (see the module's
    docstring for the rule); ``InvalidInputError`` where a ray does not meet the expected
    surfaces."""
    from shapespace.core.data.categories.geometry import approach_grasp

    P = _samples(mesh)
    _, radius, az, handle = _body_and_handle(P)
    if abs(az) > math.radians(20):
        raise InvalidInputError(f"mug: the handle points {math.degrees(az):.0f}° from +x; "
                                "move the mesh into the canonical frame first")
    H = P[handle]
    zc = 0.5 * (H[:, 2].min() + H[:, 2].max())
    near = H[np.abs(H[:, 2] - zc) < 0.003]
    y0 = float(np.median(near[:, 1])) if len(near) else 0.0
    x0 = width = 0.0
    for _ in range(2):
        tx = _crossings(mesh, (0.0, y0, zc), (1.0, 0.0, 0.0))
        if len(tx) < 2 or tx[-1] < radius:
            raise InvalidInputError("mug: a ray along +x at the handle's mid height does not "
                                    "cross the handle")
        x0 = 0.5 * (tx[-2] + tx[-1])
        ty = _crossings(mesh, (x0, -0.3, zc), (0.0, 1.0, 0.0))
        if len(ty) < 2:
            raise InvalidInputError("mug: a ray along y does not cross the handle's tube")
        y0 = -0.3 + 0.5 * (ty[0] + ty[1])
        width = ty[1] - ty[0]
    hg = approach_grasp("handle", np.array([x0, y0, zc]), np.array([-1.0, 0.0, 0.0]),
                        np.array([0.0, 1.0, 0.0]), float(width))
    opposite = P[P[:, 0] < -0.5 * radius]
    z = float(opposite[:, 2].max()) - RIM_DEPTH
    tr = _crossings(mesh, (0.0, 0.0, z), (-1.0, 0.0, 0.0))
    if len(tr) < 2:
        raise InvalidInputError("mug: a ray along -x below the rim does not cross the wall")
    wall = float(tr[1] - tr[0])
    rim = approach_grasp("rim", np.array([-0.5 * (tr[0] + tr[1]), 0.0, z]),
                         np.array([0.0, 0.0, -1.0]), np.array([1.0, 0.0, 0.0]), wall)
    return hg, rim

"""How a rigid body can rest on a table: the stable faces of its convex hull.

A body dropped at random onto a plane comes to rest on a face of its convex hull; it can rest
on a face when its centre of mass projects inside that face (else it topples off it onto a
neighbour). The share of random drops that end on a stable face is taken as the solid angle
the face subtends from the centre of mass (Van Oosterom & Strackee), the usual quasi-static
estimate (Wiegley et al. 1996; ``trimesh.poses.compute_stable_poses`` without its toppling
walk): a box lands on each face in proportion to the solid angle of that face from its
centre.

``stable_faces(points)`` returns the up direction of each stable face (minus its outward
normal) and its share, for the hull of ``points (N, 3)`` taken as a uniform solid (or a given
centre of mass: a thin shell's sits lower). Used by
the fit (``core.perception.depth.resting_poses``: the poses a model's mean shape can lie in)
and by the folder alignment (``core.space.alignment.resting_ups``: up candidates of a mesh).
"""

from __future__ import annotations

import numpy as np
from shapespace.core.errors import InvalidInputError

__all__ = ["solid_angles", "stable_faces"]


def solid_angles(triangles: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Solid angle ``(F,)`` (steradians) of each triangle ``(F, 3, 3)`` seen from
    ``centre (3,)`` (Van Oosterom & Strackee 1983)."""
    c = np.asarray(centre, dtype=np.float64)
    t = np.asarray(triangles, dtype=np.float64)
    a, b, d = t[:, 0] - c, t[:, 1] - c, t[:, 2] - c
    la, lb, ld = (np.linalg.norm(x, axis=1) for x in (a, b, d))
    den = (la * lb * ld + np.einsum("ij,ij->i", a, b) * ld + np.einsum("ij,ij->i", a, d) * lb
           + np.einsum("ij,ij->i", b, d) * la)
    return 2.0 * np.abs(np.arctan2(np.einsum("ij,ij->i", a, np.cross(b, d)), den))


def stable_faces(points: np.ndarray, centre: np.ndarray | None = None,
                 tolerance_deg: float = 0.0, contact: float | None = None,
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Up directions ``(K, 3)`` of the faces the convex hull of ``points (N, 3)`` can rest
    on, and their shares ``(K,)`` of random drops, in the order the faces were formed (the
    hull's facets; with ``tolerance_deg``, the groups' seeds by solid angle, largest first).

    ``centre (3,)``: the body's centre of mass; default the hull's as a uniform solid. A
    thin-walled body (a mug: its mass is its shell, the bottom the heaviest part) is better
    given the mean of points spread evenly over its surface, which sits lower.

    Faces: the hull's coplanar facets (each a polygon of triangles) and its lone triangles;
    with ``tolerance_deg`` > 0, the hull's triangles grouped greedily (largest solid angle
    first) with every unused triangle whose normal is within ``tolerance_deg`` of the seed's
    — the hull of a sampled cloud has a flat foot made of many nearly coplanar triangles,
    none of which alone holds the centre of mass. A face's normal: its triangles' normals
    weighted by their solid angles. A face is stable when the centre of mass projects
    strictly inside the polygon of its vertices (``contact``: of every hull vertex within
    ``contact`` × the hull's extent along the normal of the supporting plane — the patch a
    noisy sampled foot touches the table with); its share is its solid angle from the centre
    of mass over 4π, so the shares of all faces, stable or not, sum to 1 (the unstable ones'
    drops topple onto others and are not redistributed). Ties keep the hull's face order.
    """
    import trimesh
    from scipy.spatial import QhullError

    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 4 or not np.isfinite(p).all():
        raise InvalidInputError("stable faces need at least 4 finite points (N, 3)")
    sv = np.linalg.svd(p - p.mean(axis=0), compute_uv=False)
    if not sv[0] > 0 or sv[2] < 1e-9 * sv[0]:
        raise InvalidInputError("the points span no volume (all on a plane or a line)")
    try:
        hull = trimesh.convex.convex_hull(p)
    except (QhullError, ValueError) as exc:
        raise InvalidInputError(f"the points span no volume: {exc}") from None
    c = np.asarray(hull.center_mass if centre is None else centre, dtype=np.float64)
    if c.shape != (3,) or not np.isfinite(c).all():
        raise InvalidInputError("centre must be three finite numbers")
    V, F, N = np.asarray(hull.vertices), np.asarray(hull.faces), np.asarray(hull.face_normals)
    omega = solid_angles(V[F], c)
    if tolerance_deg > 0:
        groups, normals = _near_coplanar(N, omega, tolerance_deg)
    else:
        groups = [list(f) for f in hull.facets]
        grouped = {i for g in groups for i in g}
        groups += [[i] for i in range(len(F)) if i not in grouped]
        normals = [N[g[0]] for g in groups]
    ups, shares = [], []
    for g, n in zip(groups, normals, strict=True):
        if contact is None:
            vs = V[np.unique(F[g].ravel())]
        else:
            support = V @ n
            vs = V[support > support.max() - contact * float(np.ptp(support))]
        if len(vs) >= 3 and _projects_inside(vs, c, n):
            ups.append(-n)
            shares.append(float(omega[g].sum() / (4.0 * np.pi)))
    if not ups:
        return np.zeros((0, 3)), np.zeros(0)
    return np.asarray(ups), np.asarray(shares)


def _projects_inside(vs: np.ndarray, c: np.ndarray, n: np.ndarray) -> bool:
    """Whether ``c`` projects strictly inside the 2-D hull of ``vs`` on the plane ⟂ ``n``."""
    from scipy.spatial import ConvexHull, QhullError

    u = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    w = np.cross(n, u)
    try:
        face = ConvexHull(np.stack([vs @ u, vs @ w], axis=1))
    except (QhullError, ValueError):  # a sliver: holds nothing
        return False
    return bool(np.all(face.equations[:, :2] @ np.array([c @ u, c @ w])
                       + face.equations[:, 2] < 0))


def _near_coplanar(normals: np.ndarray, omega: np.ndarray, tolerance_deg: float
                   ) -> tuple[list[list[int]], list[np.ndarray]]:
    """Triangles grouped greedily by normal (seeds in order of solid angle), and each
    group's solid-angle-weighted unit normal."""
    cos_tol = np.cos(np.radians(tolerance_deg))
    used = np.zeros(len(omega), dtype=bool)
    groups, out = [], []
    for i in np.argsort(omega)[::-1]:
        if used[i]:
            continue
        member = (~used) & (normals @ normals[i] > cos_tol)
        used |= member
        n = np.average(normals[member], axis=0, weights=omega[member] + 1e-12)
        groups.append([int(k) for k in np.flatnonzero(member)])
        out.append(n / np.linalg.norm(n))
    return groups, out


"""How a rigid body can rest on a table: the stable faces of its convex hull.

A body dropped at random onto a plane comes to rest on a face of its convex hull; it can rest
on a face when its centre of mass projects inside that face (else it topples off it onto a
neighbour). The share of random drops that end on a stable face is taken as the solid angle
the face subtends from the centre of mass (Van Oosterom & Strackee), the usual quasi-static
estimate (Wiegley et al. 1996; ``trimesh.poses.compute_stable_poses`` without its toppling
walk): a box lands on each face in proportion to the solid angle of that face from its
centre.

``stable_faces(points)`` returns the up direction of each stable face (minus its outward
normal) and its share, for the hull of ``points (N, 3)`` taken as a uniform solid. Used by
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


def stable_faces(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Up directions ``(K, 3)`` of the faces the convex hull of ``points (N, 3)`` can rest
    on, and their shares ``(K,)`` of random drops, most likely first.

    Faces: the hull's coplanar facets (each a polygon of triangles) and its lone triangles.
    A face is stable when the hull's centre of mass (a uniform solid) projects strictly
    inside it; its share is its solid angle from the centre of mass over 4π, so the shares
    of all faces, stable or not, sum to 1 (the unstable ones' drops topple onto others and
    are not redistributed). Ties keep the hull's face order.
    """
    import trimesh
    from scipy.spatial import ConvexHull, QhullError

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
    c = np.asarray(hull.center_mass)
    V, F, N = np.asarray(hull.vertices), np.asarray(hull.faces), np.asarray(hull.face_normals)
    omega = solid_angles(V[F], c)
    groups = [list(f) for f in hull.facets]
    grouped = {i for g in groups for i in g}
    groups += [[i] for i in range(len(F)) if i not in grouped]
    ups, shares = [], []
    for g in groups:
        n = N[g[0]]
        u = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
        u /= np.linalg.norm(u)
        w = np.cross(n, u)
        vs = V[np.unique(F[g].ravel())]
        face = ConvexHull(np.stack([vs @ u, vs @ w], axis=1))
        if np.all(face.equations[:, :2] @ np.array([c @ u, c @ w]) + face.equations[:, 2] < 0):
            ups.append(-n)
            shares.append(float(omega[g].sum() / (4.0 * np.pi)))
    if not ups:
        return np.zeros((0, 3)), np.zeros(0)
    s = np.asarray(shares)
    order = np.argsort(-s, kind="stable")
    return np.asarray(ups)[order], s[order]

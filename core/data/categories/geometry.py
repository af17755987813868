"""Small mesh builders and grasp helpers shared by the procedural categories.

Gripper convention of every ground-truth grasp (a parallel-jaw gripper): the pose's frame has
``z`` = approach direction (from the gripper towards the object), ``x`` = the direction in
which the fingers close, ``y = z × x``; the position is the tool centre point (between the
fingertips). The ``opening`` parameter is the jaw distance in metres: the local part width for
the ``grasp`` pose, the width plus a clearance for the ``pre-grasp`` pose, which sits a fixed
distance back along the approach.
"""

from __future__ import annotations

import numpy as np
import trimesh
from shapespace.core.data.grasps import Grasp, Pose
from shapespace.core.transforms import matrix_to_quaternion

PRE_GRASP_DISTANCE = 0.08  # metres back along the approach
PRE_GRASP_CLEARANCE = 0.03  # metres of extra jaw opening before closing


def revolve_profile(profile: np.ndarray, sections: int = 64) -> trimesh.Trimesh:
    """Solid of revolution about z of a closed ``(r, z)`` profile ``(K, 2)`` that starts and
    ends on the axis (counter-clockwise in the (r, z) plane, so normals point outwards)."""
    return trimesh.creation.revolve(np.asarray(profile, dtype=float), sections=sections)


def tube(
    path: np.ndarray,
    ref: np.ndarray,
    half_a: float,
    half_b: float,
    sections: int = 20,
) -> trimesh.Trimesh:
    """A closed tube with elliptical cross-section swept along ``path`` ``(K, 3)``.

    The ellipse has semi-axis ``half_a`` along ``ref`` (made perpendicular to the path) and
    ``half_b`` along ``tangent × ref``; both ends are capped. Built directly (not through
    shapely) so the cross-section keeps its orientation along a curved path.
    """
    p = np.asarray(path, dtype=float)
    t = np.gradient(p, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    a = np.asarray(ref, dtype=float)[None, :] - (t @ np.asarray(ref, dtype=float))[:, None] * t
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b = np.cross(t, a)
    phi = np.linspace(0.0, 2.0 * np.pi, sections, endpoint=False)
    ring = (
        p[:, None, :]
        + half_a * np.cos(phi)[None, :, None] * a[:, None, :]
        + half_b * np.sin(phi)[None, :, None] * b[:, None, :]
    )
    k, s = len(p), sections
    verts = np.concatenate([ring.reshape(-1, 3), p[[0, -1]]])
    i, j = np.meshgrid(np.arange(k - 1), np.arange(s), indexing="ij")
    v00 = i * s + j
    v01 = i * s + (j + 1) % s
    v10 = v00 + s
    v11 = v01 + s
    # winding chosen so that normals point away from the path (checked by a positive volume)
    side = np.concatenate(
        [np.stack([v00, v11, v10], -1).reshape(-1, 3), np.stack([v00, v01, v11], -1).reshape(-1, 3)]
    )
    c0, c1 = k * s, k * s + 1
    jj = np.arange(s)
    cap0 = np.stack([np.full(s, c0), (jj + 1) % s, jj], -1)
    cap1 = np.stack([np.full(s, c1), (k - 1) * s + jj, (k - 1) * s + (jj + 1) % s], -1)
    return trimesh.Trimesh(verts, np.concatenate([side, cap0, cap1]), process=False)


def rotation_from_axes(x_axis: np.ndarray, z_axis: np.ndarray) -> np.ndarray:
    """The rotation ``(3, 3)`` whose columns are ``x``, ``y = z × x``, ``z`` (x made ⟂ z)."""
    z = np.asarray(z_axis, dtype=float)
    z = z / np.linalg.norm(z)
    x = np.asarray(x_axis, dtype=float)
    x = x - (x @ z) * z
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def approach_grasp(
    name: str, position: np.ndarray, approach: np.ndarray, closing: np.ndarray, width: float
) -> Grasp:
    """A ``pre-grasp`` then ``grasp`` pair at ``position`` ``(3,)`` approaching along
    ``approach`` ``(3,)`` with fingers closing along ``closing`` on a part ``width`` wide."""
    rot = rotation_from_axes(closing, approach)
    q = matrix_to_quaternion(rot)
    p = np.asarray(position, dtype=float)
    pre = p - PRE_GRASP_DISTANCE * rot[:, 2]
    return Grasp(
        name,
        (
            Pose("pre-grasp", pre, q, {"opening": float(width + PRE_GRASP_CLEARANCE)}),
            Pose("grasp", p.copy(), q.copy(), {"opening": float(width)}),
        ),
    )

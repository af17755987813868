"""Pure helpers for what the viewer draws: colours, display subsampling, gripper outlines.

No viser and no state here, so everything is testable without a browser.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from shapespace.core.data.grasps import Grasp
from shapespace.core.transforms import matrix_to_quaternion, quaternion_to_matrix

# The paper's colours: canonical red, observation blue, inferred (completed) shape green.
RED = (220, 40, 40)
BLUE = (40, 90, 230)
GREEN = (30, 170, 60)
GRIPPER = (60, 60, 60)
MAX_DISPLAY_POINTS = 50_000
DEFAULT_OPENING = 0.08  # metres, when a pose has no "opening" parameter


@dataclass(frozen=True)
class Framing:
    """Where to put the camera for a cloud: ``center (3,)``, ``radius`` (m), ``position (3,)``."""

    center: np.ndarray
    radius: float
    position: np.ndarray


def legend_html() -> str:
    """The colour legend shown in the panel."""

    def chip(rgb: tuple[int, int, int], text: str) -> str:
        r, g, b = rgb
        return (
            f'<div style="display:flex;align-items:center;gap:6px;font-size:0.8em">'
            f'<span style="display:inline-block;width:12px;height:12px;border-radius:2px;'
            f'background:rgb({r},{g},{b})"></span>{text}</div>'
        )

    return (
        '<div style="padding:2px 0">'
        + chip(RED, "canonical shape (template)")
        + chip(GREEN, "shape at the latent / completed shape")
        + chip(BLUE, "observed (partial) cloud")
        + chip(GRIPPER, "gripper outline; RGB axes = grasp poses (x, y, z)")
        + "</div>"
    )


def display_indices(n: int, limit: int = MAX_DISPLAY_POINTS, seed: int = 0) -> np.ndarray | None:
    """Indices of at most ``limit`` of ``n`` points to draw (sorted), or None to draw all.

    Fixed for a given ``n`` and ``seed`` so that a shape that follows the sliders keeps the
    same subset from frame to frame.
    """
    if n <= limit:
        return None
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(n, size=limit, replace=False))


def subsample(points: np.ndarray, limit: int = MAX_DISPLAY_POINTS) -> np.ndarray:
    """At most ``limit`` rows of ``points`` ``(N, 3)`` for display (the data stay whole)."""
    idx = display_indices(len(points), limit)
    return points if idx is None else points[idx]


def framing(points: np.ndarray) -> Framing:
    """A camera placement that shows all of ``points`` ``(N, 3)`` from the front-right, above.

    Objects are in a z-up frame (mug handle towards +x), so look from (+x, -y, +z).
    """
    lo, hi = points.min(axis=0), points.max(axis=0)
    center = (lo + hi) / 2.0
    radius = float(max(np.linalg.norm(hi - lo) / 2.0, 1e-3))
    direction = np.array([0.55, -1.0, 0.55])
    direction /= np.linalg.norm(direction)
    # 2.2 radii: the whole bounding sphere within a 50 degree field of view, with a margin.
    return Framing(center, radius, center + 2.2 * radius * direction)


def point_size(radius: float, n_points: int) -> float:
    """Point size in metres for ``n_points`` spread over an object of bounding ``radius``.

    About the spacing of ``n_points`` on a sphere of that radius (3.5 r / sqrt(N)) times 0.2,
    so a sparse model still reads as a surface and a dense one does not turn into a blob.
    """
    spacing = 3.5 * radius / np.sqrt(max(int(n_points), 1))
    return float(np.clip(0.2 * spacing, 2e-4, 0.05))


def pose_arrays(grasps: Sequence[Grasp]) -> tuple[np.ndarray, np.ndarray]:
    """All control poses of ``grasps`` as ``wxyz (K, 4)`` and ``positions (K, 3)``."""
    poses = [p for g in grasps for p in g.poses]
    if not poses:
        return np.zeros((0, 4)), np.zeros((0, 3))
    return (
        np.array([p.quaternion for p in poses], dtype=float),
        np.array([p.position for p in poses], dtype=float),
    )


def gripper_segments(grasps: Sequence[Grasp], finger: float = 0.03) -> np.ndarray:
    """Outline of a parallel-jaw gripper at every pose: ``(5 K, 2, 3)`` line segments.

    Convention of ``core.data.categories`` grasps: the pose's +z is the approach direction (gripper
    towards object), the fingers close along +-x, the position is the tool centre point between
    the fingertips, ``opening`` is the jaw distance (after warping, so it scales with the
    object). Each outline: two fingers of length ``finger`` (m), the palm joining them, a wrist
    stem, and a mark on the closing axis at the tool centre point.
    """
    segs = []
    for g in grasps:
        for p in g.poses:
            h = float(p.params.get("opening", DEFAULT_OPENING)) / 2.0
            f = float(finger)
            local = np.array(
                [
                    [[-h, 0, 0], [-h, 0, -f]],  # finger 1
                    [[h, 0, 0], [h, 0, -f]],  # finger 2
                    [[-h, 0, -f], [h, 0, -f]],  # palm
                    [[0, 0, -f], [0, 0, -1.5 * f]],  # wrist
                    [[-0.2 * f, 0, 0], [0.2 * f, 0, 0]],  # tool centre point mark
                ],
                dtype=float,
            )
            R = quaternion_to_matrix(p.quaternion)
            segs.append(local @ R.T + p.position)
    if not segs:
        return np.zeros((0, 2, 3))
    return np.concatenate(segs, axis=0)


def rpy_to_quaternion(rpy_deg: Sequence[float]) -> np.ndarray:
    """Quaternion ``[w, x, y, z]`` of roll-pitch-yaw angles (degrees, R = Rz Ry Rx)."""
    r, p, y = np.radians(np.asarray(rpy_deg, dtype=float))
    cx, sx, cy, sy, cz, sz = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return matrix_to_quaternion(Rz @ Ry @ Rx)


def quaternion_to_rpy(q: Sequence[float]) -> np.ndarray:
    """Roll-pitch-yaw angles in degrees ``(3,)`` of a quaternion (inverse of rpy_to_quaternion)."""
    R = quaternion_to_matrix(np.asarray(q, dtype=float))
    pitch = np.arcsin(np.clip(-R[2, 0], -1.0, 1.0))
    if abs(np.cos(pitch)) > 1e-6:
        roll = np.arctan2(R[2, 1], R[2, 2])
        yaw = np.arctan2(R[1, 0], R[0, 0])
    else:  # gimbal lock: put everything into yaw
        roll = 0.0
        yaw = np.arctan2(-R[0, 1], R[1, 1])
    return np.degrees([roll, pitch, yaw])


def direction_from_angles(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """Unit viewing direction ``(3,)`` (object to camera) from azimuth about +z and elevation."""
    a, e = np.radians(azimuth_deg), np.radians(elevation_deg)
    return np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])

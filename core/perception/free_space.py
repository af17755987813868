"""Free space: where a depth camera saw through, no completed surface may stand.

A depth reading at a pixel says the ray was empty up to that depth; a completed point in front
of every reading around its pixel is one the camera would have seen, and did not. The window
forgives a silhouette a few millimetres off.
"""

from __future__ import annotations

import numpy as np
from shapespace.core.perception.camera import project

FREE_SPACE_MARGIN = 0.015  # metres in front of the measured depth: sensor noise + fit error
FREE_SPACE_WINDOW = 3  # pixels each side (7 x 7: ~1 cm at 0.7 m on a Kinect-class camera)


def free_space_violation(completed: np.ndarray, depth: np.ndarray, intrinsics,
                         margin: float = FREE_SPACE_MARGIN,
                         window: int = FREE_SPACE_WINDOW) -> float:
    """Fraction of ``completed (M, 3)`` (camera frame, metres) that the camera would have seen
    in front of what it measured: inside the image and more than ``margin`` nearer than every
    depth reading ``(H, W)`` (metres) within ``window`` pixels of its pixel. Points behind a
    measurement are occluded and fine; pixels without a reading (NaN, ≤ 0) say nothing; the
    window forgives a silhouette a few millimetres off (a completed rim one pixel past the
    measured one lies in front of the table behind it)."""
    p = np.asarray(completed, dtype=float).reshape(-1, 3)
    depth = np.asarray(depth, dtype=float)
    h, w = depth.shape
    uv = np.rint(project(p, intrinsics.with_size(w, h)))
    with np.errstate(invalid="ignore"):
        inside = (p[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (
            uv[:, 1] < h)
    u, v = uv[inside, 0].astype(int), uv[inside, 1].astype(int)
    r = np.arange(-window, window + 1)
    uu = np.clip(u[:, None, None] + r[None, None, :], 0, w - 1)  # (K, 1, 2w+1)
    vv = np.clip(v[:, None, None] + r[None, :, None], 0, h - 1)  # (K, 2w+1, 1)
    patch = depth[vv, uu].reshape(len(u), len(r) ** 2)  # (K, (2w+1)^2); K may be 0
    with np.errstate(invalid="ignore"):
        patch = np.where(patch > 0, patch, np.inf)  # no reading: no constraint
        nearest = patch.min(axis=1)
        seen_through = np.isfinite(nearest) & (p[inside, 2] < nearest - margin)
    return float(seen_through.sum() / max(len(p), 1))

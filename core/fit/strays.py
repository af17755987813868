"""Stray points: the isolated points of an observed cloud (a depth sensor's flying pixels, what
a segmentation left of the background, dust), found and left out before a fit.

Why it matters here: the fit works on farthest-point subsets of the observation
(``core.fit.inference``), and a farthest-point subset takes the points farthest from the others
first, so a few percent of strays scattered around the object fill most of the coarse
subset the multi-start sees. Measured on held-out mug views with 10 % of uniform strays in
a 30 cm box: completion error 52 mm kept, 2.5 mm left out, 2.3 mm with none; fit quality
0.00 kept (``benchmarks/bench_strays.py``; docs/DESIGN.md, "Stray points").

A point is a stray when it lies in a small connected group: points closer than
``STRAY_RADIUS`` × the cloud's median distance to its 4th nearest neighbour are linked, and
groups of fewer than ``STRAY_GROUP`` of the cloud's points (and at least 3) are strays. A
surface, however it was sampled, is one large group (or a few: a handle cut off by
occlusion keeps its dozens of points); a scattered point is a group of one.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

__all__ = ["STRAY_GROUP", "STRAY_MIN_SHARE", "STRAY_RADIUS", "drop_strays", "stray_mask"]

STRAY_RADIUS = 3.0  # × the median 4th-neighbour distance: links a surface's sparse parts
STRAY_GROUP = 0.005  # groups below this share of the cloud are strays
# strays are left out only when they are at least this share of the cloud: a clean view's
# sparse edges make up to 0.5 % of tiny groups (measured on the grasp trials' 264 views);
# that few cannot move a fit, and leaving them keeps clean fits exactly as they were
STRAY_MIN_SHARE = 0.01
_NEIGHBOUR = 4


def stray_mask(points: np.ndarray, radius: float = STRAY_RADIUS,
               group: float = STRAY_GROUP) -> np.ndarray:
    """``(N,)`` bool: ``True`` for the points of ``points`` ``(N, 3)`` that lie in groups of
    fewer than ``max(3, group · N)`` points, points being linked when closer than ``radius``
    × the median distance to their 4th nearest neighbour."""
    P = np.asarray(points, dtype=float)
    n = len(P)
    small = int(math.ceil(max(3.0, group * n)))  # groups of fewer points are strays
    if n <= max(_NEIGHBOUR, small):
        return np.zeros(n, dtype=bool)
    tree = cKDTree(P)
    d, _ = tree.query(P, k=max(_NEIGHBOUR, small - 1) + 1)
    link = radius * float(np.median(d[:, _NEIGHBOUR]))
    if not link > 0:  # duplicates: no spacing to judge by
        return np.zeros(n, dtype=bool)
    # a point linked to small - 1 others is in a large group; a small group's points all
    # have fewer links, so only those candidates need the group search (few on a clean view)
    candidates = np.flatnonzero(d[:, small - 1] > link)
    mask = np.zeros(n, dtype=bool)
    if len(candidates) == 0:
        return mask
    local = np.full(n, -1)
    local[candidates] = np.arange(len(candidates))
    rows, cols, attached = [], [], np.zeros(len(candidates), dtype=bool)
    for i, near in enumerate(tree.query_ball_point(P[candidates], link)):
        j = local[np.asarray(near, dtype=int)]
        attached[i] = bool((j < 0).any())  # linked to a large group's point
        rows.append(np.full(int((j >= 0).sum()), i))
        cols.append(j[j >= 0])
    m = len(candidates)
    graph = coo_matrix((np.ones(sum(map(len, rows))), (np.concatenate(rows),
                                                       np.concatenate(cols))), shape=(m, m))
    _, label = connected_components(graph, directed=False)
    sizes = np.bincount(label)
    in_large = np.bincount(label, weights=attached) > 0
    mask[candidates] = ((sizes < small) & ~in_large)[label]
    return mask


def drop_strays(points: np.ndarray, min_share: float = STRAY_MIN_SHARE,
                ) -> tuple[np.ndarray, str | None]:
    """``points`` ``(N, 3)`` without their strays (:func:`stray_mask`) and a note saying how
    many were left out; ``points`` itself and ``None`` when the strays are fewer than
    ``min_share`` of the cloud, or when leaving them out would leave less than half of it
    (then the cloud is sparse throughout, not strewn with strays)."""
    P = np.asarray(points, dtype=float)
    stray = stray_mask(P)
    k = int(stray.sum())
    if k == 0 or k < min_share * len(P) or k > len(P) / 2:
        return points, None
    return P[~stray], (f"left out {k} stray points ({k / len(P):.0%} of the cloud: isolated "
                       "points away from the object's surface, e.g. flying pixels)")

"""A transform tree like ROS's tf: static and timed transforms, chained lookups at a stamp.

Each frame has at most one parent (as in tf). An edge ``parent → child`` holds the 4×4
transform that maps points in the child frame into the parent frame (``p_parent = T p_child``),
as a ``geometry_msgs/TransformStamped`` does (``header.frame_id`` = parent,
``child_frame_id`` = child). Static edges (``/tf_static``) hold at every time; dynamic ones
(``/tf``) are sampled and interpolated between the two samples around a stamp (translation
linearly, rotation by slerp). A stamp outside a dynamic edge's samples by more than
``tolerance_ns`` is an error naming the edge and the samples' span, never an extrapolation.

Memory is bounded: a dynamic edge keeps the samples of the last ``cache_ns`` (default 10 s,
tf's default) and at most ``max_samples`` of them.

Times are integer nanoseconds (ROS stamps). Frame names lose a leading ``/`` (ROS 1 style).
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field

import numpy as np
from shapespace.core.errors import InvalidInputError
from shapespace.core.transforms import matrix_to_quaternion, quaternion_to_matrix

MAX_FRAMES = 10_000  # a tf tree of more frames than this is not a robot's


def frame_name(name: str) -> str:
    """A frame id without its ROS 1 leading slash."""
    return str(name).lstrip("/")


def transform_matrix(translation, quaternion) -> np.ndarray:
    """The 4×4 transform of ``translation (3,)`` metres and ``quaternion (4,)`` [w, x, y, z]."""
    T = np.eye(4)
    T[:3, :3] = quaternion_to_matrix(np.asarray(quaternion, dtype=float))
    T[:3, 3] = np.asarray(translation, dtype=float)
    return T


def interpolate(T0: np.ndarray, T1: np.ndarray, alpha: float) -> np.ndarray:
    """The transform ``alpha`` ∈ [0, 1] of the way from ``T0`` to ``T1`` (4×4 each):
    translation linear, rotation by slerp along the shorter arc."""
    q0 = matrix_to_quaternion(T0[:3, :3])
    q1 = matrix_to_quaternion(T1[:3, :3])
    dot = float(np.dot(q0, q1))
    if dot < 0.0:
        q1, dot = -q1, -dot
    if dot > 0.9995:  # nearly the same rotation: normalised lerp is exact enough
        q = q0 + alpha * (q1 - q0)
    else:
        theta = np.arccos(dot)
        q = (np.sin((1 - alpha) * theta) * q0 + np.sin(alpha * theta) * q1) / np.sin(theta)
    t = (1 - alpha) * T0[:3, 3] + alpha * T1[:3, 3]
    return transform_matrix(t, q / np.linalg.norm(q))


@dataclass
class _Edge:
    parent: str
    static: bool
    stamps: list[int] = field(default_factory=list)
    transforms: list[np.ndarray] = field(default_factory=list)


class TfTree:
    """Transforms between named frames, fed message by message, looked up at a stamp."""

    def __init__(self, cache_ns: int = 10_000_000_000, max_samples: int = 10_000,
                 tolerance_ns: int = 0) -> None:
        self.cache_ns = int(cache_ns)
        self.max_samples = int(max_samples)
        self.tolerance_ns = int(tolerance_ns)
        self._edges: dict[str, _Edge] = {}  # child -> its edge to the parent

    @property
    def frames(self) -> list[str]:
        """Every frame named so far, sorted."""
        names = set(self._edges) | {e.parent for e in self._edges.values()}
        return sorted(names)

    def add(self, parent: str, child: str, stamp_ns: int, transform: np.ndarray,
            static: bool = False) -> None:
        """Record ``parent → child`` = ``transform (4, 4)`` (child points into the parent)."""
        parent, child = frame_name(parent), frame_name(child)
        T = np.asarray(transform, dtype=float)
        if not parent or not child or parent == child:
            raise InvalidInputError(f"transform {parent!r} -> {child!r}: needs two frame names")
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise InvalidInputError(f"transform {parent!r} -> {child!r} is not a finite 4x4")
        edge = self._edges.get(child)
        if edge is None or edge.parent != parent or edge.static != static:
            if edge is None and len(self._edges) >= MAX_FRAMES:
                raise InvalidInputError(f"over {MAX_FRAMES} frames in the tf tree")
            # a frame that changes parent starts over (tf does the same: the newest wins)
            edge = self._edges[child] = _Edge(parent, bool(static))
        if static:
            edge.stamps, edge.transforms = [int(stamp_ns)], [T]
            return
        stamp = int(stamp_ns)
        i = bisect.bisect_right(edge.stamps, stamp)
        if i and edge.stamps[i - 1] == stamp:
            edge.transforms[i - 1] = T
        else:
            edge.stamps.insert(i, stamp)
            edge.transforms.insert(i, T)
        newest = edge.stamps[-1]
        drop = bisect.bisect_left(edge.stamps, newest - self.cache_ns)
        drop = max(drop, len(edge.stamps) - self.max_samples)
        if drop > 0:
            del edge.stamps[:drop]
            del edge.transforms[:drop]

    def _edge_at(self, child: str, stamp_ns: int) -> np.ndarray:
        edge = self._edges[child]
        if edge.static:
            return edge.transforms[0]
        s = edge.stamps
        i = bisect.bisect_left(s, stamp_ns)
        if i < len(s) and s[i] == stamp_ns:
            return edge.transforms[i]
        if 0 < i < len(s):
            alpha = (stamp_ns - s[i - 1]) / (s[i] - s[i - 1])
            return interpolate(edge.transforms[i - 1], edge.transforms[i], alpha)
        nearest = 0 if i == 0 else len(s) - 1
        if abs(s[nearest] - stamp_ns) <= self.tolerance_ns:
            return edge.transforms[nearest]
        raise InvalidInputError(
            f"no transform {edge.parent} -> {child} at t = {stamp_ns * 1e-9:.3f} s "
            f"(its samples span {s[0] * 1e-9:.3f} .. {s[-1] * 1e-9:.3f} s)"
        )

    def _chain(self, frame: str) -> list[str]:
        """``frame`` and its ancestors up to the root."""
        out = [frame]
        while out[-1] in self._edges:
            out.append(self._edges[out[-1]].parent)
            if len(out) > MAX_FRAMES:
                raise InvalidInputError(f"the tf tree has a loop through {frame!r}")
        return out

    def lookup(self, target: str, source: str, stamp_ns: int) -> np.ndarray:
        """The 4×4 transform of ``source``-frame points into the ``target`` frame at
        ``stamp_ns``, chained through the tree (``InvalidInputError`` when the frames are not
        connected or a dynamic edge has no sample near the stamp)."""
        target, source = frame_name(target), frame_name(source)
        known = set(self.frames)
        for name, what in ((target, "target"), (source, "source")):
            if name not in known:
                raise InvalidInputError(
                    f"{what} frame {name!r} is not in the tf tree (frames: "
                    f"{', '.join(self.frames[:20]) or 'none'})"
                )
        up_s, up_t = self._chain(source), self._chain(target)
        common = next((f for f in up_s if f in set(up_t)), None)
        if common is None:
            raise InvalidInputError(
                f"frames {source!r} and {target!r} are not connected in the tf tree "
                f"(roots {up_s[-1]!r} and {up_t[-1]!r})"
            )
        stamp = int(stamp_ns)

        def to_ancestor(chain: list[str]) -> np.ndarray:
            T = np.eye(4)
            for child in chain[: chain.index(common)]:
                T = self._edge_at(child, stamp) @ T
            return T

        return np.linalg.inv(to_ancestor(up_t)) @ to_ancestor(up_s)

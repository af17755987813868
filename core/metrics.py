"""How far a prediction is from the truth: the paper's completion error, Chamfer, grasp errors.

Nearest-neighbour metrics on point clouds ``(N, 3)`` (metres in, m² or fractions out) and the
grasp-transfer errors (mm, degrees). Used by the experiments (``core.evaluation.fits``) and by the
fit's own quality figure (``core.fit.inference``).

Surface distances (:func:`surface_distances`): true ↔ completed *surface*, both directions,
RMS and 95th percentile, metres. Each surface is sampled uniformly by area (seeded) and each
sample's exact distance to the other surface's triangles is taken (``trimesh.proximity``
point-to-triangle, not to the other's vertices): what a point metric on M = 1,000 dots
cannot see, since even a perfect 1,000-point sample of a mug lies mm from its own surface.
:func:`surface_samples` keeps the per-sample distances (with the points) that it summarises.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from shapespace.core.errors import InvalidInputError
from shapespace.core.transforms import quaternion_angle

if TYPE_CHECKING:
    from shapespace.core.data.grasps import Grasp


def _nn_squared(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Squared distance ``(N,)`` from every row of ``a`` ``(N, 3)`` to its nearest row of ``b``."""
    from scipy.spatial import cKDTree

    d, _ = cKDTree(b).query(a, k=1)
    return d * d


def _cloud(x: Any, where: str) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.ndim != 2 or a.shape[1] != 3 or len(a) == 0:
        raise InvalidInputError(f"{where}: expected a non-empty (N, 3) array")
    if not np.all(np.isfinite(a)):
        raise InvalidInputError(f"{where}: points must be finite")
    return a


def completion_error(gt: np.ndarray, predicted: np.ndarray) -> float:
    """The paper's error: ``(1/N) Σ_n min_m |gt_n - predicted_m|²`` (m² for metres).

    ``gt`` ``(N, 3)`` is the noiseless full ground-truth shape, ``predicted`` ``(M, 3)``.
    """
    return float(_nn_squared(_cloud(gt, "gt"), _cloud(predicted, "predicted")).mean())


def chamfer(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric Chamfer distance: mean squared NN distance a→b plus b→a (m² for metres)."""
    a, b = _cloud(a, "a"), _cloud(b, "b")
    return float(_nn_squared(a, b).mean() + _nn_squared(b, a).mean())


def fraction_within(points: np.ndarray, reference: np.ndarray, tau: float) -> float:
    """Fraction of rows of ``points`` ``(N, 3)`` within ``tau`` of ``reference`` ``(M, 3)``
    (the fit's ``fit_quality``; no input checks: the caller's clouds are already valid)."""
    from scipy.spatial import cKDTree

    d, _ = cKDTree(reference).query(points, k=1)
    return float((d <= tau).mean())


def rms_radius(points: np.ndarray) -> float:
    """RMS distance of ``points`` ``(N, 3)`` from their centroid (metres for metres)."""
    return math.sqrt(float(((points - points.mean(0)) ** 2).sum(1).mean()))


def grasp_errors(
    predicted: Sequence[Grasp],
    truth: Sequence[Grasp],
    *,
    orientation: bool = True,
    last_only: bool = False,
) -> tuple[float, float]:
    """Mean position error (mm) and mean orientation error (degrees) over matched poses.

    Grasps are matched by name, their poses by index (both must have the same number of
    poses); ``last_only`` uses only the last pose of each grasp (the grasp itself, after
    approach / pre-grasp poses). ``InvalidInputError`` if no grasp name is shared. With
    ``orientation=False`` the second value is ``nan``.
    """
    by_name = {g.name: g for g in truth}
    pos, ang = [], []
    for g in predicted:
        t = by_name.get(g.name)
        if t is None:
            continue
        if len(t.poses) != len(g.poses):
            raise InvalidInputError(
                f"grasp {g.name!r}: {len(g.poses)} predicted poses but {len(t.poses)} true"
            )
        pairs = list(zip(g.poses, t.poses, strict=True))
        for p, q in pairs[-1:] if last_only else pairs:
            pos.append(float(np.linalg.norm(np.asarray(p.position) - np.asarray(q.position))))
            if orientation:
                ang.append(float(quaternion_angle(p.quaternion, q.quaternion)))
    if not pos:
        raise InvalidInputError("no grasp name is shared by prediction and truth")
    deg = math.degrees(float(np.mean(ang))) if orientation else math.nan
    return 1000.0 * float(np.mean(pos)), deg


@dataclass(frozen=True)
class SurfaceDistances:
    """Distances between a true and a completed surface, metres: from samples of the true
    surface to the completed one (``true_to_completed_*``: what is missed) and back
    (``completed_to_true_*``: what is invented), RMS and 95th percentile."""

    true_to_completed_rms: float
    true_to_completed_p95: float
    completed_to_true_rms: float
    completed_to_true_p95: float

    @property
    def rms(self) -> float:
        """Both directions together: ``sqrt((a² + b²) / 2)`` of the two RMS distances."""
        return math.sqrt(0.5 * (self.true_to_completed_rms**2 + self.completed_to_true_rms**2))


def _mesh(x: Any, where: str):
    import trimesh

    if not isinstance(x, trimesh.Trimesh) or len(x.faces) == 0:
        raise InvalidInputError(f"{where}: expected a non-empty triangle mesh")
    if not np.all(np.isfinite(x.vertices)):
        raise InvalidInputError(f"{where}: vertices must be finite")
    return x


def point_to_mesh(points: np.ndarray, mesh: Any) -> np.ndarray:
    """Exact distance ``(N,)`` (metres) from every point ``(N, 3)`` to the nearest point on
    ``mesh``'s triangles (a ``trimesh.Trimesh``; open meshes are fine)."""
    from trimesh.proximity import closest_point

    pts = _cloud(points, "points")
    _, d, _ = closest_point(_mesh(mesh, "mesh"), pts)
    return np.asarray(d, dtype=float)


def sample_surface(mesh: Any, n: int, seed: int = 0) -> np.ndarray:
    """``n`` points ``(n, 3)`` uniform by area on ``mesh``'s triangles (seeded)."""
    import trimesh

    pts, _ = trimesh.sample.sample_surface(_mesh(mesh, "mesh"), int(n), seed=seed)
    return np.asarray(pts, dtype=float)


@dataclass(frozen=True)
class SurfaceSamples:
    """The per-sample distances :class:`SurfaceDistances` summarises, metres: ``true_points
    (N, 3)`` area-uniform on the true surface and ``true_to_completed (N,)`` their distances to
    the completed one; ``completed_points (N, 3)`` and ``completed_to_true (N,)`` back."""

    true_points: np.ndarray
    true_to_completed: np.ndarray
    completed_points: np.ndarray
    completed_to_true: np.ndarray

    def summary(self) -> SurfaceDistances:
        """RMS and 95th percentile of each direction."""
        a, b = self.true_to_completed, self.completed_to_true
        return SurfaceDistances(
            float(np.sqrt(np.mean(a * a))), float(np.percentile(a, 95)),
            float(np.sqrt(np.mean(b * b))), float(np.percentile(b, 95)),
        )


def surface_samples(
    true_mesh: Any, completed: Any, samples: int = 4000, seed: int = 0
) -> SurfaceSamples:
    """``samples`` area-uniform points of each surface (``trimesh.Trimesh`` each; the true
    one seeded ``seed``, the completed one ``seed + 1``) and each point's exact distance to
    the other surface (module docstring)."""
    if not isinstance(samples, int) or samples < 10:
        raise InvalidInputError("samples must be an integer >= 10")
    a_pts = sample_surface(true_mesh, samples, seed)
    b_pts = sample_surface(completed, samples, seed + 1)
    return SurfaceSamples(a_pts, point_to_mesh(a_pts, completed),
                          b_pts, point_to_mesh(b_pts, true_mesh))


def surface_distances(
    true_mesh: Any, completed: Any, samples: int = 4000, seed: int = 0
) -> SurfaceDistances:
    """True ↔ completed surface distances (``trimesh.Trimesh`` each, metres), from
    ``samples`` area-uniform points of each surface (:func:`surface_samples`)."""
    return surface_samples(true_mesh, completed, samples, seed).summary()

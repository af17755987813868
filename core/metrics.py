"""How far a prediction is from the truth: the paper's completion error, Chamfer, grasp errors.

Nearest-neighbour metrics on point clouds ``(N, 3)`` (metres in, m² or fractions out) and the
grasp-transfer errors (mm, degrees). Used by the experiments (``core.evaluation.fits``) and by the
fit's own quality figure (``core.fit.inference``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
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

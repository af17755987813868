"""The CPD registrations of a training set: reduced clouds, one run per job, in parallel.

Every run goes to worker processes (``core.executors``), even with one worker: each then
sees the same single-threaded BLAS, so a model does not depend on the worker count.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from concurrent.futures import Executor
from typing import Any

import numpy as np
from shapespace.core.data.sampling import farthest_point_indices, voxel_downsample
from shapespace.core.errors import InvalidInputError
from shapespace.core.executors import run_keyed
from shapespace.core.space.model import field_kernel
from shapespace.core.space.params import TrainParams, worker_count


def rms_frame(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Centroid ``(3,)`` and RMS radius about it."""
    center = points.mean(axis=0)
    scale = float(np.sqrt(np.mean(np.sum((points - center) ** 2, axis=1))))
    if not scale > 0.0:
        raise InvalidInputError("canonical cloud has zero extent")
    return center, scale


def reduce_cloud(points: np.ndarray, n_target: int) -> np.ndarray:
    """About ``n_target`` points (exactly, when there are more) of an ``(N, 3)`` cloud.

    A voxel filter first (even density, as in the method), then farthest-point sampling to
    the exact count.
    """
    if points.shape[0] <= n_target:
        return points.copy()
    reduced = voxel_downsample(points, n_target)
    if reduced.shape[0] == n_target:
        return reduced
    if reduced.shape[0] < n_target:  # the bisection undershot: aim a little higher
        reduced = voxel_downsample(points, int(math.ceil(1.1 * n_target)))
        if reduced.shape[0] < n_target:
            reduced = points
    # Farthest-point sampling to the exact count, from the point nearest the centroid, the
    # chosen points kept in their original order.
    start = int(np.argmin(np.sum((reduced - reduced.mean(axis=0)) ** 2, axis=1)))
    return reduced[np.sort(farthest_point_indices(reduced, n_target, start=start))]


def register(
    source: np.ndarray,
    target: np.ndarray,
    beta: float,
    lam: float,
    w: float,
    max_iterations: int,
    tolerance: float,
    method: str,
) -> tuple[np.ndarray, float, int]:
    """One CPD run of ``source (M, 3)`` onto ``target (N, 3)``: weights ``(M, 3)``, fit error,
    iterations (top level so that worker processes can import it)."""
    from shapespace.core.registration.cpd import nonrigid_cpd

    res = nonrigid_cpd(
        source,
        target,
        beta=beta,
        lam=lam,
        w=w,
        max_iterations=max_iterations,
        tolerance=tolerance,
        normalize=False,
        method=method,
    )
    deformed = source + field_kernel(source, source, beta) @ res.weights
    return np.asarray(res.weights, dtype=float), fit_error(target, deformed), int(res.iterations)


def energy_row(
    source: np.ndarray, targets: Sequence[np.ndarray], *cpd: Any
) -> tuple[float, ...]:
    """Fit errors of one candidate ``source (M, 3)`` registered to each of ``targets``
    (``cpd``: the rest of :func:`register`'s arguments)."""
    return tuple(register(source, t, *cpd)[1] for t in targets)


def fit_error(target: np.ndarray, deformed: np.ndarray) -> float:
    """Mean squared distance from each target point to the nearest deformed point."""
    from scipy.spatial import cKDTree

    d, _ = cKDTree(deformed).query(target)
    return float(np.mean(d * d))


def run_jobs(
    jobs: Mapping[Any, tuple], params: TrainParams, executor: Executor | None, desc: str,
    progress: bool,
) -> dict[Any, tuple[np.ndarray, float, int]]:
    """CPD jobs ``{key: register args}`` on ``executor`` (or a fresh one for ``params``: the
    local pool, or the cluster at ``params.scheduler``); results keyed by job (order-free).

    Always in worker processes, even for one worker: every run then sees the same
    single-threaded BLAS, so results do not depend on the worker count (bit for bit).
    """
    return run_keyed(register, jobs, executor=executor, scheduler=params.scheduler,
                     workers=worker_count(params), desc=desc, unit="cpd", progress=progress)

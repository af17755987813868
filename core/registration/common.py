"""Shared pieces of CPD (:mod:`shapespace.core.registration.cpd`): input checks, the working frame,
BLAS threads, method choice and read-only results. Internal to the ``cpd*`` modules."""

from __future__ import annotations

import contextlib
import math
import numbers
import os
from collections.abc import Iterator
from typing import Literal

import numpy as np
from shapespace.core.errors import InvalidInputError

Method = Literal["auto", "dense", "fast", "accel"]
Criterion = Literal["sigma2", "likelihood", "objective"]

#: ``method="auto"`` uses the fast path when the source or the target has more points.
AUTO_FAST_POINTS = 1200


def _as_cloud(points: object, name: str, min_points: int = 1) -> np.ndarray:
    """``points`` as a C-contiguous float64 ``(K, D)`` array with D in {2, 3}, or raise."""
    try:
        a = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{name} is not a numeric array: {exc}") from None
    if a.ndim != 2 or a.shape[1] not in (2, 3):
        raise InvalidInputError(f"{name} must have shape (K, 2) or (K, 3), got {a.shape}")
    if a.shape[0] < min_points:
        raise InvalidInputError(f"{name} needs at least {min_points} points, got {a.shape[0]}")
    if not np.all(np.isfinite(a)):
        raise InvalidInputError(f"{name} contains NaN or infinite coordinates")
    return np.ascontiguousarray(a)


def _check_pair(source: object, target: object) -> tuple[np.ndarray, np.ndarray]:
    Y = _as_cloud(source, "source", min_points=2)
    X = _as_cloud(target, "target", min_points=2)
    if X.shape[1] != Y.shape[1]:
        raise InvalidInputError(
            f"source and target dimensions differ: {Y.shape[1]} vs {X.shape[1]}"
        )
    return Y, X


def _check_common(w: float, max_iterations: int, tolerance: float, method: str,
                  criterion: str) -> None:
    if not (isinstance(w, numbers.Real) and 0.0 <= float(w) < 1.0):
        raise InvalidInputError(f"w must be in [0, 1), got {w!r}")
    if isinstance(max_iterations, bool) or not isinstance(max_iterations, int | np.integer) \
            or max_iterations < 0:
        raise InvalidInputError(f"max_iterations must be an integer >= 0, got {max_iterations!r}")
    if not (isinstance(tolerance, numbers.Real) and math.isfinite(tolerance) and tolerance >= 0):
        raise InvalidInputError(f"tolerance must be a finite number >= 0, got {tolerance!r}")
    if method not in ("auto", "dense", "fast", "accel"):
        raise InvalidInputError(
            f"method must be 'auto', 'dense', 'fast' or 'accel', got {method!r}"
        )
    if criterion not in ("sigma2", "likelihood", "objective"):
        raise InvalidInputError(
            f"criterion must be 'sigma2', 'likelihood' or 'objective', got {criterion!r}"
        )


def _positive(value: float, name: str) -> float:
    if not (isinstance(value, numbers.Real) and math.isfinite(value) and value > 0):
        raise InvalidInputError(f"{name} must be a finite number > 0, got {value!r}")
    return float(value)


@contextlib.contextmanager
def blas_thread_limit(n: int | None) -> Iterator[None]:
    """Cap BLAS/LAPACK threads at ``n`` while CPD runs (``None``: leave them alone).

    CPD's per-iteration BLAS calls are small (a K×K Cholesky, M×K GEMMs); with the cores
    shared, OpenBLAS's worker threads spin, and the same run took 31 s instead of 4 s
    (4000 points, 2 busy cores).
    """
    if n is None:
        yield
        return
    if isinstance(n, bool) or not isinstance(n, numbers.Integral) or n < 1:
        raise InvalidInputError(f"blas_threads must be an integer >= 1 or None, got {n!r}")
    from threadpoolctl import threadpool_limits  # here: ~70 ms of imports

    with threadpool_limits(limits=int(n), user_api="blas"):
        yield


def resolve_threads(threads: int | None) -> int:
    """``threads`` checked; ``None``: the cores this process may run on."""
    if threads is None:
        try:
            return max(1, len(os.sched_getaffinity(0)))
        except AttributeError:  # not on Linux
            return max(1, os.cpu_count() or 1)
    if isinstance(threads, bool) or not isinstance(threads, numbers.Integral) or threads < 1:
        raise InvalidInputError(f"threads must be an integer >= 1 or None, got {threads!r}")
    return int(threads)


@contextlib.contextmanager
def thread_runner(threads: int) -> Iterator:
    """``run(fn, items) -> list``: ``fn`` over ``items`` in order, on ``threads`` threads.

    The work items are fixed by the caller (not by ``threads``), and results come back in
    item order, so sums over them do not depend on the number of threads. NumPy releases
    the GIL in its kernels, so the threads run in parallel.
    """
    if threads <= 1:
        yield lambda fn, items: [fn(i) for i in items]
        return
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=threads, thread_name_prefix="cpd") as pool:
        yield lambda fn, items: list(pool.map(fn, items))


def _choose_method(method: str, M: int, N: int) -> str:
    if method == "auto":
        return "fast" if max(M, N) > AUTO_FAST_POINTS else "dense"
    return method


def _frame(Y: np.ndarray, normalize: bool) -> tuple[np.ndarray, float]:
    """Shared frame (centre, scale): the source's centroid and RMS radius (scale 1 if off)."""
    center = Y.mean(axis=0)
    if not normalize:
        return center, 1.0  # a pure translation changes nothing in CPD but rounding
    rms = float(np.sqrt(np.mean(np.sum((Y - center) ** 2, axis=1))))
    if not rms > 0:
        raise InvalidInputError("source points are all identical")
    return center, rms


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype=np.float64)
    a.setflags(write=False)
    return a


def _progress_bar(enabled: bool, total: int, desc: str):  # noqa: ANN202 - tqdm or None
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, leave=False)

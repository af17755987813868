"""The latent shape space of a category (METHOD.md §2; the paper's Algorithm 1).

A canonical shape C ``(M, 3)`` is registered to every training instance with non-rigid CPD,
giving one weight matrix W_i ``(M, 3)`` per instance (the deformation is ``C + G W``, with the
Gaussian kernel ``G`` ``(M, M)`` of the canonical points). PCA (EM algorithm, Roweis 1998)
reduces them to ``q`` components; a latent vector ``x (q,)`` stands for the weights
``W(x) = reshape(mu + s * (A x))``. Two feature choices (``TrainParams.features``):

- ``"displacement"`` (default): PCA of the displacements ``vec(G W_i)``, centred. Each
  principal direction is a combination of training displacements, so the same combination of
  the training W gives its weights ``A_k`` exactly (no inverse of the ill-conditioned G);
  ``s = 1``. On held-out generated mugs it represents CPD's own deformation 3.4x better with
  a quarter of the components (docs/DESIGN.md, "features").
- ``"weights"``: the paper's literal recipe, PCA of the standardised ``vec(W_i)``; ``A = L``.
  W is G^-1 of a smooth field, so it carries large, inconsistent high-frequency parts
  (points sliding along the surface) that standardisation then weights like signal.

Frames: everything inside a model lives in one normalised frame per category, the canonical
cloud's centroid and RMS radius: ``x_m = center + scale * x_n``. CPD's ``beta`` and ``lam``
are meant in that frame. Every public function takes and returns metres.

Because the deformed shape is linear in the latent, the model keeps ``basis0 = G mu`` and
``basis[k] = G (s * L_k)`` so that ``deform`` is ``C + basis0 + sum_k x_k basis[k]``: O(M q),
never a linear solve.

A model on disk is a folder: ``arrays.npz`` (loaded with ``allow_pickle=False``), ``model.json``
(the card) and ``grasps.json`` (canonical grasp annotations, schema in ``core/grasps.py``).
"""

from __future__ import annotations

import io
import json
import math
import os
import shutil
import tempfile
import time
import zipfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
from shapespace.core import __version__
from shapespace.core.errors import InvalidInputError, ModelFormatError, NotFoundError
from shapespace.core.grasps import Grasp, grasps_from_json, grasps_to_json
from threadpoolctl import threadpool_limits

FORMAT = "shapespace-model"
FORMAT_VERSION = 1
ARRAYS_FILE = "arrays.npz"
CARD_FILE = "model.json"
GRASPS_FILE = "grasps.json"
FRAME_DESCRIPTION = (
    "canonical frame of the category, metres; arrays are stored in the normalised frame "
    "x_n = (x_m - center) / scale (center = canonical centroid, scale = canonical RMS radius)"
)
# Arrays in arrays.npz and their shapes in terms of M (points), q (components), n (instances).
_ARRAY_SHAPES: dict[str, tuple[str, ...]] = {
    "canonical": ("M", "3"),
    "center": ("3",),
    "scale": (),
    "weights_mean": ("M", "3"),
    "weights_std": ("M", "3"),
    "components": ("q", "M", "3"),
    "explained_variance": ("q",),
    "latent_std": ("q",),
    "training_latents": ("n", "q"),
}


# --------------------------------------------------------------------------------------------
# Data types


@dataclass(frozen=True)
class TrainParams:
    """Training settings. ``beta``/``lam``/``w`` are CPD's, in the normalised frame.

    ``points``: canonical points M. ``variance``: keep the fewest components explaining at
    least this fraction of the variance, unless ``components`` fixes q. ``canonical``: an
    instance name, or ``"auto"`` (lowest total reconstruction energy registering it to all
    others; a reduced pass of ``selection_points`` points and ``selection_iterations``
    iterations). ``workers``: processes for the CPD runs (``None``: ``os.cpu_count()``).
    """

    points: int = 1000
    # β = 1.5 (smoother fields than CPD's usual 1) and 99 % of the variance: chosen on
    # validation instances (seed 2000) of both categories; a mug handle's correspondence is
    # 1.7 mm median at β = 1.5 against 3.4 mm at β = 1 (docs/DESIGN.md)
    beta: float = 1.5
    lam: float = 3.0
    w: float = 0.0
    variance: float = 0.99
    components: int | None = None
    canonical: str = "auto"
    max_iterations: int = 150
    tolerance: float = 1e-5
    workers: int | None = None
    instance_points: float = 1.5  # instance clouds are reduced to about this many times M
    selection_points: int = 200
    selection_iterations: int = 40
    pca_max_iterations: int = 2000
    pca_tolerance: float = 1e-12
    seed: int = 0  # initial guess of the PCA-EM; the result does not depend on it
    method: str = "auto"  # CPD method ("auto" | "dense" | "fast")
    features: str = "displacement"  # what PCA sees: "displacement" (G W) or "weights" (W)


@dataclass(frozen=True)
class ShapeModel:
    """A trained latent shape space. Arrays are in the normalised frame unless said otherwise.

    ``canonical (M, 3)``, ``center (3,)`` and ``scale`` (metres: ``x_m = center + scale*x_n``),
    ``weights_mean``/``weights_std`` ``(M, 3)`` (mean and per-feature scale of the CPD
    weights), ``components (q, M, 3)`` (the weight directions A_k; orthonormal over the 3M
    features when ``features == "weights"``), ``basis0 (M, 3)`` ``= G mu``, ``basis (q, M, 3)``
    ``= G (s * A_k)`` (orthonormal when ``features == "displacement"``), ``features`` (what
    the PCA was run on), ``explained_variance (q,)`` (ratio per
    component), ``latent_std (q,)`` (spread of the training latents), ``training_latents
    (n, q)``, ``instances`` (n names), ``card`` (the JSON card), ``grasps`` (canonical grasps).
    """

    name: str
    category: str
    canonical: np.ndarray
    center: np.ndarray
    scale: float
    beta: float
    lam: float
    weights_mean: np.ndarray
    weights_std: np.ndarray
    components: np.ndarray
    basis0: np.ndarray
    basis: np.ndarray
    explained_variance: np.ndarray
    latent_std: np.ndarray
    training_latents: np.ndarray
    instances: tuple[str, ...]
    card: Mapping[str, Any] = field(default_factory=dict)
    grasps: tuple[Grasp, ...] = ()
    features: str = "weights"

    @property
    def q(self) -> int:
        """Number of latent dimensions."""
        return int(self.components.shape[0])

    @property
    def points(self) -> int:
        """Number of canonical points M."""
        return int(self.canonical.shape[0])

    @cached_property
    def point_order(self) -> np.ndarray:
        """Farthest-point ordering ``(M,)`` of the mean shape ``C + B0``: every prefix is a
        farthest-point subset (what inference fits on). Computed once per model object."""
        from shapespace.core.sampling import farthest_point_indices

        return farthest_point_indices(self.canonical + self.basis0, self.points)


# --------------------------------------------------------------------------------------------
# Small numeric helpers


def _kernel(a: np.ndarray, b: np.ndarray, beta: float) -> np.ndarray:
    """Gaussian kernel ``(K, M)``: ``exp(-|a_k - b_m|^2 / (2 beta^2))``."""
    d2 = (
        np.einsum("ij,ij->i", a, a)[:, None]
        + np.einsum("ij,ij->i", b, b)[None, :]
        - 2.0 * (a @ b.T)
    )
    np.maximum(d2, 0.0, out=d2)  # rounding can make tiny distances negative
    return np.exp(-d2 / (2.0 * beta * beta))


def _points(value: Any, where: str, min_points: int = 1) -> np.ndarray:
    """Validate an ``(N, 3)`` finite float array."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{where}: expected an (N, 3) array of numbers") from exc
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InvalidInputError(f"{where}: expected shape (N, 3), got {arr.shape}")
    if arr.shape[0] < min_points:
        raise InvalidInputError(f"{where}: needs at least {min_points} points, got {arr.shape[0]}")
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{where}: coordinates must be finite")
    return arr


def _latent(model: ShapeModel, latent: Any) -> np.ndarray:
    """Validate a latent vector ``(q,)``."""
    try:
        x = np.asarray(latent, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"latent: expected {model.q} numbers") from exc
    if x.shape != (model.q,):
        raise InvalidInputError(f"latent: expected {model.q} numbers, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise InvalidInputError("latent: numbers must be finite")
    return x


def _to_normalised(model: ShapeModel, points_m: np.ndarray) -> np.ndarray:
    return (points_m - model.center) / model.scale


def _to_metres(model: ShapeModel, points_n: np.ndarray) -> np.ndarray:
    return model.center + model.scale * points_n


def compute_basis(
    canonical: np.ndarray,
    beta: float,
    weights_mean: np.ndarray,
    weights_std: np.ndarray,
    components: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """``basis0 = G mu`` ``(M, 3)`` and ``basis[k] = G (s * L_k)`` ``(q, M, 3)`` (one G product)."""
    g = _kernel(canonical, canonical, beta)
    m = canonical.shape[0]
    q = components.shape[0]
    # Stack mu and the q scaled components as columns of one (M, 3(q+1)) matrix.
    stacked = np.concatenate([weights_mean[None], weights_std[None] * components], axis=0)
    cols = stacked.transpose(1, 0, 2).reshape(m, 3 * (q + 1))
    product = (g @ cols).reshape(m, q + 1, 3).transpose(1, 0, 2)
    return np.ascontiguousarray(product[0]), np.ascontiguousarray(product[1:])


# --------------------------------------------------------------------------------------------
# Latent API (all metres)


def canonical_shape(model: ShapeModel) -> np.ndarray:
    """The canonical points ``(M, 3)`` in metres."""
    return _to_metres(model, model.canonical)


def latent_to_weights(model: ShapeModel, latent: Any) -> np.ndarray:
    """CPD weights ``W(x) = reshape(mu + s * (L x))`` ``(M, 3)`` (normalised frame)."""
    x = _latent(model, latent)
    return model.weights_mean + model.weights_std * np.tensordot(x, model.components, axes=1)


def deformation(model: ShapeModel, latent: Any) -> np.ndarray:
    """Displacement of every canonical point ``G W(x)`` ``(M, 3)`` in metres. O(M q)."""
    x = _latent(model, latent)
    return model.scale * (model.basis0 + np.tensordot(x, model.basis, axes=1))


def deform(model: ShapeModel, latent: Any) -> np.ndarray:
    """The deformed canonical shape ``C + G W(x)`` ``(M, 3)`` in metres. O(M q), no solve."""
    x = _latent(model, latent)
    return _to_metres(model, model.canonical + model.basis0 + np.tensordot(x, model.basis, axes=1))


def displacement(model: ShapeModel, latent: Any, query: Any) -> np.ndarray:
    """The deformation field ``v(p) = sum_m g(p, c_m) W_m`` at any points ``(K, 3)`` metres."""
    pts = _points(query, "query")
    weights = latent_to_weights(model, latent)
    g = _kernel(_to_normalised(model, pts), model.canonical, model.beta)
    return model.scale * (g @ weights)


def field_jacobian(model: ShapeModel, latent: Any, query: Any) -> np.ndarray:
    """``I + dv/dp`` ``(K, 3, 3)`` at ``query`` ``(K, 3)`` metres (analytic; unit-free).

    ``v_m(p) = scale * v_n((p - center) / scale)``, so the scale cancels in the derivative.
    With ``g_km = exp(-|p_k - c_m|^2 / 2 beta^2)``: ``dv_i/dp_j = -sum_m W_mi g_km
    (p_kj - c_mj) / beta^2``.
    """
    pts = _to_normalised(model, _points(query, "query"))
    weights = latent_to_weights(model, latent)
    g = _kernel(pts, model.canonical, model.beta)  # (K, M)
    # sum_m g_km W_mi (p_kj - c_mj) = (g W)_ki p_kj - (g (W_i c_j))_k
    gw = g @ weights  # (K, 3)
    gwc = (g @ (weights[:, :, None] * model.canonical[:, None, :]).reshape(-1, 9)).reshape(
        -1, 3, 3
    )
    grad = -(gw[:, :, None] * pts[:, None, :] - gwc) / (model.beta**2)
    return np.eye(3)[None] + grad


def project(model: ShapeModel, weights: Any) -> np.ndarray:
    """The latent ``(q,)`` of CPD weights ``(M, 3)``: the orthogonal projection onto the
    principal directions in the space the PCA was run on (``L^T ((vec W - mu) / s)`` for
    ``"weights"``, ``B^T vec(G (W - mu))`` for ``"displacement"``)."""
    w = np.asarray(weights, dtype=float)
    if w.shape != model.canonical.shape or not np.all(np.isfinite(w)):
        raise InvalidInputError(f"weights: expected finite shape {model.canonical.shape}")
    if model.features == "displacement":
        g = _kernel(model.canonical, model.canonical, model.beta)
        return np.tensordot(model.basis, g @ (w - model.weights_mean), axes=([1, 2], [0, 1]))
    y = (w - model.weights_mean) / model.weights_std
    return np.tensordot(model.components, y, axes=([1, 2], [0, 1]))


def instance_latent(model: ShapeModel, name: str) -> np.ndarray:
    """The latent ``(q,)`` of training instance ``name``."""
    try:
        i = model.instances.index(name)
    except ValueError:
        raise NotFoundError(f"unknown instance {name!r} of model {model.name!r}") from None
    return model.training_latents[i].copy()


def _latent_or_instance(model: ShapeModel, value: Any) -> np.ndarray:
    if isinstance(value, str):
        return instance_latent(model, value)
    return _latent(model, value)


def interpolate(model: ShapeModel, a: Any, b: Any, alpha: float) -> np.ndarray:
    """``(1 - alpha) x_a + alpha x_b`` ``(q,)``; ``a``/``b`` are instance names or latents.

    ``alpha`` outside [0, 1] extrapolates along the same line.
    """
    if not isinstance(alpha, (int, float)) or isinstance(alpha, bool) or not math.isfinite(alpha):
        raise InvalidInputError("alpha: expected a finite number")
    xa, xb = _latent_or_instance(model, a), _latent_or_instance(model, b)
    return (1.0 - alpha) * xa + alpha * xb


def sample_latents(model: ShapeModel, rng: np.random.Generator, n: int = 1) -> np.ndarray:
    """``n`` random plausible latents ``(n, q)``: independent Gaussians with ``latent_std``."""
    if not isinstance(n, (int, np.integer)) or n < 0:
        raise InvalidInputError("n: expected a non-negative integer")
    return rng.standard_normal((int(n), model.q)) * model.latent_std


def _prior_std(model: ShapeModel) -> np.ndarray:
    # A component with no training spread would give an infinite density; floor it.
    floor = 1e-9 * max(float(model.latent_std.max(initial=0.0)), 1.0)
    return np.maximum(model.latent_std, floor)


def log_likelihood(model: ShapeModel, latent: Any) -> float:
    """Gaussian log-density of ``latent`` under the training spread (PPCA's latent prior).

    ``log N(x; 0, diag(latent_std^2))``; higher is more typical of the category.
    """
    x = _latent(model, latent)
    sd = _prior_std(model)
    z = x / sd
    return float(-0.5 * z @ z - np.log(sd).sum() - 0.5 * model.q * math.log(2.0 * math.pi))


def mahalanobis(model: ShapeModel, latent: Any) -> float:
    """Distance of ``latent`` from the mean in units of the training spread."""
    x = _latent(model, latent)
    return float(np.linalg.norm(x / _prior_std(model)))


# --------------------------------------------------------------------------------------------
# PCA by EM (Roweis 1998)


def _orthonormal(a: np.ndarray) -> np.ndarray:
    q, _ = np.linalg.qr(a)
    return q


def _fix_signs(l: np.ndarray) -> np.ndarray:
    """Flip each column so that its largest-magnitude entry is positive (stable directions)."""
    idx = np.argmax(np.abs(l), axis=0)
    signs = np.sign(l[idx, np.arange(l.shape[1])])
    signs[signs == 0] = 1.0
    return l * signs


def pca_em(
    Y: np.ndarray,
    q: int,
    max_iterations: int = 2000,
    tolerance: float = 1e-12,
    rng: np.random.Generator | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Principal subspace of the (already centred) rows of ``Y`` ``(n, p)`` by EM.

    E-step ``X = Y L (L^T L)^-1``, M-step ``L = Y^T X (X^T X)^-1``, until the subspace moves
    less than ``tolerance`` (Frobenius norm of the change of its orthonormal basis). Then L is
    orthonormalised and rotated to the principal axes (ordered by variance, each column's
    largest-magnitude entry positive). Returns ``L`` ``(p, q)`` orthonormal and the latents
    ``X = Y L`` ``(n, q)``.
    """
    Y = np.asarray(Y, dtype=float)
    if Y.ndim != 2 or not np.all(np.isfinite(Y)):
        raise InvalidInputError("pca_em: Y must be a finite (n, p) array")
    n, p = Y.shape
    if not isinstance(q, (int, np.integer)) or not 1 <= q <= min(n, p):
        raise InvalidInputError(f"pca_em: q must be within 1..{min(n, p)}, got {q}")
    rng = rng if rng is not None else np.random.default_rng(0)
    L = rng.standard_normal((p, q))
    basis = _orthonormal(L)
    for _ in range(max_iterations):
        # Solves via least squares so that a rank-deficient Y (fewer distinct instances than
        # q) does not break the iteration; the spare directions then get zero variance.
        X = np.linalg.lstsq(L.T @ L, L.T @ Y.T, rcond=None)[0].T  # (n, q)
        L = np.linalg.lstsq(X.T @ X, X.T @ Y, rcond=None)[0].T  # (p, q)
        if not np.all(np.isfinite(L)) or np.linalg.norm(L) == 0.0:
            raise InvalidInputError("pca_em: the data has no variance")
        new_basis = _orthonormal(L)
        # Distance between subspaces, stable near zero (no 1 - cos^2 cancellation).
        change = np.linalg.norm(basis - new_basis @ (new_basis.T @ basis))
        basis = new_basis
        L = basis  # keeps the iteration well conditioned; spans the same subspace
        if change < tolerance:
            break
    # Rotate to the principal axes inside the subspace.
    Z = Y @ basis  # (n, q)
    _, _, vt = np.linalg.svd(Z, full_matrices=False)
    L = _fix_signs(basis @ vt.T)
    return L, Y @ L


# --------------------------------------------------------------------------------------------
# Training


def standardise(weights: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(Y (n, 3M), mu (3M,), s (3M,))`` from stacked weights ``(n, M, 3)``.

    Features with no spread (``s`` tiny against the largest) get ``s = 1`` so they stay 0.
    """
    n = weights.shape[0]
    flat = weights.reshape(n, -1)
    mu = flat.mean(axis=0)
    s = flat.std(axis=0)
    s = np.where(s > 1e-12 * max(float(s.max(initial=0.0)), 1e-300), s, 1.0)
    return (flat - mu) / s, mu, s


def _rms_frame(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Centroid ``(3,)`` and RMS radius about it."""
    center = points.mean(axis=0)
    scale = float(np.sqrt(np.mean(np.sum((points - center) ** 2, axis=1))))
    if not scale > 0.0:
        raise InvalidInputError("canonical cloud has zero extent")
    return center, scale


def farthest_point_subset(points: np.ndarray, k: int) -> np.ndarray:
    """``k`` points ``(k, 3)`` of ``points`` by farthest-point sampling (deterministic).

    Starts at the point nearest the centroid; keeps the original order of the chosen points.
    """
    from shapespace.core.sampling import farthest_point_indices

    if k >= points.shape[0]:
        return points.copy()
    start = int(np.argmin(np.sum((points - points.mean(axis=0)) ** 2, axis=1)))
    return points[np.sort(farthest_point_indices(points, k, start=start))]


def reduce_cloud(points: np.ndarray, n_target: int) -> np.ndarray:
    """About ``n_target`` points (exactly, when there are more) of an ``(N, 3)`` cloud.

    A voxel filter first (even density, as in the method), then farthest-point sampling to
    the exact count.
    """
    if points.shape[0] <= n_target:
        return points.copy()
    from shapespace.core.sampling import voxel_downsample

    reduced = voxel_downsample(points, n_target)
    if reduced.shape[0] == n_target:
        return reduced
    if reduced.shape[0] < n_target:  # the bisection undershot: aim a little higher
        reduced = voxel_downsample(points, int(math.ceil(1.1 * n_target)))
        if reduced.shape[0] < n_target:
            reduced = points
    return farthest_point_subset(reduced, n_target)


def _register(job: tuple) -> tuple[str, np.ndarray, float, int]:
    """One CPD run (top level so that worker processes can import it)."""
    name, source, target, beta, lam, w, max_iterations, tolerance, method = job
    from shapespace.core.cpd import nonrigid_cpd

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
    deformed = source + _kernel(source, source, beta) @ res.weights
    return name, np.asarray(res.weights, dtype=float), _fit_error(target, deformed), int(
        res.iterations
    )


def _fit_error(target: np.ndarray, deformed: np.ndarray) -> float:
    """Mean squared distance from each target point to the nearest deformed point."""
    from scipy.spatial import cKDTree

    d, _ = cKDTree(deformed).query(target)
    return float(np.mean(d * d))


def _single_threaded_blas() -> None:
    """Limit BLAS to one thread in a worker process.

    With ``workers`` processes each also running multi-threaded BLAS, a 2-core machine
    oversubscribes and busy-waits (measured: the 10-instance drill trained in 32.9 s with
    2 workers x 2 BLAS threads, 2.3 s with 2 x 1).
    """
    threadpool_limits(limits=1, user_api="blas")


def _run_jobs(
    jobs: Sequence[tuple], workers: int, desc: str, progress: bool
) -> dict[str, tuple[np.ndarray, float, int]]:
    """Run CPD jobs in ``workers`` processes; results keyed by job name (order-free)."""
    from tqdm import tqdm

    out: dict[str, tuple[np.ndarray, float, int]] = {}
    bar = tqdm(total=len(jobs), desc=desc, unit="cpd", disable=not progress, leave=False)
    try:
        # Always in worker processes, even for one worker: every run then sees the same
        # single-threaded BLAS, so results do not depend on the worker count (bit for bit).
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(
            max_workers=max(1, min(workers, len(jobs))), initializer=_single_threaded_blas
        ) as pool:
            futures = [pool.submit(_register, job) for job in jobs]
            for fut in as_completed(futures):
                name, weights, err, iterations = fut.result()
                out[name] = (weights, err, iterations)
                bar.update()
    finally:
        bar.close()
    return out


def select_canonical(
    clouds: Mapping[str, np.ndarray],
    params: TrainParams,
    *,
    progress: bool = True,
) -> tuple[str, dict[str, float]]:
    """The instance with the lowest total reconstruction energy over all the others.

    A reduced pass (``selection_points`` points per candidate, ``selection_iterations`` CPD
    iterations) on all n(n-1) ordered pairs, in one shared frame (mean centroid and mean RMS
    radius of all instances) so that energies are comparable. Energy of a pair: mean squared
    distance from the target points to the deformed candidate. Returns the winner and the
    total energy of every candidate.
    """
    names = sorted(clouds)
    n_small = min(params.selection_points, params.points)
    frames = [_rms_frame(clouds[k]) for k in names]
    center = np.mean([c for c, _ in frames], axis=0)
    scale = float(np.mean([s for _, s in frames]))
    small = {
        k: reduce_cloud((clouds[k] - center) / scale, n_small) for k in names
    }
    big = {
        k: reduce_cloud(
            (clouds[k] - center) / scale, int(params.instance_points * n_small)
        )
        for k in names
    }
    jobs = [
        (f"{a}\0{b}", small[a], big[b], params.beta, params.lam, params.w,
         params.selection_iterations, params.tolerance, params.method)
        for a in names
        for b in names
        if a != b
    ]
    results = _run_jobs(jobs, _workers(params), "canonical selection", progress)
    energy = dict.fromkeys(names, 0.0)
    for key, (_, err, _) in results.items():
        energy[key.split("\0")[0]] += err
    winner = min(names, key=lambda k: (energy[k], k))
    return winner, energy


def _workers(params: TrainParams) -> int:
    return max(1, int(params.workers if params.workers is not None else (os.cpu_count() or 1)))


def _validate_params(params: TrainParams, n: int) -> None:
    if not isinstance(params.points, int) or params.points < 10:
        raise InvalidInputError("points: expected an integer of at least 10")
    for key in ("beta", "lam"):
        v = getattr(params, key)
        if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
            raise InvalidInputError(f"{key}: expected a positive number")
    if not 0.0 <= params.w < 1.0:
        raise InvalidInputError("w: expected a number in [0, 1)")
    if params.features not in ("displacement", "weights"):
        raise InvalidInputError("features: expected 'displacement' or 'weights'")
    if params.components is None:
        if not 0.0 < params.variance <= 1.0:
            raise InvalidInputError("variance: expected a fraction in (0, 1]")
    elif not isinstance(params.components, int) or not 1 <= params.components <= n - 1:
        raise InvalidInputError(
            f"components: expected an integer within 1..{n - 1} (instances - 1)"
        )


def _now_iso(created: float | None) -> str:
    if created is None:
        created = time.time()
    return datetime.fromtimestamp(created, tz=UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def train(
    clouds: Mapping[str, Any],
    params: TrainParams = TrainParams(),
    *,
    name: str,
    category: str,
    progress: bool = True,
    grasps: Sequence[Grasp] = (),
    card_extra: Mapping[str, Any] | None = None,
    created: float | None = None,
    log: Callable[[str], None] | None = None,
) -> ShapeModel:
    """Learn a latent shape space from instance clouds ``{name: (N, 3)}`` metres.

    Every cloud must be in the category's canonical frame. The canonical instance (named, or
    chosen automatically) is reduced to ``params.points`` points; every instance cloud to
    about ``params.instance_points`` times that. ``created`` (Unix seconds) fixes the card's
    creation time for reproducible builds. ``grasps`` are the canonical grasp annotations.
    """
    if not isinstance(clouds, Mapping) or len(clouds) < 2:
        raise InvalidInputError("training needs at least 2 instances")
    names = sorted(clouds)
    data = {k: _points(clouds[k], f"instance {k!r}", min_points=10) for k in names}
    _validate_params(params, len(names))
    say = log or (lambda _msg: None)
    selection: dict[str, Any] = {"method": "named"}
    if params.canonical == "auto":
        winner, energy = select_canonical(data, params, progress=progress)
        ranked = sorted(names, key=lambda k: (energy[k], k))
        runner = ranked[1]
        margin = energy[runner] - energy[winner]
        selection = {
            "method": "auto",
            "points": min(params.selection_points, params.points),
            "iterations": params.selection_iterations,
            "energies": {k: energy[k] for k in ranked},
            "runner_up": runner,
            "margin": margin,
            "relative_margin": margin / energy[runner] if energy[runner] > 0 else 0.0,
        }
        say(
            f"canonical: {winner} (total energy {energy[winner]:.4g}; runner-up {runner} "
            f"{energy[runner]:.4g}, margin {margin:.3g} = "
            f"{100 * selection['relative_margin']:.1f}%; selection pass at "
            f"{selection['points']} points, {params.selection_iterations} iterations)"
        )
        canonical_name = winner
    else:
        if params.canonical not in data:
            raise NotFoundError(f"canonical instance {params.canonical!r} is not in the set")
        canonical_name = params.canonical

    center, scale = _rms_frame(data[canonical_name])
    normalised = {k: (v - center) / scale for k, v in data.items()}
    canonical = reduce_cloud(normalised[canonical_name], params.points)
    n_instance = int(round(params.instance_points * canonical.shape[0]))
    jobs = [
        (k, canonical, reduce_cloud(normalised[k], n_instance), params.beta, params.lam,
         params.w, params.max_iterations, params.tolerance, params.method)
        for k in names
    ]
    results = _run_jobs(jobs, _workers(params), f"registering {len(names)} instances", progress)
    weights = np.stack([results[k][0] for k in names])  # (n, M, 3)
    fit = {k: results[k][1] for k in names}
    iterations = {k: results[k][2] for k in names}

    model = fit_shape_space(
        weights,
        canonical,
        center,
        scale,
        params,
        name=name,
        category=category,
        instances=tuple(names),
        grasps=tuple(grasps),
    )
    card = dict(model.card)
    card.update(
        {
            "canonical_instance": canonical_name,
            "canonical_selection": selection,
            "created": _now_iso(created),
            "registration_error": {
                "description": "mean squared distance (normalised frame) from each instance "
                "point to the registered canonical",
                "per_instance": fit,
                "cpd_iterations": iterations,
            },
        }
    )
    if card_extra:
        card.update(card_extra)
    return _replace_card(model, card)


def _replace_card(model: ShapeModel, card: Mapping[str, Any]) -> ShapeModel:
    from dataclasses import replace

    return replace(model, card=card)


def fit_shape_space(
    weights: np.ndarray,
    canonical: np.ndarray,
    center: np.ndarray,
    scale: float,
    params: TrainParams = TrainParams(),
    *,
    name: str = "model",
    category: str = "object",
    instances: Sequence[str] | None = None,
    grasps: tuple[Grasp, ...] = (),
) -> ShapeModel:
    """The PCA-EM part of training: a model from CPD weights ``(n, M, 3)`` (normalised frame).

    ``canonical (M, 3)`` normalised; ``center (3,)``, ``scale`` give metres.
    """
    weights = np.asarray(weights, dtype=float)
    canonical = np.asarray(canonical, dtype=float)
    n, m, _ = weights.shape
    if weights.shape[1:] != canonical.shape or n < 2:
        raise InvalidInputError("weights must be (n >= 2, M, 3) matching the canonical (M, 3)")
    names = tuple(instances) if instances is not None else tuple(f"instance_{i}" for i in range(n))
    _validate_params(params, n)
    if params.features == "displacement":
        g = _kernel(canonical, canonical, params.beta)
        flat_w = weights.reshape(n, -1)
        mu = flat_w.mean(axis=0)
        s = np.ones_like(mu)
        Y = np.einsum("ij,njk->nik", g, weights - mu.reshape(m, 3)).reshape(n, -1)
    else:
        Y, mu, s = standardise(weights)
    total = float(np.sum(Y * Y))
    if not total > 0.0:
        raise InvalidInputError("the training instances do not differ: nothing to learn")
    # All n - 1 directions when q comes from the variance rule (then truncate), else q = K.
    q_fit = params.components if params.components is not None else min(n - 1, Y.shape[1])
    L, X = pca_em(
        Y, q_fit, params.pca_max_iterations, params.pca_tolerance,
        np.random.default_rng(params.seed),
    )
    ratio = np.sum(X * X, axis=0) / total
    if params.components is None:
        # The smallest q with cumulative ratio >= variance (small slack for rounding).
        q = int(np.searchsorted(np.cumsum(ratio), params.variance - 1e-12) + 1)
        q = min(max(q, 1), q_fit)
    else:
        q = params.components
    L, X, ratio = L[:, :q], X[:, :q], ratio[:q]
    if params.features == "displacement":
        # L_k = Y^T X_k / |X_k|^2 (X = Y L, L orthonormal, inside the row space of Y), and
        # Y = G (W - mu), so the weights of direction k are (W - mu)^T X_k / |X_k|^2.
        coeff = X / np.sum(X * X, axis=0)
        L = ((weights.reshape(n, -1) - mu).T @ coeff)
    components = np.ascontiguousarray(L.T.reshape(q, m, 3))
    weights_mean, weights_std = mu.reshape(m, 3), s.reshape(m, 3)
    basis0, basis = compute_basis(canonical, params.beta, weights_mean, weights_std, components)
    latent_std = X.std(axis=0)
    card = _make_card(
        name=name,
        category=category,
        instances=names,
        params=params,
        points=m,
        ratio=ratio,
        latent_std=latent_std,
        center=center,
        scale=scale,
    )
    return ShapeModel(
        name=name,
        category=category,
        canonical=canonical,
        center=np.asarray(center, dtype=float).copy(),
        scale=float(scale),
        beta=float(params.beta),
        lam=float(params.lam),
        weights_mean=weights_mean,
        weights_std=weights_std,
        components=components,
        basis0=basis0,
        basis=basis,
        explained_variance=ratio,
        latent_std=latent_std,
        training_latents=np.ascontiguousarray(X),
        instances=names,
        card=card,
        grasps=grasps,
        features=params.features,
    )


def _make_card(
    *,
    name: str,
    category: str,
    instances: Sequence[str],
    params: TrainParams,
    points: int,
    ratio: np.ndarray,
    latent_std: np.ndarray,
    center: np.ndarray,
    scale: float,
) -> dict[str, Any]:
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "name": name,
        "category": category,
        "canonical_instance": instances[0] if instances else None,
        "instances": list(instances),
        "parameters": {
            "beta": float(params.beta),
            "lam": float(params.lam),
            "w": float(params.w),
            "points": int(params.points),
            "variance": float(params.variance),
            "components": params.components,
            "max_iterations": int(params.max_iterations),
            "tolerance": float(params.tolerance),
            "instance_points": float(params.instance_points),
            "cpd_method": params.method,
            "features": params.features,
        },
        "points": int(points),
        "q": int(ratio.shape[0]),
        "variance_explained": {
            "per_component": [float(v) for v in ratio],
            "total": float(np.sum(ratio)),
        },
        "latent_std": [float(v) for v in latent_std],
        "units": "m",
        "frame": FRAME_DESCRIPTION,
        "normalisation": {
            "center": [float(v) for v in center],
            "scale": float(scale),
        },
        "created": _now_iso(None),
        "software_version": __version__,
    }


# --------------------------------------------------------------------------------------------
# Model folders


def _npz_bytes(arrays: Mapping[str, np.ndarray]) -> bytes:
    """An ``.npz`` archive with fixed member timestamps (np.savez stamps the current time,
    which would make rebuilt models differ byte-wise)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for key in sorted(arrays):
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            member = io.BytesIO()
            np.lib.format.write_array(member, np.asarray(arrays[key], order="C"),
                                      allow_pickle=False)
            zf.writestr(info, member.getvalue())
    return buf.getvalue()


def model_arrays(model: ShapeModel) -> dict[str, np.ndarray]:
    """The arrays stored in ``arrays.npz`` (the basis is recomputed on load)."""
    return {
        "canonical": model.canonical,
        "center": np.asarray(model.center, dtype=float),
        "scale": np.asarray(model.scale, dtype=float),
        "weights_mean": model.weights_mean,
        "weights_std": model.weights_std,
        "components": model.components,
        "explained_variance": model.explained_variance,
        "latent_std": model.latent_std,
        "training_latents": model.training_latents,
    }


def _write_file(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def save_model(
    model: ShapeModel, folder: str | os.PathLike, *, grasps: Sequence[Grasp] | None = None
) -> Path:
    """Write ``folder`` (``arrays.npz``, ``model.json``, ``grasps.json``) atomically.

    Everything goes into a temporary sibling folder first, which then replaces ``folder``;
    a crash leaves either the old model or the new one, never a mixture. ``grasps`` overrides
    ``model.grasps``.
    """
    folder = Path(folder)
    parent = folder.resolve().parent
    parent.mkdir(parents=True, exist_ok=True)
    card = dict(model.card)
    card.update(
        {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "name": model.name,
            "category": model.category,
            "q": model.q,
            "points": model.points,
            "instances": list(model.instances),
        }
    )
    grasp_list = tuple(grasps) if grasps is not None else tuple(model.grasps)
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", suffix=".tmp", dir=parent))
    try:
        _write_file(tmp / ARRAYS_FILE, _npz_bytes(model_arrays(model)))
        _write_file(tmp / CARD_FILE, (json.dumps(card, indent=2) + "\n").encode())
        payload = grasps_to_json(grasp_list)
        version = _next_grasp_version(parent / folder.name / GRASPS_FILE, payload)
        grasp_doc = {"version": version, "grasps": payload}
        _write_file(tmp / GRASPS_FILE, (json.dumps(grasp_doc, indent=2) + "\n").encode())
        os.chmod(tmp, 0o755)
        target = parent / folder.name
        if target.exists():
            # Directories cannot be os.replace'd onto a non-empty one: swap via a backup.
            backup = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", suffix=".old", dir=parent))
            os.rmdir(backup)
            os.rename(target, backup)
            os.rename(tmp, target)
            shutil.rmtree(backup, ignore_errors=True)
        else:
            os.rename(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return folder


def _read_card(folder: Path) -> dict[str, Any]:
    path = folder / CARD_FILE
    if not path.is_file():
        raise ModelFormatError(f"{folder}: not a model folder (no {CARD_FILE})")
    try:
        card = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelFormatError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(card, dict):
        raise ModelFormatError(f"{path}: expected a JSON object")
    if card.get("format") != FORMAT:
        raise ModelFormatError(f"{path}: not a shapespace model card")
    version = card.get("format_version")
    if version != FORMAT_VERSION:
        raise ModelFormatError(
            f"{path}: model format version {version!r} is not supported "
            f"(this shapespace {__version__} reads version {FORMAT_VERSION})"
        )
    for key, kind in (("name", str), ("category", str), ("instances", list)):
        if not isinstance(card.get(key), kind):
            raise ModelFormatError(f"{path}: missing or invalid {key!r}")
    if not all(isinstance(v, str) for v in card["instances"]) or len(
        set(card["instances"])
    ) != len(card["instances"]):
        raise ModelFormatError(f"{path}: 'instances' must be distinct names")
    params = card.get("parameters")
    if not isinstance(params, dict):
        raise ModelFormatError(f"{path}: missing 'parameters'")
    for key in ("beta", "lam"):
        v = params.get(key)
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not v > 0:
            raise ModelFormatError(f"{path}: parameters.{key} must be a positive number")
    return card


def _read_arrays(folder: Path) -> dict[str, np.ndarray]:
    path = folder / ARRAYS_FILE
    if not path.is_file():
        raise ModelFormatError(f"{folder}: missing {ARRAYS_FILE}")
    arrays: dict[str, np.ndarray] = {}
    try:
        with np.load(path, allow_pickle=False) as npz:
            missing = sorted(set(_ARRAY_SHAPES) - set(npz.files))
            if missing:
                raise ModelFormatError(f"{path}: missing arrays {missing}")
            for key in _ARRAY_SHAPES:
                arrays[key] = npz[key]
    except ModelFormatError:
        raise
    except Exception as exc:  # zipfile/npy errors of a truncated or foreign file
        raise ModelFormatError(f"{path}: unreadable ({type(exc).__name__}: {exc})") from None
    return arrays


def _check_arrays(path: Path, arrays: Mapping[str, np.ndarray], card: Mapping) -> None:
    dims: dict[str, int] = {"3": 3}
    for key, spec in _ARRAY_SHAPES.items():
        a = arrays[key]
        if a.dtype != np.float64:
            raise ModelFormatError(f"{path}: array {key!r} has dtype {a.dtype}, expected float64")
        if a.ndim != len(spec):
            raise ModelFormatError(f"{path}: array {key!r} has shape {a.shape}, expected {spec}")
        for size, sym in zip(a.shape, spec, strict=True):
            if dims.setdefault(sym, size) != size:
                raise ModelFormatError(
                    f"{path}: array {key!r} has shape {a.shape}, inconsistent with "
                    f"{', '.join(f'{k}={v}' for k, v in dims.items() if k != '3')}"
                )
        if not np.all(np.isfinite(a)):
            raise ModelFormatError(f"{path}: array {key!r} has non-finite values")
    if dims.get("q", 0) < 1 or dims.get("M", 0) < 1:
        raise ModelFormatError(f"{path}: empty model")
    if dims["n"] != len(card["instances"]):
        raise ModelFormatError(
            f"{path}: {dims['n']} training latents but {len(card['instances'])} instances"
        )
    for key, sym in (("q", "q"), ("points", "M")):
        if key in card and card[key] != dims[sym]:
            raise ModelFormatError(f"{path}: card says {key}={card[key]}, arrays have {dims[sym]}")
    if not float(arrays["scale"]) > 0 or not np.all(arrays["weights_std"] > 0):
        raise ModelFormatError(f"{path}: scale and weights_std must be positive")


def _read_grasps(folder: Path) -> tuple[Grasp, ...]:
    from shapespace.core.grasps import read_grasp_file

    path = folder / GRASPS_FILE
    try:
        return read_grasp_file(path)[1]  # a missing file: no grasps
    except InvalidInputError as exc:
        raise ModelFormatError(f"{path}: broken grasp file ({exc})") from None


def _next_grasp_version(path: Path, payload: list) -> int:
    """Version for a rewritten grasp file: unchanged content keeps its version (so rebuilds
    are byte-identical), changed content gets the next one (clients holding the old version
    then see a conflict instead of silently overwriting)."""
    try:
        old = json.loads(path.read_text(encoding="utf-8"))
        version = int(old["version"])
        same = grasps_to_json(grasps_from_json(old)) == payload
    except Exception:  # absent or unreadable: start afresh
        return 1
    return version if same else version + 1


def load_model(folder: str | os.PathLike) -> ShapeModel:
    """Read a model folder written by ``save_model``; ``ModelFormatError`` if it is broken."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ModelFormatError(f"{folder}: not a model folder")
    card = _read_card(folder)
    arrays = _read_arrays(folder)
    _check_arrays(folder / ARRAYS_FILE, arrays, card)
    params = card["parameters"]
    beta = float(params["beta"])
    features = params.get("features", "weights")  # models from before the choice existed
    if features not in ("displacement", "weights"):
        raise ModelFormatError(f"{folder}: unknown features {features!r} in the card")
    canonical = arrays["canonical"]
    basis0, basis = compute_basis(
        canonical, beta, arrays["weights_mean"], arrays["weights_std"], arrays["components"]
    )
    return ShapeModel(
        name=card["name"],
        category=card["category"],
        canonical=canonical,
        center=arrays["center"],
        scale=float(arrays["scale"]),
        beta=beta,
        lam=float(params["lam"]),
        weights_mean=arrays["weights_mean"],
        weights_std=arrays["weights_std"],
        components=arrays["components"],
        basis0=basis0,
        basis=basis,
        explained_variance=arrays["explained_variance"],
        latent_std=arrays["latent_std"],
        training_latents=arrays["training_latents"],
        instances=tuple(card["instances"]),
        card=card,
        features=features,
        grasps=_read_grasps(folder),
    )

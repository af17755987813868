"""The latent shape space of a category: latent <-> shape and field (METHOD.md §2).

A canonical shape C ``(M, 3)`` is registered to every training instance with non-rigid CPD,
giving one weight matrix W_i ``(M, 3)`` per instance (the deformation is ``C + G W``, with the
Gaussian kernel ``G`` ``(M, M)`` of the canonical points). PCA (EM algorithm, Roweis 1998)
reduces them to ``q`` components; a latent vector ``x (q,)`` stands for the weights
``W(x) = reshape(mu + s * (A x))``. How the model is learned, and the two feature choices
(``"displacement"``: ``s = 1``, ``basis`` orthonormal; ``"weights"``: the paper's literal
recipe), are in ``core/space/training.py``; model folders in ``core/space/store.py``.

Frames: everything inside a model lives in one normalised frame per category, the canonical
cloud's centroid and RMS radius: ``x_m = center + scale * x_n``. CPD's ``beta`` and ``lam``
are meant in that frame. Every public function takes and returns metres.

Because the deformed shape is linear in the latent, the model keeps ``basis0 = G mu`` and
``basis[k] = G (s * L_k)`` so that ``deform`` is ``C + basis0 + sum_k x_k basis[k]``: O(M q),
never a linear solve.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np
from shapespace.core.errors import InvalidInputError, NotFoundError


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
    (n, q)``, ``instances`` (n names), ``card`` (the JSON card), ``grasps`` (canonical grasps),
    ``surface`` (the closed canonical mesh, ``core.space.surface``; ``None``: points only).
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
    # core.data.grasps.Grasp, not imported here: grasps depends on this module (no circle)
    grasps: tuple[Any, ...] = ()
    features: str = "weights"
    # core.space.surface.CanonicalSurface (closed canonical mesh), or None: points only
    surface: Any = None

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
        from shapespace.core.data.sampling import farthest_point_indices

        return farthest_point_indices(self.canonical + self.basis0, self.points)

    @cached_property
    def memo(self) -> dict:
        """Values derived from this model object alone, kept for its lifetime by the layers
        that use it (``core.grasping.warp`` keeps the prepared warp of the grasps it warps):
        a per-object memo, not global state; empty at load, freed with the object (by the
        garbage collector: what it keeps may refer back to the model)."""
        return {}

    @cached_property
    def canonical_tree(self) -> Any:
        """``scipy.spatial.cKDTree`` of the canonical points in metres (nearest-point queries
        of the grasp warp), built once per model object."""
        from scipy.spatial import cKDTree

        return cKDTree(_to_metres(self, self.canonical))


# --------------------------------------------------------------------------------------------
# Kernel, validation, frames


def field_kernel(a: np.ndarray, b: np.ndarray, beta: float) -> np.ndarray:
    """Gaussian kernel ``(K, M)``: ``exp(-|a_k - b_m|^2 / (2 beta^2))``, ``a (K, 3)``, ``b (M, 3)``.

    The one kernel of the model's field, in training and in use. Not ``cpd.gaussian_kernel``
    (cdist): the two agree to ~3e-16 but not bit for bit, and the shipped models were built
    with this one (switching changes their components by up to ~2e-13 relative).
    """
    d2 = (
        np.einsum("ij,ij->i", a, a)[:, None]
        + np.einsum("ij,ij->i", b, b)[None, :]
        - 2.0 * (a @ b.T)
    )
    np.maximum(d2, 0.0, out=d2)  # rounding can make tiny distances negative
    return np.exp(-d2 / (2.0 * beta * beta))


def check_points(value: Any, where: str, min_points: int = 1) -> np.ndarray:
    """Validate an ``(N, 3)`` finite float array (``InvalidInputError`` naming ``where``)."""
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


def check_latent(model: ShapeModel, latent: Any) -> np.ndarray:
    """Validate a latent vector ``(q,)`` of ``model`` (``InvalidInputError`` otherwise)."""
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
    g = field_kernel(canonical, canonical, beta)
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
    x = check_latent(model, latent)
    return model.weights_mean + model.weights_std * np.tensordot(x, model.components, axes=1)


def deformation(model: ShapeModel, latent: Any) -> np.ndarray:
    """Displacement of every canonical point ``G W(x)`` ``(M, 3)`` in metres. O(M q)."""
    x = check_latent(model, latent)
    return model.scale * (model.basis0 + np.tensordot(x, model.basis, axes=1))


def deform(model: ShapeModel, latent: Any) -> np.ndarray:
    """The deformed canonical shape ``C + G W(x)`` ``(M, 3)`` in metres. O(M q), no solve."""
    x = check_latent(model, latent)
    return _to_metres(model, model.canonical + model.basis0 + np.tensordot(x, model.basis, axes=1))


def displacement(model: ShapeModel, latent: Any, query: Any) -> np.ndarray:
    """The deformation field ``v(p) = sum_m g(p, c_m) W_m`` at any points ``(K, 3)`` metres."""
    pts = check_points(query, "query")
    weights = latent_to_weights(model, latent)
    g = field_kernel(_to_normalised(model, pts), model.canonical, model.beta)
    return model.scale * (g @ weights)


def field_jacobian(model: ShapeModel, latent: Any, query: Any) -> np.ndarray:
    """``I + dv/dp`` ``(K, 3, 3)`` at ``query`` ``(K, 3)`` metres (analytic; unit-free).

    ``v_m(p) = scale * v_n((p - center) / scale)``, so the scale cancels in the derivative.
    With ``g_km = exp(-|p_k - c_m|^2 / 2 beta^2)``: ``dv_i/dp_j = -sum_m W_mi g_km
    (p_kj - c_mj) / beta^2``.
    """
    pts = _to_normalised(model, check_points(query, "query"))
    weights = latent_to_weights(model, latent)
    g = field_kernel(pts, model.canonical, model.beta)  # (K, M)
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
        g = field_kernel(model.canonical, model.canonical, model.beta)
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
    return check_latent(model, value)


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
    x = check_latent(model, latent)
    sd = _prior_std(model)
    z = x / sd
    return float(-0.5 * z @ z - np.log(sd).sum() - 0.5 * model.q * math.log(2.0 * math.pi))


def mahalanobis(model: ShapeModel, latent: Any) -> float:
    """Distance of ``latent`` from the mean in units of the training spread."""
    x = check_latent(model, latent)
    return float(np.linalg.norm(x / _prior_std(model)))

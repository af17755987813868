"""Learning a shape space: registrations, PCA-EM, canonical selection (the paper's Algorithm 1).

``train`` reduces the instance clouds, registers the canonical to every instance with
non-rigid CPD (parallel worker processes, results keyed by name), and ``fit_shape_space``
runs PCA (EM algorithm, Roweis 1998) on the weights. Two feature choices
(``TrainParams.features``):

- ``"displacement"`` (default): PCA of the displacements ``vec(G W_i)``, centred. Each
  principal direction is a combination of training displacements, so the same combination of
  the training W gives its weights ``A_k`` exactly (no inverse of the ill-conditioned G);
  ``s = 1``. On held-out generated mugs it represents CPD's own deformation 3.4x better with
  a quarter of the components (docs/DESIGN.md, "features").
- ``"weights"``: the paper's literal recipe, PCA of the standardised ``vec(W_i)``; ``A = L``.
  W is G^-1 of a smooth field, so it carries large, inconsistent high-frequency parts
  (points sliding along the surface) that standardisation then weights like signal.

The result is a ``core.space.model.ShapeModel`` whose card follows ``core.space.store``.
Given the instances' ``meshes``, the canonical instance's mesh becomes the model's closed
canonical surface (``core.space.surface.build_surface``); without it the model has points only.

Its parts live beside it: ``params`` (``TrainParams``), ``registrations`` (the CPD runs),
``canonical`` (the canonical search) and ``pca`` (PCA-EM).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import Executor
from dataclasses import replace
from typing import Any

import numpy as np
from shapespace.core.errors import InvalidInputError, NotFoundError
from shapespace.core.executors import make_executor
from shapespace.core.space.canonical import choose_canonical, selection_card, selection_message
from shapespace.core.space.model import ShapeModel, check_points, compute_basis, field_kernel
from shapespace.core.space.params import TrainParams, validate_params, worker_count
from shapespace.core.space.pca import pca_em, standardise
from shapespace.core.space.registrations import reduce_cloud, rms_frame, run_jobs
from shapespace.core.space.store import iso_time, make_card
from shapespace.core.space.surface import build_surface

__all__ = ["TrainParams", "fit_shape_space", "train"]


def train(
    clouds: Mapping[str, Any],
    params: TrainParams = TrainParams(),  # noqa: B008 - frozen, so one shared default is safe
    *,
    name: str,
    category: str,
    progress: bool = True,
    grasps: Sequence[Any] = (),
    card_extra: Mapping[str, Any] | None = None,
    created: float | None = None,
    log: Callable[[str], None] | None = None,
    executor: Executor | None = None,
    meshes: Mapping[str, Any] | None = None,
) -> ShapeModel:
    """Learn a latent shape space from instance clouds ``{name: (N, 3)}`` metres.

    Every cloud must be in the category's canonical frame. The canonical instance (named, or
    chosen automatically) is reduced to ``params.points`` points; every instance cloud to
    about ``params.instance_points`` times that. ``created`` (Unix seconds) fixes the card's
    creation time for reproducible builds. ``grasps`` are the canonical grasp annotations.
    ``executor``: where the CPD runs go (default: one made from ``params.scheduler`` and
    ``params.workers`` by ``core.executors.make_executor``, shut down at the end).
    ``meshes``: ``{name: trimesh.Trimesh or mesh file path}`` of (some of) the instances; the
    canonical instance's becomes the model's closed canonical surface (repaired if open or
    in parts, simplified; its notes go to the card and to ``log``).
    """
    if not isinstance(clouds, Mapping) or len(clouds) < 2:
        raise InvalidInputError("training needs at least 2 instances")
    names = sorted(clouds)
    data = {k: check_points(clouds[k], f"instance {k!r}", min_points=10) for k in names}
    validate_params(params, len(names))
    if params.canonical != "auto" and params.canonical not in data:
        raise NotFoundError(f"canonical instance {params.canonical!r} is not in the set")
    own = executor is None
    if own:  # one pool (or one cluster connection) for the selection and the registrations
        executor = make_executor(params.scheduler, min(worker_count(params), len(names) ** 2))
    assert executor is not None
    try:
        selection: dict[str, Any] = {"method": "named"}
        canonical_name = params.canonical
        if params.canonical == "auto":
            sel = choose_canonical(data, params, progress=progress, executor=executor)
            selection = selection_card(sel, params)
            if log is not None:
                log(selection_message(selection))
            canonical_name = sel.winner
        center, scale = rms_frame(data[canonical_name])
        normalised = {k: (v - center) / scale for k, v in data.items()}
        canonical = reduce_cloud(normalised[canonical_name], params.points)
        n_instance = int(round(params.instance_points * canonical.shape[0]))
        jobs = {
            k: (canonical, reduce_cloud(normalised[k], n_instance), params.beta, params.lam,
                params.w, params.max_iterations, params.tolerance, params.method)
            for k in names
        }
        results = run_jobs(jobs, params, executor, f"registering {len(names)} instances",
                            progress)
    finally:
        if own:
            executor.shutdown(wait=True, cancel_futures=True)
    weights = np.stack([results[k][0] for k in names])  # (n, M, 3)
    fit = {k: results[k][1] for k in names}
    iterations = {k: results[k][2] for k in names}

    surface = None
    if meshes and canonical_name in meshes:
        mesh = meshes[canonical_name]
        if not hasattr(mesh, "faces"):  # a path
            from shapespace.core.data.io import load_mesh

            mesh = load_mesh(mesh)
        surface = build_surface(mesh, center, scale, source=f"mesh of {canonical_name}")
        if log is not None:
            log(f"canonical surface: {len(surface.vertices)} vertices, {len(surface.faces)} "
                f"faces{''.join('; ' + n for n in surface.notes)}")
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
            "created": iso_time(created),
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
    return replace(model, card=card, surface=surface)


def fit_shape_space(
    weights: np.ndarray,
    canonical: np.ndarray,
    center: np.ndarray,
    scale: float,
    params: TrainParams = TrainParams(),  # noqa: B008 - frozen, so one shared default is safe
    *,
    name: str = "model",
    category: str = "object",
    instances: Sequence[str] | None = None,
    grasps: tuple[Any, ...] = (),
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
    validate_params(params, n)
    if params.features == "displacement":
        g = field_kernel(canonical, canonical, params.beta)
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
    card = make_card(
        name=name,
        category=category,
        instances=names,
        parameters=_card_parameters(params),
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


def _card_parameters(params: TrainParams) -> dict[str, Any]:
    """The training settings recorded in the card's ``parameters`` (key order is the file's)."""
    return {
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
    }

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

The result is a ``core.space.ShapeModel`` whose card follows ``core.model_store``.

Why this module is long: the registrations, the canonical selection (full and shortlist
searches) and the PCA-EM share the job format, the normalised frame and the parameters; the
canonical search is the natural piece to move into a module of its own.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import Executor
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from shapespace.core.errors import InvalidInputError, NotFoundError
from shapespace.core.executors import make_executor, run_keyed
from shapespace.core.model_store import iso_time, make_card
from shapespace.core.sampling import farthest_point_indices, voxel_downsample
from shapespace.core.space import ShapeModel, check_points, compute_basis, field_kernel

# --------------------------------------------------------------------------------------------
# Parameters


@dataclass(frozen=True)
class TrainParams:
    """Training settings. ``beta``/``lam``/``w`` are CPD's, in the normalised frame.

    ``points``: canonical points M. ``variance``: keep the fewest components explaining at
    least this fraction of the variance, unless ``components`` fixes q. ``canonical``: an
    instance name, or ``"auto"`` (lowest total reconstruction energy registering it to all
    others; a reduced pass of ``selection_points`` points and ``selection_iterations``
    iterations; ``selection`` "shortlist" or "full", see :func:`choose_canonical`).
    ``workers``: local processes for the CPD runs (``None``: ``os.cpu_count()``).
    ``scheduler``: ``tcp://HOST:PORT`` of a Dask scheduler to run them on instead (``None``:
    ``$SHAPESPACE_SCHEDULER`` if set, else local; ``""``: local); same results either way.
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
    selection: str = "shortlist"  # canonical search: "shortlist" (O(n^1.5) runs) or "full"
    shortlist_targets: int | None = None  # s of the shortlist search (None: see shortlist_sizes)
    shortlist_size: int | None = None  # k of the shortlist search
    scheduler: str | None = None  # where the CPD runs go (not part of the model)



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


def _register(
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
    deformed = source + field_kernel(source, source, beta) @ res.weights
    return np.asarray(res.weights, dtype=float), _fit_error(target, deformed), int(res.iterations)


def _energy_row(
    source: np.ndarray, targets: Sequence[np.ndarray], *cpd: Any
) -> tuple[float, ...]:
    """Fit errors of one candidate ``source (M, 3)`` registered to each of ``targets``
    (``cpd``: the rest of :func:`_register`'s arguments)."""
    return tuple(_register(source, t, *cpd)[1] for t in targets)


def _fit_error(target: np.ndarray, deformed: np.ndarray) -> float:
    """Mean squared distance from each target point to the nearest deformed point."""
    from scipy.spatial import cKDTree

    d, _ = cKDTree(deformed).query(target)
    return float(np.mean(d * d))


def _run_jobs(
    jobs: Mapping[Any, tuple], params: TrainParams, executor: Executor | None, desc: str,
    progress: bool,
) -> dict[Any, tuple[np.ndarray, float, int]]:
    """CPD jobs ``{key: _register args}`` on ``executor`` (or a fresh one for ``params``: the
    local pool, or the cluster at ``params.scheduler``); results keyed by job (order-free).

    Always in worker processes, even for one worker: every run then sees the same
    single-threaded BLAS, so results do not depend on the worker count (bit for bit).
    """
    return run_keyed(_register, jobs, executor=executor, scheduler=params.scheduler,
                     workers=_workers(params), desc=desc, unit="cpd", progress=progress)


@dataclass(frozen=True)
class CanonicalSelection:
    """What :func:`choose_canonical` found.

    ``energy``: total reconstruction energy over all the others, for every candidate that got
    the full search (all of them with ``search="full"``, the shortlist otherwise).
    ``sample_energy``: mean energy over the target sample, for every candidate (shortlist
    search only). ``registrations``: reduced CPD runs it took.
    """

    winner: str
    energy: Mapping[str, float]
    search: str  # "full" | "shortlist"
    sample_energy: Mapping[str, float]
    targets: tuple[str, ...]
    shortlist: tuple[str, ...]
    registrations: int


def shortlist_sizes(n: int, params: TrainParams) -> tuple[int, int]:
    """``(targets s, shortlist k)`` of the shortlist search for ``n`` instances.

    Defaults ``s = max(8, ceil(2 sqrt n))``, ``k = max(3, ceil(sqrt n))`` (each at most what
    there is): about ``n s + k n`` = O(n^1.5) runs instead of n(n-1).
    """
    root = math.sqrt(n)
    s = params.shortlist_targets or max(8, math.ceil(2 * root))
    k = params.shortlist_size or max(3, math.ceil(root))
    return min(s, n - 1), min(k, n)


def _selection_clouds(
    clouds: Mapping[str, np.ndarray], params: TrainParams
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Candidates (``selection_points``) and targets (x ``instance_points``) in one shared
    frame (mean centroid and mean RMS radius of all instances), so energies compare."""
    names = sorted(clouds)
    n_small = min(params.selection_points, params.points)
    frames = [_rms_frame(clouds[k]) for k in names]
    center = np.mean([c for c, _ in frames], axis=0)
    scale = float(np.mean([s for _, s in frames]))
    small = {k: reduce_cloud((clouds[k] - center) / scale, n_small) for k in names}
    big = {
        k: reduce_cloud((clouds[k] - center) / scale, int(params.instance_points * n_small))
        for k in names
    }
    return small, big


def choose_canonical(
    clouds: Mapping[str, np.ndarray],
    params: TrainParams,
    *,
    progress: bool = True,
    executor: Executor | None = None,
) -> CanonicalSelection:
    """The instance with the lowest total reconstruction energy over all the others.

    A reduced pass (``selection_points`` points per candidate, ``selection_iterations`` CPD
    iterations). Energy of a pair: mean squared distance from the target points to the
    deformed candidate. ``params.selection``:

    - ``"full"``: all n(n-1) ordered pairs.
    - ``"shortlist"`` (default): every candidate against a fixed random sample of ``s``
      targets; the ``k`` lowest mean energies make the shortlist, whose members then get
      their remaining pairs. The winner is the lowest *total* among the shortlist, computed
      from exactly the pairs the full search would run, so it is the full search's winner
      whenever that is shortlisted. Falls back to "full" when that is not more runs.
    """
    names = sorted(clouds)
    n = len(names)
    small, big = _selection_clouds(clouds, params)
    s, k = shortlist_sizes(n, params)

    def energies(pairs: list[tuple[str, str]], desc: str) -> dict[tuple[str, str], float]:
        # one task per candidate (its targets in a row): reduced runs take ~35 ms, too short
        # for a cluster's per-task cost (measured: 2x slower per run on Dask one by one)
        rows: dict[str, list[str]] = {}
        for a, b in pairs:
            rows.setdefault(a, []).append(b)
        jobs = {
            a: (small[a], tuple(big[b] for b in bs), params.beta, params.lam, params.w,
                params.selection_iterations, params.tolerance, params.method)
            for a, bs in rows.items()
        }
        res = run_keyed(_energy_row, jobs, executor=executor, scheduler=params.scheduler,
                        workers=_workers(params), desc=desc, unit="candidate",
                        progress=progress)
        return {(a, b): e for a, bs in rows.items() for b, e in zip(bs, res[a], strict=True)}

    everything = [(a, b) for a in names for b in names if a != b]
    # shortlist cost: the sample pairs, then the shortlist's remaining pairs
    shortlist_cost = n * s + k * (n - 1 - s)
    if params.selection == "full" or shortlist_cost >= len(everything):
        err = energies(everything, "canonical selection")
        total = {a: math.fsum(err[(a, b)] for b in names if b != a) for a in names}
        winner = min(names, key=lambda c: (total[c], c))
        return CanonicalSelection(winner, total, "full", {}, tuple(names), tuple(names),
                                  len(everything))
    # A fixed seed (not params.seed, which only starts the PCA-EM): the same sample every run.
    order = np.random.default_rng(0).permutation(n)
    targets = [names[i] for i in sorted(order[: s + 1])]  # one spare for the self pair
    sample = {a: [b for b in targets if b != a][:s] for a in names}
    err = energies([(a, b) for a in names for b in sample[a]], "canonical shortlist")
    mean = {a: math.fsum(err[(a, b)] for b in sample[a]) / s for a in names}
    shortlist = sorted(names, key=lambda c: (mean[c], c))[:k]
    rest = [(a, b) for a in shortlist for b in names if b != a and (a, b) not in err]
    err.update(energies(rest, f"canonical selection ({k} candidates)"))
    total = {a: math.fsum(err[(a, b)] for b in names if b != a) for a in shortlist}
    winner = min(shortlist, key=lambda c: (total[c], c))
    return CanonicalSelection(winner, total, "shortlist", mean, tuple(targets),
                              tuple(shortlist), len(err))


def select_canonical(
    clouds: Mapping[str, np.ndarray],
    params: TrainParams,
    *,
    progress: bool = True,
    executor: Executor | None = None,
) -> tuple[str, dict[str, float]]:
    """The winner of :func:`choose_canonical` and the total energy of each fully searched
    candidate (every instance with ``params.selection="full"``)."""
    sel = choose_canonical(clouds, params, progress=progress, executor=executor)
    return sel.winner, dict(sel.energy)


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
    if params.selection not in ("shortlist", "full"):
        raise InvalidInputError("selection: expected 'shortlist' or 'full'")
    for key in ("shortlist_targets", "shortlist_size"):
        v = getattr(params, key)
        if v is not None and (not isinstance(v, int) or v < 1):
            raise InvalidInputError(f"{key}: expected a positive integer or None")
    if params.components is None:
        if not 0.0 < params.variance <= 1.0:
            raise InvalidInputError("variance: expected a fraction in (0, 1]")
    elif not isinstance(params.components, int) or not 1 <= params.components <= n - 1:
        raise InvalidInputError(
            f"components: expected an integer within 1..{n - 1} (instances - 1)"
        )


def _selection_card(sel: CanonicalSelection, params: TrainParams) -> dict[str, Any]:
    """The card's ``canonical_selection`` record of an automatic choice."""
    ranked = sorted(sel.energy, key=lambda k: (sel.energy[k], k))
    runner = ranked[1] if len(ranked) > 1 else None
    margin = sel.energy[runner] - sel.energy[sel.winner] if runner else 0.0
    out: dict[str, Any] = {
        "method": "auto",
        "search": sel.search,
        "points": min(params.selection_points, params.points),
        "iterations": params.selection_iterations,
        "registrations": sel.registrations,
        "energies": {k: sel.energy[k] for k in ranked},
        "runner_up": runner,
        "margin": margin,
        "relative_margin": margin / sel.energy[runner] if runner and sel.energy[runner] > 0
        else 0.0,
    }
    if sel.search == "shortlist":
        out["shortlist"] = list(sel.shortlist)
        out["targets"] = list(sel.targets)
        out["sample_energies"] = dict(sel.sample_energy)
    return out


def _selection_message(sel: Mapping[str, Any]) -> str:
    winner = next(iter(sel["energies"]))
    runner = sel["runner_up"]
    e = sel["energies"]
    rival = (f"runner-up {runner} {e[runner]:.4g}, margin {sel['margin']:.3g} = "
             f"{100 * sel['relative_margin']:.1f}%" if runner else "no runner-up")
    return (
        f"canonical: {winner} (total energy {e[winner]:.4g}; {rival}; selection pass at "
        f"{sel['points']} points, {sel['iterations']} iterations, {sel['search']} search: "
        f"{sel['registrations']} registrations)"
    )


def train(
    clouds: Mapping[str, Any],
    params: TrainParams = TrainParams(),
    *,
    name: str,
    category: str,
    progress: bool = True,
    grasps: Sequence[Any] = (),
    card_extra: Mapping[str, Any] | None = None,
    created: float | None = None,
    log: Callable[[str], None] | None = None,
    executor: Executor | None = None,
) -> ShapeModel:
    """Learn a latent shape space from instance clouds ``{name: (N, 3)}`` metres.

    Every cloud must be in the category's canonical frame. The canonical instance (named, or
    chosen automatically) is reduced to ``params.points`` points; every instance cloud to
    about ``params.instance_points`` times that. ``created`` (Unix seconds) fixes the card's
    creation time for reproducible builds. ``grasps`` are the canonical grasp annotations.
    ``executor``: where the CPD runs go (default: one made from ``params.scheduler`` and
    ``params.workers`` by ``core.executors.make_executor``, shut down at the end).
    """
    if not isinstance(clouds, Mapping) or len(clouds) < 2:
        raise InvalidInputError("training needs at least 2 instances")
    names = sorted(clouds)
    data = {k: check_points(clouds[k], f"instance {k!r}", min_points=10) for k in names}
    _validate_params(params, len(names))
    if params.canonical != "auto" and params.canonical not in data:
        raise NotFoundError(f"canonical instance {params.canonical!r} is not in the set")
    own = executor is None
    if own:  # one pool (or one cluster connection) for the selection and the registrations
        executor = make_executor(params.scheduler, min(_workers(params), len(names) ** 2))
    assert executor is not None
    try:
        selection: dict[str, Any] = {"method": "named"}
        canonical_name = params.canonical
        if params.canonical == "auto":
            sel = choose_canonical(data, params, progress=progress, executor=executor)
            selection = _selection_card(sel, params)
            if log is not None:
                log(_selection_message(selection))
            canonical_name = sel.winner
        center, scale = _rms_frame(data[canonical_name])
        normalised = {k: (v - center) / scale for k, v in data.items()}
        canonical = reduce_cloud(normalised[canonical_name], params.points)
        n_instance = int(round(params.instance_points * canonical.shape[0]))
        jobs = {
            k: (canonical, reduce_cloud(normalised[k], n_instance), params.beta, params.lam,
                params.w, params.max_iterations, params.tolerance, params.method)
            for k in names
        }
        results = _run_jobs(jobs, params, executor, f"registering {len(names)} instances",
                            progress)
    finally:
        if own:
            executor.shutdown(wait=True, cancel_futures=True)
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
    return _replace_card(model, card)


def _replace_card(model: ShapeModel, card: Mapping[str, Any]) -> ShapeModel:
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
    _validate_params(params, n)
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

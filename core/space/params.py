"""Training settings (``TrainParams``) and their checks at the boundary."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

from shapespace.core.errors import InvalidInputError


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


def worker_count(params: TrainParams) -> int:
    return max(1, int(params.workers if params.workers is not None else (os.cpu_count() or 1)))


def validate_params(params: TrainParams, n: int) -> None:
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

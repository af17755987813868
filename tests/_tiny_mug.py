"""A tiny real mug model and synthetic views of it, shared by the fitting tests
(``test_em.py``, ``test_inference.py``; each wraps :func:`train_tiny_mug` in its own fixture)."""

from __future__ import annotations

import numpy as np
from shapespace.core import space as ss

# ---------------------------------------------------------------------------------------------
# a tiny real model: CPD + PCA-EM on a few generated mugs at small M


def train_tiny_mug():
    """CPD + PCA-EM on 6 generated mugs at M = 200 (a few seconds)."""
    from shapespace.core.data.categories import CATEGORIES, instance_params
    from shapespace.core.data.sampling import full_view

    mug = CATEGORIES["mug"]
    clouds = {}
    for i in range(6):
        mesh = mug.make_mesh(instance_params("mug", i, 0))
        clouds[f"mug_{i:03d}"] = full_view(mesh, n_points=400, subdivisions=1)
    # β = 1 and q = 4 of the 5 that 6 instances allow: in this tiny space a smoother field or
    # a full-rank latent holds a near-pure size change, which a fitted scale then trades
    # against point for point (the recovery tests compare points by index)
    params = ss.TrainParams(points=200, canonical="mug_000", max_iterations=60, workers=1,
                            beta=1.0, components=4)
    grasps = mug.ground_truth_grasps(instance_params("mug", 0, 0))
    return ss.train(clouds, params, name="tiny-mug", category="mug", progress=False,
                    grasps=grasps)


def partial(points: np.ndarray, direction, keep: float = 0.0) -> np.ndarray:
    """The points on the side of ``direction`` (a crude, noiseless visibility cut)."""
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    return points[(points - points.mean(0)) @ d > keep]


def synthetic_view(model, latent, R, t, s=1.0, direction=(1.0, 0.3, 0.5)):
    """Observation ``s R deform(x) + t`` of the visible side: exactly the model's family."""
    D = ss.deform(model, latent)
    return partial(s * D @ R.T + t, R @ np.asarray(direction)), s * D @ R.T + t


def rms(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(((a - b) ** 2).sum(1).mean()))

"""Fitting a model to an observation: latent shape and rigid pose from a partial, noisy cloud.

- ``inference``: ``infer`` (subsets, multi-start, finalists, occlusion step, retry, fit
  quality) and ``noise_estimate``;
- ``params``: ``InferenceParams``, ``InferenceResult``, ``Hypothesis`` and the input checks;
- ``em`` / ``em_steps``: the EM loops (one start, all starts batched) and one iteration's
  closed forms (E-step, pose, latent, σ²);
- ``yaw_sweep``: on an ambiguous view, the yaw hypotheses and the arc free space allows;
- ``strays``: isolated points left out before a fit;
- ``confidence``: the calibrated "probably wrong" verdict of a fit.

Works on any object with a ``ShapeModel``'s arrays; imports ``core.data`` and
``core.metrics``, never ``core.space``'s training or anything above.
"""

from __future__ import annotations

from shapespace.core.fit.confidence import Assessment, assess, coverage
from shapespace.core.fit.inference import infer, noise_estimate, reduce_observation
from shapespace.core.fit.params import (
    ORIENTATION_PRIOR,
    Hypothesis,
    InferenceParams,
    InferenceResult,
    prior_matrix,
    validate_observation,
    validate_params,
    validate_viewpoint,
)
from shapespace.core.fit.strays import drop_strays, stray_mask

__all__ = [
    "Assessment",
    "Hypothesis",
    "InferenceParams",
    "InferenceResult",
    "ORIENTATION_PRIOR",
    "assess",
    "coverage",
    "drop_strays",
    "infer",
    "noise_estimate",
    "prior_matrix",
    "reduce_observation",
    "stray_mask",
    "validate_observation",
    "validate_params",
    "validate_viewpoint",
]

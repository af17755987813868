"""Coherent Point Drift (Myronenko & Song 2010): rigid and non-rigid registration of point sets.

- ``cpd``: the public API (``rigid_cpd``, ``nonrigid_cpd`` and their results) and the
  non-rigid EM loop;
- ``rigid``: rigid CPD with optional scale;
- ``estep``: the E-step's posteriors, dense and truncated (k-d tree, tiled);
- ``kernel``: the coherence kernel, its low-rank (Nyström) form and the Woodbury solve;
- ``common``: input checks, the working frame, the BLAS thread cap.

Uses ``core.data.sampling`` (farthest points for the Nyström landmarks) and nothing above it.
"""

from __future__ import annotations

from shapespace.core.registration.cpd import NonrigidResult, mean_nn_error, nonrigid_cpd
from shapespace.core.registration.kernel import gaussian_kernel
from shapespace.core.registration.rigid import RigidResult, rigid_cpd

__all__ = [
    "NonrigidResult",
    "RigidResult",
    "gaussian_kernel",
    "mean_nn_error",
    "nonrigid_cpd",
    "rigid_cpd",
]

"""Facade: the public names of the latent shape space, from the three modules that hold them.

Nothing is defined here. ``from shapespace.core.shape_space import X`` keeps working for
every public name; new code may import from the module that owns the concept:

- ``core/space.py``: ``ShapeModel`` and latent <-> shape and field (``deform``,
  ``displacement``, ``field_jacobian``, ``project``, ``log_likelihood``, ...);
- ``core/training.py``: ``TrainParams``, registrations, PCA-EM, canonical selection,
  ``train``, ``fit_shape_space``;
- ``core/model_store.py``: model folders (``save_model``, ``load_model`` of a folder or a
  shipped model's name), the card and the file-format constants.
"""

from __future__ import annotations

from shapespace.core.model_store import (
    ARRAYS_FILE,
    CARD_FILE,
    FORMAT,
    FORMAT_VERSION,
    FRAME_DESCRIPTION,
    GRASPS_FILE,
    SHIPPED_MODELS_DIR,
    load_model,
    make_card,
    model_arrays,
    resolve_model_folder,
    save_model,
    shipped_model_dir,
    shipped_models,
)
from shapespace.core.space import (
    ShapeModel,
    canonical_shape,
    check_points,
    compute_basis,
    deform,
    deformation,
    displacement,
    field_jacobian,
    field_kernel,
    instance_latent,
    interpolate,
    latent_to_weights,
    log_likelihood,
    mahalanobis,
    project,
    sample_latents,
)
from shapespace.core.training import (
    TrainParams,
    fit_shape_space,
    pca_em,
    reduce_cloud,
    select_canonical,
    standardise,
    train,
)

# The kernel's old private name; benchmarks/bench_shape_space.py still uses it.
_kernel = field_kernel

__all__ = [
    "ARRAYS_FILE",
    "CARD_FILE",
    "FORMAT",
    "FORMAT_VERSION",
    "FRAME_DESCRIPTION",
    "GRASPS_FILE",
    "SHIPPED_MODELS_DIR",
    "ShapeModel",
    "TrainParams",
    "canonical_shape",
    "check_points",
    "compute_basis",
    "deform",
    "deformation",
    "displacement",
    "field_jacobian",
    "field_kernel",
    "fit_shape_space",
    "instance_latent",
    "interpolate",
    "latent_to_weights",
    "load_model",
    "log_likelihood",
    "mahalanobis",
    "make_card",
    "model_arrays",
    "pca_em",
    "project",
    "reduce_cloud",
    "resolve_model_folder",
    "sample_latents",
    "save_model",
    "select_canonical",
    "shipped_model_dir",
    "shipped_models",
    "standardise",
    "train",
]

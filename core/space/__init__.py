"""The latent shape space of a category: the model, how it is learned, how it is stored.

- ``model``: ``ShapeModel`` and latent <-> shape and deformation field (``deform``,
  ``displacement``, ``field_jacobian``, ``project``, ``interpolate``, the prior);
- ``training``: ``train`` and ``fit_shape_space`` (the paper's Algorithm 1), built from
  ``params`` (``TrainParams``), ``registrations`` (the CPD runs, in parallel), ``canonical``
  (choosing the canonical instance) and ``pca`` (PCA by EM);
- ``alignment``: a folder of instances brought into one frame (units, up, yaw, outliers),
  written up by ``alignment_report`` (a markdown page and a contact sheet);
- ``store``: model folders (``arrays.npz`` + ``model.json`` + ``grasps.json``), atomic
  saves, checked loads, shipped models by name;
- ``surface``: the closed canonical surface and the completed mesh (``completed_mesh``,
  ``warp_surface``), its fold checks and mesh files.

``from shapespace.core.space import load_model, deform`` is the usual entry point.
"""

from __future__ import annotations

from shapespace.core.space.alignment import (
    Alignment,
    AlignParams,
    MeshAlignment,
    align_for_training,
    align_instances,
    closed_end,
    folder_warnings,
    pose_free_canonical,
)
from shapespace.core.space.alignment_report import contact_sheet, report_text, write_report
from shapespace.core.space.canonical import (
    CanonicalSelection,
    choose_canonical,
    select_canonical,
    shortlist_sizes,
)
from shapespace.core.space.model import (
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
from shapespace.core.space.params import TrainParams
from shapespace.core.space.pca import pca_em, standardise
from shapespace.core.space.registrations import reduce_cloud
from shapespace.core.space.store import (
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
from shapespace.core.space.surface import (
    CanonicalSurface,
    CompletedMesh,
    build_surface,
    completed_mesh,
    mesh_bytes,
    surface_field,
    warp_surface,
)
from shapespace.core.space.training import fit_shape_space, train

__all__ = [
    "AlignParams",
    "Alignment",
    "MeshAlignment",
    "align_for_training",
    "align_instances",
    "closed_end",
    "contact_sheet",
    "folder_warnings",
    "pose_free_canonical",
    "report_text",
    "write_report",
    "ARRAYS_FILE",
    "CARD_FILE",
    "CanonicalSelection",
    "CanonicalSurface",
    "CompletedMesh",
    "FORMAT",
    "FORMAT_VERSION",
    "FRAME_DESCRIPTION",
    "GRASPS_FILE",
    "SHIPPED_MODELS_DIR",
    "ShapeModel",
    "TrainParams",
    "build_surface",
    "canonical_shape",
    "check_points",
    "choose_canonical",
    "completed_mesh",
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
    "mesh_bytes",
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
    "shortlist_sizes",
    "standardise",
    "surface_field",
    "train",
    "warp_surface",
]

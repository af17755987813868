"""Measuring the method: the paper's experiments and the grasp trials, end to end.

- ``experiments``: what the experiments run (parameters, held-out meshes, perturbed cases);
- ``fits``: every method fitted to every case, measured into one CSV row each, in parallel;
- ``report``: the experiments written up (CSV, ``summary.md``, figures);
- ``paper``: ``evaluate``, ``write_report``, ``rewrite_report``;
- ``grasp_cases``, ``grasp_trials``, ``grasp_report``: each method's grasps tried in MuJoCo
  on held-out instances (``run_grasp_trials``; ``trial_for_view`` for the front ends), and
  their write-up;
- ``real_mugs``: real mug scans moved into the canonical frame, their grasps annotated from the
  geometry (``scripts/extract_real_mugs.py`` writes them; ``grasp_cases.mesh_instance`` reads
  them).

The top package: it may use everything below it.
"""

from __future__ import annotations

from shapespace.core.evaluation.grasp_cases import GraspTrialParams, quick_grasp_params
from shapespace.core.evaluation.grasp_trials import (
    GraspTrialReport,
    run_grasp_trials,
    trial_for_view,
)

# the paper's experiments: their names as the old core.evaluation module gave them
from shapespace.core.evaluation.paper import (  # noqa: E402
    CSV_COLUMNS,
    MESH_SUFFIXES,
    METHODS,
    PI,
    STYLE,
    SWEEPS,
    Case,
    EvalParams,
    EvalReport,
    Fit,
    Perturbation,
    apply_perturbation,
    chamfer,
    completion_error,
    conditions,
    crop_fraction,
    default_methods,
    evaluate,
    field_jacobian_fd,
    fit,
    grasp_errors,
    held_out,
    make_cases,
    make_perturbation,
    mesh_files_in,
    quick_params,
    rewrite_report,
    rows_from_csv,
    rows_to_csv,
    run_fits,
    summary_markdown,
    transform_grasps,
    write_report,
)

__all__ = [
    "CSV_COLUMNS",
    "Case",
    "EvalParams",
    "EvalReport",
    "Fit",
    "GraspTrialParams",
    "GraspTrialReport",
    "MESH_SUFFIXES",
    "METHODS",
    "PI",
    "Perturbation",
    "STYLE",
    "SWEEPS",
    "apply_perturbation",
    "chamfer",
    "completion_error",
    "conditions",
    "crop_fraction",
    "default_methods",
    "evaluate",
    "field_jacobian_fd",
    "fit",
    "grasp_errors",
    "held_out",
    "make_cases",
    "make_perturbation",
    "mesh_files_in",
    "quick_grasp_params",
    "quick_params",
    "rewrite_report",
    "rows_from_csv",
    "rows_to_csv",
    "run_fits",
    "run_grasp_trials",
    "summary_markdown",
    "transform_grasps",
    "trial_for_view",
    "write_report",
]

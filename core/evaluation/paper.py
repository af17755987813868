"""The paper's experiments (METHOD.md §5), end to end: CLS against plain CPD on perturbed views.

:func:`evaluate` runs them and writes the report; :func:`rewrite_report` redoes the report of
a finished run. The pieces, by concept: ``core.evaluation.experiments`` (what is run: parameters,
test views, perturbed cases), ``core.evaluation.fits`` (each method fitted to each case and
measured, in parallel), ``core.metrics`` (the errors), ``core.evaluation.report`` (CSV,
``summary.md``, figures). The package (``core.evaluation``) re-exports their public names.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from shapespace.core.errors import InvalidInputError
from shapespace.core.evaluation.experiments import (
    MESH_SUFFIXES,
    METHODS,
    PI,
    SWEEPS,
    Case,
    EvalParams,
    Perturbation,
    apply_perturbation,
    conditions,
    crop_fraction,
    default_methods,
    held_out,
    make_cases,
    make_perturbation,
    mesh_files_in,
    quick_params,
    transform_grasps,
    validate_params,
)
from shapespace.core.evaluation.fits import (
    Fit,
    TrialContext,
    field_jacobian_fd,
    fit,
    grasp_reference,
    run_fits,
    sampling_floors,
)
from shapespace.core.evaluation.report import (
    CSV_COLUMNS,
    STYLE,
    rows_from_csv,
    rows_to_csv,
    summary_markdown,
    sweep_figure,
)
from shapespace.core.metrics import chamfer, completion_error, grasp_errors

__all__ = [
    "CSV_COLUMNS", "MESH_SUFFIXES", "METHODS", "PI", "STYLE", "SWEEPS", "Case", "EvalParams",
    "EvalReport", "Fit", "Perturbation", "apply_perturbation", "chamfer", "completion_error",
    "conditions", "crop_fraction", "default_methods", "evaluate", "field_jacobian_fd", "fit",
    "grasp_errors", "held_out", "make_cases", "make_perturbation", "mesh_files_in",
    "quick_params", "rewrite_report", "rows_from_csv", "rows_to_csv", "run_fits",
    "summary_markdown", "transform_grasps", "write_report",
]  # fmt: skip


@dataclass(frozen=True)
class EvalReport:
    """What :func:`evaluate` wrote: rows (dicts with :data:`CSV_COLUMNS` keys) and paths."""

    rows: tuple[Mapping[str, Any], ...]
    csv_path: Path
    summary_path: Path
    figures: tuple[Path, ...]
    seconds: float


def _true_meshes(model, meshes: dict) -> dict:
    """``{instance: (vertices, faces)}`` of the loaded test meshes ``{path: trimesh}``, for the
    surface metrics (none for a points-only model)."""
    if getattr(model, "surface", None) is None:
        return {}
    return {Path(p).stem: (np.asarray(m.vertices, float), np.asarray(m.faces))
            for p, m in meshes.items()}


def evaluate(
    model,
    test_meshes: Sequence[str | os.PathLike],
    params: EvalParams = EvalParams(),  # noqa: B008 - frozen, so one shared default is safe
    out_dir: str | os.PathLike = "reports",
) -> EvalReport:
    """Run the experiments on ``test_meshes`` and write ``fits.csv``, ``summary.md`` and
    ``fig7_sweeps.png`` / ``beyond_occlusion_yaw.png`` into ``out_dir``."""
    from shapespace.core.data.io import atomic_write_text
    from shapespace.core.space import canonical_shape

    validate_params(params)
    t0 = time.perf_counter()
    paths = [Path(p) for p in test_meshes]
    if not paths:
        raise InvalidInputError("no test meshes")
    paths = sorted(paths)[: params.instances] if params.instances else sorted(paths)
    workers = params.workers or os.cpu_count() or 1
    out = Path(out_dir)
    from shapespace.core.data.io import load_mesh

    meshes = {p: load_mesh(p) for p in paths}  # read once: the views and the surface metrics
    cases = make_cases(paths, params, progress=params.progress, meshes=meshes)
    ctx = TrialContext(model=model, canonical_m=canonical_shape(model), params=params,
                       meshes=_true_meshes(model, meshes))
    rows = _fits(ctx, cases, params, workers)
    seconds = time.perf_counter() - t0
    info = {
        "model": model.name,
        "instances": [p.stem for p in paths],
        "seconds": seconds,
        "workers": workers,
        "grasp_reference": grasp_reference(model, paths),
        "floor": sampling_floors(cases, model.points),
        "points": model.points,
    }
    csv_path = atomic_write_text(out / "fits.csv", rows_to_csv(rows))
    run = {"params": _params_to_json(params), "info": info}
    atomic_write_text(out / "run.json", json.dumps(run, indent=1) + "\n")
    summary_path, figs = write_report(rows, params, info, out)
    return EvalReport(tuple(rows), Path(csv_path), summary_path, figs, seconds)


def _fits(ctx: TrialContext, cases: Sequence[Case], params: EvalParams, workers: int) -> list:
    """Every (case, method) row: :func:`run_fits` locally, or the same rows (keyed by task)
    on the Dask cluster of ``params.scheduler`` / ``$SHAPESPACE_SCHEDULER``."""
    from shapespace.core.evaluation import fits as trials
    from shapespace.core.executors import resolve_scheduler, run_keyed

    if resolve_scheduler(params.scheduler) is None:
        return run_fits(ctx, cases, params.methods, workers, params.progress)
    k = len(params.methods)
    tasks = {i * k + j: (c, m) for i, c in enumerate(cases) for j, m in enumerate(params.methods)}
    rows = run_keyed(trials._row, tasks, scheduler=params.scheduler, shared=ctx, desc="fits",
                     unit="fit", progress=params.progress)
    return list(rows.values())


def write_report(
    rows: Sequence[Mapping[str, Any]], params: EvalParams, info: Mapping[str, Any], out: Path
) -> tuple[Path, tuple[Path, ...]]:
    """``summary.md`` and the PNG figures of ``rows`` into ``out``."""
    from shapespace.core.data.io import atomic_write_bytes, atomic_write_text

    out = Path(out)
    summary_path = atomic_write_text(out / "summary.md", summary_markdown(rows, params, info))
    figs = []
    main = [s for s in ("noise", "translation", "rotation") if params.levels(s)]
    extra = [s for s in ("occlusion", "yaw") if params.levels(s)]
    name_ = info.get("model", "")
    for name, sweeps, title in (
        ("fig7_sweeps.png", main, f"{name_}: CLS vs CPD (paper Fig. 7)"),
        ("beyond_occlusion_yaw.png", extra, f"{name_}: occlusion and yaw"),
    ):
        if sweeps:
            figs.append(atomic_write_bytes(out / name, sweep_figure(rows, params, sweeps, title)))
    return Path(summary_path), tuple(Path(f) for f in figs)


def _params_to_json(params: EvalParams) -> dict[str, Any]:
    d = {f: getattr(params, f) for f in EvalParams.__dataclass_fields__}
    d["inference"] = None if params.inference is None else repr(params.inference)
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


def rewrite_report(out_dir: str | os.PathLike) -> EvalReport:
    """Redo ``summary.md`` and the figures of a finished run from its ``fits.csv`` and
    ``run.json`` (no fitting), e.g. after a change of the report's layout."""
    out = Path(out_dir)
    try:
        rows = rows_from_csv((out / "fits.csv").read_text(encoding="utf-8"))
        run = json.loads((out / "run.json").read_text(encoding="utf-8"))
        fields = dict(run["params"])
        fields["inference"] = None  # only the fits need it
        params = EvalParams(**{k: tuple(v) if isinstance(v, list) else v
                               for k, v in fields.items()})
        info = run["info"]
    except (OSError, KeyError, TypeError, ValueError) as exc:
        raise InvalidInputError(f"{out}: not a finished evaluation ({exc})") from None
    summary_path, figs = write_report(rows, params, info, out)
    return EvalReport(tuple(rows), out / "fits.csv", summary_path, figs,
                      float(info.get("seconds", 0.0)))

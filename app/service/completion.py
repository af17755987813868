"""Shape completion: decode an uploaded cloud, fit a model to it in the worker pool, and
return the completed shape with the model's grasps carried into the observation's frame."""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from shapespace.core.errors import InvalidInputError, ShapespaceError, UnsupportedFormatError

from .models import ModelRegistry
from .options import CompleteOptions, complete_options
from .output import finite_or_raise, flatten_grasps, rows
from .validation import check_upload_size, validate_points
from .workers import FitPool, fit_result


def parse_cloud(
    data: bytes, filename: str | None, fmt: str | None, *, max_upload_bytes: int
) -> tuple[np.ndarray, tuple[str, ...]]:
    """Decode an uploaded cloud (PLY, PCD, XYZ, NPY) after checking its size.

    Returns ``(points (N, 3), notes)``; notes say e.g. how many NaN rows were dropped.
    Only the extension of the client's ``filename`` is looked at; it is never a path.
    """
    from shapespace.core.io import parse_cloud_with_notes

    check_upload_size(len(data), max_upload_bytes, f"the upload has {len(data)} bytes")
    if not data:
        raise InvalidInputError("the uploaded file is empty")
    if fmt is not None and (
        not isinstance(fmt, str) or not re.fullmatch(r"[A-Za-z]{1,8}", fmt)
    ):
        raise UnsupportedFormatError(f"unknown cloud format {str(fmt)[:16]!r}")
    safe_name = None
    if filename:
        ext = Path(str(filename)).suffix.lower()
        if re.fullmatch(r"\.[a-z0-9]{1,8}", ext):
            safe_name = f"upload{ext}"
    try:
        return parse_cloud_with_notes(data, safe_name, fmt)
    except ShapespaceError:
        raise
    except (ValueError, TypeError, IndexError, OverflowError, MemoryError) as exc:
        raise InvalidInputError(f"the cloud could not be read: {exc}") from exc


class Completion:
    """Fits of the models in ``registry`` run in ``pool``. Thread-safe (the pool bounds how
    many run at once; everything else here is per call)."""

    def __init__(self, registry: ModelRegistry, pool: FitPool) -> None:
        self._registry = registry
        self._pool = pool

    def complete(
        self,
        name: str,
        points: Any,
        options: CompleteOptions | Mapping[str, Any] | None,
        *,
        fit_timeout_s: float,
        queue_timeout_s: float,
    ) -> dict[str, Any]:
        """Fit model ``name`` to an observed cloud ``(N, 3)``; see ``Service.complete``."""
        from shapespace.core.grasps import grasps_to_json, warp_poses

        e = self._registry.entry(name)
        opts = complete_options(options)
        observed = validate_points(points)
        reply, waited = self._pool.run(
            (str(e.folder), e.stamp(), observed, opts.as_params()),
            fit_timeout_s=fit_timeout_s,
            queue_timeout_s=queue_timeout_s,
        )
        r = fit_result(reply, name)
        with np.errstate(all="ignore"):
            grasps = (
                warp_poses(
                    e.model,
                    r["latent"],
                    e.grasps,
                    rotation=r["rotation"],
                    translation=r["translation"],
                    scale=r["scale"],
                )
                if e.grasps
                else ()
            )
        out = {
            "model": name,
            "latent": [float(v) for v in r["latent"]],
            "rotation": [float(v) for v in r["rotation"]],
            "translation": [float(v) for v in r["translation"]],
            "scale": r["scale"],
            "energy": r["energy"],
            "sigma2": r["sigma2"],
            "fit_quality": r["fit_quality"],
            "iterations": r["iterations"],
            "seconds": r["seconds"],
            "start": r["start"],
            "notes": r["notes"],
            "ambiguous": r["ambiguous"],
            "energy_gap": r["energy_gap"],
            "grasps": grasps_to_json(grasps),
            "points": rows(r["completed"]),
            "observed_points": int(len(observed)),
            "wait_seconds": float(waited),
        }
        finite_or_raise(
            np.asarray(
                [
                    out["scale"],
                    out["sigma2"],
                    out["fit_quality"],
                    *out["latent"],
                    *out["rotation"],
                    *out["translation"],
                    *flatten_grasps(out["grasps"]),
                ],
                dtype=float,
            ),
            "the fit result",
        )
        if not math.isfinite(out["energy"]):
            out["energy"] = float(np.nan_to_num(out["energy"], posinf=1e300, neginf=-1e300))
        return out

"""The work of one fit-worker request, run inside the worker process (under its time and
memory limits; ``workers._fit_one`` dispatches on the request's kind).

A request is a dict with ``kind``: ``"cloud"`` (default: a cloud fit, :func:`fit_cloud`),
``"depth"`` (a depth frame, ``depth.fit_depth``), ``"trial"`` (a grasp trial,
``grasp_trial.run_grasp_trial``) or ``"decode"`` (an uploaded file's points only, for the
viewer to show before it fits: :func:`decode_file`), plus ``folder``/``stamp`` (the model,
cached per worker by folder and file stamp) and ``grasps`` (the service's current grasps of
the model: the cached model's own may be older than a save).

Shared here: the fit's judgement (``suspect``/``reasons``/``coverage`` from
``core.fit.confidence.assess``) and its ``alternatives`` (``InferenceResult.alternatives``: the
ranked distinct hypotheses of an ambiguous view, each with its grasps warped).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np


def cached_model(request: dict[str, Any], cache: dict[str, tuple[float, Any]]) -> tuple[Any, float]:
    """``(ShapeModel, RMS radius of its canonical shape in metres)`` of the request's model,
    loaded once per folder and file stamp."""
    from shapespace.core.space import canonical_shape, load_model

    from .validation import rms_radius

    folder, stamp = request["folder"], request["stamp"]
    hit = cache.get(folder)
    if hit is None or hit[0] != stamp:
        m = load_model(Path(folder))
        cache[folder] = (stamp, (m, rms_radius(canonical_shape(m))))
    return cache[folder][1]


def inference_params(overrides: dict[str, Any], known: set[str]) -> Any:
    """``InferenceParams`` with the request's overrides (unknown keys ignored)."""
    from shapespace.core.fit.inference import InferenceParams

    return replace(InferenceParams(), **{k: v for k, v in overrides.items() if k in known})


def verdict(result: Any, observed: np.ndarray, model: Any) -> dict[str, Any]:
    """``{suspect, reasons, coverage}`` of a fit to ``observed (N, 3)`` (same units as the
    result), by ``core.fit.confidence.assess``."""
    from shapespace.core.fit.confidence import assess

    a = assess(result, observed, float(model.scale))
    return {"suspect": bool(a.suspect), "reasons": [str(r) for r in a.reasons],
            "coverage": float(a.coverage)}


def alternatives(model: Any, result: Any, grasps: tuple, k: float = 1.0) -> list[dict[str, Any]]:
    """The result's alternative hypotheses, best first, JSON-ready, with the grasps warped
    for each; lengths divided by ``k`` (the cloud's rescale factor)."""
    from shapespace.core.data.grasps import grasps_to_json
    from shapespace.core.grasping.warp import warp_poses

    out = []
    for rank, h in enumerate(result.alternatives, start=1):
        rotation = np.asarray(h.rotation, dtype=float)
        translation = np.asarray(h.translation, dtype=float) / k
        scale = float(h.scale) / k
        latent = np.asarray(h.latent, dtype=float)
        with np.errstate(all="ignore"):
            warped = warp_poses(model, latent, grasps, rotation=rotation,
                                translation=translation, scale=scale) if grasps else ()
        out.append({
            "rank": rank,
            "latent": latent.tolist(),
            "rotation": rotation.tolist(),
            "translation": translation.tolist(),
            "scale": scale,
            "energy_gap": float(h.energy_gap),
            "fit_quality": float(h.fit_quality),
            "start": str(h.start),
            "grasps": grasps_to_json(warped),
        })
    return out


def decode_file(request: dict[str, Any]) -> dict[str, Any]:
    """``{points (N, 3), notes}`` of the upload at ``request["source"]`` (``("file", path,
    safe name, format)``), validated as a fit's points are."""
    from .uploads import decode_upload
    from .validation import validate_points

    _, path, safe_name, fmt = request["source"]
    points, notes = decode_upload(Path(path).read_bytes(), safe_name, fmt)
    return {"points": validate_points(points), "notes": tuple(notes)}


def fit_cloud(request: dict[str, Any], cache: dict, known: set[str]) -> dict[str, Any]:
    """One cloud fit: decode (an upload), check the scale, fit (about ``up`` when given, by
    ``core.perception.depth.infer_upright``), judge it, warp the grasps."""
    from shapespace.core.data.grasps import grasps_to_json
    from shapespace.core.grasping.warp import warp_poses
    from shapespace.core.perception.depth import infer_upright

    from .uploads import decode_upload
    from .validation import scale_factor, validate_points

    model, model_radius = cached_model(request, cache)
    source = request["source"]
    notes: list[str] = []
    if source[0] == "file":
        _, path, safe_name, fmt = source
        points, parse_notes = decode_upload(Path(path).read_bytes(), safe_name, fmt)
        notes.extend(parse_notes)
        points = validate_points(points)
    else:
        points = source[1]
    k = scale_factor(points, model_radius, rescale=bool(request.get("rescale")))
    if k != 1.0:
        notes.append(f"the cloud was rescaled by {k:g} to metres (rescale=true); the results "
                     "are in the cloud's own units")
    params = inference_params(request["overrides"], known)
    if k != 1.0 and params.viewpoint is not None:
        params = replace(params, viewpoint=tuple(float(v) * k for v in params.viewpoint))
    fitted = points * k if k != 1.0 else points
    up = request.get("up")
    r = infer_upright(model, fitted, up, params)
    if up is not None:
        notes.append("yaw starts about the given up direction")
    scale = float(r.scale) / k
    translation = np.asarray(r.translation, dtype=float) / k
    rotation = np.asarray(r.rotation, dtype=float)
    latent = np.asarray(r.latent, dtype=float)
    grasps = request.get("grasps") or ()
    with np.errstate(all="ignore"):
        warped = (
            warp_poses(
                model, latent, grasps, rotation=rotation, translation=translation, scale=scale
            )
            if grasps
            else ()
        )
    return {
        "latent": latent,
        "rotation": rotation,
        "translation": translation,
        "scale": scale,
        "energy": float(r.energy),
        "sigma2": float(r.sigma2) / (k * k),
        "fit_quality": float(r.fit_quality),
        "iterations": int(r.iterations),
        "seconds": float(r.seconds),
        "start": str(r.start),
        "notes": [*notes, *(str(n) for n in r.notes)],
        "energy_gap": None if r.energy_gap is None else float(r.energy_gap),
        "ambiguous": bool(r.ambiguous),
        "completed": np.asarray(r.completed, dtype=float) / k,
        "grasps": grasps_to_json(warped),
        "observed_points": int(len(points)),
        **verdict(r, fitted, model),
        "alternatives": alternatives(model, r, grasps, k),
    }

"""The work of one fit-worker request, run inside the worker process (under its time and
memory limits; ``workers._fit_one`` dispatches on the request's kind).

A request is a dict with ``kind``: ``"cloud"`` (default: a cloud fit, :func:`fit_cloud`),
``"depth"`` (a depth frame, ``depth.fit_depth``), ``"live"`` (a live feed's frame, as
``shapespace track`` fits it: :func:`fit_live_frame`), ``"trial"`` (a grasp trial,
``grasp_trial.run_grasp_trial``) or ``"decode"`` (an uploaded file's points only, for the
viewer to show before it fits: :func:`decode_file`), plus ``folder``/``stamp`` (the model,
cached per worker by folder and file stamp) and ``grasps`` (the service's current grasps of
the model: the cached model's own may be older than a save).

A fit's answer is ``InferenceResult.to_dict`` (or ``DepthCompletion.to_dict``): the one
result schema of every front end (``app.api.schemas.CompletionOut``), with the fit's verdict
(``suspect``/``reasons``/``coverage``) and its ranked ``alternatives``, each with its grasps.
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


def inference_params(overrides: dict[str, Any], known: set[str], base: Any = None) -> Any:
    """``base`` (default ``InferenceParams()``, a cloud's) with the request's overrides
    (unknown keys ignored)."""
    from shapespace.core.fit.inference import InferenceParams

    base = InferenceParams() if base is None else base
    return replace(base, **{k: v for k, v in overrides.items() if k in known})


def in_units(result: Any, k: float) -> Any:
    """``result`` (an ``InferenceResult`` of a cloud scaled by ``k``) in the cloud's own units:
    translations, scales and shapes divided by ``k``, σ² by ``k²`` (rotations, latents, the
    verdict unchanged)."""
    if k == 1.0:
        return result

    def back(h: Any) -> Any:
        return replace(h, translation=np.asarray(h.translation, dtype=float) / k,
                       scale=float(h.scale) / k, completed=np.asarray(h.completed) / k)

    return replace(back(result), sigma2=float(result.sigma2) / (k * k),
                   alternatives=tuple(back(h) for h in result.alternatives))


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
    # one result schema for every front end: InferenceResult.to_dict, in the cloud's units
    out = in_units(r, k).to_dict(model, tuple(request.get("grasps") or ()),
                                 refine=bool(request["overrides"].get("refine")))
    out["notes"] = [*notes, *out["notes"]]
    out["observed_points"] = int(len(points))
    return out


def fit_live_frame(request: dict[str, Any], cache: dict) -> dict[str, Any]:
    """One live frame fitted in the worker as ``shapespace track`` fits it
    (``core.robot.track.fit_or_reason``, default parameters, BLAS on one thread), with the
    service's current grasps of the model: ``{"result": FrameResult}`` or ``{"skipped":
    reason}``."""
    from shapespace.core.robot.track import fit_or_reason
    from threadpoolctl import threadpool_limits

    model, _ = cached_model(request, cache)
    key = ("live", request["grasps_key"], request["stamp"])
    hit = cache.get("live-grasps")
    if hit is None or hit[0] != key or hit[1] is not model:  # the grasps of this version
        cache["live-grasps"] = (key, model, replace(model, grasps=tuple(request["grasps"])))
    model = cache["live-grasps"][2]
    with threadpool_limits(limits=1, user_api="blas"):
        outcome = fit_or_reason(model, request["frame"], request["base_frame"])
    return {"skipped": outcome} if isinstance(outcome, str) else {"result": outcome}

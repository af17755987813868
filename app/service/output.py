"""JSON-ready results: plain lists of floats, no numpy, no NaN; a non-finite result is an
input error (the input was too extreme), never a NaN in a response."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from shapespace.core.errors import InvalidInputError


def finite_or_raise(arr: np.ndarray, what: str) -> np.ndarray:
    """``arr`` unchanged if all finite, else ``InvalidInputError`` naming ``what``."""
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{what} is not finite (the input is too extreme)")
    return arr


def rows(arr: np.ndarray) -> list[list[float]]:
    """``(M, k)`` array as a list of ``M`` lists of floats."""
    return np.asarray(arr, dtype=float).tolist()


def flatten_grasps(grasps: Sequence[Mapping[str, Any]]) -> list[float]:
    """Every number of a grasps JSON list (positions, quaternions, parameters), for one
    finiteness check."""
    vals: list[float] = []
    for g in grasps:
        for p in g.get("poses", ()):
            vals.extend(p["position"])
            vals.extend(p["quaternion"])
            vals.extend(p.get("params", {}).values())
    return vals


def alternatives_numbers(alternatives: Sequence[Mapping[str, Any]]) -> list[float]:
    """Every number of a fit's ``alternatives`` (poses, latents, their grasps), for one
    finiteness check."""
    vals: list[float] = []
    for h in alternatives:
        vals.extend(h["latent"])
        vals.extend(h["rotation"])
        vals.extend(h["translation"])
        vals.extend((h["scale"], h["energy_gap"], h["fit_quality"]))
        vals.extend(flatten_grasps(h["grasps"]))
    return vals


def jsonable(obj: Any) -> Any:
    """Plain JSON types from a card (mappings, sequences, numpy scalars; NaN -> None)."""
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(float(obj)) else None
    if obj is None or isinstance(obj, str):
        return obj
    return str(obj)

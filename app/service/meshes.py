"""Completed meshes for download: a fit's result (its latent and pose) -> a mesh file.

The fit runs in the workers as always; the mesh is the model's closed canonical surface
carried through the fitted field (``core.space.surface``): O(V q) per request once the
model's surface maps are prepared (once per loaded model), so it runs here, after the fit.
A field that folds the surface adds its reason to the fit's ``reasons`` and sets
``suspect``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from shapespace.core.errors import InvalidInputError

MESH_DOWNLOADS = ("ply", "glb")


def mesh_download(model: Any, result: Mapping[str, Any], fmt: str) -> tuple[bytes, dict]:
    """``(file bytes, summary)`` of the completed mesh of ``result`` (a completion's JSON
    result: ``latent``, ``rotation``, ``translation``, ``scale``); ``fmt`` ply or glb. The
    summary is ``result`` without ``points`` and ``grasps``, with ``mesh`` (counts, folds,
    notes) and the fold's reason among ``reasons``."""
    from shapespace.core.space.surface import mesh_bytes, require_surface, warp_surface

    if fmt not in MESH_DOWNLOADS:
        raise InvalidInputError(f"mesh_format must be one of {', '.join(MESH_DOWNLOADS)}")
    require_surface(model)
    mesh = warp_surface(model, np.asarray(result["latent"], float),
                        np.asarray(result["rotation"], float),
                        np.asarray(result["translation"], float), float(result["scale"]))
    summary = {k: v for k, v in result.items() if k not in ("points", "grasps")}
    summary["alternatives"] = [
        {k: v for k, v in h.items() if k != "grasps"} for h in result.get("alternatives", ())
    ]
    summary["mesh"] = {"vertices": int(len(mesh.vertices)), "faces": int(len(mesh.faces)),
                       "format": fmt, "folded": bool(mesh.folded), "notes": list(mesh.notes)}
    if mesh.folded:
        summary["suspect"] = True
        summary["reasons"] = [*summary.get("reasons", []), mesh.suspect_reason]
    return mesh_bytes(mesh, fmt), summary

"""Routes over a model's grasps: read them with their version, replace them (optimistic
concurrency: a stale version gives 409), and warp canonical-frame poses onto a shape."""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI
from shapespace.app.api.errors import error_responses
from shapespace.app.api.schemas import GraspsIn, GraspsOut, VersionOut, WarpIn, WarpOut
from shapespace.app.service import Service
from shapespace.core.errors import InvalidInputError


def install(app: FastAPI, svc: Service) -> None:
    """``GET``/``PUT /models/{name}/grasps`` and ``POST /models/{name}/warp``."""

    @app.get(
        "/models/{name}/grasps",
        response_model=GraspsOut,
        responses=error_responses(404, 422),
        tags=["grasps"],
    )
    def get_grasps(name: str) -> dict[str, Any]:
        """The canonical grasps and their version (pass it back to PUT)."""
        version, grasps = svc.get_grasps(name)
        return {"version": version, "grasps": grasps}

    @app.put(
        "/models/{name}/grasps",
        response_model=VersionOut,
        responses=error_responses(404, 409, 413, 422),
        tags=["grasps"],
    )
    def put_grasps(name: str, body: GraspsIn) -> dict[str, Any]:
        """Replace the canonical grasps (atomic). `version` must be the current one (else
        409: someone saved in between; reload and apply the change again)."""
        grasps = [g.model_dump() for g in body.grasps]
        version = svc.put_grasps(name, grasps, body.version)
        return {"version": version, **svc.model_copy(name)}  # where the save went

    @app.post(
        "/models/{name}/warp",
        response_model=WarpOut,
        responses=error_responses(404, 422),
        tags=["grasps"],
    )
    def warp(name: str, body: WarpIn) -> dict[str, Any]:
        """Warp canonical-frame poses onto the shape of `latent`, then apply the rigid
        transform (rotation [w, x, y, z], translation, scale), e.g. a fit's."""
        if (body.pose is None) == (body.poses is None):
            raise InvalidInputError("give exactly one of 'pose' or 'poses'")
        poses = [body.pose] if body.pose is not None else list(body.poses or [])
        out = svc.warp(
            name,
            body.latent,
            [p.model_dump() for p in poses],
            rotation=body.rotation,
            translation=body.translation,
            scale=body.scale,
            carry=body.carry,
        )
        return {"poses": out}

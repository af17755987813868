"""Routes over the loaded models and their shapes: list, model card, canonical shape, the shape
of a latent, interpolation between instances or latents."""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI
from shapespace.app.api.errors import error_responses
from shapespace.app.api.schemas import InterpolateIn, ModelInfo, ModelSummary, ShapeIn, ShapeOut
from shapespace.app.service import Service


def install(app: FastAPI, svc: Service) -> None:
    """``GET /models``, ``GET /models/{name}``, ``/canonical``, ``/shape``, ``/interpolate``."""

    @app.get("/models", response_model=list[ModelSummary], tags=["models"])
    def list_models() -> list[dict[str, Any]]:
        """The loaded models (a plain ``def``: FastAPI runs it in its thread pool, since
        listing looks at the models folder and may load a model that appeared there)."""
        return svc.list_models()

    @app.get(
        "/models/{name}",
        response_model=ModelInfo,
        responses=error_responses(404, 422),
        tags=["models"],
    )
    def model_info(name: str) -> dict[str, Any]:
        """Model card, latent spreads and the training instances' latents."""
        return svc.model_info(name)

    @app.get(
        "/models/{name}/canonical",
        response_model=ShapeOut,
        responses=error_responses(404, 422),
        tags=["shapes"],
    )
    def canonical(name: str) -> dict[str, Any]:
        """The canonical shape (M, 3) and its grasps."""
        out = svc.canonical(name)
        out.pop("name", None)
        return out

    @app.post(
        "/models/{name}/shape",
        response_model=ShapeOut,
        responses=error_responses(404, 422),
        tags=["shapes"],
    )
    def shape(name: str, body: ShapeIn) -> dict[str, Any]:
        """The shape of a latent vector (q,) with the model's grasps warped onto it."""
        return svc.shape(name, body.latent)

    @app.post(
        "/models/{name}/interpolate",
        response_model=ShapeOut,
        responses=error_responses(404, 422),
        tags=["shapes"],
    )
    def interpolate(name: str, body: InterpolateIn) -> dict[str, Any]:
        """The shape at (1 - alpha) a + alpha b (a, b: instance names or latents)."""
        return svc.interpolate(name, body.a, body.b, body.alpha)

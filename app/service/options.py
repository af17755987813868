"""Per-request options: ``CompleteOptions`` (a fit) and ``TrainingOptions`` (a training job),
each validated, and their construction from a JSON object (unknown keys are an error)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from typing import Any

from shapespace.core.errors import InvalidInputError
from shapespace.core.space import TrainParams

from .validation import (
    is_name,
    validate_direction,
    validate_rotation_prior,
    validate_viewpoint,
)


@dataclass(frozen=True)
class CompleteOptions:
    """Per-request options of ``complete``; ``None`` keeps the default: ``InferenceParams()``'s
    for a cloud, ``core.perception.DEPTH_PARAMS``'s for a depth frame.

    ``estimate_scale``: fit a uniform scale too; ``starts``: number of starting rotations;
    ``max_iterations``: per start; ``energy``: ``"cpd"`` or ``"paper"``; ``rotations``:
    ``"yaw"`` (starts about the up axis: the object stands upright) or ``"full"`` (starts over
    all of SO(3), for clouds in any orientation; about 6x slower); ``retry``: with yaw starts,
    redo a poor fit with tilted starts (default true; false bounds the latency of objects
    known to stand upright); ``occlusion``: on a partial view, leave the shape's points hidden
    behind the observed surface out of the refinement (default true); ``viewpoint``: the
    sensor's position in the cloud's frame, metres (``[0, 0, 0]`` for camera coordinates;
    default: estimated from the fit); ``rescale``: a cloud whose size cannot be the
    category's in metres (e.g. millimetres) is scaled by the power of ten that fits, instead
    of refused with 422 (default false; the results stay in the cloud's units); ``up``: the
    direction the object stands along in the cloud's frame (e.g. the gravity's opposite seen
    from a camera): the yaw starts turn about it (``core.perception.depth.infer_upright``), instead
    of about the cloud's +z (default); ``free_space``: on an ambiguous view with a known
    sensor (``viewpoint``, a depth frame), choose the pose by what the sensor saw around the
    object (``core.fit.yaw_sweep``; default true; false for a cloud occluded by something else);
    ``rotation_prior``: a weight ≥ 0 (0 = default, none; 20 is what the grasp trials use):
    the object stands roughly in the model's canonical orientation in the cloud's frame (a
    depth frame: in the robot's base frame, so it needs ``camera_pose``), so what the view
    leaves open is decided towards it (a hidden handle: the free yaw nearest to the
    canonical one); ``refine``: the grasps refined on the completed mesh (a model with a
    surface): centred on the part between the fingers, opened to its width plus a margin,
    backed off along the approach until the gripper is free, with ``refinement`` (what
    changed, per grasp) in the answer (``core.grasping.refine``; default false: the grasps as
    transferred).
    """

    estimate_scale: bool | None = None
    starts: int | None = None
    max_iterations: int | None = None
    energy: str | None = None
    rotations: str | None = None
    retry: bool | None = None
    occlusion: bool | None = None
    free_space: bool | None = None
    viewpoint: tuple[float, float, float] | None = None
    rescale: bool | None = None
    up: tuple[float, float, float] | None = None
    rotation_prior: float | None = None
    refine: bool | None = None

    def validated(self) -> CompleteOptions:
        if self.viewpoint is not None:
            vp = validate_viewpoint(self.viewpoint)
            if vp != self.viewpoint:
                return replace(self, viewpoint=vp).validated()
        if self.up is not None:
            vec = validate_direction(self.up, "up")
            if vec != self.up:
                return replace(self, up=vec).validated()
        if self.rotation_prior is not None:
            v = validate_rotation_prior(self.rotation_prior)
            if v != self.rotation_prior or not isinstance(self.rotation_prior, float):
                return replace(self, rotation_prior=v).validated()
        for key in ("estimate_scale", "retry", "occlusion", "free_space", "rescale", "refine"):
            v = getattr(self, key)
            if v is not None and not isinstance(v, bool):
                raise InvalidInputError(f"{key} must be true or false")
        for key, lo, hi in (("starts", 1, 64), ("max_iterations", 1, 1000)):
            v = getattr(self, key)
            if v is not None and (
                isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi
            ):
                raise InvalidInputError(f"{key} must be an integer in [{lo}, {hi}]")
        if self.energy is not None and self.energy not in ("cpd", "paper"):
            raise InvalidInputError("energy must be 'cpd' or 'paper'")
        if self.rotations is not None and self.rotations not in ("yaw", "full"):
            raise InvalidInputError("rotations must be 'yaw' or 'full'")
        return self

    def as_params(self) -> dict[str, Any]:
        """The ``InferenceParams`` overrides (only the options that were set)."""
        out = {
            f.name: getattr(self, f.name) for f in fields(self)
            if getattr(self, f.name) is not None and f.name not in ("retry", "rescale", "up")
        }
        if self.retry is False:
            out["retry_quality"] = None
        return out


@dataclass(frozen=True)
class TrainingOptions:
    """Options of ``start_training`` (a subset of ``core.space.TrainParams``)."""

    points: int = 500
    canonical: str = "auto"
    variance: float = TrainParams.variance
    components: int | None = None
    beta: float = TrainParams.beta
    lam: float = TrainParams.lam
    max_iterations: int = 150
    # bring the meshes into one frame first (core.space.alignment): units, up, yaw, outliers;
    # ``units`` m/cm/mm/in for every file, ``up`` [x, y, z] of every file, ``overrides``
    # {instance: {skip, scale, up, rotation}}, ``drop_outliers``: leave them out
    align: bool = False
    units: str | None = None
    up: tuple[float, float, float] | None = None
    overrides: Mapping[str, Any] | None = None
    drop_outliers: bool = False

    def validated(self) -> TrainingOptions:
        def _int(v: Any, lo: int, hi: int, key: str) -> None:
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                raise InvalidInputError(f"{key} must be an integer in [{lo}, {hi}]")

        def _float(v: Any, lo: float, hi: float, key: str) -> None:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not lo < v <= hi:
                raise InvalidInputError(f"{key} must be a number in ({lo}, {hi}]")

        _int(self.points, 50, 5000, "points")
        _int(self.max_iterations, 1, 1000, "max_iterations")
        if self.components is not None:
            _int(self.components, 1, 256, "components")
        _float(self.variance, 0.0, 1.0, "variance")
        _float(self.beta, 0.0, 100.0, "beta")
        _float(self.lam, 0.0, 1e6, "lam")
        if not isinstance(self.canonical, str) or not (
            self.canonical == "auto" or is_name(self.canonical)
        ):
            raise InvalidInputError("canonical must be 'auto' or an instance name")
        for key in ("align", "drop_outliers"):
            if not isinstance(getattr(self, key), bool):
                raise InvalidInputError(f"{key} must be true or false")
        if not self.align and (self.units is not None or self.up is not None
                               or self.overrides is not None or self.drop_outliers):
            raise InvalidInputError("units, up, overrides and drop_outliers need align")
        if self.units is not None and self.units not in ("m", "cm", "mm", "in"):
            raise InvalidInputError("units must be one of m, cm, mm, in")
        if self.up is not None:
            object.__setattr__(self, "up", validate_direction(self.up, "up"))
        if self.overrides is not None and not isinstance(self.overrides, Mapping):
            raise InvalidInputError("overrides must be an object {instance: {skip, scale, up, "
                                    "rotation}}")
        return self


def complete_options(options: CompleteOptions | Mapping[str, Any] | None) -> CompleteOptions:
    """Validated ``CompleteOptions`` from options, a JSON object or ``None`` (defaults)."""
    if options is None:
        return CompleteOptions()
    if isinstance(options, CompleteOptions):
        return options.validated()
    if not isinstance(options, Mapping):
        raise InvalidInputError("options must be an object")
    known = {f.name for f in fields(CompleteOptions)}
    unknown = set(options) - known
    if unknown:
        raise InvalidInputError(f"unknown options {sorted(unknown)}")
    return CompleteOptions(**{k: v for k, v in options.items() if v is not None}).validated()


def training_options(params: TrainingOptions | Mapping[str, Any] | None) -> TrainingOptions:
    """Validated ``TrainingOptions`` from options, a JSON object or ``None`` (defaults)."""
    if params is None:
        return TrainingOptions()
    if isinstance(params, TrainingOptions):
        return params.validated()
    if not isinstance(params, Mapping):
        raise InvalidInputError("params must be an object")
    known = {f.name for f in fields(TrainingOptions)}
    unknown = set(params) - known
    if unknown:
        raise InvalidInputError(f"unknown training options {sorted(unknown)}")
    return TrainingOptions(**{k: v for k, v in params.items() if v is not None}).validated()

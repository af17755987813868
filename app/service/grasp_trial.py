"""Grasp trials: one of a model's grasps, placed on an object by a fit, executed in
MuJoCo on the object's mesh (``core.grasping.physics.run_trial``), in the fit worker under its
memory bound and the trial's time limit.

The grasp is placed either by fitting the model to a ``view`` (a cloud of the object) with
``method`` (``cls``: warped through the fitted latent and pose, the product; ``rigid``: the
fitted pose only; ``cpd``: plain non-rigid CPD; ``cls-refined``: ``cls`` refined on the
completed mesh, ``core.grasping.refine``) through
``core.evaluation.grasp_trials.trial_for_view``, or by a ``fit`` the client already has (``{latent,
rotation, translation, scale}``, e.g. from ``/complete``), through which the model's grasp is warped
here. ``to_observation`` (4×4) maps the mesh's frame into the view's / fit's frame (default: the
same frame). The trial runs in the mesh's frame: the table under the mesh's lowest point, gravity
along its -z.

Server side: :class:`TrialInput` (checked before a worker is taken; ``trial_pool.py`` sends
it to a worker). Worker side: :func:`run_grasp_trial`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from shapespace.core.errors import InvalidInputError, UnsupportedFormatError

from .validation import (
    MESH_EXTENSIONS,
    numbers,
    validate_rigid,
    validate_rotation_prior,
    validate_viewpoint,
)

METHODS = ("cls", "rigid", "cpd", "cls-refined")
DEFAULT_TRIAL_TIMEOUT_S = 120.0  # a decomposition (<= 20 s) plus a few seconds of simulation


@dataclass(frozen=True)
class TrialInput:
    """One trial request. ``mesh``: the staged object mesh (``mesh_name``: the client's file
    name, for its extension); ``grasp``: the model's grasp name; ``view``/``view_name``: a
    staged cloud, or ``fit``: ``{latent, rotation, translation, scale}``; ``method`` for a
    view; ``to_observation``: 4×4 nested list (mesh frame → view frame); ``viewpoint``: the
    sensor's ``[x, y, z]`` in the view's frame (with a ``view``); ``rotation_prior``: the
    object stands roughly as the model's canonical one (with a ``view`` and ``cls`` or
    ``rigid``; ``InferenceParams.rotation_prior``); ``shake``: shake
    the lifted object; ``seed``: of the trial's pose noise (none by default: deterministic)."""

    mesh: Path
    mesh_name: str | None
    grasp: str
    view: Path | None = None
    view_name: str | None = None
    fit: Mapping[str, Any] | None = None
    method: str = "cls"
    to_observation: Any = None
    viewpoint: Any = None
    rotation_prior: Any = None
    shake: bool = True
    seed: int = 0

    def validated(self, q: int) -> TrialInput:
        """Checks that need no decoding (``q``: the model's latent dimension)."""
        ext = Path(str(self.mesh_name or "")).suffix.lower().lstrip(".")
        if ext not in MESH_EXTENSIONS:
            raise UnsupportedFormatError(
                f"mesh: unknown format {ext or '(no extension)'!r}; send a file named "
                f"*.{', *.'.join(MESH_EXTENSIONS)}"
            )
        if not isinstance(self.grasp, str) or not 0 < len(self.grasp) <= 64:
            raise InvalidInputError("grasp: expected a grasp name (1-64 characters)")
        if (self.view is None) == (self.fit is None):
            raise InvalidInputError("give exactly one of 'view' (a cloud to fit) or 'fit'")
        if self.method not in METHODS:
            raise InvalidInputError(f"method: expected one of {', '.join(METHODS)}")
        if not isinstance(self.shake, bool):
            raise InvalidInputError("shake must be true or false")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not (
                0 <= self.seed < 2**32):
            raise InvalidInputError("seed must be an integer in [0, 2^32)")
        vp = self.viewpoint
        if vp is not None:
            if self.view is None:
                raise InvalidInputError("viewpoint: only with a 'view' to fit")
            vp = validate_viewpoint(vp)
        prior = self.rotation_prior
        if prior is not None:
            if self.view is None or self.method == "cpd":
                raise InvalidInputError("rotation_prior: only with a 'view' fitted by cls or "
                                        "rigid")
            prior = validate_rotation_prior(prior)
        fit = self.fit
        if fit is not None:
            from .validation import validate_latent

            if not isinstance(fit, Mapping):
                raise InvalidInputError("fit: expected {latent, rotation, translation, scale}")
            extra = sorted(set(fit) - {"latent", "rotation", "translation", "scale"})
            if extra:
                raise InvalidInputError(f"fit: unknown fields {extra[:8]}")
            if "latent" not in fit:
                raise InvalidInputError("fit: latent is required")
            x = validate_latent(q, fit["latent"])
            rq, t, s = validate_rigid(fit.get("rotation", [1.0, 0.0, 0.0, 0.0]),
                                      fit.get("translation", [0.0, 0.0, 0.0]),
                                      fit.get("scale", 1.0))
            fit = {"latent": x.tolist(), "rotation": (rq / np.linalg.norm(rq)).tolist(),
                   "translation": t.tolist(), "scale": float(s)}
        T = self.to_observation
        if T is not None:
            if isinstance(T, Mapping) and "matrix" in T:
                T = T["matrix"]
            flat = numbers(np.asarray(T, dtype=float) if _is_nested(T) else T, "to_observation")
            if flat.size != 16:
                raise InvalidInputError("to_observation: expected a 4x4 matrix")
            M = flat.reshape(4, 4)
            R = M[:3, :3]
            if not np.allclose(M[3], [0, 0, 0, 1]) or not np.allclose(
                    R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
                raise InvalidInputError("to_observation: expected a rigid 4x4 (rotation, "
                                        "translation; last row 0 0 0 1)")
            T = M.tolist()
        return replace(self, fit=fit, to_observation=T, viewpoint=vp, rotation_prior=prior)

    def as_request(self) -> dict[str, Any]:
        ext = Path(str(self.mesh_name or "")).suffix.lower().lstrip(".")
        view_ext = Path(str(self.view_name or "")).suffix.lower()
        return {
            "mesh": (str(self.mesh), ext),
            "grasp": self.grasp,
            "view": None if self.view is None else (
                str(self.view), f"upload{view_ext}" if view_ext[1:].isalnum() else None),
            "fit": None if self.fit is None else dict(self.fit),
            "method": self.method,
            "to_observation": self.to_observation,
            "viewpoint": None if self.viewpoint is None else list(self.viewpoint),
            "rotation_prior": self.rotation_prior,
            "shake": self.shake,
            "seed": self.seed,
        }


def _is_nested(value: Any) -> bool:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise InvalidInputError("to_observation: expected a 4x4 matrix of numbers") from None
    return arr.ndim == 2


# ----------------------------------------------------------------------------- worker side


def run_grasp_trial(request: dict[str, Any], cache: dict, known: set[str]) -> dict[str, Any]:
    """The trial in the worker; JSON-ready ``{grasp, method, frame, tried, fit?, ...outcome,
    trajectory}`` (see :func:`trial_json`)."""
    from shapespace.core.data.io import parse_mesh
    from shapespace.core.data.repair import repair_mesh
    from shapespace.core.evaluation.experiments import EvalParams
    from shapespace.core.evaluation.grasp_trials import (
        homogeneous_inverse,
        rigid_grasps,
        trial_for_view,
    )
    from shapespace.core.fit.params import InferenceParams
    from shapespace.core.grasping.physics import TrialParams, run_trial
    from shapespace.core.grasping.physics.collision import prepare_mesh
    from shapespace.core.grasping.warp import warp_poses

    from .tasks import cached_model
    from .uploads import decode_upload
    from .validation import validate_points

    model, _ = cached_model(request, cache)
    # the service's grasps: the cached model's own may be older than a save
    model = replace(model, grasps=tuple(request.get("grasps") or ()))
    t = request["trial"]
    name = t["grasp"]
    if name not in {g.name for g in model.grasps}:
        raise InvalidInputError(f"model {model.name!r} has no grasp {name!r} (it has: "
                                f"{', '.join(g.name for g in model.grasps) or 'none'})")
    mesh_path, ext = t["mesh"]
    mesh = parse_mesh(Path(mesh_path).read_bytes(), ext, "mesh")
    mesh_notes: tuple[str, ...] = ()
    try:  # a mesh the physics takes as it is stays as it is
        prepare_mesh(mesh, "mesh")
    except InvalidInputError:  # open, double-walled, in parts, mm: made one closed solid
        repaired = repair_mesh(mesh, where="mesh")
        mesh, mesh_notes = repaired.mesh, repaired.notes
    params = TrialParams(shake=bool(t["shake"]), seed=int(t["seed"]))
    T = np.eye(4) if t["to_observation"] is None else np.asarray(t["to_observation"], float)
    cache_dir = request.get("hulls_cache_dir")
    if t["fit"] is not None:
        f = t["fit"]
        with np.errstate(all="ignore"):
            warped = warp_poses(model, np.asarray(f["latent"], float), model.grasps,
                                rotation=np.asarray(f["rotation"], float),
                                translation=np.asarray(f["translation"], float),
                                scale=float(f["scale"]))
        inv = homogeneous_inverse(T)
        (grasp,) = [g for g in rigid_grasps(warped, inv[:3, :3], inv[:3, 3]) if g.name == name]
        result = run_trial(mesh, grasp, params, cache_dir=cache_dir)
        method = "fit"
    else:
        view_path, safe = t["view"]
        points, _ = decode_upload(Path(view_path).read_bytes(), safe, None)
        observed = validate_points(points, "view")
        vp, prior = t.get("viewpoint"), t.get("rotation_prior")
        fit = None if prior is None else EvalParams(inference=InferenceParams(
            rotation_prior=float(prior)))
        result = trial_for_view(model, mesh, observed, name, t["method"], to_observation=T,
                                params=params, cache_dir=cache_dir, fit=fit,
                                viewpoint=None if vp is None else np.asarray(vp, float))
        method = t["method"]
    return {**trial_json(result, name, method), "mesh_notes": list(mesh_notes)}


def trial_json(result: Any, grasp: str, method: str) -> dict[str, Any]:
    """A ``core.grasping.physics.TrialResult`` as the API's answer: the outcome at the top, the
    recorded motion under ``trajectory`` (all in the mesh's frame)."""
    from shapespace.core.grasping.physics.trial import result_to_json

    r = result_to_json(result)
    trajectory = {k: r.pop(k) for k in ("times", "hand_pos", "hand_quat", "fingers",
                                        "object_pos", "object_quat")}
    return {
        "grasp": grasp,
        "method": method,
        "frame": "mesh",
        "outcome": "success" if r["success"] else "failure",
        **{k: _plain(v) for k, v in r.items()},
        "trajectory": trajectory,
    }


def _plain(v: Any) -> Any:
    if isinstance(v, (np.bool_, bool)):
        return bool(v)
    if isinstance(v, np.floating):
        return float(v)
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, list):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    return v

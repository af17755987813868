"""``POST /models/{name}/trial``: try one of the model's grasps in physics (MuJoCo) on an
uploaded object mesh, placed by fitting a view or by a given fit; answer the outcome, its
cause and the recorded trajectory."""

from __future__ import annotations

from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import anyio
import anyio.to_thread
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse
from shapespace.app.api.errors import error_responses
from shapespace.app.api.forms import check_parts, number, stage, text, value
from shapespace.app.api.schemas import TrialOut
from shapespace.app.service import Service, TrialInput
from shapespace.core.errors import InvalidInputError

PARTS = ("mesh", "grasp", "view", "fit", "method", "to_observation", "viewpoint",
         "rotation_prior", "shake", "seed")

TRIAL_DESCRIPTION = """
Execute one of the model's grasps in MuJoCo on the **true** object mesh you upload: the
parallel-jaw gripper travels the grasp's poses, closes to its force limit, lifts 15 cm and
holds (and shakes); success = lifted ≥ 10 cm with both fingers on the object. Runs in a fit
worker under its memory bound and the trial time limit (504 past it).

**multipart/form-data** parts:
- `mesh` (file, required): the object (PLY, OBJ, STL, OFF, GLB; metres; watertight; its
  frame is the trial's: the table under its lowest point, gravity along -z). A mesh that is
  empty, not watertight, too large (faces or size) or unreadable answers 422; an unknown
  extension 415; a body over the limit 413;
- `grasp` (text, required): the model's grasp name, e.g. `handle`;
- the placement, one of: `view` (file: a cloud of the object, PLY/PCD/XYZ/NPY, fitted here
  with `method`: `cls` (default: warped through the fitted latent and pose), `rigid` (the
  pose only), `cpd` (plain CPD) or `cls-refined` (`cls`, then refined on the completed mesh
  as `/complete?refine=true` does; a model with a surface)), or `fit` (JSON text:
  `{"latent": [...], "rotation": [w, x, y, z], "translation": [...], "scale": s}`, e.g.
  from `/complete`);
- `to_observation` (JSON 4×4, optional): the rigid map of the mesh's frame into the view's /
  fit's frame (default identity);
- `viewpoint` (JSON `[x, y, z]`, optional, with a `view`): the sensor's position in the
  view's frame, metres; CLS then chooses an ambiguous view's pose by what the sensor saw
  around the cloud, as `/complete` does;
- `rotation_prior` (number, optional, with a `view` and `cls`/`rigid`): the object stands
  roughly as the model's canonical one in the view's frame (e.g. 20, as the grasp trials'
  orientation prior), as `/complete`'s option of that name;
- `shake` (`true`/`false`, default true), `seed` (integer, default 0).

The answer: `outcome` (`success`/`failure`), `cause` (`success`, `collision`,
`empty_closure`, `slip`) with `detail`, `lifted` (m), finger `contacts`, `phases`, and
`trajectory` (`times` (T,), `hand_pos` (T, 3), `hand_quat` (T, 4) [w, x, y, z], `fingers`
(T, 2) pad offsets, `object_pos` (T, 3), `object_quat` (T, 4)) in the mesh's frame, for
playback.
"""

TRIAL_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["mesh", "grasp"],
                    "properties": {
                        "mesh": {"type": "string", "format": "binary",
                                 "description": "the object mesh (PLY, OBJ, STL, OFF, GLB)"},
                        "grasp": {"type": "string", "example": "handle"},
                        "view": {"type": "string", "format": "binary",
                                 "description": "a cloud of the object to fit"},
                        "fit": {"type": "string", "description": "JSON fit",
                                "example": '{"latent": [0, 0, 0, 0, 0], "rotation": [1, 0, 0, '
                                '0], "translation": [0, 0, 0], "scale": 1.0}'},
                        "method": {"type": "string",
                                   "enum": ["cls", "rigid", "cpd", "cls-refined"],
                                   "default": "cls"},
                        "to_observation": {"type": "string", "description": "JSON 4x4",
                                           "example": "[[1,0,0,0],[0,1,0,0],[0,0,1,0],"
                                           "[0,0,0,1]]"},
                        "viewpoint": {"type": "string", "description": "JSON [x, y, z]",
                                      "example": "[0, 0, 0]"},
                        "rotation_prior": {"type": "number", "minimum": 0, "maximum": 1000,
                                           "example": 20},
                        "shake": {"type": "boolean", "default": True},
                        "seed": {"type": "integer", "default": 0},
                    },
                },
            },
        },
    },
}


def install(app: FastAPI, svc: Service, run_fit: Callable[..., Awaitable[Any]]) -> None:
    """The grasp trial route; ``run_fit(fn, *args)`` runs under a fit slot."""

    @app.post(
        "/models/{name}/trial",
        response_model=TrialOut,
        responses=error_responses(404, 413, 415, 422, 503, 504),
        openapi_extra=TRIAL_BODY,
        description=TRIAL_DESCRIPTION,
        tags=["grasps"],
    )
    async def grasp_trial(name: str, request: Request) -> JSONResponse:
        svc.get_model(name)  # 404 before reading a large body
        ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if ctype != "multipart/form-data":
            raise InvalidInputError("send the trial as multipart/form-data (parts: mesh, "
                                    "grasp, view or fit, ...)")
        paths: list[Path] = []
        form = await request.form(max_files=4, max_fields=16)
        try:
            trial = await anyio.to_thread.run_sync(_trial_from_form, svc, form, paths)
            result = await run_fit(svc.grasp_trial, name, trial)
        finally:
            await form.close()
            for p in paths:
                p.unlink(missing_ok=True)
        return JSONResponse(result)


def _bool(raw: str, key: str) -> bool:
    t = raw.strip().lower()
    if t in ("true", "1", "yes"):
        return True
    if t in ("false", "0", "no"):
        return False
    raise InvalidInputError(f"{key}: expected true or false")


def _trial_from_form(svc: Service, form: Any, paths: list[Path]) -> TrialInput:
    """The :class:`TrialInput` of a parsed form (files staged; appended to ``paths``)."""
    check_parts(form, PARTS)
    for key in ("mesh", "grasp"):
        if key not in form:
            raise InvalidInputError(f"{key}: this part is required")
    mesh = form["mesh"]
    mesh_path = stage(svc, mesh, "mesh", paths)
    view = form.get("view")
    view_path = stage(svc, view, "view", paths) if view is not None else None
    seed = number(text(form["seed"], "seed"), "seed") if "seed" in form else 0
    if not isinstance(seed, int):
        raise InvalidInputError("seed: expected an integer")
    return TrialInput(
        mesh=mesh_path,
        mesh_name=mesh.filename,
        grasp=text(form["grasp"], "grasp").strip(),
        view=view_path,
        view_name=None if view is None else view.filename,
        fit=value(text(form["fit"], "fit"), "fit") if "fit" in form else None,
        method=text(form["method"], "method").strip() if "method" in form else "cls",
        to_observation=(value(text(form["to_observation"], "to_observation"), "to_observation")
                        if "to_observation" in form else None),
        viewpoint=(value(text(form["viewpoint"], "viewpoint"), "viewpoint")
                   if "viewpoint" in form else None),
        rotation_prior=(number(text(form["rotation_prior"], "rotation_prior"), "rotation_prior")
                        if "rotation_prior" in form else None),
        shake=_bool(text(form["shake"], "shake"), "shake") if "shake" in form else True,
        seed=seed,
    )

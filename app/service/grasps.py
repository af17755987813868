"""Grasp annotations of the loaded models: read, save (validated, atomic, versioned; a shipped
model is copied to the user's folder first and saved there) and warp poses through a shape's
deformation and a rigid transform."""

from __future__ import annotations

from typing import Any

import numpy as np
from shapespace.core.errors import ConflictError, InvalidInputError

from .events import Listeners
from .models import GRASPS_FILE, ModelRegistry
from .output import finite_or_raise, flatten_grasps
from .validation import (
    MAX_GRASP_POSES,
    MAX_GRASPS,
    check_pose_bounds,
    validate_latent,
    validate_pose_list,
    validate_rigid,
)


def validated_grasps(grasps_json: Any) -> tuple[Any, ...]:
    """``core.data.grasps.Grasp`` tuple of a grasp document, bounded to what a gripper needs
    (every fit warps all of a model's grasps): at most ``MAX_GRASPS`` grasps of
    ``MAX_GRASP_POSES`` poses, positions within the coordinate bounds."""
    from shapespace.core.data.grasps import grasps_from_json

    if isinstance(grasps_json, (list, tuple)) and len(grasps_json) > MAX_GRASPS:
        raise InvalidInputError(f"grasps: at most {MAX_GRASPS} grasps per model")
    grasps = grasps_from_json(grasps_json)
    for i, g in enumerate(grasps):
        if len(g.poses) > MAX_GRASP_POSES:
            raise InvalidInputError(f"grasps[{i}].poses: at most {MAX_GRASP_POSES} poses per grasp")
        check_pose_bounds(g.poses, f"grasps[{i}].poses")
    return grasps


class Grasps:
    """Grasps of the models in ``registry``. Thread-safe: a save holds its model's lock from
    the version check to the cache update, so concurrent saves of one model serialise."""

    def __init__(self, registry: ModelRegistry, events: Listeners) -> None:
        self._registry = registry
        self._events = events

    def get(self, name: str) -> tuple[int, list[dict[str, Any]]]:
        """``(version, grasps_json)`` of the model's canonical grasps (version 0: none saved)."""
        from shapespace.core.data.grasps import grasps_to_json

        e = self._registry.entry(name)
        with e.lock:
            return e.grasps_version, grasps_to_json(e.grasps)

    def put(self, name: str, grasps_json: Any, expected_version: Any) -> int:
        """Validate and save grasps atomically; ``ConflictError`` if ``expected_version`` is
        not the current version. Returns the new version; notifies ``"grasps"``."""
        from shapespace.core.data.grasps import write_grasp_file

        e = self._registry.entry(name)
        if isinstance(expected_version, bool) or not isinstance(expected_version, int):
            raise InvalidInputError("version must be an integer")
        grasps = validated_grasps(grasps_json)
        with e.lock:
            if expected_version != e.grasps_version:
                raise ConflictError(
                    f"grasps of {name!r} are at version {e.grasps_version}, not "
                    f"{expected_version}: reload them and apply your change again"
                )
            self._registry.make_user_copy(e)  # a shipped model is never written
            new_version = int(write_grasp_file(e.folder / GRASPS_FILE, grasps, expected_version))
            e.grasps_version, e.grasps = new_version, tuple(grasps)
        self._events.notify("grasps", name)
        return new_version

    def warp(
        self,
        name: str,
        latent: Any,
        poses: Any,
        *,
        rotation: Any = (1.0, 0.0, 0.0, 0.0),
        translation: Any = (0.0, 0.0, 0.0),
        scale: Any = 1.0,
        carry: str = "anchor",
    ) -> list[dict[str, Any]]:
        """Warp canonical-frame poses (a list of pose objects) through the deformation of
        ``latent`` ``(q,)`` and then the rigid transform ``x' = s R x + t``; returns the poses.

        ``carry``: ``"anchor"`` treats the poses as one grasp motion (as grasps are warped
        everywhere else), ``"field"`` warps each pose on its own
        (``core.grasping.warp.warp_poses``).
        """
        from shapespace.core.data.grasps import Grasp, grasps_to_json
        from shapespace.core.grasping.warp import warp_poses
        from shapespace.core.transforms import normalize_quaternion

        e = self._registry.entry(name)
        x = validate_latent(e.model.q, latent)
        parsed = validate_pose_list(poses)
        q, t, s = validate_rigid(rotation, translation, scale)
        with np.errstate(all="ignore"):
            (g,) = warp_poses(
                e.model,
                x,
                (Grasp("warp", parsed),),
                rotation=normalize_quaternion(q),
                translation=t,
                scale=float(s),
                carry=carry,
            )
        out = grasps_to_json((g,))[0]["poses"]
        finite_or_raise(np.asarray(flatten_grasps([{"poses": out}]), dtype=float), "a pose")
        return out

    def prepare_warp(self, name: str, grasps_json: Any) -> Any:
        """A grasp document (as ``put`` takes) validated and prepared for warping to any
        latent of the model (``core.grasping.warp.GraspWarp``: its ``warp(latent, rotation,
        translation, scale)`` costs O(grasps × q), whatever the model's point count — the
        viewer prepares once per document and warps on every slider move)."""
        from shapespace.core.grasping.warp import prepare_warp

        e = self._registry.entry(name)
        grasps = validated_grasps(grasps_json)
        return prepare_warp(e.model, grasps)

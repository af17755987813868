"""From a depth frame to an observation the fit can use: points, viewpoint and up direction.

``observe_depth`` chains :mod:`shapespace.core.perception.camera` (back-projection) and
:mod:`shapespace.core.perception.segmentation` (mask, or support plane + clustering) and settles
the two things a fit needs beyond the points, in the camera frame:

- the *viewpoint* (for the occlusion step) is the camera's origin, always;
- the *up* direction (for the yaw starts) comes, in this order, from an explicit ``up``
  (camera frame), from the camera pose (the base frame's up, default +z, seen from the
  camera), or from the fitted support plane's normal; else it is unknown (``None``) and the
  fit assumes the cloud's own +z, as for any cloud.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from shapespace.core.errors import InvalidInputError
from shapespace.core.perception.camera import Intrinsics, to_frame, up_in_camera
from shapespace.core.perception.segmentation import Plane, SegmentParams, segment

UP_SOURCES = ("given", "camera pose", "support plane")


@dataclass(frozen=True)
class DepthObservation:
    """The object seen in a depth frame, in the camera frame (metres).

    ``points (N, 3)``; ``mask (H, W)`` bool, the pixels used; ``viewpoint (3,)`` the sensor
    (the origin); ``up (3,)`` unit or ``None`` with ``up_source`` one of ``UP_SOURCES``;
    ``camera_pose (4, 4)`` camera → base or ``None``; ``plane`` the support plane if fitted.
    """

    points: np.ndarray
    mask: np.ndarray
    viewpoint: np.ndarray
    up: np.ndarray | None
    up_source: str | None
    camera_pose: np.ndarray | None
    plane: Plane | None
    notes: tuple[str, ...]

    def to_base(self, points: np.ndarray) -> np.ndarray:
        """Camera-frame points ``(K, 3)`` in the base frame (needs a camera pose)."""
        if self.camera_pose is None:
            raise InvalidInputError("no camera pose: the base frame is unknown")
        return to_frame(points, self.camera_pose)


def _unit(v: object, what: str) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=float).reshape(3)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{what} must be 3 numbers") from exc
    n = float(np.linalg.norm(a))
    if not np.isfinite(n) or n < 1e-9:
        raise InvalidInputError(f"{what} must be a finite non-zero vector")
    return a / n


def observe_depth(
    depth: np.ndarray,
    intrinsics: Intrinsics,
    *,
    mask: np.ndarray | None = None,
    bbox: tuple[int, int, int, int] | None = None,
    seed_pixel: tuple[int, int] | None = None,
    camera_pose: np.ndarray | None = None,
    up: object | None = None,
    up_base: object = (0.0, 0.0, 1.0),
    params: SegmentParams | None = None,
) -> DepthObservation:
    """The object in ``depth (H, W)`` metres as a :class:`DepthObservation`.

    ``up`` is in the camera frame; ``up_base`` is the base frame's up (used with
    ``camera_pose``, a validated camera → base ``(4, 4)``).
    """
    seg = segment(depth, intrinsics, mask=mask, bbox=bbox, seed_pixel=seed_pixel,
                  params=SegmentParams() if params is None else params)
    notes = list(seg.notes)
    pose = None if camera_pose is None else np.asarray(camera_pose, dtype=float)
    if up is not None:
        up_vec, source = _unit(up, "up"), "given"
    elif pose is not None:
        up_vec, source = up_in_camera(pose, up_base), "camera pose"
    elif seg.plane is not None:
        up_vec, source = seg.plane.normal.copy(), "support plane"
    else:
        up_vec, source = None, None
    if up_vec is not None and seg.plane is not None and source != "support plane":
        tilt = float(np.degrees(np.arccos(np.clip(abs(up_vec @ seg.plane.normal), -1, 1))))
        if tilt > 15.0:
            notes.append(f"the support plane is {tilt:.0f} deg off the up direction used")
    if up_vec is not None:
        notes.append(f"up direction from the {source}")
    return DepthObservation(seg.points, seg.mask, np.zeros(3), up_vec, source, pose,
                            seg.plane, tuple(notes))


def upright_rotation(up: object) -> np.ndarray:
    """The smallest rotation ``(3, 3)`` taking the unit ``up`` onto +z."""
    u = _unit(up, "up")
    z = np.array([0.0, 0.0, 1.0])
    c = float(u @ z)
    if c < -1.0 + 1e-12:  # upside down: half a turn about x
        return np.diag([1.0, -1.0, -1.0])
    k = np.cross(u, z)
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + K + K @ K / (1.0 + c)


def infer_upright(model, points: np.ndarray, up: object | None, params=None,
                  viewpoint: object | None = None, free_space=None, point_views=None):
    """:func:`~shapespace.core.fit.inference.infer` on a cloud whose up direction is known.

    The fit's yaw starts assume the object stands along the cloud's +z; a camera's frame has
    z along the optical axis. The cloud is turned so that ``up`` is +z (about the origin, so
    the camera stays at the origin), fitted there, and the result turned back: rotation,
    translation and completed shape are in the cloud's own frame. ``up=None``: plain infer.
    ``free_space``: as for :func:`~shapespace.core.fit.inference.infer`, in the cloud's frame;
    so is ``params.prior_rotation`` (the orientation ``rotation_prior`` prefers), and so are
    ``params.viewpoints`` (several sensors, with ``point_views``: each point's sensor).
    """
    from dataclasses import replace

    from shapespace.core.fit.inference import InferenceParams, infer
    from shapespace.core.transforms import matrix_to_quaternion, quaternion_to_matrix

    params = InferenceParams() if params is None else params
    if viewpoint is not None:
        params = replace(params, viewpoint=tuple(float(v) for v in np.reshape(viewpoint, 3)))
    if up is None:
        return infer(model, points, params, free_space=free_space, point_views=point_views)
    G = upright_rotation(up)
    if params.viewpoint is not None:
        params = replace(params, viewpoint=tuple(G @ np.asarray(params.viewpoint, float)))
    if params.viewpoints is not None:
        params = replace(params, viewpoints=tuple(
            tuple(float(v) for v in G @ np.asarray(vp, float)) for vp in params.viewpoints))
    if params.prior_rotation is not None:
        params = replace(params, prior_rotation=tuple(float(v) for v in matrix_to_quaternion(
            G @ quaternion_to_matrix(np.asarray(params.prior_rotation, float)))))
    turned = None if free_space is None else (lambda c: free_space(np.asarray(c) @ G))
    res = infer(model, np.asarray(points, dtype=float) @ G.T, replace(params, up=(0.0, 0.0, 1.0)),
                free_space=turned, point_views=point_views)
    def back(h):  # the same pose and shape in the cloud's own frame
        return replace(h, rotation=matrix_to_quaternion(G.T @ quaternion_to_matrix(h.rotation)),
                       translation=G.T @ np.asarray(h.translation, dtype=float),
                       completed=np.asarray(h.completed) @ G)

    return replace(back(res), alternatives=tuple(back(h) for h in res.alternatives))


def grasps_to_frame(grasps, transform: np.ndarray) -> tuple:
    """Grasps moved by a rigid 4×4 ``transform`` (positions and orientations; params kept)."""
    from dataclasses import replace

    from shapespace.core.transforms import matrix_to_quaternion, quaternion_to_matrix

    T = np.asarray(transform, dtype=float)
    R, t = T[:3, :3], T[:3, 3]
    return tuple(
        replace(g, poses=tuple(
            replace(p, position=R @ np.asarray(p.position, float) + t,
                    quaternion=matrix_to_quaternion(R @ quaternion_to_matrix(p.quaternion)))
            for p in g.poses))
        for g in grasps
    )


@dataclass(frozen=True)
class DepthCompletion:
    """A depth frame completed: the ``observation``, the fit ``result`` (camera frame),
    ``grasps`` in the camera frame and, with a camera pose, ``grasps_base`` and
    ``completed_base (M, 3)`` in the base frame (else ``None``); ``assessment`` whether
    the fit is probably wrong (:mod:`shapespace.core.fit.confidence`)."""

    observation: DepthObservation
    result: object
    grasps: tuple
    grasps_base: tuple | None
    completed_base: np.ndarray | None
    assessment: object = None


def complete_depth(model, depth: np.ndarray, intrinsics: Intrinsics, *,
                   mask: np.ndarray | None = None,
                   bbox: tuple[int, int, int, int] | None = None,
                   seed_pixel: tuple[int, int] | None = None,
                   camera_pose: np.ndarray | None = None, up: object | None = None,
                   params=None, segment_params: SegmentParams | None = None,
                   grasps=None) -> DepthCompletion:
    """Depth frame → object → upright fit → warped grasps, in the camera (and base) frame.

    ``grasps`` defaults to the model's own; ``params`` are the
    :class:`~shapespace.core.fit.inference.InferenceParams` (its viewpoint and up are set here).
    A ``rotation_prior`` prefers the canonical orientation in the robot's base frame
    (``params.prior_rotation`` is read there, default identity), so it needs the
    ``camera_pose``: the camera's own frame says nothing of how the object stands.
    """
    from dataclasses import replace

    from shapespace.core.fit.confidence import assess
    from shapespace.core.fit.inference import InferenceParams
    from shapespace.core.fit.params import prior_matrix
    from shapespace.core.grasping.warp import warp_poses
    from shapespace.core.perception.free_space import free_space_violation
    from shapespace.core.transforms import matrix_to_quaternion

    obs = observe_depth(depth, intrinsics, mask=mask, bbox=bbox, seed_pixel=seed_pixel,
                        camera_pose=camera_pose, up=up, params=segment_params)
    params = InferenceParams() if params is None else params
    if params.rotation_prior > 0:
        if obs.camera_pose is None:
            raise InvalidInputError("rotation_prior on a depth frame needs its camera_pose: "
                                    "the preferred orientation is the robot base's")
        # base → camera: the canonical orientation the base prefers, seen from the camera
        in_camera = obs.camera_pose[:3, :3].T @ prior_matrix(params)
        params = replace(params, prior_rotation=tuple(
            float(v) for v in matrix_to_quaternion(in_camera)))
    # an ambiguous view's pose is chosen by what the frame saw through (the table, the
    # background), which a segmented cloud alone does not show
    res = infer_upright(model, obs.points, obs.up, params, viewpoint=obs.viewpoint,
                        free_space=lambda c: free_space_violation(c, depth, intrinsics))
    res = replace_notes(res, obs.notes)
    chosen = model.grasps if grasps is None else grasps
    warped = warp_poses(model, res.latent, chosen, res.rotation, res.translation, res.scale)
    verdict = assess(res, obs.points, float(model.scale),
                     free_space=free_space_violation(res.completed, depth, intrinsics),
                     plane=obs.plane)
    if obs.camera_pose is None:
        return DepthCompletion(obs, res, warped, None, None, verdict)
    return DepthCompletion(obs, res, warped, grasps_to_frame(warped, obs.camera_pose),
                           obs.to_base(res.completed), verdict)


def replace_notes(result, notes: tuple[str, ...]):
    """``result`` with ``notes`` put before its own."""
    from dataclasses import replace

    return replace(result, notes=tuple(notes) + tuple(result.notes))

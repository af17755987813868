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
from typing import Any

import numpy as np
from shapespace.core.errors import InvalidInputError
from shapespace.core.fit.params import InferenceParams
from shapespace.core.perception.camera import Intrinsics, to_frame, up_in_camera
from shapespace.core.perception.segmentation import Plane, SegmentParams, segment
from shapespace.core.transforms import upright_rotation

UP_SOURCES = ("given", "camera pose", "support plane")
# A depth frame's fit: 350 points on the fine level (a cloud's default: 400) and a looser stop
# (energy change 5e-4, not 2e-4): against a frame's millimetres of sensor noise the last
# points bought little: fewer wrong fits on bench_depth and the stereo calibration frames, more
# look-again cases right, a few more stereo false alarms (README, depth section), and about as
# fast (real_latency.md times both in one run: 0.95-1.00 per fit). 300 points lost a lying
# mug's resting pose (tests/core/perception/test_depth.py); fewer coarse points raised false
# alarms.
DEPTH_PARAMS = InferenceParams(model_points=350, fit_points=350, tolerance=5e-4)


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
    clipped: tuple[str, ...] = ()  # the box edges the object runs into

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
    mask_label: int | None = None,
    rgb: np.ndarray | None = None,
) -> DepthObservation:
    """The object in ``depth (H, W)`` metres as a :class:`DepthObservation`.

    ``up`` is in the camera frame; ``up_base`` is the base frame's up (used with
    ``camera_pose``, a validated camera → base ``(4, 4)``). ``mask`` may be a label image
    (``mask_label`` picks the object; see :func:`~shapespace.core.perception.segmentation.segment`).
    ``rgb (H, W, 3)`` uint8, the registered colour image: with a box, it splits a touching
    neighbour of another colour off the object (``segment``).
    """
    seg = segment(depth, intrinsics, mask=mask, bbox=bbox, seed_pixel=seed_pixel,
                  params=SegmentParams() if params is None else params, mask_label=mask_label,
                  rgb=rgb)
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
                            seg.plane, tuple(notes), seg.clipped)


def infer_upright(model, points: np.ndarray, up: object | None, params=None,
                  viewpoint: object | None = None, free_space=None, point_views=None,
                  resting: np.ndarray | None = None, judge: bool = True):
    """:func:`~shapespace.core.fit.inference.infer` on a cloud whose up direction is known.

    The fit's yaw starts assume the object stands along the cloud's +z; a camera's frame has
    z along the optical axis. The cloud is turned so that ``up`` is +z (about the origin, so
    the camera stays at the origin), fitted there, and the result turned back: rotation,
    translation and completed shape are in the cloud's own frame. ``up=None``: plain infer.
    ``free_space``: as for :func:`~shapespace.core.fit.inference.infer`, in the cloud's frame;
    so is ``params.prior_rotation`` (the orientation ``rotation_prior`` prefers), and so are
    ``params.viewpoints`` (several sensors, with ``point_views``: each point's sensor).
    ``resting (3, 3)``: the object rests in this pose (canonical → resting frame, z up; one of
    :func:`resting_poses`) instead of upright: the yaw starts turn it about the up direction.
    ``judge``: as for :func:`~shapespace.core.fit.inference.infer` (``False``: the caller
    judges the fit itself).
    """
    from dataclasses import replace

    from shapespace.core.fit.inference import infer
    from shapespace.core.transforms import matrix_to_quaternion, quaternion_to_matrix

    params = InferenceParams() if params is None else params
    if viewpoint is not None:
        params = replace(params, viewpoint=tuple(float(v) for v in np.reshape(viewpoint, 3)))
    if up is None:
        return infer(model, points, params, free_space=free_space, point_views=point_views,
                     judge=judge)
    G = upright_rotation(up)
    axis = np.array([0.0, 0.0, 1.0])
    if resting is not None:  # fit R' about the model's axis a = Rᵀz; the pose is then R R'
        R_rest = np.asarray(resting, dtype=float)
        G, axis = R_rest.T @ G, R_rest.T @ axis
    if params.viewpoint is not None:
        params = replace(params, viewpoint=tuple(G @ np.asarray(params.viewpoint, float)))
    if params.viewpoints is not None:
        params = replace(params, viewpoints=tuple(
            tuple(float(v) for v in G @ np.asarray(vp, float)) for vp in params.viewpoints))
    if params.prior_rotation is not None:
        params = replace(params, prior_rotation=tuple(float(v) for v in matrix_to_quaternion(
            G @ quaternion_to_matrix(np.asarray(params.prior_rotation, float)))))
    turned = None if free_space is None else (lambda c: free_space(np.asarray(c) @ G))
    res = infer(model, np.asarray(points, dtype=float) @ G.T,
                replace(params, up=tuple(float(v) for v in axis)), free_space=turned,
                point_views=point_views, judge=judge)
    def back(h):  # the same pose and shape in the cloud's own frame
        return replace(h, rotation=matrix_to_quaternion(G.T @ quaternion_to_matrix(h.rotation)),
                       translation=G.T @ np.asarray(h.translation, dtype=float),
                       completed=np.asarray(h.completed) @ G)

    return replace(back(res), alternatives=tuple(back(h) for h in res.alternatives))


_RESTING_CACHE = 8  # models whose resting poses are kept (content-keyed, oldest out)
_RESTING: dict[bytes, tuple] = {}


def resting_poses(model, max_poses: int = 5, min_share: float = 0.02,
                  merge_deg: float = 20.0) -> tuple[tuple[float, np.ndarray], ...]:
    """How the model's mean shape can rest on a table: ``((share, R (3, 3)), ...)``, most
    likely first, ``R`` taking the canonical frame to a resting one (z up; any yaw about z).

    The stable faces of the convex hull of the mean shape (the centre of mass, of the hull
    as a solid, projects inside the face), each weighted by the solid angle it subtends from
    the centre of mass (the share of random drops that land on it, toppling aside), merged
    when their up directions are within ``merge_deg``; shares under ``min_share`` dropped.
    The upright pose (the identity) is always first. Cached per model.
    """
    import hashlib

    from shapespace.core.data.stable_poses import stable_faces

    # keyed by the mean shape's bytes (an id() can be reused), bounded (a service reloads
    # models): a cache, not state, since the value is a pure function of the key
    key = hashlib.sha1(np.ascontiguousarray(model.canonical).tobytes()
                       + np.ascontiguousarray(model.basis0).tobytes()).digest()
    cached = _RESTING.get(key)
    if cached is not None:
        return cached
    ups, shares = stable_faces(np.asarray(model.canonical) + np.asarray(model.basis0))
    order = np.argsort(-shares, kind="stable")
    ups, shares = ups[order], shares[order]
    merged: list[list] = [[0.0, np.array([0.0, 0.0, 1.0])]]
    for share, up in zip(shares, ups, strict=True):  # most likely first
        for m in merged:
            if float(up @ m[1]) > np.cos(np.radians(merge_deg)):
                m[0] += share
                break
        else:
            merged.append([share, up])
    out = [merged[0]] + sorted((m for m in merged[1:] if m[0] >= min_share),
                               key=lambda v: -v[0])
    poses = tuple((float(sh), upright_rotation(up)) for sh, up in out[:max_poses])
    _RESTING[key] = poses
    for old in list(_RESTING)[:-_RESTING_CACHE]:  # the oldest beyond the bound
        _RESTING.pop(old, None)
    return poses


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

    def to_dict(self, model=None, grasps=None, *, folder=None,
                next_view=None, refine: bool = False) -> dict[str, Any]:
        """JSON-ready, with the field names of every front end (the REST API's completion
        schema, ``shapespace complete --depth --json``): the result's fields
        (:meth:`~shapespace.core.fit.params.InferenceResult.to_dict`, camera frame) with
        this frame's verdict, the mask used (:func:`mask_json`), free space, contact, the
        viewpoint, up, the support plane and, with a camera pose, ``base``; ``frames`` (1)
        and ``next_view`` (the ``core.perception.next_view`` proposal given, e.g.
        ``next_view_of_depth(done, depth, intrinsics)``, else null). ``model`` warps the
        alternatives' ``grasps`` (default: the model's own); ``folder`` as there; ``refine``:
        the grasps (camera and base frame) refined on the completed mesh, with
        ``refinement`` (``core.grasping.refine.refine_answer``)."""
        from shapespace.core.data.grasps import grasps_to_json
        from shapespace.core.grasping.warp import warp_poses

        r, obs, a = self.result, self.observation, self.assessment
        out = r.to_dict(model, grasps, folder=folder)
        out["frame"] = "camera"
        out["grasps"] = grasps_to_json(self.grasps)
        out["observed_points"] = int(len(obs.points))
        if a is not None:
            out.update(suspect=bool(a.suspect), reasons=[str(x) for x in a.reasons],
                       coverage=float(a.coverage))
        plane = obs.plane
        out.update({
            "free_space": None if a is None or a.free_space is None else float(a.free_space),
            "contact": None if a is None or a.contact is None else float(a.contact),
            "mask": mask_json(obs.mask),
            "viewpoint": np.asarray(obs.viewpoint, float).tolist(),
            "up": None if obs.up is None else np.asarray(obs.up, float).tolist(),
            "up_source": obs.up_source,
            "plane": None if plane is None else {
                "normal": np.asarray(plane.normal, float).tolist(),
                "offset": float(plane.offset), "inlier_rms": float(plane.inlier_rms)},
            "camera_pose": None if obs.camera_pose is None else obs.camera_pose.tolist(),
            "base": None,
            "frames": 1,
            "next_view": None if next_view is None else next_view.to_dict(),
        })
        if obs.camera_pose is not None:
            T = obs.camera_pose
            chosen = () if model is None else tuple(model.grasps if grasps is None else grasps)
            alternatives = []
            for rank, h in enumerate(r.alternatives, start=1):
                with np.errstate(all="ignore"):
                    warped = warp_poses(model, h.latent, chosen, h.rotation, h.translation,
                                        h.scale) if chosen else ()
                q, t = pose_in_frame(T, h.rotation, h.translation)
                alternatives.append({"rank": rank, "rotation": q, "translation": t,
                                     "grasps": grasps_to_json(grasps_to_frame(warped, T))})
            q, t = pose_in_frame(T, r.rotation, r.translation)
            out["base"] = {
                "frame": "base", "rotation": q, "translation": t,
                "points": np.asarray(self.completed_base, float).tolist(),
                "grasps": grasps_to_json(self.grasps_base), "alternatives": alternatives,
            }
        if refine:
            from shapespace.core.grasping.refine import refine_answer

            out = refine_answer(model, out, camera_pose=obs.camera_pose)
        return out


def pose_in_frame(T: np.ndarray, rotation, translation) -> tuple[list[float], list[float]]:
    """A similarity's rotation (wxyz) and translation (3,) after the rigid 4×4 ``T`` (e.g.
    camera → base): ``x_b = R_T (s R x + t) + t_T``; as lists of floats."""
    from shapespace.core.transforms import matrix_to_quaternion, quaternion_to_matrix

    T = np.asarray(T, dtype=float)
    R = T[:3, :3] @ quaternion_to_matrix(np.asarray(rotation, dtype=float))
    t = T[:3, :3] @ np.asarray(translation, dtype=float) + T[:3, 3]
    return np.asarray(matrix_to_quaternion(R), float).tolist(), t.tolist()


def mask_json(mask: np.ndarray) -> dict[str, Any]:
    """The mask ``(H, W)`` bool as ``{width, height, pixels, bbox, rle, png}``: ``bbox``
    ``[u_min, v_min, u_max, v_max]`` (inclusive pixel indices, ``None`` when empty), ``rle``
    COCO's uncompressed run-length form (``{"size": [H, W], "counts": [...]}``, column-major
    runs starting with background; ``pycocotools.mask.frPyObjects`` reads it), ``png`` base64
    of an 8-bit PNG (255 = object)."""
    import base64

    from shapespace.core.perception.depth_sim import mask_png

    m = np.asarray(mask, dtype=bool)
    h, w = m.shape
    flat = m.T.ravel()  # COCO runs are column-major
    change = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    counts = np.diff(np.concatenate([[0], change, [flat.size]]))
    if flat.size and flat[0]:
        counts = np.concatenate([[0], counts])  # runs start with background
    # the box from the rows and columns that hold any pixel (a whole frame's pixel
    # coordinates would cost more than the rest of this answer)
    rows, cols = np.flatnonzero(m.any(axis=1)), np.flatnonzero(m.any(axis=0))
    bbox = [int(cols[0]), int(rows[0]), int(cols[-1]), int(rows[-1])] if len(rows) else None
    return {
        "width": int(w),
        "height": int(h),
        "pixels": int(np.count_nonzero(m)),
        "bbox": bbox,
        "rle": {"size": [int(h), int(w)], "counts": counts.tolist()},
        "png": base64.b64encode(mask_png(m)).decode("ascii"),
    }


def complete_depth(model, depth: np.ndarray, intrinsics: Intrinsics, *,
                   mask: np.ndarray | None = None,
                   bbox: tuple[int, int, int, int] | None = None,
                   seed_pixel: tuple[int, int] | None = None,
                   camera_pose: np.ndarray | None = None, up: object | None = None,
                   params=None, segment_params: SegmentParams | None = None,
                   grasps=None, mask_label: int | None = None,
                   resting: bool = True, rgb: np.ndarray | None = None) -> DepthCompletion:
    """Depth frame → object → upright fit → warped grasps, in the camera (and base) frame.

    ``grasps`` defaults to the model's own; ``params`` are the
    :class:`~shapespace.core.fit.inference.InferenceParams` (its viewpoint and up are set
    here; default :data:`DEPTH_PARAMS`).
    A ``rotation_prior`` prefers the canonical orientation in the robot's base frame
    (``params.prior_rotation`` is read there, default identity), so it needs the
    ``camera_pose``: the camera's own frame says nothing of how the object stands.
    ``resting``: when the upright fit does not explain the view well or does not stand on
    the support plane, the model's other resting poses (:func:`resting_poses`: a drill or a
    mug on its side) are fitted too, each with its yaw starts, and the table contact and
    the energy decide (noted); a pose kept for standing that explains the view more than
    :data:`STANDING_COST_SUSPECT` per point worse than another tried is suspect.
    ``rgb (H, W, 3)`` uint8: the colour image registered to the
    depth, used with a ``bbox`` to split a touching neighbour off the object
    (:func:`observe_depth`).
    """
    from dataclasses import replace

    from shapespace.core.fit.confidence import NOISE_SIGMAS, assess, extrapolation
    from shapespace.core.fit.params import prior_matrix
    from shapespace.core.grasping.warp import warp_poses
    from shapespace.core.perception.free_space import FREE_SPACE_MARGIN, free_space_violation
    from shapespace.core.transforms import matrix_to_quaternion

    obs = observe_depth(depth, intrinsics, mask=mask, bbox=bbox, seed_pixel=seed_pixel,
                        camera_pose=camera_pose, up=up, params=segment_params,
                        mask_label=mask_label, rgb=rgb)
    params = DEPTH_PARAMS if params is None else params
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
    def free(c):
        return free_space_violation(c, depth, intrinsics)

    # judged once, below, with the frame (free space, support, noise): not here as a cloud
    res = infer_upright(model, obs.points, obs.up, params, viewpoint=obs.viewpoint,
                        free_space=free, judge=False)
    sigma = frame_noise(obs)  # the frame's own noise: for the resting poses and the verdict
    stood = ()  # what choosing a pose that stands cost in how well it explains the view
    if resting and obs.up is not None and obs.plane is not None:
        res, cost = _best_resting(model, obs, params, res, free, sigma or 0.0)
        if cost > STANDING_COST_SUSPECT:
            stood = (f"another pose explains the view clearly better (energy {cost:.2f} per "
                     "point lower) but does not stand on the surface or needs a size at the "
                     "model's bounds: the pose is probably wrong",)
    # beyond the training span: said, not flagged (core.fit.confidence: right fits of a real
    # mug can need an extreme shape coordinate)
    beyond = extrapolation(res.latent, model.latent_std)
    res = replace_notes(res, (*obs.notes, *((beyond,) if beyond else ())))
    chosen = model.grasps if grasps is None else grasps
    warped = warp_poses(model, res.latent, chosen, res.rotation, res.translation, res.scale)
    clipped = () if not obs.clipped else (
        f"the segment runs into the box's {' and '.join(obs.clipped)} edge: the box may cut "
        "the object or hold part of another",)
    verdict = assess(res, obs.points, float(model.scale),
                     free_space=free_space_violation(
                         res.completed, depth, intrinsics,
                         margin=FREE_SPACE_MARGIN + NOISE_SIGMAS * (sigma or 0.0)),
                     plane=obs.plane, noise=sigma, extra_reasons=clipped + stood)
    # the frame's verdict (free space, contact, noise) is the result's: one answer
    res = replace(res, suspect=verdict.suspect, reasons=verdict.reasons,
                  coverage=verdict.coverage,
                  notes=tuple(dict.fromkeys(res.notes + verdict.notes)))
    if obs.camera_pose is None:
        return DepthCompletion(obs, res, warped, None, None, verdict)
    return DepthCompletion(obs, res, warped, grasps_to_frame(warped, obs.camera_pose),
                           obs.to_base(res.completed), verdict)


RESTING_QUALITY = 0.85  # an upright fit explaining this much (within the frame's noise), standing
# on the table, with its axis within RESTING_TILT degrees of the table's normal, is kept
RESTING_TILT = 30.0
# the resting pose kept for standing on the table explains the view this much worse (energy
# per point) than the best fit tried (which does not stand, or needs a size at the model's
# bounds): suspect. On the stereo calibration frames (bench_real.py --seed 2000 --drills 8)
# the two such fits above 0.14 were back-to-front drills (1.0 and 1.1; one otherwise
# unflagged), every right fit 0.13 or less; seen on seed 1000 too (not held out): two wrong
# (0.49, 2.0), every right 0.06 or less
STANDING_COST_SUSPECT = 0.3


def _best_resting(model, obs: DepthObservation, params, upright, free, sigma: float):
    """``(fit, cost)``: the fit among the model's resting poses that stands on the support
    plane, and how much higher its energy is than the lowest of every pose tried (0 when
    the best one stands). The fit: the one that stands (lowest
    point within the contact tolerance + 3 σ of the frame's noise ``sigma``, metres, from
    :func:`frame_noise`, 0 when unknown) with the lowest energy;
    ``upright`` when it explains the view well, stands and is upright (its axis within
    ``RESTING_TILT`` of the table's normal: a tilted fit is one resting pose among others,
    and on the stereo calibration frames, objects of seed 2000 of ``bench_real.py``, 13 of
    the 31 fits kept tilted without this were wrong, 11 of them with a resting pose more
    than 30° away 0.1–1.3 lower in energy, while every right one's was 0.13 or more above
    it; see ``complete_depth``)."""
    from dataclasses import replace

    from shapespace.core.fit.confidence import CONTACT_SUSPECT, NOISE_SIGMAS, explained
    from shapespace.core.transforms import quaternion_to_matrix, rotation_angle

    tol = CONTACT_SUSPECT + NOISE_SIGMAS * sigma

    def contact(r) -> float:
        return float(np.min(obs.plane.height(np.asarray(r.completed))))

    def explains() -> bool:  # within the frame's noise too (a k-d tree: only when needed)
        return upright.fit_quality >= RESTING_QUALITY or explained(
            upright.completed, obs.points,
            max(0.1 * float(model.scale), NOISE_SIGMAS * sigma)) >= RESTING_QUALITY

    # the model's up axis as fitted, against the table's: a fit that tilted the object (the
    # tilted retry) says it is not upright, and then the resting poses are its rivals
    axis = quaternion_to_matrix(upright.rotation)[:, 2]
    tilt = float(np.degrees(np.arccos(np.clip(axis @ np.asarray(obs.up, float), -1.0, 1.0))))
    if abs(contact(upright)) <= tol and tilt <= RESTING_TILT and explains():
        return upright, 0.0
    quick = replace(params, retry_quality=None)
    tried = [("upright", upright)]
    for share, R in resting_poses(model)[1:]:
        tried.append((f"resting pose {len(tried)} ({share:.0%} of drops)",
                      infer_upright(model, obs.points, obs.up, quick, viewpoint=obs.viewpoint,
                                    free_space=free, resting=R, judge=False)))
    lo, hi = params.scale_bounds
    standing = [t for t in tried if abs(contact(t[1])) <= tol
                and lo * 1.05 < t[1].scale < hi / 1.05] or tried  # at a bound: forced
    standing.sort(key=lambda t: t[1].energy)
    name, best = standing[0]
    notes = best.notes + ("resting poses: " + ", ".join(
        f"{n} E={r.energy:.4g} contact {1000 * contact(r):.0f} mm" for n, r in tried)
        + f"; kept {name}",)
    # another resting pose that stands and explains the view almost as well: ambiguous
    R_best = quaternion_to_matrix(best.rotation)
    rivals = [r.energy - best.energy for _, r in standing[1:]
              if rotation_angle(R_best.T @ quaternion_to_matrix(r.rotation)) > np.radians(30)]
    gap = best.energy_gap
    if rivals and (gap is None or min(rivals) < gap):
        gap = float(min(rivals))
        notes += (f"another resting pose explains the view almost as well (energy gap "
                  f"{gap:.3g})",)
    cost = float(best.energy - min(r.energy for _, r in tried))
    return replace(best, notes=notes, energy_gap=gap,
                   ambiguous=best.ambiguous or (gap is not None and gap < params.ambiguity_gap)
                   ), cost


def frame_noise(obs: DepthObservation) -> float | None:
    """The depth noise σ (metres) the frame shows at the object: the support plane's
    residual RMS where it was seen, grown with the square of the object's depth (both
    stereo, ``σ ∝ z²``, and time-of-flight cameras grow about so); ``None`` without a plane.
    """
    plane = obs.plane
    if plane is None or not plane.inlier_depth > 0:
        return None
    z = float(np.median(obs.points[:, 2]))
    return float(plane.inlier_rms * max(z / plane.inlier_depth, 0.5) ** 2)


def replace_notes(result, notes: tuple[str, ...]):
    """``result`` with ``notes`` put before its own."""
    from dataclasses import replace

    return replace(result, notes=tuple(dict.fromkeys(tuple(notes) + tuple(result.notes))))

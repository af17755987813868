"""Several depth frames, one fit: the frames' points in the robot's base frame, fitted as one
observation.

Each :class:`Frame` is a depth image with its camera's intrinsics and its pose (camera →
base). :func:`complete_frames`:

1. *fuses* the frames taken from the same pose (within ``POSE_TOLERANCE_M`` and
   ``POSE_TOLERANCE_DEG``, same image size and intrinsics) into one by a per-pixel median of
   their readings (a pixel needs a reading in at least half of them), before segmentation:
   averaging frames of a still camera cuts the sensor noise;
2. segments each fused frame (:func:`~shapespace.core.perception.depth.observe_depth`) and
   moves its points to the base frame; each frame's noise level (the out-of-plane spread of
   its points, :func:`~shapespace.core.fit.inference.noise_estimate`) sets its weight (a
   frame twice as noisy as the least noisy one keeps a quarter of its points, at least
   ``MIN_WEIGHT`` of them) and its free-space margin (``NOISE_MARGIN`` × its noise, at
   least the single-frame ``FREE_SPACE_MARGIN``);
3. fits the union upright in the base frame (its up is ``up_base``), with each frame's
   camera as that frame's viewpoint for the occlusion step (``InferenceParams.viewpoints``)
   and the free-space check summed over the frames (the yaw sweep of an ambiguous view and
   the verdict both use it).

The result, completed shape and grasps are in the base frame.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np
from shapespace.core.errors import InvalidInputError
from shapespace.core.perception.camera import Intrinsics, parse_camera_pose
from shapespace.core.perception.depth import DepthObservation, observe_depth, replace_notes
from shapespace.core.perception.free_space import FREE_SPACE_MARGIN, free_space_violation
from shapespace.core.perception.segmentation import Plane, SegmentParams

__all__ = ["MAX_FRAMES", "MIN_WEIGHT", "NOISE_MARGIN", "POSE_TOLERANCE_DEG", "POSE_TOLERANCE_M",
           "Frame", "FramesCompletion", "FramesObservation", "FusedFrame", "complete_frames",
           "frames_free_space", "fuse_frames", "observe_frames", "same_pose"]

POSE_TOLERANCE_M = 0.002  # camera positions closer than this (and turned less than below)...
POSE_TOLERANCE_DEG = 0.5  # ...are one pose: their frames are fused pixel by pixel
NOISE_MARGIN = 4.0  # a frame's free-space margin in units of its own noise level
MIN_WEIGHT = 0.25  # the smallest share of its points a noisy frame keeps
MAX_FRAMES = 16  # frames one call fits (each is segmented; their union is thinned anyway)


@dataclass(frozen=True)
class Frame:
    """One depth frame: ``depth (H, W)`` metres (NaN/≤ 0 invalid), its ``intrinsics``, its
    ``camera_pose (4, 4)`` camera → base, and optionally what narrows the segmentation
    (``mask (H, W)`` bool, ``bbox (u0, v0, u1, v1)``, ``seed_pixel (u, v)``)."""

    depth: np.ndarray
    intrinsics: Intrinsics
    camera_pose: np.ndarray
    mask: np.ndarray | None = None
    bbox: tuple[int, int, int, int] | None = None
    seed_pixel: tuple[int, int] | None = None


@dataclass(frozen=True)
class FusedFrame:
    """The frames of one pose fused: the median ``frame`` and the indices of its ``members``
    among the input frames."""

    frame: Frame
    members: tuple[int, ...]


@dataclass(frozen=True)
class FramesObservation:
    """The object seen in several frames, in the base frame: ``points (N, 3)`` and the frame
    of each ``point_views (N,)`` (an index into ``fused``); ``viewpoints (K, 3)`` the
    cameras' positions; ``observations`` each fused frame's own (camera frame); ``noise (K,)``
    each fused frame's noise level (metres) and ``weights (K,)`` the share of its points
    kept; ``plane`` the first frame's support plane in the base frame, if fitted."""

    points: np.ndarray
    point_views: np.ndarray
    viewpoints: np.ndarray
    fused: tuple[FusedFrame, ...]
    observations: tuple[DepthObservation, ...]
    noise: np.ndarray
    weights: np.ndarray
    plane: Plane | None
    notes: tuple[str, ...]


@dataclass(frozen=True)
class FramesCompletion:
    """Several frames completed: the ``observation``, the fit ``result``, ``grasps`` and
    ``completed (M, 3)``, all in the base frame; ``assessment`` whether the fit is probably
    wrong (:mod:`shapespace.core.fit.confidence`); ``next_view`` the view that would best
    settle a flagged fit, or one whose grasps the view leaves in doubt
    (:class:`~shapespace.core.perception.next_view.NextView`), else ``None``."""

    observation: FramesObservation
    result: object
    grasps: tuple
    completed: np.ndarray
    assessment: object
    next_view: object = None


def _as_frame(f: object, i: int) -> Frame:
    if not isinstance(f, Frame):
        raise InvalidInputError(f"frame {i + 1} is not a Frame")
    depth = np.asarray(f.depth, dtype=float)
    if depth.ndim != 2:
        raise InvalidInputError(f"frame {i + 1}: depth must be (H, W), got {depth.shape}")
    h, w = depth.shape
    intr = f.intrinsics.with_size(w, h)
    if f.camera_pose is None:
        raise InvalidInputError(f"frame {i + 1} has no camera pose: several frames meet only "
                                "in the base frame")
    return replace(f, depth=depth, intrinsics=intr, camera_pose=parse_camera_pose(f.camera_pose))


def same_pose(a: np.ndarray, b: np.ndarray, tol_m: float = POSE_TOLERANCE_M,
              tol_deg: float = POSE_TOLERANCE_DEG) -> bool:
    """Whether the poses ``a`` and ``b`` ``(4, 4)`` agree within ``tol_m`` metres and
    ``tol_deg`` degrees."""
    d = float(np.linalg.norm(a[:3, 3] - b[:3, 3]))
    c = (float(np.trace(a[:3, :3].T @ b[:3, :3])) - 1.0) / 2.0
    return d <= tol_m and math.degrees(math.acos(min(1.0, max(-1.0, c)))) <= tol_deg


def fuse_frames(frames: Sequence[Frame]) -> tuple[FusedFrame, ...]:
    """The ``frames`` grouped by pose (:func:`same_pose`, same image size and intrinsics; in
    order of first appearance) and each group fused: the per-pixel median of its valid
    readings where at least half of the group has one (NaN elsewhere); the first member's
    pose, the union of the members' masks, the first member's ``bbox`` and ``seed_pixel``.
    A group of one is the frame itself."""
    checked = [_as_frame(f, i) for i, f in enumerate(frames)]
    if not checked:
        raise InvalidInputError("no depth frames")
    groups: list[list[int]] = []
    for i, f in enumerate(checked):
        for g in groups:
            first = checked[g[0]]
            if (first.depth.shape == f.depth.shape and first.intrinsics == f.intrinsics
                    and same_pose(first.camera_pose, f.camera_pose)):
                g.append(i)
                break
        else:
            groups.append([i])
    out = []
    for g in groups:
        first = checked[g[0]]
        if len(g) == 1:
            out.append(FusedFrame(first, (g[0],)))
            continue
        stack = np.stack([checked[i].depth for i in g])
        with np.errstate(invalid="ignore"):
            stack = np.where(np.isfinite(stack) & (stack > 0), stack, np.nan)
        count = np.isfinite(stack).sum(0)
        enough = count >= max(1, math.ceil(len(g) / 2))
        med = np.full(first.depth.shape, np.nan)
        med[enough] = np.nanmedian(stack[:, enough], axis=0)
        masks = [checked[i].mask for i in g if checked[i].mask is not None]
        mask = None if not masks else np.logical_or.reduce([np.asarray(m, bool) for m in masks])
        out.append(FusedFrame(replace(first, depth=med, mask=mask), tuple(g)))
    return tuple(out)


def _plane_to_base(plane: Plane, pose: np.ndarray) -> Plane:
    R, t = pose[:3, :3], pose[:3, 3]
    n = R @ plane.normal
    return Plane(n, float(plane.offset - n @ t), plane.inlier_rms)


def observe_frames(frames: Sequence[Frame], *, up_base: object = (0.0, 0.0, 1.0),
                   segment_params: SegmentParams | None = None,
                   seed: int = 0) -> FramesObservation:
    """The object in ``frames`` (same-pose frames fused first, :func:`fuse_frames`) as one
    :class:`FramesObservation` in the base frame. At most ``MAX_FRAMES`` frames."""
    from shapespace.core.fit.inference import noise_estimate

    if len(frames) > MAX_FRAMES:
        raise InvalidInputError(f"{len(frames)} frames; at most {MAX_FRAMES} in one fit")
    fused = fuse_frames(frames)
    params = SegmentParams() if segment_params is None else segment_params
    observations, clouds, noise, notes = [], [], [], []
    for ff in fused:
        f = ff.frame
        try:
            obs = observe_depth(f.depth, f.intrinsics, mask=f.mask, bbox=f.bbox,
                                seed_pixel=f.seed_pixel, camera_pose=f.camera_pose,
                                up_base=up_base, params=params)
        except InvalidInputError as exc:
            raise InvalidInputError(f"frame {ff.members[0] + 1}: {exc}") from None
        observations.append(obs)
        clouds.append(obs.to_base(obs.points))
        noise.append(noise_estimate(obs.points, k=int(np.clip(len(obs.points) // 50, 6, 40))))
        if len(ff.members) > 1:
            notes.append(f"frames {', '.join(str(i + 1) for i in ff.members)} share a pose: "
                         "fused by their per-pixel median")
    noise_a = np.asarray(noise, dtype=float)
    floor = max(float(noise_a.min()), 1e-6)
    weights = np.clip((floor / np.maximum(noise_a, floor)) ** 2, MIN_WEIGHT, 1.0)
    rng = np.random.default_rng(seed)
    points, views = [], []
    for k, (cloud, w) in enumerate(zip(clouds, weights, strict=True)):
        if w < 1.0:
            keep = rng.random(len(cloud)) < w
            cloud = cloud[keep]
            notes.append(f"frame {fused[k].members[0] + 1} is {noise_a[k] / floor:.1f}x as noisy "
                         f"as the least noisy: kept {w:.0%} of its points")
        points.append(cloud)
        views.append(np.full(len(cloud), k))
    first = observations[0]
    plane = None if first.plane is None else _plane_to_base(first.plane,
                                                            fused[0].frame.camera_pose)
    return FramesObservation(
        np.concatenate(points), np.concatenate(views),
        np.stack([ff.frame.camera_pose[:3, 3] for ff in fused]), fused, tuple(observations),
        noise_a, weights, plane, tuple(notes))


def frames_free_space(fused: Sequence[FusedFrame], noise: Sequence[float] | None = None
                      ) -> Callable[[np.ndarray], float]:
    """A completed shape ``(M, 3)`` in the base frame → the sum over the frames of the
    fraction each would have seen in front of what it measured
    (:func:`~shapespace.core.perception.free_space.free_space_violation`, each frame with the
    margin its ``noise`` level asks for)."""
    noise = [0.0] * len(fused) if noise is None else list(noise)
    cams = []
    for ff, sigma in zip(fused, noise, strict=True):
        inv = np.linalg.inv(ff.frame.camera_pose)
        margin = max(FREE_SPACE_MARGIN, NOISE_MARGIN * float(sigma))
        cams.append((inv[:3, :3], inv[:3, 3], ff.frame.depth, ff.frame.intrinsics, margin))

    def violation(completed: np.ndarray) -> float:
        c = np.asarray(completed, dtype=float).reshape(-1, 3)
        return float(sum(free_space_violation(c @ R.T + t, depth, intr, margin=margin)
                         for R, t, depth, intr, margin in cams))

    return violation


def complete_frames(model, frames: Sequence[Frame], *, up_base: object = (0.0, 0.0, 1.0),
                    params=None, segment_params: SegmentParams | None = None,
                    grasps=None, next_view: bool | None = None,
                    reach=None) -> FramesCompletion:
    """Frames → one observation → upright fit → warped grasps, all in the base frame.

    ``params``: :class:`~shapespace.core.fit.inference.InferenceParams` (its viewpoints and
    up are set here; ``prior_rotation`` is read in the base frame; default a depth frame's,
    :data:`~shapespace.core.perception.depth.DEPTH_PARAMS`). ``next_view``: propose
    the view that best settles the fit (:func:`~shapespace.core.perception.next_view.
    propose_next_view`, within ``reach``): ``None`` (default) when the fit is flagged
    (ambiguous or suspect) or leaves its grasps in doubt (``grasp_doubt`` of the warped
    grasps at least ``LOOK_DOUBT``), ``True`` always, ``False`` never.
    """
    from shapespace.core.fit.confidence import assess
    from shapespace.core.grasping.warp import warp_poses
    from shapespace.core.perception.depth import DEPTH_PARAMS, infer_upright

    params = DEPTH_PARAMS if params is None else params
    if params.viewpoint is not None or params.viewpoints is not None:
        raise InvalidInputError("the frames' camera poses are their viewpoints: give none")
    obs = observe_frames(frames, up_base=up_base, segment_params=segment_params,
                         seed=params.seed)
    free = frames_free_space(obs.fused, obs.noise)
    params = replace(params, viewpoints=tuple(tuple(float(v) for v in vp)
                                              for vp in obs.viewpoints))
    res = infer_upright(model, obs.points, up_base, params, free_space=free,
                        point_views=obs.point_views, judge=False)
    res = replace_notes(res, obs.notes + tuple(f"frame {k + 1}: {n}" for k, o in
                                               enumerate(obs.observations) for n in o.notes))
    chosen = model.grasps if grasps is None else grasps
    warped = warp_poses(model, res.latent, chosen, res.rotation, res.translation, res.scale)
    free_of_result = free(res.completed)  # the verdict's, and the next view's for the result
    verdict = assess(res, obs.points, float(model.scale), free_space=free_of_result,
                     plane=obs.plane)
    # the frames' verdict (free space, contact) is the result's: one answer
    res = replace(res, suspect=verdict.suspect, reasons=verdict.reasons,
                  coverage=verdict.coverage,
                  notes=tuple(dict.fromkeys(res.notes + verdict.notes)))
    done = FramesCompletion(obs, res, warped, np.asarray(res.completed), verdict)
    flagged = bool(res.ambiguous or verdict.suspect)
    if next_view is not False:
        from shapespace.core.perception.next_view import propose_next_view

        last = obs.fused[-1].frame
        done = replace(done, next_view=propose_next_view(
            res, last.camera_pose, last.intrinsics, free_space=free, up=up_base, reach=reach,
            observed=obs.points, grasps=warped, always=bool(next_view or flagged),
            result_free_space=free_of_result))
    return done

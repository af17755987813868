"""Grasps carried through the deformation field: canonical poses -> an instance's poses.

Two steps, as scikit-learn separates fit and transform: :func:`prepare_warp` does once per
grasp set everything that does not depend on the latent (anchors, kernel rows, patch weights)
and folds it into per-anchor linear maps of the latent; :meth:`GraspWarp.warp` then costs
O(E q) for E anchors and q latents, whatever the number of canonical points M (the viewer's
slider path prepares once and warps on every move). :func:`warp_poses` is the two in one.

Gripper convention (each pose's frame, columns of its rotation matrix): x = the closing
direction (the fingers move along ±x), y = the finger width direction, z = the approach
direction (pointing from the hand towards the object).

* position: ``p' = s R (p + v(p)) + t`` with ``v = space.displacement``;
* orientation, ``"jacobian"``: the frame ``F`` (3, 3) maps to ``nearest_rotation(J F)`` with the
  field Jacobian ``J = I + ∂v/∂p`` at ``p`` (polar decomposition: the paper's "orthonormalise
  the warped quaternions"), then ``R ·``;
* orientation, ``"local"`` (default): ``F`` maps to ``R_loc F`` with ``R_loc`` the rotation that
  best carries the canonical points near ``p`` onto their deformed positions (Kabsch, Gaussian
  weights of width ``radius`` × the model's RMS radius), then ``R ·``. It is the Jacobian's
  rotation averaged over a gripper-sized patch: the point-wise Jacobian of the smooth CPD field
  rotates frames by 10-17° where the true grasps do not rotate at all (generated mugs), the
  patch fit by a few degrees (docs/DESIGN.md);
* parameters named ``opening``/``width`` (or ``*_opening``, ``opening_*``, ...) are multiplied
  by the local stretch ``|J x̂|`` along the closing axis ``x̂``, times ``s``; others are copied.
* ``carry="anchor"`` (default): in each grasp only the *anchor* pose (the one nearest to the
  canonical surface: the grasp itself) goes through the field; the other poses (approach,
  pre-grasp, ...) keep their offset and relative orientation to it in the anchor's warped
  frame, and the whole grasp opens by the anchor's stretch. The smooth field extrapolates
  poorly centimetres away from the surface, where approach poses live (it scaled a 43 mm
  opening to 1-66 mm there). ``carry="field"`` warps every pose independently.

Every map used is linear in the latent: ``W(x) = mu + s L x`` and the deformation
``G W(x)`` are, hence so are ``v``, ``∂v/∂p`` and the Kabsch cross-covariance
``H = sum_m w_m d_m (c_m - c̄)^T`` (``d_m`` the deformed points) -- which is what lets
:func:`prepare_warp` precompute them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from shapespace.core.data.grasps import Grasp, Pose, is_length_param
from shapespace.core.errors import InvalidInputError
from shapespace.core.space.model import ShapeModel, canonical_shape, check_latent, field_kernel
from shapespace.core.transforms import (
    check_similarity,
    matrix_to_quaternion,
    nearest_rotation,
    quaternion_to_matrix,
)

ORIENTATIONS = ("local", "jacobian")
CARRIES = ("anchor", "field")
WARP_MEMO = 4  # prepared warps kept per model and options (model's grasps + recent requests)


@dataclass(frozen=True, eq=False)
class GraspWarp:
    """Grasps of one model prepared for warping to any latent (from :func:`prepare_warp`).

    With K poses over all grasps and E evaluated points (one anchor per grasp, or every pose
    for ``carry="field"``); ``A[0] + sum_k x_k A[k + 1]`` gives each latent-linear map.
    """

    model: ShapeModel
    grasps: tuple[Grasp, ...]
    orientation: str
    carry: str
    positions: np.ndarray  # (K, 3) canonical pose positions, metres
    frames: np.ndarray  # (K, 3, 3) canonical pose frames
    anchors: np.ndarray  # (K,) flat pose index of each pose's anchor (itself for "field")
    where: np.ndarray  # (K,) row of each pose's evaluated point
    displacement: np.ndarray  # (q + 1, E, 3) v at the evaluated points, metres
    jacobian: np.ndarray  # (q + 1, E, 3, 3) ∂v/∂p there
    cross_covariance: np.ndarray | None  # (q + 1, E, 3, 3) the patch Kabsch H ("local")

    def warp(
        self,
        latent: np.ndarray,
        rotation: np.ndarray = (1.0, 0.0, 0.0, 0.0),
        translation: np.ndarray = (0.0, 0.0, 0.0),
        scale: float = 1.0,
    ) -> tuple[Grasp, ...]:
        """The grasps transferred to the instance ``latent`` ``(q,)`` and then the rigid
        transform ``x' = s R x + t`` (``rotation`` ``(4,)`` wxyz, ``translation`` ``(3,)``
        metres: an :class:`~core.fit.inference.InferenceResult`'s; the defaults leave the instance
        in the model's canonical frame, as the sliders show it)."""
        if not self.grasps or not len(self.positions):
            return self.grasps
        x = check_latent(self.model, latent)
        Rg, t, s = check_similarity(rotation, translation, scale)

        coef = np.concatenate([[1.0], x])
        disp = np.tensordot(coef, self.displacement, axes=1)  # (E, 3)
        J = np.eye(3) + np.tensordot(coef, self.jacobian, axes=1)  # (E, 3, 3)
        P, F, where = self.positions, self.frames, self.where
        JF = J[where] @ F  # (K, 3, 3): each pose's frame through its point's Jacobian
        if self.cross_covariance is None:
            R_loc = nearest_rotation(JF) @ np.transpose(F, (0, 2, 1))
        else:
            R_loc = nearest_rotation(np.tensordot(coef, self.cross_covariance, axes=1))[where]
        if self.carry == "anchor":
            anchors = self.anchors
            moved = (P[anchors] + disp[where]) + np.einsum("kij,kj->ki", R_loc, P - P[anchors])
            stretch = np.linalg.norm(JF[anchors][:, :, 0], axis=1)  # |J x̂|, x̂ = F[:, :, 0]
        else:
            moved = P + disp[where]
            stretch = np.linalg.norm(JF[:, :, 0], axis=1)
        positions = s * moved @ Rg.T + t
        quats = matrix_to_quaternion(Rg[None] @ R_loc @ F)

        out, k = [], 0
        for g in self.grasps:
            new_poses = []
            for pose in g.poses:
                params = {
                    key: float(v * stretch[k] * s) if is_length_param(key) else float(v)
                    for key, v in pose.params.items()
                }
                new_poses.append(Pose(pose.name, positions[k].copy(), quats[k].copy(), params))
                k += 1
            out.append(Grasp(g.name, tuple(new_poses)))
        return tuple(out)


def prepare_warp(
    model: ShapeModel,
    grasps: Sequence[Grasp],
    orientation: str = "local",
    radius: float = 0.5,
    carry: str = "anchor",
) -> GraspWarp:
    """Precompute the warp of ``grasps`` (canonical frame) for ``model``; see the module
    docstring for ``orientation``, ``radius`` and ``carry``. O((q + 1) E M)."""
    if orientation not in ORIENTATIONS:
        raise InvalidInputError("orientation must be 'local' or 'jacobian'")
    if carry not in CARRIES:
        raise InvalidInputError("carry must be 'anchor' or 'field'")
    if not (isinstance(radius, (int, float)) and math.isfinite(radius) and radius > 0):
        raise InvalidInputError("radius must be a positive number")
    grasps = tuple(grasps)
    poses = [p for g in grasps for p in g.poses]
    if not poses:  # nothing to warp: ``warp`` returns the (empty) grasps as they are
        none = np.zeros(0, dtype=int)
        return GraspWarp(model, grasps, orientation, carry, np.zeros((0, 3)),
                         np.zeros((0, 3, 3)), none, none, np.zeros((1, 0, 3)),
                         np.zeros((1, 0, 3, 3)), None)
    P = np.stack([p.position for p in poses])  # (K, 3)
    F = quaternion_to_matrix(np.stack([p.quaternion for p in poses]))  # (K, 3, 3)
    if carry == "anchor":
        anchors = _anchor_indices(model, grasps, P)
        evaluated, where = np.unique(anchors, return_inverse=True)
    else:
        anchors = evaluated = where = np.arange(len(poses))
    Q = P[evaluated]  # (E, 3)

    # the q + 1 weight matrices whose combination W(x) = mu + sum_k x_k (s L_k) is the latent's
    stacked = np.concatenate([model.weights_mean[None], model.weights_std * model.components])
    pts = (Q - model.center) / model.scale  # normalised frame, where the field is defined
    g = field_kernel(pts, model.canonical, model.beta)  # (E, M)
    gw = g @ stacked  # (q + 1, E, 3)
    # ∂v_i/∂p_j = -sum_m W_mi g_m (p_j - c_mj) / beta^2 (the scale cancels)
    wc = (stacked[..., :, None] * model.canonical[None, :, None, :]).reshape(len(stacked), -1, 9)
    gwc = (g @ wc).reshape(len(stacked), -1, 3, 3)
    jacobian = -(gw[..., :, None] * pts[None, :, None, :] - gwc) / model.beta**2

    cross = None
    if orientation == "local":
        C = canonical_shape(model)
        c0 = C - C.mean(axis=0)  # H is invariant to shifts of c and d: centred, nothing lost
        d2 = ((Q[:, None, :] - C[None]) ** 2).sum(-1)  # (E, M)
        logw = -d2 / (2.0 * (radius * float(model.scale)) ** 2)
        w = np.exp(logw - logw.max(axis=1, keepdims=True))  # far poses: nearest points dominate
        w /= w.sum(axis=1, keepdims=True)
        # the deformed points d(x) = C + scale (B0 + sum_k x_k B_k), as q + 1 terms
        terms = model.scale * np.concatenate([model.basis0[None], model.basis])
        terms[0] += c0
        wc0 = w @ c0  # (E, 3) weighted centroids of the canonical patch
        h = (w @ (terms[..., :, None] * c0[None, :, None, :]).reshape(len(terms), -1, 9))
        cross = h.reshape(len(terms), -1, 3, 3) - (w @ terms)[..., :, None] * wc0[None, :, None, :]

    return GraspWarp(model, grasps, orientation, carry, P, F, np.asarray(anchors),
                     np.asarray(where), model.scale * gw, jacobian, cross)


def warp_poses(
    model: ShapeModel,
    latent: np.ndarray,
    grasps: Sequence[Grasp],
    rotation: np.ndarray = (1.0, 0.0, 0.0, 0.0),
    translation: np.ndarray = (0.0, 0.0, 0.0),
    scale: float = 1.0,
    orientation: str = "local",
    radius: float = 0.5,
    carry: str = "anchor",
) -> tuple[Grasp, ...]:
    """Grasps of the canonical shape transferred to the instance ``latent`` ``(q,)`` and the
    rigid transform ``x' = s R x + t``: ``prepare_warp(...).warp(...)`` (module docstring)."""
    return _prepared(model, grasps, orientation, radius, carry).warp(latent, rotation,
                                                                     translation, scale)


def _prepared(model: ShapeModel, grasps: Sequence[Grasp], orientation: str, radius: float,
              carry: str) -> GraspWarp:
    """:func:`prepare_warp`, kept in the model object's ``memo`` for the last
    ``WARP_MEMO`` grasps tuples it was prepared for with these options (a depth frame → grasps
    path warps the model's own grasps on every fit; the preparation is most of a warp's time;
    a request's own grasps, a new tuple each time, do not evict the model's). The same object,
    so the same warps, bit for bit; a list is prepared afresh."""
    memo = getattr(model, "memo", None)
    if not isinstance(memo, dict) or not isinstance(grasps, tuple):
        return prepare_warp(model, grasps, orientation=orientation, radius=radius, carry=carry)
    key = ("grasp_warp", orientation, radius, carry)
    recent: list[GraspWarp] = list(memo.get(key, ()))
    hit = next((w for w in recent if w.grasps is grasps), None)
    if hit is None:
        hit = prepare_warp(model, grasps, orientation=orientation, radius=radius, carry=carry)
    # a new list, swapped in whole: another thread reading the old one sees a whole list
    memo[key] = [hit] + [w for w in recent if w is not hit][: WARP_MEMO - 1]
    return hit


def _anchor_indices(model: ShapeModel, grasps: Sequence[Grasp], P: np.ndarray) -> np.ndarray:
    """For every pose (flattened over ``grasps``; positions ``P`` ``(K, 3)``) the flat index of
    its grasp's anchor: the pose nearest to the canonical points."""
    dist, _ = model.canonical_tree.query(P)
    out, start = [], 0
    for g in grasps:
        out += [start + int(np.argmin(dist[start : start + len(g.poses)]))] * len(g.poses)
        start += len(g.poses)
    return np.asarray(out, dtype=int)

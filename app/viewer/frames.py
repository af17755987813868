"""The rigid frame of a fit (model -> observation) and simple views of a cloud.

``Rigid`` is ``x' = s R x + t`` (as ``core.transforms.apply_rigid``), with the inverse the
annotation gizmos need when the model is shown in an observation's frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import ConvexHull, QhullError
from shapespace.core.errors import InvalidInputError
from shapespace.core.transforms import matrix_to_quaternion, quaternion_to_matrix


@dataclass(frozen=True)
class Rigid:
    """``x' = scale * rotation @ x + translation``; ``rotation (3, 3)``, ``translation (3,)``."""

    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))
    scale: float = 1.0

    @staticmethod
    def from_fit(wxyz, translation, scale: float) -> Rigid:
        return Rigid(
            quaternion_to_matrix(np.asarray(wxyz, dtype=float)),
            np.asarray(translation, dtype=float),
            float(scale),
        )

    @staticmethod
    def from_matrix(matrix) -> Rigid:
        """The rigid motion of a 4×4 transform ``matrix`` (rotation and translation)."""
        m = np.asarray(matrix, dtype=float)
        return Rigid(m[:3, :3].copy(), m[:3, 3].copy(), 1.0)

    def after(self, inner: Rigid) -> Rigid:
        """``self ∘ inner``: ``inner`` first, then ``self`` (e.g. a fit in the camera frame,
        then the camera frame into the displayed one)."""
        return Rigid(self.rotation @ inner.rotation,
                     self.scale * self.rotation @ inner.translation + self.translation,
                     self.scale * inner.scale)

    @property
    def is_identity(self) -> bool:
        return (
            np.allclose(self.rotation, np.eye(3))
            and np.allclose(self.translation, 0)
            and self.scale == 1.0
        )

    @property
    def wxyz(self) -> np.ndarray:
        return matrix_to_quaternion(self.rotation)

    def apply(self, points: np.ndarray) -> np.ndarray:
        """``(N, 3)`` model-frame points into the observation frame."""
        if self.is_identity:
            return np.asarray(points, dtype=float)
        return self.scale * np.asarray(points, dtype=float) @ self.rotation.T + self.translation

    def apply_pose(self, position: np.ndarray, wxyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A model-frame pose in the observation frame: ``(position (3,), wxyz (4,))``."""
        p = self.scale * self.rotation @ np.asarray(position, dtype=float) + self.translation
        q = matrix_to_quaternion(self.rotation @ quaternion_to_matrix(np.asarray(wxyz, float)))
        return p, q

    def invert_pose(self, position: np.ndarray, wxyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The model-frame pose of an observation-frame pose (inverse of ``apply_pose``)."""
        p = self.rotation.T @ (np.asarray(position, dtype=float) - self.translation) / self.scale
        q = matrix_to_quaternion(self.rotation.T @ quaternion_to_matrix(np.asarray(wxyz, float)))
        return p, q


def visible_points(points: np.ndarray, eye: np.ndarray, radius_factor: float = 100.0) -> np.ndarray:
    """The points of a cloud ``(N, 3)`` seen from ``eye`` ``(3,)`` (a partial view of a cloud).

    Hidden point removal (Katz, Tal and Basri 2007): spherical flipping about the eye, then the
    convex hull of the flipped points and the eye; points on the hull are visible. Used to make
    a partial view of a training instance, whose mesh the model does not keep.
    """
    p = np.asarray(points, dtype=float) - np.asarray(eye, dtype=float)
    norms = np.linalg.norm(p, axis=1, keepdims=True)
    if len(p) < 4 or np.any(norms < 1e-12):
        raise InvalidInputError("the viewpoint must lie outside a cloud of at least 4 points")
    r = float(norms.max()) * radius_factor
    flipped = p + 2.0 * (r - norms) * p / norms
    try:
        hull = ConvexHull(np.vstack([flipped, np.zeros((1, 3))]))
    except QhullError as exc:
        raise InvalidInputError(f"cannot compute the visible part: {exc}") from None
    idx = hull.vertices[hull.vertices < len(p)]
    return np.asarray(points, dtype=float)[np.sort(idx)]

"""Grasps carried to a new instance and tried on it.

- ``warp``: grasp poses through the fitted deformation field (prepared once per grasp set,
  warped per latent);
- ``refine``: warped grasps checked against the completed (closed) mesh with the gripper's
  boxes: centred on the part between the fingers, opened to its width plus a margin, backed
  off along the approach until free; a report of what changed per grasp;
- ``physics/``: physics trials of a grasp in MuJoCo (collision hulls, the parallel-jaw
  gripper, the scene, one trial).

The experiment that tries every method's grasps on held-out instances is an evaluation:
``core.evaluation.grasp_trials``.
"""

from __future__ import annotations

from shapespace.core.grasping.refine import (
    GraspRefinement,
    RefinedGrasps,
    RefineParams,
    refine_answer,
    refine_for_fit,
    refine_grasps,
)
from shapespace.core.grasping.warp import GraspWarp, prepare_warp, warp_poses

__all__ = [
    "GraspRefinement",
    "GraspWarp",
    "RefineParams",
    "RefinedGrasps",
    "refine_answer",
    "refine_for_fit",
    "refine_grasps",
    "prepare_warp",
    "warp_poses",
]

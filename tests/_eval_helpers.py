"""Small builders shared by the experiment tests (metrics, experiments, trials, evaluation)."""

from __future__ import annotations

import math

import numpy as np
from shapespace.core.data.grasps import Grasp, Pose
from shapespace.core.transforms import matrix_to_quaternion

PI = math.pi

# a run small enough for a test: 1 partial view, 1-2 levels per sweep, a few hundred points
TINY = dict(
    partial_views=1,
    noise=(0.004,),
    translation=(0.01, 0.05),
    rotation=(PI / 16, 3 * PI / 8),
    occlusion=(0.5,),
    yaw=(PI,),
    max_points=200,
    gt_points=300,
    progress=False,
)


def make_grasp(name: str, positions, rotations) -> Grasp:
    """A grasp ``name`` with one pose per (position ``(3,)``, rotation ``(3, 3)``)."""
    poses = tuple(
        Pose(f"p{i}", np.asarray(p, float), matrix_to_quaternion(R), {})
        for i, (p, R) in enumerate(zip(positions, rotations, strict=True))
    )
    return Grasp(name, poses)

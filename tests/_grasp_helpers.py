"""Random grasps shared by the grasp-file and the grasp-warp tests."""

from __future__ import annotations

import numpy as np
from shapespace.core.data.grasps import Grasp, Pose
from shapespace.core.transforms import matrix_to_quaternion, random_rotation


def sample_grasps(rng, k: int = 4) -> tuple[Grasp, ...]:
    poses = tuple(
        Pose(
            f"p{i}",
            np.array([0.01, -0.02, 0.05]) + 0.04 * rng.standard_normal(3),
            matrix_to_quaternion(random_rotation(rng)),
            {"opening": 0.06, "speed": 0.5},
        )
        for i in range(k)
    )
    return (Grasp("handle", poses[:2]), Grasp("rim", poses[2:]))

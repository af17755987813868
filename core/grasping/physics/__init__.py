"""Physics trials of grasps in MuJoCo: does a grasp pick the object up?

* :mod:`.collision`: mesh validation and convex decomposition (CoACD), cached on disk;
* :mod:`.gripper`: the parallel-jaw gripper (``gripper.xml``) and its geometry;
* :mod:`.scene`: the MJCF scene (table, object, gripper);
* :mod:`.trial`: :func:`run_trial` and its :class:`TrialParams` / :class:`TrialResult`.
"""

from shapespace.core.grasping.physics.collision import (
    DecompositionParams,
    collision_hulls,
    default_cache_dir,
    prepare_mesh,
)
from shapespace.core.grasping.physics.gripper import MAX_OPENING, gripper_boxes
from shapespace.core.grasping.physics.trial import (
    CAUSES,
    TrialParams,
    TrialResult,
    result_to_json,
    run_trial,
)

__all__ = [
    "CAUSES",
    "MAX_OPENING",
    "DecompositionParams",
    "TrialParams",
    "TrialResult",
    "collision_hulls",
    "default_cache_dir",
    "gripper_boxes",
    "prepare_mesh",
    "result_to_json",
    "run_trial",
]

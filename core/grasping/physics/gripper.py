"""The parallel-jaw gripper of the grasp trials: its MJCF (``gripper.xml``) and its geometry.

The MJCF file is package data beside this module; :func:`gripper_xml` reads it for the scene
builder (:mod:`.scene` includes it through MuJoCo's virtual file system). The grasp
convention is that of :mod:`shapespace.core.data.grasps`: hand frame = pose frame, x = closing,
y = finger width, z = approach, origin = the tool centre point between the pads.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from importlib import resources

import numpy as np

GRIPPER_FILE = "gripper.xml"
MAX_OPENING = 0.10  # metres: both fingers at their joint limit (0.05 each)
FINGER_JOINTS = ("finger_left", "finger_right")
PAD_GEOMS = ("pad_left", "pad_right")
HAND_BODIES = ("hand", "finger_left", "finger_right")


@cache
def gripper_xml() -> str:
    """The text of ``gripper.xml``."""
    return resources.files(__package__).joinpath(GRIPPER_FILE).read_text(encoding="utf-8")


@dataclass(frozen=True)
class Box:
    """A box of the gripper, in its body's frame: ``half_size`` ``(3,)``, ``position``
    ``(3,)`` metres (the gripper's boxes are axis aligned in their bodies)."""

    body: str
    name: str
    half_size: np.ndarray
    position: np.ndarray


def gripper_boxes() -> tuple[Box, ...]:
    """The gripper's boxes (palm on ``hand``; pad and finger on each finger body), e.g. for a
    viewer that animates the bodies from a trial's trajectory: body ``hand`` at the recorded
    hand pose, ``finger_left`` moved by ``-q_left`` along the hand's x, ``finger_right`` by
    ``+q_right``."""
    import mujoco

    model = mujoco.MjModel.from_xml_string(gripper_xml())
    out = []
    for g in range(model.ngeom):
        body = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, int(model.geom_bodyid[g]))
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g)
        out.append(Box(body, name, model.geom_size[g].copy(), model.geom_pos[g].copy()))
    return tuple(out)

"""The MuJoCo scene of a grasp trial: table plane, the object as a free body, the gripper.

Frames: the scene's world frame is the object mesh's frame (metres), gravity along its -z. The
table is the plane ``z = `` the lowest point of the collision hulls, so an object given
standing on ``z = 0`` (the procedural categories, the YCB scans) rests where it is. The
object's mass is ``density × volume`` of the true (unioned) mesh, its centre of mass and
inertia those of that solid; its collision shape is the set of convex hulls of
:mod:`.collision`.

Friction: MuJoCo takes a contact's parameters from the geom of higher ``priority``. The pads
and the table have priority 1, the object 0, so the pad-object contact has the trial's
``friction`` (torsional ``torsion``) and the object-table contact ``table_friction``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from shapespace.core.errors import InvalidInputError
from shapespace.core.grasping.physics.gripper import (
    FINGER_JOINTS,
    GRIPPER_FILE,
    PAD_GEOMS,
    gripper_xml,
)


@dataclass(frozen=True)
class SceneIds:
    """Indices into the compiled model (MuJoCo ids)."""

    object_body: int
    hand_body: int
    target_mocap: int  # index into data.mocap_pos
    object_qpos: int  # start of the object's free joint in qpos (pos 3, quat 4)
    hand_qpos: int
    finger_qpos: tuple[int, int]  # left, right slide joints
    finger_dof: tuple[int, int]
    actuators: tuple[int, int]  # left, right
    pad_geoms: tuple[int, int]
    left_geoms: frozenset[int]  # geoms of the left finger body (pad and finger)
    right_geoms: frozenset[int]
    hand_geoms: frozenset[int]  # every geom of the gripper
    object_geoms: frozenset[int]
    table_geom: int
    table_height: float


def _floats(a: np.ndarray) -> str:
    return " ".join(f"{v:.9g}" for v in np.asarray(a, float).ravel())


def scene_xml(
    hulls: list[trimesh.Trimesh],
    solid: trimesh.Trimesh,
    density: float,
    friction: float,
    torsion: float,
    table_friction: float,
    timestep: float,
    contact_timeconst: float,
) -> tuple[str, float]:
    """The MJCF text of the scene and the table height (metres)."""
    if not np.isfinite(density) or density <= 0:
        raise InvalidInputError("density must be a positive number (kg/m³)")
    mass = float(density * solid.volume)
    com = np.asarray(solid.center_mass, float)
    # trimesh: inertia of unit density about the centre of mass, mesh axes
    I = np.asarray(solid.moment_inertia, float) * density
    full = [I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]]
    table = float(min(h.vertices[:, 2].min() for h in hulls))
    assets = "\n".join(
        f'    <mesh name="hull{i}" vertex="{_floats(h.vertices)}"/>' for i, h in enumerate(hulls)
    )
    geoms = "\n".join(
        f'      <geom name="hull{i}" class="object" type="mesh" mesh="hull{i}"/>'
        for i in range(len(hulls))
    )
    xml = f"""<mujoco model="grasp_trial">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{timestep:.9g}" gravity="0 0 -9.81" integrator="implicitfast"
          cone="elliptic" impratio="10"/>
  <default>
    <geom solref="{contact_timeconst:.9g} 1" solimp="0.95 0.99 0.001"/>
    <default class="object">
      <geom contype="1" conaffinity="1" condim="4" priority="0" density="0"
            friction="{friction:.9g} {torsion:.9g} 0.0001" rgba="0.8 0.6 0.4 1"/>
    </default>
  </default>
  <asset>
{assets}
  </asset>
  <include file="{GRIPPER_FILE}"/>
  <worldbody>
    <geom name="table" type="plane" size="0 0 0.01" pos="0 0 {table:.9g}" contype="1"
          conaffinity="1" condim="3" priority="1" friction="{table_friction:.9g} 0.005 0.0001"/>
    <body name="object">
      <freejoint name="object"/>
      <inertial pos="{_floats(com)}" mass="{mass:.9g}" fullinertia="{_floats(full)}"/>
{geoms}
    </body>
  </worldbody>
  <contact>
    <exclude body1="finger_left" body2="finger_right"/>
  </contact>
</mujoco>
"""
    return xml, table


def build_scene(
    hulls: list[trimesh.Trimesh],
    solid: trimesh.Trimesh,
    density: float = 1000.0,
    friction: float = 1.0,
    torsion: float = 0.005,
    table_friction: float = 0.5,
    timestep: float = 0.002,
    contact_timeconst: float = 0.01,
    grip_force: float = 40.0,
):
    """Compile the scene: ``(mujoco.MjModel, SceneIds)``.

    ``hulls``: the object's convex hulls (mesh frame); ``solid``: the true mesh (mass
    properties); ``density`` kg/m³; ``friction`` pad-object sliding coefficient, ``torsion``
    its torsional coefficient (m); ``grip_force`` N per finger (the actuators' force limit).
    """
    import mujoco

    for name, v in (("friction", friction), ("table_friction", table_friction),
                    ("grip_force", grip_force), ("timestep", timestep)):
        if not np.isfinite(v) or v <= 0:
            raise InvalidInputError(f"{name} must be a positive number")
    if not np.isfinite(torsion) or torsion < 0:
        raise InvalidInputError("torsion must be a non-negative number")
    xml, table = scene_xml(
        hulls, solid, density, friction, torsion, table_friction, timestep, contact_timeconst
    )
    try:
        model = mujoco.MjModel.from_xml_string(xml, {GRIPPER_FILE: gripper_xml().encode()})
    except ValueError as exc:  # MuJoCo's compile errors (e.g. a degenerate hull)
        raise InvalidInputError(f"mesh: MuJoCo cannot compile the object: {exc}") from None

    def gid(name: str) -> int:
        return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)

    def bid(name: str) -> int:
        return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)

    def jid(name: str) -> int:
        return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)

    acts = tuple(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in FINGER_JOINTS)
    model.actuator_forcerange[list(acts)] = [-grip_force, grip_force]
    for p in PAD_GEOMS:  # the pads carry the trial's friction (priority 1)
        model.geom_friction[gid(p)] = [friction, torsion, 0.0001]
    body_of = model.geom_bodyid
    hand_bodies = {bid("hand"), bid("finger_left"), bid("finger_right")}
    obj = bid("object")
    ids = SceneIds(
        object_body=obj,
        hand_body=bid("hand"),
        target_mocap=int(model.body_mocapid[bid("hand_target")]),
        object_qpos=int(model.jnt_qposadr[jid("object")]),
        hand_qpos=int(model.jnt_qposadr[jid("hand")]),
        finger_qpos=tuple(int(model.jnt_qposadr[jid(n)]) for n in FINGER_JOINTS),
        finger_dof=tuple(int(model.jnt_dofadr[jid(n)]) for n in FINGER_JOINTS),
        actuators=acts,
        pad_geoms=tuple(gid(p) for p in PAD_GEOMS),
        left_geoms=frozenset(np.flatnonzero(body_of == bid("finger_left")).tolist()),
        right_geoms=frozenset(np.flatnonzero(body_of == bid("finger_right")).tolist()),
        hand_geoms=frozenset(g for g in range(model.ngeom) if body_of[g] in hand_bodies),
        object_geoms=frozenset(np.flatnonzero(body_of == obj).tolist()),
        table_geom=gid("table"),
        table_height=table,
    )
    return model, ids

"""Procedural cordless drills in the canonical drill frame (METHOD.md): metres, z up, bottom of
the battery at z = 0, the handle's axis through the origin near the z axis (tilted forward by
``handle_tilt``), the chuck pointing towards +y.

Parts (concatenated, overlapping where they join): battery pack (box), handle (elliptical
tube along the tilted axis), motor housing (capsule along y, part of it behind the handle),
clutch collar and tapered chuck (revolved profiles), trigger (box in front of the handle just
below the housing).

Independent modes of variation: battery size and offset, handle length, width, depth and tilt,
housing radius, length and overhang, chuck radius and length, trigger size.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import trimesh
from shapespace.core.data.categories.geometry import approach_grasp, revolve_profile, tube
from shapespace.core.data.grasps import Grasp
from shapespace.core.errors import InvalidInputError
from shapespace.core.transforms import axis_angle_to_matrix

NAME = "drill"


@dataclass(frozen=True)
class Params:
    """Drill parameters (metres; ``handle_tilt`` in degrees, ``motor_back`` a fraction)."""

    battery_width: float = 0.072  # x
    battery_length: float = 0.100  # y
    battery_height: float = 0.042  # z
    battery_offset: float = 0.006  # y of the battery centre
    handle_length: float = 0.110  # battery top to housing bottom, along the axis
    handle_width: float = 0.033  # x (what a gripper closes on)
    handle_depth: float = 0.042  # across the handle in the yz-plane
    handle_tilt: float = 12.0  # degrees, top of the handle towards +y
    motor_radius: float = 0.031
    motor_length: float = 0.155  # capsule length along y
    motor_back: float = 0.35  # fraction of the housing behind the handle axis
    chuck_radius: float = 0.017
    chuck_length: float = 0.052
    trigger_length: float = 0.023  # along the handle
    trigger_depth: float = 0.012  # how far it protrudes forward

    @property
    def axis(self) -> np.ndarray:
        """Unit direction of the handle axis (through the origin)."""
        t = math.radians(self.handle_tilt)
        return np.array([0.0, math.sin(t), math.cos(t)])

    @property
    def forward(self) -> np.ndarray:
        """Unit direction perpendicular to the handle axis in the yz-plane, towards +y."""
        t = math.radians(self.handle_tilt)
        return np.array([0.0, math.cos(t), -math.sin(t)])

    def axis_point(self, z: float) -> np.ndarray:
        """The point of the handle axis at height ``z``."""
        return self.axis * (z / self.axis[2])

    @property
    def motor_z(self) -> float:
        """Height of the motor housing axis."""
        top = self.battery_height + self.handle_length * self.axis[2]
        return top + 0.6 * self.motor_radius

    @property
    def trigger_z(self) -> float:
        """Height of the trigger centre, just below the housing."""
        return self.motor_z - self.motor_radius - 0.5 * self.trigger_length - 0.004


RANGES = {
    "battery_width": (0.060, 0.085),
    "battery_length": (0.080, 0.120),
    "battery_height": (0.030, 0.055),
    "battery_offset": (-0.010, 0.020),
    "handle_length": (0.090, 0.130),
    "handle_width": (0.028, 0.038),
    "handle_depth": (0.035, 0.050),
    "handle_tilt": (4.0, 20.0),
    "motor_radius": (0.025, 0.038),
    "motor_length": (0.120, 0.190),
    "motor_back": (0.25, 0.45),
    "chuck_radius": (0.012, 0.022),
    "chuck_length": (0.035, 0.070),
    "trigger_length": (0.018, 0.028),
    "trigger_depth": (0.008, 0.016),
}


def canonical_params() -> Params:
    """Mid-range parameters (the canonical instance, index 0)."""
    return Params()


def sample_params(rng: np.random.Generator) -> Params:
    """Independent uniform draws of every parameter."""
    return _validate(Params(**{k: float(rng.uniform(*r)) for k, r in RANGES.items()}))


def _validate(p: Params) -> Params:
    vals = list(p.__dict__.items())
    if not all(isinstance(v, (int, float)) and math.isfinite(v) for _, v in vals):
        raise InvalidInputError("drill parameters must be finite numbers")
    if any(v <= 0 for k, v in vals if k not in ("battery_offset", "handle_tilt")):
        raise InvalidInputError("drill sizes must be positive")
    if not -45.0 < p.handle_tilt < 45.0 or not 0.0 < p.motor_back < 1.0:
        raise InvalidInputError("need |handle_tilt| < 45 degrees and 0 < motor_back < 1")
    if p.motor_length <= 2 * p.motor_radius or p.chuck_radius >= p.motor_radius:
        raise InvalidInputError("motor housing must be longer than wide and wider than the chuck")
    return p


def _along_y(mesh: trimesh.Trimesh, y0: float, z: float) -> trimesh.Trimesh:
    """Turn a mesh built along +z into one along +y, starting at ``y0`` at height ``z``."""
    m = mesh.copy()
    rot = np.eye(4)
    rot[:3, :3] = axis_angle_to_matrix([1.0, 0.0, 0.0], -0.5 * math.pi)  # z -> +y
    m.apply_transform(rot)
    m.apply_translation([0.0, y0, z])
    return m


def _housing_span(p: Params) -> tuple[float, float]:
    y_axis = p.axis_point(p.motor_z)[1]
    back = y_axis - p.motor_back * p.motor_length
    return back, back + p.motor_length


def make_mesh(params: Params) -> trimesh.Trimesh:
    """The drill's triangle mesh (parts concatenated)."""
    p = _validate(params)
    bh = p.battery_height
    battery = trimesh.creation.box(
        extents=(p.battery_width, p.battery_length, bh),
        transform=trimesh.transformations.translation_matrix([0.0, p.battery_offset, 0.5 * bh]),
    )
    # handle from inside the battery to the housing axis
    ends = np.stack([p.axis_point(0.5 * bh), p.axis_point(p.motor_z)])
    path = np.linspace(ends[0], ends[1], 8)
    handle = tube(path, [1.0, 0.0, 0.0], 0.5 * p.handle_width, 0.5 * p.handle_depth, sections=24)

    y_back, y_front = _housing_span(p)
    r = p.motor_radius
    housing = trimesh.creation.capsule(height=p.motor_length - 2 * r, radius=r, count=[24, 24])
    housing = _along_y(housing, 0.5 * (y_back + y_front), p.motor_z)
    collar_r, collar_l = 0.78 * r, 0.018
    collar = revolve_profile(
        [[0, 0], [collar_r, 0], [collar_r, collar_l], [0, collar_l]], sections=40
    )
    collar = _along_y(collar, y_front - 0.6 * r, p.motor_z)
    cr, cl = p.chuck_radius, p.chuck_length
    chuck = revolve_profile(
        [[0, 0], [cr, 0], [cr, 0.75 * cl], [0.7 * cr, cl], [0, cl]], sections=40
    )
    chuck = _along_y(chuck, y_front - 0.6 * r + collar_l - 0.002, p.motor_z)

    # trigger: a box aligned with the handle, protruding from its front face
    t = math.radians(p.handle_tilt)
    centre = p.axis_point(p.trigger_z) + p.forward * (0.5 * p.handle_depth + 0.5 * p.trigger_depth
                                                      - 0.003)
    tf = np.eye(4)
    tf[:3, :3] = axis_angle_to_matrix([1.0, 0.0, 0.0], -t)  # tilt the box like the handle
    tf[:3, 3] = centre
    trigger = trimesh.creation.box(
        extents=(0.011, p.trigger_depth + 0.006, p.trigger_length), transform=tf
    )
    return trimesh.util.concatenate([battery, handle, housing, collar, chuck, trigger])


def ground_truth_grasps(params: Params) -> tuple[Grasp, ...]:
    """``handle``: the power grasp at the trigger: the handle axis point at the trigger's
    height, approached from behind (perpendicular to the handle, towards +y), fingers closing
    along x on the handle width."""
    p = _validate(params)
    return (
        approach_grasp(
            "handle", p.axis_point(p.trigger_z), p.forward, np.array([1.0, 0.0, 0.0]),
            p.handle_width,
        ),
    )

"""Procedural cordless drills, shaped and sized like the drill/drivers sold today, in the
canonical drill frame (METHOD.md): metres, z up, bottom of the battery at z = 0, the grip's
axis through the origin (tilted forward by ``handle_tilt``), the chuck pointing towards +y.

Parts (closed solids, concatenated, overlapping where they join):

- **battery pack**: a box under the grip, wider (x) and longer (y) than the grip and the
  housing, standing a little forward of the grip (``battery_offset``); what the drill stands on;
- **foot**: the grip's flared base, lofted from a rounded rectangle on the battery's top to the
  grip's oval;
- **pistol grip**: an oval tube along the tilted axis (``handle_width`` across x: what a
  gripper closes on; ``handle_depth`` front to back), from inside the foot into the housing;
- **motor housing**: a loft along y of superellipse cross-sections taller than wide, a domed
  back end behind the grip (``body_back`` of its length), tapering towards the gearbox nose
  (``nose_taper``);
- **clutch collar** and **keyless chuck** (solids of revolution about the housing's axis);
- **trigger**: a box at the top front of the grip, just below the housing.

Sizes (independent uniform draws, :data:`RANGES`, spanning compact to full-size drill/drivers
as sold): length chuck to back 15–28 cm (median 21), height 20–28 cm (median 24), battery
pack 7–10 cm wide and 9.5–13.5 cm long, grip tilt 0–20°, chuck 3–4.6 cm across and 4–6 cm
long; the canonical instance (mid-range) is 21 cm long, 24 cm high, its battery 8.5 cm wide.

Ground-truth grasp ``handle``: the power grasp on the grip at the trigger (see
:func:`ground_truth_grasps`).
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
SECTIONS = 32  # ring vertices of the lofted parts (a multiple of 4: extremes are vertices)


@dataclass(frozen=True)
class Params:
    """Drill parameters (metres; ``handle_tilt`` in degrees; ``body_back`` and
    ``nose_taper`` fractions)."""

    battery_width: float = 0.085  # x
    battery_length: float = 0.115  # y
    battery_height: float = 0.055  # z
    battery_offset: float = 0.012  # y of the battery centre ahead of the grip axis at its top
    foot_height: float = 0.018  # flared base of the grip on the battery
    handle_length: float = 0.100  # foot top to housing bottom, along the axis
    handle_width: float = 0.035  # x (what a gripper closes on)
    handle_depth: float = 0.048  # across the grip in the yz-plane, front to back
    handle_tilt: float = 10.0  # degrees, top of the grip towards +y
    body_width: float = 0.060  # housing, x
    body_height: float = 0.068  # housing, z
    body_length: float = 0.125  # housing, back end to nose, along y
    body_back: float = 0.35  # fraction of the housing behind the grip axis
    nose_taper: float = 0.78  # gearbox nose size / motor section size
    collar_length: float = 0.014  # clutch collar along y
    chuck_radius: float = 0.019
    chuck_length: float = 0.049
    trigger_length: float = 0.025  # along the grip
    trigger_depth: float = 0.013  # how far it stands out in front of the grip

    @property
    def axis(self) -> np.ndarray:
        """Unit direction of the grip axis (through the origin)."""
        t = math.radians(self.handle_tilt)
        return np.array([0.0, math.sin(t), math.cos(t)])

    @property
    def forward(self) -> np.ndarray:
        """Unit direction perpendicular to the grip axis in the yz-plane, towards +y."""
        t = math.radians(self.handle_tilt)
        return np.array([0.0, math.cos(t), -math.sin(t)])

    def axis_point(self, z: float) -> np.ndarray:
        """The point of the grip axis at height ``z``."""
        return self.axis * (z / self.axis[2])

    @property
    def grip_bottom_z(self) -> float:
        """Height where the foot ends and the grip's own oval begins."""
        return self.battery_height + self.foot_height

    @property
    def housing_bottom_z(self) -> float:
        """Height of the housing's underside (on its axis line, over the grip)."""
        return self.grip_bottom_z + self.handle_length * self.axis[2]

    @property
    def motor_z(self) -> float:
        """Height of the housing's (and the chuck's) axis."""
        return self.housing_bottom_z + 0.5 * self.body_height

    @property
    def trigger_z(self) -> float:
        """Height of the trigger's centre, just below the housing."""
        return self.housing_bottom_z - 0.5 * self.trigger_length - 0.004


RANGES = {
    "battery_width": (0.070, 0.100),
    "battery_length": (0.095, 0.135),
    "battery_height": (0.040, 0.070),
    "battery_offset": (-0.005, 0.030),
    "foot_height": (0.012, 0.025),
    "handle_length": (0.085, 0.115),
    "handle_width": (0.030, 0.040),
    "handle_depth": (0.040, 0.056),
    "handle_tilt": (0.0, 20.0),
    "body_width": (0.052, 0.068),
    "body_height": (0.058, 0.078),
    "body_length": (0.100, 0.150),
    "body_back": (0.25, 0.45),
    "nose_taper": (0.65, 0.90),
    "collar_length": (0.008, 0.020),
    "chuck_radius": (0.015, 0.023),
    "chuck_length": (0.038, 0.060),
    "trigger_length": (0.020, 0.030),
    "trigger_depth": (0.010, 0.016),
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
    if not -45.0 < p.handle_tilt < 45.0 or not 0.0 < p.body_back < 1.0:
        raise InvalidInputError("need |handle_tilt| < 45 degrees and 0 < body_back < 1")
    if not 0.3 <= p.nose_taper <= 1.0:
        raise InvalidInputError("need 0.3 <= nose_taper <= 1")
    if p.body_length <= p.body_height or p.chuck_radius >= 0.5 * min(p.body_width,
                                                                      p.body_height):
        raise InvalidInputError("the housing must be longer than high and wider than the chuck")
    if p.handle_width >= min(p.battery_width, p.body_width) or p.handle_depth >= p.body_length:
        raise InvalidInputError("the grip must be narrower than the battery and the housing")
    return p


def _superellipse(sections: int, power: float) -> tuple[np.ndarray, np.ndarray]:
    """Unit superellipse ``|u|^n + |v|^n = 1`` sampled at ``sections`` angles: ``(u, v)``."""
    phi = np.linspace(0.0, 2.0 * np.pi, sections, endpoint=False)
    c, s = np.cos(phi), np.sin(phi)
    e = 2.0 / power
    return np.sign(c) * np.abs(c) ** e, np.sign(s) * np.abs(s) ** e


def _loft(
    centres: np.ndarray,
    u_dir: np.ndarray,
    v_dir: np.ndarray,
    half_u: np.ndarray,
    half_v: np.ndarray,
    power: float = 2.0,
) -> trimesh.Trimesh:
    """A closed solid through superellipse rings: ring ``k`` is centred at ``centres[k]``
    ``(K, 3)`` in the plane of ``u_dir``/``v_dir`` ``(3,)`` (fixed unit directions), with
    semi-axes ``half_u[k]``, ``half_v[k]`` ``(K,)``; both ends capped; faces wound outwards."""
    c = np.asarray(centres, dtype=float)
    u, v = _superellipse(SECTIONS, power)
    ring = (c[:, None, :] + np.asarray(half_u, float)[:, None, None] * u[None, :, None] * u_dir
            + np.asarray(half_v, float)[:, None, None] * v[None, :, None] * v_dir)
    k, s = len(c), SECTIONS
    verts = np.concatenate([ring.reshape(-1, 3), c[[0, -1]]])
    i, j = np.meshgrid(np.arange(k - 1), np.arange(s), indexing="ij")
    v00, v01 = i * s + j, i * s + (j + 1) % s
    v10, v11 = v00 + s, v01 + s
    side = np.concatenate([np.stack([v00, v11, v10], -1).reshape(-1, 3),
                           np.stack([v00, v01, v11], -1).reshape(-1, 3)])
    jj = np.arange(s)
    cap0 = np.stack([np.full(s, k * s), (jj + 1) % s, jj], -1)
    cap1 = np.stack([np.full(s, k * s + 1), (k - 1) * s + jj, (k - 1) * s + (jj + 1) % s], -1)
    mesh = trimesh.Trimesh(verts, np.concatenate([side, cap0, cap1]), process=False)
    if mesh.volume < 0:  # the path runs against u × v: turn every face
        mesh = trimesh.Trimesh(verts, mesh.faces[:, ::-1], process=False)
    return mesh


def _along_y(mesh: trimesh.Trimesh, y0: float, z: float) -> trimesh.Trimesh:
    """Turn a mesh built along +z into one along +y, starting at ``y0`` at height ``z``."""
    m = mesh.copy()
    rot = np.eye(4)
    rot[:3, :3] = axis_angle_to_matrix([1.0, 0.0, 0.0], -0.5 * math.pi)  # z -> +y
    m.apply_transform(rot)
    m.apply_translation([0.0, y0, z])
    return m


def housing_span(p: Params) -> tuple[float, float]:
    """``(y_back, y_nose)`` of the motor housing."""
    y_axis = p.axis_point(p.motor_z)[1]
    back = y_axis - p.body_back * p.body_length
    return back, back + p.body_length


_X, _Y, _Z = np.eye(3)


def _housing(p: Params) -> trimesh.Trimesh:
    """Domed back (a quarter ellipse over 0.3 body heights), motor section, then a linear
    taper over the front 40 % to the gearbox nose; superellipse sections (n = 2.6)."""
    y0, y1 = housing_span(p)
    dome = 0.3 * p.body_height
    t = np.linspace(0.0, 1.0, 7)[1:]
    y_dome = y0 + dome * (1.0 - np.cos(0.5 * np.pi * t))
    f_dome = np.concatenate([[0.25], np.sin(0.5 * np.pi * t)])
    y_taper = np.linspace(y1 - 0.4 * p.body_length, y1, 5)
    f_taper = np.linspace(1.0, p.nose_taper, 5)
    ys = np.concatenate([[y0], y_dome, y_taper])
    f = np.concatenate([f_dome, f_taper])
    centres = np.stack([np.zeros_like(ys), ys, np.full_like(ys, p.motor_z)], axis=1)
    return _loft(centres, _X, _Z, 0.5 * p.body_width * f, 0.5 * p.body_height * f, power=2.6)


def _foot(p: Params) -> trimesh.Trimesh:
    """From a rounded rectangle on the battery's top (inset 8 mm per side, 70 % of its
    length) up to the grip's oval at ``grip_bottom_z``; the oval carries on 2 mm into the grip."""
    top_axis = p.axis_point(p.grip_bottom_z)
    zb = p.battery_height - 0.002  # starts inside the battery
    yb = p.axis_point(p.battery_height)[1] + p.battery_offset
    s = np.linspace(0.0, 1.0, 6)
    w = s ** 2  # flare: wide at the battery, closing in quickly towards the grip
    centres = np.stack([np.zeros(6), (1 - w) * yb + w * top_axis[1],
                        zb + s * (p.grip_bottom_z + 0.002 - zb)], axis=1)
    half_x = (1 - w) * (0.5 * p.battery_width - 0.008) + w * 0.5 * p.handle_width
    half_y = (1 - w) * 0.35 * p.battery_length + w * 0.5 * p.handle_depth / p.axis[2]
    power = 4.0
    return _loft(centres, _X, _Y, half_x, half_y, power=power)


def make_mesh(params: Params) -> trimesh.Trimesh:
    """The drill's triangle mesh (closed parts concatenated)."""
    p = _validate(params)
    bh = p.battery_height
    battery = trimesh.creation.box(
        extents=(p.battery_width, p.battery_length, bh),
        transform=trimesh.transformations.translation_matrix(
            [0.0, p.axis_point(bh)[1] + p.battery_offset, 0.5 * bh]),
    )
    # grip from inside the foot to well inside the housing
    ends = np.stack([p.axis_point(p.grip_bottom_z - 0.004), p.axis_point(p.motor_z)])
    grip = tube(np.linspace(ends[0], ends[1], 8), _X, 0.5 * p.handle_width,
                0.5 * p.handle_depth, sections=SECTIONS)

    y_back, y_nose = housing_span(p)
    nose = 0.5 * p.nose_taper * min(p.body_width, p.body_height)
    collar_r = max(0.92 * nose, 1.08 * p.chuck_radius)
    cl = p.collar_length
    collar = revolve_profile([[0, 0], [collar_r, 0], [collar_r, cl], [0, cl]], sections=40)
    collar = _along_y(collar, y_nose - 0.003, p.motor_z)
    cr, ck = p.chuck_radius, p.chuck_length
    chuck = revolve_profile(
        [[0, 0], [0.85 * cr, 0], [cr, 0.15 * ck], [cr, 0.7 * ck], [0.62 * cr, ck], [0, ck]],
        sections=40,
    )
    chuck = _along_y(chuck, y_nose - 0.003 + cl - 0.002, p.motor_z)

    # trigger: a box aligned with the grip, standing out of its front face
    centre = p.axis_point(p.trigger_z) + p.forward * (0.5 * p.handle_depth
                                                      + 0.5 * p.trigger_depth - 0.003)
    tf = np.eye(4)
    tf[:3, :3] = axis_angle_to_matrix([1.0, 0.0, 0.0], -math.radians(p.handle_tilt))
    tf[:3, 3] = centre
    trigger = trimesh.creation.box(
        extents=(0.012, p.trigger_depth + 0.006, p.trigger_length), transform=tf
    )
    return trimesh.util.concatenate([battery, _foot(p), grip, _housing(p), collar, chuck,
                                     trigger])


def ground_truth_grasps(params: Params) -> tuple[Grasp, ...]:
    """``handle``: the power grasp at the trigger: the grip axis point at the trigger's
    height, approached from behind (perpendicular to the grip, towards +y), fingers closing
    along x on the grip's width (``handle_width``)."""
    p = _validate(params)
    return (
        approach_grasp(
            "handle", p.axis_point(p.trigger_z), p.forward, np.array([1.0, 0.0, 0.0]),
            p.handle_width,
        ),
    )

"""Procedural mugs in the canonical mug frame (METHOD.md): metres, z up, bottom at z = 0, body
axis through the origin, opening at +z, handle towards +x.

The body is a revolved closed profile (outer wall with taper, rounded rim, inner wall, floor),
so the inside is visible through the open top. The handle is an elliptical tube swept along an
outline in the xz-plane (``round``: half ellipse; ``d``: rounded rectangle with large corners;
``square``: rounded rectangle with tight corners) between two attachment heights.

Independent modes of variation: body radius, height, taper, wall and floor thickness, handle
outline, attachment heights, reach, tube width and thickness.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import trimesh
from shapespace.core.data.categories.geometry import approach_grasp, revolve_profile, tube
from shapespace.core.data.grasps import Grasp
from shapespace.core.errors import InvalidInputError

NAME = "mug"
HANDLE_SHAPES = ("round", "d", "square")


@dataclass(frozen=True)
class Params:
    """Mug parameters (metres; fractions are of ``height``)."""

    radius: float = 0.045  # mean outer body radius
    height: float = 0.095  # bottom to rim top
    taper: float = 1.0  # top radius / bottom radius
    wall: float = 0.004  # side wall thickness
    bottom: float = 0.007  # floor thickness
    handle_shape: str = "d"
    handle_top: float = 0.8  # upper attachment height (fraction)
    handle_bottom: float = 0.28  # lower attachment height (fraction)
    handle_reach: float = 0.024  # outer wall to the outermost handle centreline
    handle_width: float = 0.013  # tube extent along y (what a gripper closes on)
    handle_thickness: float = 0.009  # tube extent in the handle's plane

    @property
    def radius_bottom(self) -> float:
        return 2.0 * self.radius / (1.0 + self.taper)

    @property
    def radius_top(self) -> float:
        return self.taper * self.radius_bottom

    def outer_radius(self, z: float) -> float:
        """Outer wall radius at height ``z`` (linear taper)."""
        return self.radius_bottom + (self.radius_top - self.radius_bottom) * z / self.height


RANGES = {
    "radius": (0.035, 0.055),
    "height": (0.070, 0.120),
    "taper": (0.85, 1.15),
    "wall": (0.0025, 0.006),
    "bottom": (0.004, 0.010),
    "handle_top": (0.70, 0.90),
    "handle_bottom": (0.15, 0.36),
    "handle_reach": (0.016, 0.032),
    "handle_width": (0.008, 0.018),
    "handle_thickness": (0.006, 0.013),
}


def canonical_params() -> Params:
    """Mid-range parameters (the canonical instance, index 0)."""
    return Params()


def _validate(p: Params) -> Params:
    if p.handle_shape not in HANDLE_SHAPES:
        raise InvalidInputError(f"handle_shape must be one of {HANDLE_SHAPES}")
    vals = [v for k, v in p.__dict__.items() if k != "handle_shape"]
    if not all(isinstance(v, (int, float)) and math.isfinite(v) and v > 0 for v in vals):
        raise InvalidInputError("mug parameters must be finite and positive")
    if not (p.wall < 0.5 * p.radius and p.bottom < 0.5 * p.height):
        raise InvalidInputError("mug walls too thick for the body")
    if not 0 < p.handle_bottom < p.handle_top < 1:
        raise InvalidInputError("need 0 < handle_bottom < handle_top < 1")
    return p


def _handle_half_height(p: Params) -> float:
    return 0.5 * (p.handle_top - p.handle_bottom) * p.height


def sample_params(rng: np.random.Generator) -> Params:
    """Independent uniform draws of every parameter; the tube is thinned where the outline
    bends too tightly for it (so the swept surface never folds)."""
    u = {k: float(rng.uniform(*r)) for k, r in RANGES.items()}
    shape = HANDLE_SHAPES[int(rng.integers(len(HANDLE_SHAPES)))]
    p = Params(handle_shape=shape, **u)
    b = _handle_half_height(p)
    # a handle at most ~1.4x as wide as it is tall, like real mugs
    reach = min(p.handle_reach, 1.4 * b)
    a = reach + 0.5 * p.wall
    bend = b * b / a if shape == "round" else _corner_radius(shape, a, b, p.handle_thickness)
    thickness = min(p.handle_thickness, 1.6 * bend)
    return _validate(
        Params(**{**p.__dict__, "handle_reach": reach, "handle_thickness": thickness})
    )


def _corner_radius(shape: str, a: float, b: float, thickness: float) -> float:
    if shape == "d":
        return 0.75 * min(a, b)
    return min(max(0.7 * thickness, 0.3 * min(a, b)), 0.9 * min(a, b))


def _handle_geometry(p: Params) -> tuple[np.ndarray, float, float]:
    """Centreline ``(K, 3)`` of the handle (upper attachment to lower), x0 and a."""
    z_u, z_l = p.handle_top * p.height, p.handle_bottom * p.height
    zc, b = 0.5 * (z_u + z_l), 0.5 * (z_u - z_l)
    # x0: mid-wall of the wider attachment; the narrower end gets a short horizontal stub
    x0 = max(p.outer_radius(z_u), p.outer_radius(z_l)) - 0.5 * p.wall
    a = p.handle_reach + 0.5 * p.wall
    if p.handle_shape == "round":
        th = np.linspace(0.5 * np.pi, -0.5 * np.pi, 61)
        outline = np.stack([x0 + a * np.cos(th), zc + b * np.sin(th)], axis=1)
    else:
        rc = _corner_radius(p.handle_shape, a, b, p.handle_thickness)
        th = np.linspace(0.5 * np.pi, 0.0, 16)
        top = np.stack([x0 + a - rc + rc * np.cos(th), z_u - rc + rc * np.sin(th)], axis=1)
        bot = np.stack([x0 + a - rc + rc * np.cos(-th[::-1]), z_l + rc + rc * np.sin(-th[::-1])],
                       axis=1)
        side = np.stack([np.full(9, x0 + a), np.linspace(z_u - rc, z_l + rc, 11)[1:-1]], axis=1)
        start = np.linspace([x0, z_u], top[0], 6)[:-1]
        end = np.linspace(bot[-1], [x0, z_l], 6)[1:]
        outline = np.concatenate([start, top, side, bot, end])
    stubs = []
    for z, where in ((z_u, 0), (z_l, -1)):
        x_end = p.outer_radius(z) - 0.5 * p.wall
        if x0 - x_end > 1e-5:
            stubs.append((where, np.array([[x_end, z]])))
    for where, stub in stubs:
        outline = np.concatenate([stub, outline]) if where == 0 else np.concatenate([outline, stub])
    # drop duplicate consecutive points (zero-length tangents)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(outline, axis=0), axis=1) > 1e-9])
    outline = outline[keep]
    path = np.stack([outline[:, 0], np.zeros(len(outline)), outline[:, 1]], axis=1)
    return path, x0, a


def make_mesh(params: Params) -> trimesh.Trimesh:
    """The mug's triangle mesh (body and handle concatenated; they overlap in the wall)."""
    p = _validate(params)
    h, w = p.height, p.wall
    r_b, r_t = p.radius_bottom, p.radius_top
    rim = np.linspace(0.0, np.pi, 9)  # rounded rim, outer to inner
    rim_pts = np.stack([r_t - 0.5 * w + 0.5 * w * np.cos(rim), h - 0.5 * w + 0.5 * w * np.sin(rim)],
                       axis=1)
    inner_floor_r = p.outer_radius(p.bottom) - w
    profile = np.concatenate(
        [
            [[0.0, 0.0], [r_b, 0.0]],
            rim_pts,
            [[inner_floor_r, p.bottom], [0.0, p.bottom]],
        ]
    )
    body = revolve_profile(profile, sections=72)
    path, _, _ = _handle_geometry(p)
    handle = tube(path, [0.0, 1.0, 0.0], 0.5 * p.handle_width, 0.5 * p.handle_thickness)
    return trimesh.util.concatenate([body, handle])


def ground_truth_grasps(params: Params) -> tuple[Grasp, ...]:
    """``handle``: the midpoint of the handle's outermost arc (on its centreline), approached
    from +x, fingers closing along y on the tube width; ``rim``: the rim opposite the handle
    (-x), 8 mm below its top in the middle of the wall, approached from above, fingers closing
    radially on the wall thickness."""
    p = _validate(params)
    _, x0, a = _handle_geometry(p)
    zc = 0.5 * (p.handle_top + p.handle_bottom) * p.height
    handle = approach_grasp(
        "handle", np.array([x0 + a, 0.0, zc]), np.array([-1.0, 0.0, 0.0]),
        np.array([0.0, 1.0, 0.0]), p.handle_width,
    )
    z = p.height - 0.008
    rim = approach_grasp(
        "rim", np.array([-(p.outer_radius(z) - 0.5 * p.wall), 0.0, z]),
        np.array([0.0, 0.0, -1.0]), np.array([1.0, 0.0, 0.0]), p.wall,
    )
    return (handle, rim)

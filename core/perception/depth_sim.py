"""Synthetic RGB-D depth frames: a pinhole depth camera over a table and an object.

There is no real depth frame among the test data, so frames are rendered: one ray per pixel
(the camera of :mod:`shapespace.core.perception.camera`, optical frame) against a table plane and
the object mesh, then the sensor effects of a Kinect-class camera are applied, each of which a
real pipeline must survive:

- depth-dependent noise, σ(z) = 1.2 mm + 1.9 mm · (z − 0.4 m)² (Kinect v2; Nguyen, Izadi and
  Lovell, 3DIMPVT 2012);
- *flying pixels* at depth edges: a pixel straddling foreground and background reports a depth
  in between;
- missing pixels: at grazing incidence (the sensor gets no return) and at random;
- quantisation to the depth unit of a 16-bit PNG (1 mm).

The true object mask (pixels whose ray first hits the object) comes with the frame, so
segmentation can be scored.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass

import numpy as np
from shapespace.core.errors import InvalidInputError
from shapespace.core.perception.camera import Intrinsics, make_intrinsics

KINECT = make_intrinsics(525.0, 525.0, 319.5, 239.5, 640, 480)  # 640x480, ~62° horizontal


@dataclass(frozen=True)
class SensorNoise:
    """Sensor effects (defaults: a Kinect v2-class camera). All lengths in metres."""

    sigma0: float = 0.0012  # σ at 0.4 m
    sigma2: float = 0.0019  # growth per (z − 0.4 m)²
    quantum: float = 0.001  # depth unit of the 16-bit output
    flying_fraction: float = 0.5  # share of depth-edge pixels that fly
    edge_jump: float = 0.02  # a neighbour this much further makes a depth edge
    missing_fraction: float = 0.005  # random dropouts
    grazing_deg: float = 80.0  # incidence beyond this returns nothing
    max_range: float = 4.5


NO_NOISE = SensorNoise(sigma0=0.0, sigma2=0.0, quantum=0.0, flying_fraction=0.0,
                       missing_fraction=0.0, grazing_deg=90.0)


@dataclass(frozen=True)
class DepthFrame:
    """A rendered frame: ``depth (H, W)`` metres (NaN invalid), the true ``object_mask
    (H, W)`` bool (rays that hit the object), ``flying (H, W)`` bool (pixels given a mixed
    depth), the camera and its pose (camera → world ``(4, 4)``)."""

    depth: np.ndarray
    object_mask: np.ndarray
    flying: np.ndarray
    intrinsics: Intrinsics
    camera_pose: np.ndarray


def table_mesh(size: float = 1.5, height: float = 0.0):
    """A square table top ``size`` metres wide at ``z = height`` (two triangles, facing up)."""
    import trimesh

    h = size / 2.0
    v = np.array([[-h, -h, height], [h, -h, height], [h, h, height], [-h, h, height]])
    return trimesh.Trimesh(v, np.array([[0, 1, 2], [0, 2, 3]]), process=False)


def pixel_rays(intrinsics: Intrinsics) -> np.ndarray:
    """Camera-frame ray directions ``(H*W, 3)`` with z = 1 (row-major over pixels)."""
    if not (intrinsics.width and intrinsics.height):
        raise InvalidInputError("rendering needs the image size in the intrinsics")
    u, v = np.meshgrid(np.arange(intrinsics.width, dtype=float),
                       np.arange(intrinsics.height, dtype=float))
    x = (u.ravel() - intrinsics.cx) / intrinsics.fx
    y = (v.ravel() - intrinsics.cy) / intrinsics.fy
    return np.stack([x, y, np.ones_like(x)], axis=1)


def render_depth(meshes, intrinsics: Intrinsics, camera_pose: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ideal depth ``(H, W)`` (NaN where no hit), the index of the mesh hit ``(H, W)`` (−1
    none) and the cosine of the incidence angle ``(H, W)``, for meshes in world coordinates.
    """
    import trimesh

    if not meshes:
        raise InvalidInputError("nothing to render")
    scene = trimesh.util.concatenate(list(meshes))
    owner = np.concatenate([np.full(len(m.faces), i) for i, m in enumerate(meshes)])
    T = np.asarray(camera_pose, dtype=float)
    d_cam = pixel_rays(intrinsics)
    d_world = d_cam @ T[:3, :3].T
    unit = d_world / np.linalg.norm(d_world, axis=1, keepdims=True)
    origins = np.broadcast_to(T[:3, 3], unit.shape)
    loc, ray_idx, tri = scene.ray.intersects_location(origins, unit, multiple_hits=False)
    n = intrinsics.width * intrinsics.height
    depth = np.full(n, np.nan)
    label = np.full(n, -1)
    cosine = np.zeros(n)
    if len(ray_idx):
        z = (np.asarray(loc) - T[:3, 3]) @ T[:3, 2]  # along the optical axis
        depth[ray_idx] = z
        label[ray_idx] = owner[tri]
        normals = np.asarray(scene.face_normals)[tri]
        cosine[ray_idx] = np.abs(np.einsum("ij,ij->i", normals, unit[ray_idx]))
    shape = (intrinsics.height, intrinsics.width)
    return depth.reshape(shape), label.reshape(shape), cosine.reshape(shape)


def _depth_edges(depth: np.ndarray, jump: float) -> tuple[np.ndarray, np.ndarray]:
    """Pixels next to a much deeper neighbour ``(H, W)`` bool, and that neighbour's depth."""
    far = np.full_like(depth, np.nan)
    filled = np.where(np.isfinite(depth), depth, np.inf)  # a miss is "infinitely far"
    with np.errstate(invalid="ignore"):  # inf - inf where both miss: not an edge
        return _edges(depth, filled, far, jump)


def _edges(depth: np.ndarray, filled: np.ndarray, far: np.ndarray, jump: float
           ) -> tuple[np.ndarray, np.ndarray]:
    for axis in (0, 1):
        for shift in (1, -1):
            nb = np.roll(filled, shift, axis=axis)
            deeper = (nb - filled > jump) & np.isfinite(depth)
            cand = np.where(np.isfinite(nb), nb, depth + 5 * jump)
            far = np.where(deeper & ~np.isfinite(far), cand, far)
    return np.isfinite(far), far


def apply_sensor_noise(depth: np.ndarray, cosine: np.ndarray, noise: SensorNoise,
                       rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The ideal ``depth (H, W)`` as a sensor reports it (NaN = no return), and the mask of
    flying pixels ``(H, W)``."""
    z = np.array(depth, dtype=float)
    valid = np.isfinite(z)
    if noise.grazing_deg < 90.0:
        valid &= cosine > math.cos(math.radians(noise.grazing_deg))
    valid &= z < noise.max_range
    fly = np.zeros(z.shape, bool)
    if noise.flying_fraction > 0:
        edge, far = _depth_edges(np.where(valid, z, np.nan), noise.edge_jump)
        fly = edge & (rng.random(z.shape) < noise.flying_fraction)
        mix = rng.random(z.shape)
        z = np.where(fly, z + mix * (far - z), z)
    sigma = noise.sigma0 + noise.sigma2 * (z - 0.4) ** 2
    z = z + rng.standard_normal(z.shape) * np.where(valid, sigma, 0.0)
    if noise.missing_fraction > 0:
        valid &= rng.random(z.shape) >= noise.missing_fraction
    if noise.quantum > 0:
        z = np.round(z / noise.quantum) * noise.quantum
    z[~valid | (z <= 0)] = np.nan
    return z, fly & valid


def place_on_table(mesh, rotation: np.ndarray | None = None, xy=(0.0, 0.0)):
    """A copy of ``mesh`` rotated by ``rotation (3, 3)`` about its centroid and set down with
    its lowest point on the table (z = 0) at ``xy``; returns (mesh, object-to-world (4, 4))."""
    R = np.eye(3) if rotation is None else np.asarray(rotation, dtype=float)
    c = np.asarray(mesh.centroid, dtype=float)
    v = (np.asarray(mesh.vertices) - c) @ R.T
    t = np.array([xy[0], xy[1], -v[:, 2].min()]) - R @ c
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    placed = mesh.copy()
    placed.apply_transform(T)
    return placed, T


def render_frame(object_mesh, camera_pose: np.ndarray, intrinsics: Intrinsics = KINECT,
                 noise: SensorNoise = SensorNoise(), rng: np.random.Generator | None = None,
                 table: bool = True) -> DepthFrame:
    """A noisy frame of ``object_mesh`` (world coordinates) on a table at z = 0."""
    rng = np.random.default_rng(0) if rng is None else rng
    meshes = [object_mesh] + ([table_mesh()] if table else [])
    ideal, label, cosine = render_depth(meshes, intrinsics, camera_pose)
    depth, flying = apply_sensor_noise(ideal, cosine, noise, rng)
    return DepthFrame(depth.astype(np.float64), label == 0, flying & np.isfinite(depth),
                      intrinsics,
                      np.asarray(camera_pose, dtype=float))


def depth_png(depth: np.ndarray, scale: float = 0.001) -> bytes:
    """A 16-bit PNG of ``depth (H, W)`` metres in units of ``scale`` (0 = invalid)."""
    from PIL import Image

    units = np.where(np.isfinite(depth), np.round(depth / scale), 0)
    if units.max(initial=0) > 65535:
        raise InvalidInputError("depth beyond the 16-bit range for this scale")
    buf = io.BytesIO()
    Image.fromarray(units.astype(np.uint16)).save(buf, format="PNG")
    return buf.getvalue()


def mask_png(mask: np.ndarray) -> bytes:
    """An 8-bit PNG of a mask ``(H, W)`` (255 = object)."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.where(mask, 255, 0).astype(np.uint8)).save(buf, format="PNG")
    return buf.getvalue()

"""Synthetic RGB-D depth frames: a pinhole depth camera over a table and objects.

Frames are rendered: one ray per pixel (the camera of
:mod:`shapespace.core.perception.camera`, optical frame) against a table and the object meshes,
then the effects of a sensor are applied, each of which a real pipeline must survive. Two
sensors: a Kinect-class time-of-flight camera (:class:`SensorNoise`, below) and an active
stereo camera of the RealSense D4xx class (:class:`StereoNoise`, :func:`render_stereo_frame`,
its effects and their sources in its docstring).

Kinect-class effects:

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
    labels: np.ndarray | None = None  # (H, W) int: index of the object hit, -1 none/table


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


# ----------------------------------------------------------------------------- stereo

# A RealSense D415-class camera at 640x480: the intrinsics of the real RealSense frames in
# ../shared/data/real (fx 616 px), the D415's 55 mm baseline (Intel RealSense D400 Series
# Product Family Datasheet, doc. 337029, table "Depth module": D415 baseline 55 mm, D435 50 mm).
STEREO_D415 = make_intrinsics(616.4, 616.2, 310.3, 236.6, 640, 480)


@dataclass(frozen=True)
class Surface:
    """How an object's surface looks to a stereo camera: ``dark`` the fraction of its pixels
    lost in blobs (dark or untextured paint the projector pattern does not reach: no match);
    ``glossy`` whether near-normal incidence saturates (a specular highlight: no match)."""

    dark: float = 0.0
    glossy: bool = False


@dataclass(frozen=True)
class StereoNoise:
    """An active-stereo depth camera (defaults: RealSense D415 at 640x480). Lengths in metres.

    - *depth from disparity*: ``z = f b / d``; a disparity error of ``sigma_d`` pixels (RMS)
      gives ``σ_z = z² σ_d / (f b)`` — the depth-RMS formula of Intel's datasheet (doc.
      337029, "Depth RMS error = distance² × subpixel / (focal length × baseline)") and of
      Grunnet-Jepsen et al., "Tuning depth cameras for best performance" (Intel white paper,
      2019), who give subpixel RMS 0.05–0.1 px on good texture; Ahn et al., "Analysis and
      noise modeling of the Intel RealSense D435 for mobile robots" (URAI 2019) and
      Halmetschlager-Funek et al., "An empirical evaluation of ten depth cameras" (IEEE RAM
      2019) measure the quadratic growth, with ~1–2 mm at 0.5 m and a few mm at 1 m;
      ``sigma_d = 0.1`` sits in that range;
    - *spatially correlated noise*: block matching over a window makes neighbours' errors
      alike; ``correlated_share`` of the disparity variance is white noise blurred over
      ``correlation_px`` pixels (a bumpy, not a grainy, surface);
    - *occlusion shadow*: the second imager sits ``baseline`` to the right (+x); background
      the right imager cannot see (left of every foreground object) and the image's left
      band whose match would fall outside the right image have no depth (the datasheet's
      "invalid depth band");
    - *edge fattening*: a matching window straddling a depth step reports the nearer depth:
      background pixels up to ``window_px`` from a foreground edge take it
      (``fattening_fraction`` of them); *flying pixels*: ``flying_fraction`` of the other
      edge pixels report a depth between the two;
    - *holes* on dark or glossy surfaces (see :class:`Surface`), at grazing incidence
      (beyond ``grazing_deg``) and at random (``missing_fraction``);
    - a slightly *wavy table* (``table_wave`` amplitude, ``table_wavelength``): real table
      tops and the sensor's own low-frequency depth bias are not a perfect plane (Intel's
      white paper names a plane-fit RMS of ~0.1–0.3 % of the distance as typical);
    - quantisation to the 1 mm depth unit of the 16-bit output; range ``min_range`` (the
      D415's MinZ at this resolution, ~0.16 m) to ``max_range``.
    """

    baseline: float = 0.055
    sigma_d: float = 0.1
    correlated_share: float = 0.6
    correlation_px: float = 2.0
    window_px: int = 3
    fattening_fraction: float = 0.6
    flying_fraction: float = 0.3
    edge_jump: float = 0.015
    grazing_deg: float = 80.0
    specular_cos: float = 0.99
    missing_fraction: float = 0.002
    table_wave: float = 0.0015
    table_wavelength: float = 0.25
    quantum: float = 0.001
    min_range: float = 0.16
    max_range: float = 3.0


STEREO_NO_NOISE = StereoNoise(sigma_d=0.0, window_px=0, fattening_fraction=0.0,
                              flying_fraction=0.0, grazing_deg=90.0, specular_cos=2.0,
                              missing_fraction=0.0, table_wave=0.0, quantum=0.0)


def stereo_sigma(z: np.ndarray | float, focal_px: float, noise: StereoNoise = StereoNoise()
                 ) -> np.ndarray:
    """Depth RMS ``σ_z = z² σ_d / (f b)`` (metres) at depth ``z`` (metres, any shape)."""
    return np.asarray(z, dtype=float) ** 2 * noise.sigma_d / (focal_px * noise.baseline)


def wavy_table_mesh(size: float = 1.5, amplitude: float = 0.0015, wavelength: float = 0.25,
                    rng: np.random.Generator | None = None, cells: int = 96):
    """A table top at z ≈ 0, ``size`` metres wide, its height a sum of two sinusoids of
    ``amplitude`` metres (RMS) and ``wavelength`` metres with random phase and direction."""
    import trimesh

    rng = np.random.default_rng(0) if rng is None else rng
    s = np.linspace(-size / 2.0, size / 2.0, cells + 1)
    x, y = np.meshgrid(s, s)
    z = np.zeros_like(x)
    for _ in range(2):
        a = rng.uniform(0, np.pi)
        k = 2 * np.pi / wavelength * rng.uniform(0.7, 1.3)
        z += amplitude * np.sin(k * (np.cos(a) * x + np.sin(a) * y) + rng.uniform(0, 2 * np.pi))
    v = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    i = np.arange(cells)[:, None] * (cells + 1) + np.arange(cells)[None, :]
    i = i.ravel()
    faces = np.concatenate([np.stack([i, i + 1, i + cells + 2], 1),
                            np.stack([i, i + cells + 2, i + cells + 1], 1)])
    return trimesh.Trimesh(v, faces, process=False)


def _stereo_shadow(z: np.ndarray, focal: float, baseline: float) -> np.ndarray:
    """``(H, W)`` bool: pixels the right imager (``baseline`` to +x) cannot see, or whose match
    falls outside its image. ``z`` NaN where nothing was hit (no constraint)."""
    h, w = z.shape
    u = np.broadcast_to(np.arange(w, dtype=float), (h, w))
    with np.errstate(invalid="ignore", divide="ignore"):
        ur = np.where(np.isfinite(z), u - focal * baseline / z, np.inf)
    # the nearest match position to the right of each pixel (nearer points shift further left)
    right_min = np.minimum.accumulate(ur[:, ::-1], axis=1)[:, ::-1]
    nxt = np.full_like(ur, np.inf)
    nxt[:, :-1] = right_min[:, 1:]
    return np.isfinite(z) & ((ur > nxt + 0.5) | (ur < 0))


def _correlated(shape: tuple[int, int], length: float, rng: np.random.Generator) -> np.ndarray:
    """Unit-variance Gaussian noise ``shape`` blurred over ``length`` pixels."""
    from scipy import ndimage

    field = ndimage.gaussian_filter(rng.standard_normal(shape), length)
    return field / max(float(field.std()), 1e-12)


def apply_stereo_noise(depth: np.ndarray, labels: np.ndarray, cosine: np.ndarray,
                       intrinsics: Intrinsics, noise: StereoNoise, rng: np.random.Generator,
                       surfaces: tuple[Surface, ...] = ()) -> tuple[np.ndarray, np.ndarray]:
    """The ideal ``depth (H, W)`` as a stereo camera reports it (NaN = no depth) and the mask
    ``(H, W)`` of pixels given a wrong depth at an edge (fattened or flying). ``labels`` the
    object hit per pixel (``surfaces[k]`` describes object ``k``; others are matte)."""
    from scipy import ndimage

    z = np.array(depth, dtype=float)
    f = float(intrinsics.fx)
    valid = np.isfinite(z) & (z >= noise.min_range) & (z <= noise.max_range)
    if noise.grazing_deg < 90.0:
        valid &= cosine > math.cos(math.radians(noise.grazing_deg))
    zv = np.where(valid, z, np.nan)
    valid &= ~_stereo_shadow(zv, f, noise.baseline)
    edge_px = np.zeros(z.shape, bool)
    if noise.window_px > 0 and noise.fattening_fraction > 0:
        filled = np.where(valid, z, np.inf)
        reach = rng.integers(1, noise.window_px + 1, z.shape)
        take = rng.random(z.shape) < noise.fattening_fraction
        for k in range(1, noise.window_px + 1):
            near = ndimage.minimum_filter(filled, size=2 * k + 1, mode="nearest")
            fat = valid & take & (reach == k) & (z - near > noise.edge_jump) & np.isfinite(near)
            z = np.where(fat, near, z)
            edge_px |= fat
    if noise.flying_fraction > 0:
        edge, far = _depth_edges(np.where(valid & ~edge_px, z, np.nan), noise.edge_jump)
        fly = edge & (rng.random(z.shape) < noise.flying_fraction)
        z = np.where(fly, z + rng.random(z.shape) * (far - z), z)
        edge_px |= fly
    if noise.sigma_d > 0:
        c = noise.correlated_share
        n = math.sqrt(c) * _correlated(z.shape, noise.correlation_px, rng) + \
            math.sqrt(1.0 - c) * rng.standard_normal(z.shape)
        with np.errstate(invalid="ignore", divide="ignore"):
            disparity = f * noise.baseline / z + noise.sigma_d * n
            z = np.where(disparity > 0, f * noise.baseline / disparity, np.nan)
    for k, surf in enumerate(surfaces):
        own = labels == k
        if surf.dark > 0 and own.any():
            blobs = _correlated(z.shape, 4.0, rng)
            valid &= ~(own & (blobs < np.quantile(blobs[own], min(surf.dark, 1.0))))
        if surf.glossy:
            valid &= ~ndimage.binary_dilation(own & (cosine > noise.specular_cos))
    if noise.missing_fraction > 0:
        valid &= rng.random(z.shape) >= noise.missing_fraction
    if noise.quantum > 0:
        z = np.round(z / noise.quantum) * noise.quantum
    valid &= np.isfinite(z) & (z > 0)
    z[~valid] = np.nan
    return z, edge_px & valid


def render_stereo_frame(objects, camera_pose: np.ndarray,
                        intrinsics: Intrinsics = STEREO_D415,
                        noise: StereoNoise = StereoNoise(),
                        rng: np.random.Generator | None = None,
                        surfaces: tuple[Surface, ...] = (), table: bool = True) -> DepthFrame:
    """A stereo frame of ``objects`` (meshes in world coordinates, the first the target) on a
    (wavy) table at z ≈ 0; ``labels`` tells which object each pixel saw (−1: table/none)."""
    rng = np.random.default_rng(0) if rng is None else rng
    meshes = list(objects)
    if table:
        meshes.append(wavy_table_mesh(amplitude=noise.table_wave,
                                      wavelength=noise.table_wavelength, rng=rng))
    ideal, label, cosine = render_depth(meshes, intrinsics, camera_pose)
    label = np.where(label < len(objects), label, -1)
    depth, wrong = apply_stereo_noise(ideal, label, cosine, intrinsics, noise, rng, surfaces)
    return DepthFrame(depth, label == 0, wrong, intrinsics, np.asarray(camera_pose, float),
                      label)

"""Depth cameras: intrinsics, depth images, back-projection and camera poses.

Conventions (those of OpenCV and ROS's optical frames): the camera frame has x to the right
of the image, y down and z along the optical axis, so a pixel ``(u, v)`` with depth ``z``
(metres, along z, not along the ray) lies at ``((u - cx) z / fx, (v - cy) z / fy, z)``.
Pixel centres sit at integer coordinates. A *camera pose* is the 4×4 transform from the
camera frame to the robot's base frame (``p_base = R p_cam + t``); quaternions are
``[w, x, y, z]`` as everywhere in shapespace.

Depth images: 16-bit PNG with a depth scale (default 1 mm per unit), or float32 ``.npy`` /
TIFF in metres. Zeros and NaN are invalid pixels. Intrinsics: ``fx fy cx cy``, a 3×3 ``K``,
or a CameraInfo-style JSON/YAML (ROS 1 ``K``/``height``/``width``, ROS 2 ``k``, or the
``camera_calibration_parsers`` YAML with ``camera_matrix: {rows, cols, data}``).
"""

from __future__ import annotations

import io
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from shapespace.core.errors import InvalidInputError, UnsupportedFormatError
from shapespace.core.transforms import normalize_quaternion, quaternion_to_matrix

MAX_PIXELS = 4096 * 4096  # far beyond any depth camera; bounds memory before decoding
MAX_DEPTH_M = 100.0  # metres; a larger valid depth is a unit mistake, not a scene
DEPTH_FORMATS = ("png", "npy", "tiff")


@dataclass(frozen=True)
class Intrinsics:
    """A pinhole camera: focal lengths and principal point in pixels, image size.

    ``width``/``height`` may be 0 when unknown (a bare ``fx fy cx cy``); they are then taken
    from the depth image.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int = 0
    height: int = 0

    @property
    def matrix(self) -> np.ndarray:
        """The 3×3 camera matrix ``K``."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def with_size(self, width: int, height: int) -> Intrinsics:
        """The same camera with its image size filled in (checked when already known)."""
        if self.width and self.height and (self.width, self.height) != (width, height):
            raise InvalidInputError(
                f"the intrinsics are for a {self.width}x{self.height} image but the depth "
                f"image is {width}x{height}"
            )
        return Intrinsics(self.fx, self.fy, self.cx, self.cy, int(width), int(height))


def _finite(value: Any, where: str) -> float:
    try:
        f = float(value)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{where} must be a number") from exc
    if not math.isfinite(f):
        raise InvalidInputError(f"{where} must be finite")
    return f


def make_intrinsics(fx: Any, fy: Any, cx: Any, cy: Any, width: Any = 0,
                    height: Any = 0) -> Intrinsics:
    """Validated :class:`Intrinsics` (positive focal lengths, image size ≥ 0)."""
    fx, fy, cx, cy = (_finite(v, n) for v, n in ((fx, "fx"), (fy, "fy"), (cx, "cx"), (cy, "cy")))
    if fx <= 0 or fy <= 0:
        raise InvalidInputError("fx and fy must be positive (pixels)")
    try:
        w, h = int(width), int(height)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError("width and height must be integers") from exc
    if w < 0 or h < 0 or w * h > MAX_PIXELS:
        raise InvalidInputError(f"image size {w}x{h} is out of range")
    return Intrinsics(fx, fy, cx, cy, w, h)


def intrinsics_from_matrix(K: Any, width: int = 0, height: int = 0) -> Intrinsics:
    """Intrinsics from a 3×3 ``K`` (nested or flat row-major; zero skew required)."""
    try:
        k = np.asarray(K, dtype=float).reshape(3, 3)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError("K must be 3x3 numbers (9 values, row-major)") from exc
    if not np.all(np.isfinite(k)):
        raise InvalidInputError("K must be finite")
    if abs(k[0, 1]) > 1e-9 * max(abs(k[0, 0]), 1.0) or not np.allclose(k[2], [0, 0, 1]):
        raise InvalidInputError("K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew)")
    if k[1, 0] != 0 or k[2, 0] != 0:
        raise InvalidInputError("K must be upper triangular")
    return make_intrinsics(k[0, 0], k[1, 1], k[0, 2], k[1, 2], width, height)


def intrinsics_from_dict(obj: Any) -> Intrinsics:
    """Intrinsics from a parsed JSON/YAML object in any of the accepted layouts."""
    if isinstance(obj, list | tuple):
        if len(obj) == 4:
            return make_intrinsics(*obj)
        return intrinsics_from_matrix(obj)
    if not isinstance(obj, Mapping):
        raise InvalidInputError("intrinsics must be an object, [fx, fy, cx, cy] or a 3x3 K")
    width = obj.get("width", obj.get("image_width", 0))
    height = obj.get("height", obj.get("image_height", 0))
    if all(k in obj for k in ("fx", "fy", "cx", "cy")):
        return make_intrinsics(obj["fx"], obj["fy"], obj["cx"], obj["cy"], width, height)
    for key in ("K", "k"):  # ROS 1 / ROS 2 CameraInfo
        if key in obj:
            return intrinsics_from_matrix(obj[key], width, height)
    cm = obj.get("camera_matrix")  # camera_calibration_parsers YAML
    if isinstance(cm, Mapping) and "data" in cm:
        return intrinsics_from_matrix(cm["data"], width, height)
    raise InvalidInputError(
        "intrinsics need fx, fy, cx, cy, or K (3x3), or a CameraInfo with K/k, "
        "or camera_matrix.data"
    )


def parse_intrinsics(data: bytes | str, filename: str | None = None) -> Intrinsics:
    """Intrinsics from JSON or YAML text, or the plain text ``fx fy cx cy [width height]``."""
    text = data.decode("utf-8", errors="strict") if isinstance(data, bytes) else data
    if len(text) > 1 << 20:
        raise InvalidInputError("intrinsics file over 1 MiB")
    stripped = text.strip()
    if not stripped:
        raise InvalidInputError("intrinsics are empty")
    plain = stripped.replace(",", " ").split()
    try:
        values = [float(v) for v in plain]
    except ValueError:
        values = []
    if values and len(values) in (4, 6):
        return make_intrinsics(*values)
    obj: Any
    try:
        obj = json.loads(stripped)
    except ValueError:
        try:
            import yaml

            obj = yaml.safe_load(stripped)
        except Exception as exc:  # yaml raises many error types; all mean "not readable"
            raise InvalidInputError(
                f"intrinsics{f' in {filename}' if filename else ''} are neither JSON nor "
                "YAML nor 'fx fy cx cy'"
            ) from exc
    return intrinsics_from_dict(obj)


def _sniff_depth(data: bytes, filename: str | None) -> str:
    if data.startswith(b"\x89PNG\r\n\x1a\n"):
        return "png"
    if data.startswith(b"\x93NUMPY"):
        return "npy"
    if data[:4] in (b"II*\x00", b"MM\x00*"):
        return "tiff"
    ext = (filename or "").rsplit(".", 1)[-1].lower() if filename and "." in filename else ""
    raise UnsupportedFormatError(
        f"depth image{f' {filename}' if filename else ''} is not PNG, NPY or TIFF"
        + (f" (extension .{ext})" if ext else "")
    )


def _image_array(data: bytes, what: str, palette: bool = False) -> np.ndarray:
    """A single-channel image ``(H, W)`` from PNG/TIFF bytes, size checked before decoding;
    ``palette``: a palette image's indices (a label image saved with a colour map)."""
    from PIL import Image

    try:
        img = Image.open(io.BytesIO(data))
        w, h = img.size
        if w * h > MAX_PIXELS or w < 1 or h < 1:
            raise InvalidInputError(f"{what} of {w}x{h} pixels is out of range")
        img.load()
    except InvalidInputError:
        raise
    except Exception as exc:  # PIL raises many types for corrupt files
        raise InvalidInputError(f"{what} could not be decoded: {exc}") from exc
    if palette and img.mode == "P":
        return np.asarray(img)
    if img.mode in ("RGB", "RGBA", "P", "LA"):
        raise InvalidInputError(f"{what} must have one channel, not {img.mode}")
    return np.asarray(img)


def _npy_array(data: bytes, what: str) -> np.ndarray:
    try:
        arr = np.load(io.BytesIO(data), allow_pickle=False)
    except Exception as exc:  # ValueError for pickles, others for corrupt headers
        raise InvalidInputError(f"{what} is not a readable .npy array: {exc}") from exc
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[:, :, 0]
    if arr.ndim != 2 or arr.size == 0 or arr.size > MAX_PIXELS:
        raise InvalidInputError(f"{what} must be a non-empty 2-D array, got shape {arr.shape}")
    if arr.dtype.kind not in "fiu":
        raise InvalidInputError(f"{what} must be numeric, got {arr.dtype}")
    return arr


def read_depth(data: bytes, filename: str | None = None, depth_scale: float = 0.001) -> np.ndarray:
    """A depth image in metres ``(H, W)`` float64, NaN where invalid.

    Integer images (16-bit PNG/TIFF, integer ``.npy``) are multiplied by ``depth_scale``
    (metres per unit; 0.001 for the usual millimetre PNG); float images are metres.
    """
    scale = _finite(depth_scale, "depth_scale")
    if scale <= 0:
        raise InvalidInputError("depth_scale must be positive (metres per unit)")
    if not data:
        raise InvalidInputError("depth image is empty")
    fmt = _sniff_depth(data, filename)
    what = "depth image"
    arr = _npy_array(data, what) if fmt == "npy" else _image_array(data, what)
    if arr.dtype.kind in "iu":
        if arr.dtype.itemsize == 1:
            raise InvalidInputError("an 8-bit image is not a depth image (use 16-bit PNG)")
        depth = arr.astype(np.float64) * scale
    else:
        depth = arr.astype(np.float64)
    depth[~np.isfinite(depth) | (depth <= 0)] = np.nan
    valid = np.isfinite(depth)
    if not valid.any():
        raise InvalidInputError("depth image has no valid pixel (all zero or NaN)")
    if float(np.nanmax(depth)) > MAX_DEPTH_M:
        raise InvalidInputError(
            f"depth up to {np.nanmax(depth):.4g} m: is the depth scale right? (integer "
            "images are multiplied by depth_scale, float images must be metres)"
        )
    return depth


def read_mask(data: bytes, filename: str | None = None, label: int | None = None
              ) -> np.ndarray:
    """An object mask ``(H, W)`` bool from PNG/NPY/TIFF: non-zero = object; with ``label``
    the image is an instance segmenter's label image (integer ids, 0 = background) and the
    object is the pixels of that id (:func:`label_pixels`)."""
    if not data:
        raise InvalidInputError("mask is empty")
    fmt = _sniff_depth(data, filename)
    arr = np.asarray(_npy_array(data, "mask") if fmt == "npy"
                     else _image_array(data, "mask", palette=label is not None))
    mask = label_pixels(arr, label, any_id=True, name="mask label")
    if not mask.any():
        raise InvalidInputError("mask selects no pixel")
    return mask


def label_pixels(labels: np.ndarray, label: int | None = None, *,
                 bbox: tuple[int, int, int, int] | None = None,
                 seed_pixel: tuple[int, int] | None = None, any_id: bool = False,
                 name: str = "mask_label") -> np.ndarray:
    """The object's pixels ``(H, W)`` bool of a mask or an instance segmenter's label image
    ``labels (H, W)`` (bool: the mask itself; integer ids, 0 = background).

    The object is the pixels of ``label`` (a positive id that must be there; on a bool mask
    only 1, its pixels), else every non-zero pixel when ``any_id`` or the image holds one
    id, else the id under ``seed_pixel`` ``(u, v)``, else the id filling most of ``bbox``
    ``(u0, v0, u1, v1)``; else the choice is unclear: :class:`InvalidInputError`, as for
    a non-integer label image. ``name`` is how the messages call ``label``.
    """
    arr = np.asarray(labels)
    if arr.dtype == bool:
        if label is not None and label != 1:
            raise InvalidInputError(f"{name} needs a label image, the mask is boolean")
        return arr
    if arr.dtype.kind not in "iuf":
        raise InvalidInputError(f"mask must be boolean or integer labels, got {arr.dtype}")
    if label is not None:
        if isinstance(label, bool) or not isinstance(label, (int, np.integer)) or label <= 0:
            raise InvalidInputError(f"{name} must be a positive integer id (0 is background)")
        if arr.dtype.kind == "f" and not np.all(np.isfinite(arr) & (arr == np.round(arr))):
            raise InvalidInputError("a label image must hold integer ids")
        mask = arr == int(label)
        if not mask.any():
            ids = np.unique(arr[arr != 0])[:20]
            raise InvalidInputError(f"{name} {int(label)} is not in the label image (ids "
                                    f"{', '.join(str(int(i)) for i in ids) or 'none'})")
        return mask
    nonzero = arr != 0
    if any_id:
        return nonzero
    ids = np.unique(arr[nonzero])
    if len(ids) <= 1:
        return nonzero
    h, w = arr.shape[:2]
    if seed_pixel is not None:
        u, v = (int(x) for x in seed_pixel)
        if 0 <= v < h and 0 <= u < w and arr[v, u] != 0:
            return arr == arr[v, u]
    if bbox is not None:
        u0, v0, u1, v1 = (int(x) for x in bbox)
        inside = arr[max(v0, 0):v1, max(u0, 0):u1]
        inside = inside[inside != 0]
        if inside.size:
            vals, counts = np.unique(inside, return_counts=True)
            return arr == vals[int(np.argmax(counts))]
    raise InvalidInputError(f"the mask is a label image with {len(ids)} objects: give "
                            f"{name}, a seed pixel or a box to say which")


MAX_RGB_BYTES = 64 * 1024 * 1024  # a 4096 x 4096 RGB PNG stays well under this


def read_rgb(data: bytes, filename: str | None = None) -> np.ndarray:
    """A colour image ``(H, W, 3)`` uint8 from PNG/JPEG/TIFF (or an ``(H, W, 3)`` uint8
    ``.npy``), size checked before decoding (at most ``MAX_PIXELS``); grey or alpha images
    are converted to RGB."""
    from PIL import Image

    if not data:
        raise InvalidInputError("rgb image is empty")
    if len(data) > MAX_RGB_BYTES:
        raise InvalidInputError(f"rgb image of {len(data)} bytes is over the "
                                f"{MAX_RGB_BYTES} byte limit")
    if data.startswith(b"\x93NUMPY"):
        try:
            arr = np.load(io.BytesIO(data), allow_pickle=False)
        except Exception as exc:
            raise InvalidInputError(f"rgb is not a readable .npy array: {exc}") from exc
        if arr.ndim != 3 or arr.shape[2] != 3 or arr.dtype != np.uint8 or \
                arr.shape[0] * arr.shape[1] > MAX_PIXELS:
            raise InvalidInputError(f"rgb .npy must be (H, W, 3) uint8, got {arr.shape} "
                                    f"{arr.dtype}")
        return arr
    try:
        img = Image.open(io.BytesIO(data))
        w, h = img.size
        if w * h > MAX_PIXELS or w < 1 or h < 1:
            raise InvalidInputError(f"rgb image of {w}x{h} pixels is out of range")
        if img.format not in ("PNG", "JPEG", "TIFF", "BMP"):
            raise UnsupportedFormatError(
                f"rgb image{f' {filename}' if filename else ''} is {img.format}, not PNG, "
                "JPEG or TIFF")
        img = img.convert("RGB")
    except (InvalidInputError, UnsupportedFormatError):
        raise
    except Exception as exc:  # PIL raises many types for corrupt or unknown files
        raise UnsupportedFormatError(f"rgb image could not be decoded: {exc}") from exc
    return np.asarray(img, dtype=np.uint8)


def back_project(
    depth: np.ndarray, intrinsics: Intrinsics, mask: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points ``(N, 3)`` and their pixels ``(N, 2)`` (u, v) of valid depths.

    ``depth`` ``(H, W)`` metres along z (NaN/≤0 invalid); ``mask`` ``(H, W)`` bool keeps
    only the selected pixels.
    """
    depth = np.asarray(depth, dtype=float)
    if depth.ndim != 2:
        raise InvalidInputError(f"depth must be (H, W), got shape {depth.shape}")
    h, w = depth.shape
    intrinsics = intrinsics.with_size(w, h)
    valid = np.isfinite(depth) & (depth > 0)
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != depth.shape:
            raise InvalidInputError(f"mask is {mask.shape[::-1]} pixels, depth {depth.shape[::-1]}")
        valid &= mask
    v, u = np.nonzero(valid)
    z = depth[v, u]
    x = (u - intrinsics.cx) * z / intrinsics.fx
    y = (v - intrinsics.cy) * z / intrinsics.fy
    return np.stack([x, y, z], axis=1), np.stack([u, v], axis=1)


def project(points: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """Pixel coordinates ``(N, 2)`` (u, v, float) of camera-frame points ``(N, 3)``, z > 0."""
    p = np.asarray(points, dtype=float).reshape(-1, 3)
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = intrinsics.fx * p[:, 0] / z + intrinsics.cx
        v = intrinsics.fy * p[:, 1] / z + intrinsics.cy
    return np.stack([u, v], axis=1)


def parse_camera_pose(obj: Any) -> np.ndarray:
    """The camera-to-base transform ``(4, 4)`` from a 4×4 (nested or flat) or an object
    ``{"position": [x, y, z], "quaternion": [w, x, y, z]}`` (``orientation`` also accepted).
    """
    if isinstance(obj, Mapping):
        if "matrix" in obj:
            return parse_camera_pose(obj["matrix"])
        pos = obj.get("position", obj.get("translation"))
        quat = obj.get("quaternion", obj.get("orientation", obj.get("rotation")))
        if pos is None or quat is None:
            raise InvalidInputError(
                "camera pose needs position and quaternion [w, x, y, z], or a 4x4 matrix"
            )
        if isinstance(quat, Mapping):  # ROS geometry_msgs style {x, y, z, w}
            try:
                quat = [quat["w"], quat["x"], quat["y"], quat["z"]]
            except KeyError as exc:
                raise InvalidInputError("orientation needs w, x, y, z") from exc
        if isinstance(pos, Mapping):
            try:
                pos = [pos["x"], pos["y"], pos["z"]]
            except KeyError as exc:
                raise InvalidInputError("position needs x, y, z") from exc
        try:
            t = np.asarray(pos, dtype=float).reshape(3)
            q = np.asarray(quat, dtype=float).reshape(4)
        except (TypeError, ValueError) as exc:
            raise InvalidInputError("position must be 3 numbers, quaternion 4 (w, x, y, z)") \
                from exc
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(q))):
            raise InvalidInputError("camera pose must be finite")
        T = np.eye(4)
        T[:3, :3] = quaternion_to_matrix(normalize_quaternion(q))
        T[:3, 3] = t
        return T
    try:
        T = np.asarray(obj, dtype=float).reshape(4, 4)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError("camera pose must be a 4x4 matrix or position + quaternion") \
            from exc
    if not np.all(np.isfinite(T)):
        raise InvalidInputError("camera pose must be finite")
    if not np.allclose(T[3], [0, 0, 0, 1]):
        raise InvalidInputError("camera pose's last row must be [0, 0, 0, 1]")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise InvalidInputError("camera pose's rotation must be orthonormal with det +1")
    return T


def to_frame(points: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """Points ``(N, 3)`` moved by a 4×4 rigid ``transform``."""
    T = np.asarray(transform, dtype=float)
    return np.asarray(points, dtype=float) @ T[:3, :3].T + T[:3, 3]


def up_in_camera(camera_pose: np.ndarray, up_base: Any = (0.0, 0.0, 1.0)) -> np.ndarray:
    """The base frame's up direction ``(3,)`` expressed in the camera frame (unit)."""
    up = np.asarray(up_base, dtype=float).reshape(3)
    n = np.linalg.norm(up)
    if not np.isfinite(n) or n < 1e-12:
        raise InvalidInputError("up must be a finite non-zero vector")
    return np.asarray(camera_pose, dtype=float)[:3, :3].T @ (up / n)


def look_at(eye: Any, target: Any, up: Any = (0.0, 0.0, 1.0)) -> np.ndarray:
    """The camera-to-world pose ``(4, 4)`` of an optical-frame camera at ``eye`` looking at
    ``target`` with the image's "up" (−y) as close to ``up`` as possible."""
    eye = np.asarray(eye, dtype=float).reshape(3)
    z = np.asarray(target, dtype=float).reshape(3) - eye
    nz = np.linalg.norm(z)
    if nz < 1e-12:
        raise InvalidInputError("eye and target coincide")
    z /= nz
    upv = np.asarray(up, dtype=float).reshape(3)
    if abs(float(np.dot(upv, z))) > 0.999 * np.linalg.norm(upv):  # looking along up
        upv = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(z, upv)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = eye
    return T

"""The Complete tab's depth frame: a depth image with its intrinsics (and optionally a mask,
the camera's pose and a colour image) uploaded, shown as an image in the panel with the mask
tinted red, the camera drawn as a small frustum, and completed through
``Service.complete_depth``.

The scene stands with the table down: with a camera pose it is shown in the robot's base
frame; without one, turned so that the support plane's up (the answer's ``up``) is +z (before
the fit: the image's up). ``display_pose`` is that camera → displayed transform. The frame's
picture on the frustum is off by default ("Picture on the camera"), so it never hides the
object; the colour image, when given, is shown in the panel (display only).

The viewer decodes the frame only to draw it (``core.perception.camera.read_depth``,
``back_project``: the preview and the blue points); the fit decodes the staged files itself in a
worker.

A flagged fit with a camera pose answers a ``next_view``: the camera pose that would best
settle it, drawn as a green frustum where it stands relative to the current camera.

Pure parts: ``depth_preview`` (the image), ``frustum_fov`` (the frustum's shape),
``mask_from_json`` (the service's mask back to pixels), ``next_view_in_camera`` (the proposed
camera relative to the current one), ``display_pose`` (camera → displayed frame),
``transform_points``.
"""

from __future__ import annotations

import base64
import io
import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import viser
from shapespace.core.errors import InvalidInputError, ShapespaceError
from shapespace.core.perception.camera import read_rgb  # the one reader: REST and CLI use it too

MASK_TINT = np.array([230.0, 30.0, 30.0])
MASK_ALPHA = 0.55  # how strongly mask pixels turn red
INVALID = (30, 40, 70)  # pixels without depth
MAX_PREVIEW_WIDTH = 640  # the panel image is shrunk to this width (display only)
FRUSTUM_SCALE = 0.05  # m: the camera drawn small beside a table-top object


def transform_points(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``points (N, 3)`` through the 4×4 rigid ``pose`` (``core.transforms.apply_rigid``)."""
    from shapespace.core.transforms import apply_rigid

    T = np.asarray(pose, dtype=float)
    return apply_rigid(points, T[:3, :3], T[:3, 3])


def display_pose(camera_pose: Any = None, up: Any = None) -> np.ndarray:
    """The camera → displayed transform ``(4, 4)`` of a depth frame: its ``camera_pose``
    (camera → base) when given; else a rotation that turns ``up (3,)`` (camera frame: the
    support plane's normal) to +z with the camera looking along +y; else the image's up
    (−y) as up."""
    if camera_pose is not None:
        return np.asarray(camera_pose, dtype=float).reshape(4, 4)
    z = np.array([0.0, -1.0, 0.0]) if up is None else np.asarray(up, dtype=float)
    z = z / np.linalg.norm(z)
    y = np.array([0.0, 0.0, 1.0]) - z[2] * z  # the optical axis, made horizontal
    if np.linalg.norm(y) < 1e-6:  # looking straight down
        y = np.array([0.0, -1.0, 0.0]) - z[1] * z
    y = y / np.linalg.norm(y)
    out = np.eye(4)
    out[:3, :3] = np.stack([np.cross(y, z), y, z])  # rows: displayed axes in the camera frame
    return out


def depth_preview(depth: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """An RGB image ``(H, W, 3)`` uint8 of ``depth (H, W)`` metres: near bright, far dark
    (2nd-98th percentile of the valid depths), invalid pixels dark blue, ``mask (H, W)``
    pixels tinted red."""
    d = np.asarray(depth, dtype=float)
    valid = np.isfinite(d) & (d > 0)
    out = np.empty(d.shape + (3,), dtype=float)
    out[:] = INVALID
    if valid.any():
        lo, hi = np.percentile(d[valid], [2.0, 98.0])
        g = 1.0 - np.clip((d[valid] - lo) / max(hi - lo, 1e-6), 0.0, 1.0)
        out[valid] = (40.0 + 200.0 * g)[:, None]
    if mask is not None:
        m = np.asarray(mask, dtype=bool)
        if m.shape != d.shape:
            raise InvalidInputError(f"mask is {m.shape[::-1]} pixels, depth {d.shape[::-1]}")
        out[m] = (1.0 - MASK_ALPHA) * out[m] + MASK_ALPHA * MASK_TINT
    return np.round(out).astype(np.uint8)


def shrink(image: np.ndarray, width: int = MAX_PREVIEW_WIDTH) -> np.ndarray:
    """Every k-th pixel of ``image (H, W, 3)`` so that it is at most ``width`` wide."""
    k = int(np.ceil(image.shape[1] / width))
    return image[::k, ::k] if k > 1 else image


def frustum_fov(fy: float, width: int, height: int) -> tuple[float, float]:
    """``(vertical field of view (rad), aspect w/h)`` of a pinhole camera."""
    return float(2.0 * np.arctan2(height / 2.0, fy)), float(width) / float(height)


def next_view_in_camera(out: dict[str, Any]) -> tuple[np.ndarray, np.ndarray] | None:
    """The proposed next camera of a depth completion ``out`` in the current camera's frame
    (the displayed one): its orientation ``(4,)`` wxyz and position ``(3,)``; ``None``
    without a ``next_view`` (or without the current camera pose)."""
    from shapespace.core.transforms import matrix_to_quaternion

    nv, pose = out.get("next_view"), out.get("camera_pose")
    if not nv or pose is None or out.get("frame") != "camera":
        return None
    rel = np.linalg.inv(np.asarray(pose, dtype=float)) @ np.asarray(nv["camera_pose"], float)
    return matrix_to_quaternion(rel[:3, :3]), rel[:3, 3]


def mask_from_json(doc: dict[str, Any]) -> np.ndarray:
    """The ``mask`` of ``Service.complete_depth`` (its PNG) as ``(H, W)`` bool."""
    from PIL import Image

    img = Image.open(io.BytesIO(base64.b64decode(doc["png"])))
    m = np.asarray(img) > 0
    if m.shape != (int(doc["height"]), int(doc["width"])):
        raise InvalidInputError("the service's mask does not match its size")
    return m


@dataclass(frozen=True)
class Frame:
    """What was uploaded: bytes and names of the depth, intrinsics, mask; the camera pose."""

    depth: bytes | None = None
    depth_name: str | None = None
    intrinsics: bytes | None = None
    intrinsics_name: str | None = None
    mask: bytes | None = None
    mask_name: str | None = None
    camera_pose: Any = None
    pose_name: str | None = None
    depth_scale: float | None = None  # metres per unit; None: the panel's "Depth scale"


class DepthUpload:
    """The "Depth frame" controls of the Complete tab (current GUI container).

    ``on_frame(points, label)`` is called with the back-projected points of a new frame;
    ``complete(name, options)`` runs the fit and returns the service's answer."""

    def __init__(self, session: Any, gui: Any, on_frame: Any) -> None:
        self.s = session
        self._on_frame = on_frame
        self.frame = Frame()
        self.intrinsics: Any = None  # core.perception.camera.Intrinsics of the shown frame
        self.depth: np.ndarray | None = None  # (H, W) metres of the shown frame
        self.frustum: Any = None
        self.next_frustum: Any = None
        self.display = display_pose()  # (4, 4) camera -> displayed frame of the shown frame
        self.rgb: np.ndarray | None = None  # (H, W, 3) uint8: the colour image, display only
        guard = session.guard
        with gui.add_folder("Depth frame", expand_by_default=False):
            self.depth_button = gui.add_upload_button(
                "Upload depth image", icon=viser.Icon.UPLOAD,
                hint="16-bit PNG/TIFF (× depth scale) or float .npy in metres")
            self.scale = gui.add_number("Depth scale (m/unit)", 0.001, min=1e-6, max=10.0,
                                        step=1e-4)
            self.intr_button = gui.add_upload_button(
                "Upload intrinsics", icon=viser.Icon.UPLOAD,
                hint="JSON/YAML: fx fy cx cy, K, or a CameraInfo")
            self.intr_text = gui.add_text("fx fy cx cy", "",
                                          hint="Or type the intrinsics: fx fy cx cy (pixels)")
            self.mask_button = gui.add_upload_button(
                "Upload mask (optional)", icon=viser.Icon.UPLOAD,
                hint="PNG/NPY, non-zero = object; without one the table is removed")
            self.pose_button = gui.add_upload_button(
                "Upload camera pose (optional)", icon=viser.Icon.UPLOAD,
                hint="JSON: a 4x4 camera → base, or {position, quaternion [w,x,y,z]}")
            self.rgb_button = gui.add_upload_button(
                "Upload colour image (optional)", icon=viser.Icon.UPLOAD,
                hint="PNG/JPEG of the same view: shown beside the depth (not used by the fit)")
            self.clear_button = gui.add_button("Clear mask and pose")
            self.show_button = gui.add_button("Show depth frame", disabled=True)
            self.picture = gui.add_checkbox(
                "Picture on the camera", False,
                hint="Draw the frame's picture on the camera's frustum in the 3-D view (off: "
                "the frustum alone, so that it never hides the object)")
            self.info = gui.add_markdown("Upload a depth image and its intrinsics.")
            self.image = gui.add_image(np.zeros((4, 4, 3), np.uint8), label="Depth frame",
                                       visible=False)
            self.rgb_image = gui.add_image(np.zeros((4, 4, 3), np.uint8), label="Colour image",
                                           visible=False)
        self.depth_button.on_upload(lambda _: guard(self._on_depth))
        self.intr_button.on_upload(lambda _: guard(self._on_intrinsics))
        self.mask_button.on_upload(lambda _: guard(self._on_mask))
        self.pose_button.on_upload(lambda _: guard(self._on_pose))
        self.clear_button.on_click(lambda _: guard(self._on_clear))
        self.rgb_button.on_upload(lambda _: guard(self._on_rgb))
        self.picture.on_update(lambda _: guard(self._on_picture))
        self.show_button.on_click(lambda _: guard(self.show))

    # ------------------------------------------------------------------ uploads

    def _on_depth(self) -> None:
        f = self.depth_button.value
        self.frame = replace(self.frame, depth=f.content, depth_name=f.name)
        self._ready(f"depth {f.name}")

    def _on_intrinsics(self) -> None:
        f = self.intr_button.value
        self.frame = replace(self.frame, intrinsics=f.content, intrinsics_name=f.name)
        self._ready(f"intrinsics {f.name}")

    def _on_mask(self) -> None:
        f = self.mask_button.value
        self.frame = replace(self.frame, mask=f.content, mask_name=f.name)
        self._ready(f"mask {f.name}")

    def _on_pose(self) -> None:
        f = self.pose_button.value
        try:
            pose = json.loads(f.content.decode("utf-8"))
        except (UnicodeDecodeError, ValueError) as exc:
            raise InvalidInputError(f"camera pose {f.name!r} is not JSON") from exc
        self.frame = replace(self.frame, camera_pose=pose, pose_name=f.name)
        self._ready(f"camera pose {f.name}")

    def _on_rgb(self) -> None:
        f = self.rgb_button.value
        rgb = read_rgb(f.content, f.name)
        self.rgb_image.image = shrink(rgb)
        self.rgb_image.visible = True
        # Set last: whoever sees the colour image held sees it shown too.
        self.rgb = rgb
        self.info.content = f"Got colour image {f.name} ({rgb.shape[1]}×" \
            f"{rgb.shape[0]}, shown only)."
        self._on_picture()

    def _on_picture(self) -> None:
        if self.frustum is not None and self.intrinsics is not None:
            self.draw_frustum()

    def _on_clear(self) -> None:
        self.frame = replace(self.frame, mask=None, mask_name=None, camera_pose=None,
                             pose_name=None)
        self._ready("no mask, no pose")

    def intrinsics_text(self) -> tuple[str, str | None]:
        """The intrinsics to use: the uploaded file, else the typed ``fx fy cx cy``."""
        if self.frame.intrinsics is not None:
            return self.frame.intrinsics.decode("utf-8", errors="replace"), \
                self.frame.intrinsics_name
        return self.intr_text.value.strip(), None

    def _ready(self, what: str) -> None:
        has = self.frame.depth is not None and (
            self.frame.intrinsics is not None or self.intr_text.value.strip())
        self.show_button.disabled = not has
        bits = [b for b in (self.frame.depth_name, self.frame.intrinsics_name,
                            self.frame.mask_name, self.frame.pose_name) if b]
        self.info.content = f"Got {what}. Files: {', '.join(bits) or 'none'}." + (
            "" if has else " Still needed: a depth image and intrinsics.")
        if has:
            self.show()

    # ------------------------------------------------------------------ display

    def show(self) -> None:
        """Decode the frame for display: the image, the frustum, the blue points."""
        from shapespace.core.perception.camera import (
            back_project,
            parse_camera_pose,
            parse_intrinsics,
            read_depth,
            read_mask,
        )

        f = self.frame
        if f.depth is None:
            raise InvalidInputError("upload a depth image first")
        text, name = self.intrinsics_text()
        try:
            depth = read_depth(f.depth, f.depth_name, float(
                self.scale.value if f.depth_scale is None else f.depth_scale))
            intr = parse_intrinsics(text, name).with_size(depth.shape[1], depth.shape[0])
            mask = None if f.mask is None else read_mask(f.mask, f.mask_name)
            points, _ = back_project(depth, intr, mask)
        except ShapespaceError as exc:
            self.s.say(f"could not read the depth frame: {exc}", error=True, where=self.info)
            return
        if len(points) < 10:
            self.s.say("the depth frame has (almost) no valid pixels", error=True,
                       where=self.info)
            return
        self.depth, self.intrinsics = depth, intr
        self.display = display_pose(None if f.camera_pose is None
                                    else parse_camera_pose(f.camera_pose))
        self.show_image(mask)
        self.draw_frustum()
        h, w = depth.shape
        label = (f"depth frame {f.depth_name} ({w}×{h}, "
                 f"{'mask ' + str(f.mask_name) if f.mask is not None else 'no mask'}"
                 f"{', camera pose' if f.camera_pose is not None else ''})")
        self._on_frame(transform_points(self.display, points), label)

    def show_image(self, mask: np.ndarray | None) -> None:
        """The depth image in the panel with ``mask`` (or none) tinted red."""
        if self.depth is None:
            return
        self.image.image = shrink(depth_preview(self.depth, mask))
        self.image.visible = True

    def picture_image(self) -> np.ndarray | None:
        """What the frustum shows: nothing (default), or the colour image, else the depth."""
        if not self.picture.value or self.depth is None:
            return None
        return shrink(self.rgb if self.rgb is not None else depth_preview(self.depth), 160)

    def draw_frustum(self) -> None:
        """The camera where it stands in the displayed frame (``self.display``), small, with
        its picture only when "Picture on the camera" is ticked."""
        from shapespace.core.transforms import matrix_to_quaternion

        intr = self.intrinsics
        fov, aspect = frustum_fov(intr.fy, intr.width, intr.height)
        D = self.display
        self.frustum = self.s.client.scene.add_camera_frustum(
            "/camera", fov, aspect, scale=FRUSTUM_SCALE, color=(230, 120, 20),
            thickness=0.0015, image=self.picture_image(),
            wxyz=tuple(float(v) for v in matrix_to_quaternion(D[:3, :3])),
            position=tuple(float(v) for v in D[:3, 3]))

    def show_result(self, out: dict[str, Any]) -> np.ndarray:
        """A completion of this frame arrived: the scene turned table-down by its answer
        (base frame, or the support plane's ``up``), the frustum redrawn there; returns the
        camera → displayed transform ``(4, 4)``."""
        self.display = display_pose(out.get("camera_pose"), out.get("up"))
        if self.intrinsics is not None:
            self.draw_frustum()
        return self.display

    def draw_next_view(self, out: dict[str, Any]) -> bool:
        """The proposed next camera of the fit ``out`` as a green frustum (or none: the old
        one removed); whether one was drawn."""
        if self.next_frustum is not None:
            self.next_frustum.remove()
            self.next_frustum = None
        from shapespace.core.transforms import matrix_to_quaternion, quaternion_to_matrix

        where = next_view_in_camera(out)
        if where is None or self.intrinsics is None:
            return False
        rel = np.eye(4)
        rel[:3, :3], rel[:3, 3] = quaternion_to_matrix(where[0]), where[1]
        T = self.display @ rel  # the next camera in the displayed frame
        intr = self.intrinsics
        fov, aspect = frustum_fov(intr.fy, intr.width, intr.height)
        self.next_frustum = self.s.client.scene.add_camera_frustum(
            "/next_view", fov, aspect, scale=FRUSTUM_SCALE, color=(40, 200, 60),
            thickness=0.002, wxyz=tuple(float(v) for v in matrix_to_quaternion(T[:3, :3])),
            position=tuple(float(v) for v in T[:3, 3]))
        return True

    def hide(self) -> None:
        """Another observation replaced the frame: no image, no frustum."""
        self.image.visible = False
        if self.frustum is not None:
            self.frustum.remove()
            self.frustum = None
        if self.next_frustum is not None:
            self.next_frustum.remove()
            self.next_frustum = None
        self.depth = None
        self.rgb = None
        self.rgb_image.visible = False

    def masked_points(self, mask: np.ndarray) -> np.ndarray:
        """The frame's points ``(N, 3)`` under ``mask (H, W)``, in the displayed frame."""
        from shapespace.core.perception.camera import back_project

        return transform_points(self.display, back_project(self.depth, self.intrinsics,
                                                           mask)[0])

    # ------------------------------------------------------------------ fit

    def complete(self, name: str, options: dict[str, Any]) -> dict[str, Any]:
        """``Service.complete_depth`` on the uploaded frame (staged to files, removed)."""
        return self.complete_frames(name, [self.frame], options)

    def complete_frames(self, name: str, frames: list[Frame], options: dict[str, Any]
                        ) -> dict[str, Any]:
        """``Service.complete_depth`` on ``frames`` (one: camera frame; several, each with
        its camera pose: one fit in the base frame, as REST's repeated parts), staged to
        files and removed after."""
        from shapespace.app.service import DepthInput

        svc = self.s.service
        staged: list[Path] = []

        def stage(data: bytes) -> Path:
            path = svc.new_upload_path()
            staged.append(path)
            path.write_bytes(data)
            return path

        try:
            inputs = []
            for f in frames:
                if f.intrinsics is not None:
                    text, intr_name = f.intrinsics.decode("utf-8", errors="replace"), \
                        f.intrinsics_name
                else:
                    text, intr_name = self.intrinsics_text()
                inputs.append(DepthInput(
                    depth=stage(f.depth), depth_name=f.depth_name, intrinsics=text,
                    intrinsics_name=intr_name,
                    depth_scale=float(self.scale.value if f.depth_scale is None
                                      else f.depth_scale),
                    mask=None if f.mask is None else stage(f.mask), mask_name=f.mask_name,
                    camera_pose=f.camera_pose))
            return svc.complete_depth(name, inputs[0] if len(inputs) == 1 else inputs,
                                      options)
        finally:
            for p in staged:
                p.unlink(missing_ok=True)

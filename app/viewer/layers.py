"""The 3D scene of one browser tab: its layers, the layer list, the ground grid, the camera.

Layers (colours from ``drawing``): the canonical shape (red, drawn smaller and faded so the
green shape reads on top of it), the shape at the latent or the completed shape (green, or
coloured by the error overlay), the observed cloud (blue), the warped grasps as one
batched-axes node plus gripper outlines, and the ground grid in metres with the up axis.
Every point layer has its own size (× the automatic size) and fade. viser 1.1.1 point clouds
have no opacity, so "fade" blends a layer's colours towards the white background: the other
layers then read as the foreground (true transparency would need a mesh per point).

``Layers`` also keeps what the drawing needs of the shown model: its canonical ``(M, 3)``,
the fixed display subset and the bounding radius. It owns no per-client state beyond its
scene handles and styles; the session says what to draw.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from shapespace.app.viewer import drawing
from shapespace.app.viewer.frames import Rigid
from shapespace.app.viewer.surface_layer import SurfaceLayer
from shapespace.core.data.grasps import Grasp

POINT_LAYERS = ("canonical", "shape", "observed")
BASE_COLORS = {"canonical": drawing.RED, "shape": drawing.GREEN, "observed": drawing.BLUE}
DEFAULT_STYLE = {"canonical": (0.6, 0.55), "shape": (1.0, 0.0), "observed": (1.0, 0.0)}
BACKGROUND = np.array([255.0, 255.0, 255.0])


def faded(colors: np.ndarray, fade: float) -> np.ndarray:
    """``colors`` (``(3,)`` or ``(N, 3)``, 0..255) blended towards the background by ``fade``
    (0: as is, 1: background)."""
    c = np.asarray(colors, dtype=float)
    return np.round((1.0 - fade) * c + fade * BACKGROUND).astype(np.uint8)


def grid_spec(points: np.ndarray) -> tuple[float, float, np.ndarray]:
    """``(size, cell, position (3,))`` of a ground grid under ``points (N, 3)``: square,
    centred under them at their lowest z, 1 cm cells for table-top objects (10 cm for
    objects over half a metre across), a whole number of 10-cell sections."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    radius = float(np.linalg.norm(hi - lo) / 2.0)
    cell = 0.01 if radius < 0.25 else 0.1
    section = 10 * cell
    size = section * max(2.0, np.ceil(4.0 * radius / section))
    center = (lo + hi) / 2.0
    return float(size), cell, np.array([center[0], center[1], lo[2]])


def view_direction(center: np.ndarray, camera: np.ndarray, default: np.ndarray,
                   turn_deg: float = 30.0, elevation_deg: float = 35.0) -> np.ndarray:
    """Unit direction ``(3,)`` (object to viewer) that looks at ``center`` from the side of
    a ``camera`` position (z up): its azimuth turned by ``turn_deg``, at ``elevation_deg``
    (``default`` when the camera is straight above)."""
    d = np.asarray(camera, dtype=float) - np.asarray(center, dtype=float)
    if np.hypot(d[0], d[1]) < 1e-9:
        return np.asarray(default, dtype=float)
    a = np.arctan2(d[1], d[0]) + np.radians(turn_deg)
    e = np.radians(elevation_deg)
    return np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])


class Layers:
    """Scene nodes and layer controls of one client (``client.scene``, ``client.gui``)."""

    def __init__(self, client: Any, max_display_points: int) -> None:
        self.client = client
        self.max_display_points = int(max_display_points)
        self.canonical: np.ndarray | None = None  # (M, 3), model frame
        self.shape_idx: np.ndarray | None = None  # display subset of the M points, or None
        self.radius = 0.1  # bounding radius of the canonical (m)
        self.axes_count = -1
        self.segment_count = -1
        self.axes_node: Any = None
        self.gripper_node: Any = None
        self.grid_node: Any = None
        self.style = {k: list(v) for k, v in DEFAULT_STYLE.items()}
        self.shape_colors: np.ndarray | None = None  # the error overlay's, or None: green
        self.grid_cell = 0.01
        self.surface = SurfaceLayer(client)  # the completed surface (after a completion)
        # a depth frame's camera position (displayed frame, z up): the object is framed from
        # that side, so that what the camera saw faces the viewer; None: the default side
        self.view_from: np.ndarray | None = None

    # ------------------------------------------------------------------ building

    def add_controls(self, gui: Any, on_change: Callable[[], None],
                     on_zoom: Callable[[], None]) -> None:
        """The "Layers" folder: a checkbox per layer, zoom to fit, size and fade per layer."""
        with gui.add_folder("Layers", expand_by_default=True):
            self.zoom_button = gui.add_button("Zoom to fit", hint="Frame everything shown")
            self.show_canonical = gui.add_checkbox("Canonical (red)", True)
            self.show_shape = gui.add_checkbox("Shape / completed (green)", True)
            self.surface.add_controls(gui)
            self.show_observed = gui.add_checkbox("Observed (blue)", True)
            self.show_grasps = gui.add_checkbox("Grasps", True)
            self.show_error = gui.add_checkbox(
                "Error colours", False, hint="Colour the shape by its distance to a reference")
            self.error_against = gui.add_dropdown("Error to", ["observed"])
            self.colorbar = gui.add_html("", visible=False)
            self.show_grid = gui.add_checkbox("Grid (1 cm)", True)
            with gui.add_folder("Point size and fade", expand_by_default=False):
                self.style_layer = gui.add_dropdown("Layer", list(POINT_LAYERS),
                                                    initial_value="shape")
                self.style_size = gui.add_slider("Size ×", 0.25, 4.0, 0.05, 1.0)
                self.style_fade = gui.add_slider("Fade", 0.0, 0.9, 0.05, 0.0)
        boxes = (self.show_canonical, self.show_shape, self.show_observed, self.show_grasps,
                 self.show_grid)
        for box in boxes:
            box.on_update(lambda _: on_change())
        self.zoom_button.on_click(lambda _: on_zoom())
        self.style_layer.on_update(lambda _: self._show_style())
        self.style_size.on_update(lambda _: self._set_style())
        self.style_fade.on_update(lambda _: self._set_style())
        self._show_style()

    def add_nodes(self) -> None:
        """The scene nodes, each with a placeholder until a model is shown."""
        scene = self.client.scene

        def cloud(name: str, color: tuple, visible: bool = True):
            # one placeholder point; float32 because float16 (viser's default) is too coarse
            return scene.add_point_cloud(
                name, np.zeros((1, 3)), color, point_size=0.002, point_shape="circle",
                precision="float32", visible=visible,
            )

        self.canonical_pc = cloud("/canonical", drawing.RED)
        self.shape_pc = cloud("/shape", drawing.GREEN)
        self.observed_pc = cloud("/observed", drawing.BLUE, visible=False)
        self.set_axes(np.zeros((0, 4)), np.zeros((0, 3)))
        self.set_gripper(np.zeros((0, 2, 3)))
        self.place_grid(np.array([[-0.1, -0.1, 0.0], [0.1, 0.1, 0.1]]))

    # ------------------------------------------------------------------ styles

    def _show_style(self) -> None:
        size, fade = self.style[self.style_layer.value]
        self._syncing = True
        try:
            self.style_size.value = size
            self.style_fade.value = fade
        finally:
            self._syncing = False

    def _set_style(self) -> None:
        if getattr(self, "_syncing", False):
            return
        layer = self.style_layer.value
        self.style[layer] = [float(self.style_size.value), float(self.style_fade.value)]
        self.restyle()

    def pc(self, layer: str) -> Any:
        return {"canonical": self.canonical_pc, "shape": self.shape_pc,
                "observed": self.observed_pc}[layer]

    def layer_colors(self, layer: str) -> np.ndarray:
        """The colours a point layer is drawn with now (its base or overlay, faded)."""
        base = self.shape_colors if layer == "shape" and self.shape_colors is not None else (
            np.asarray(BASE_COLORS[layer], dtype=float))
        return faded(base, self.style[layer][1])

    # ------------------------------------------------------------------ model

    def set_model(self, canonical: np.ndarray) -> None:
        """Keep the new model's canonical ``(M, 3)``, display subset and radius (no drawing)."""
        self.canonical = canonical
        self.shape_idx = drawing.display_indices(len(canonical), self.max_display_points)
        self.radius = drawing.framing(canonical).radius

    def restyle(self) -> None:
        """Point sizes and colours from the styles; axis lengths for the model."""
        size = self.point_size()
        with self.client.atomic():
            for layer in POINT_LAYERS:
                pc = self.pc(layer)
                auto = self.observed_size if layer == "observed" else size
                pc.point_size = auto * self.style[layer][0]
                pc.colors = self.layer_colors(layer)
        self.axes_count = -1  # re-make with this model's axis length
        self.segment_count = -1

    @property
    def observed_size(self) -> float:
        return getattr(self, "_observed_size", self.point_size())

    def point_size(self) -> float:
        n = len(self.canonical) if self.canonical is not None else 1000
        return drawing.point_size(self.radius, min(n, self.max_display_points))

    # ------------------------------------------------------------------ drawing

    def draw_canonical(self, frame: Rigid) -> None:
        """The red canonical in the displayed ``frame``."""
        pts = frame.apply(self.canonical)
        shown = pts if self.shape_idx is None else pts[self.shape_idx]
        self.canonical_pc.points = shown.astype(np.float32)

    def shown_shape(self, points: np.ndarray) -> np.ndarray:
        """The displayed subset of a shape ``(M, 3)``."""
        return points if self.shape_idx is None else points[self.shape_idx]

    def draw_shape(self, points: np.ndarray, warped: Sequence[Grasp],
                   colors: np.ndarray | None = None) -> None:
        """The shape ``(M, 3)`` (green, or ``colors`` of the displayed subset) and the
        ``warped`` grasps' frames and outlines."""
        shown = self.shown_shape(points)
        wxyz, positions = drawing.pose_arrays(warped)
        recolor = colors is not None or self.shape_colors is not None
        self.shape_colors = None if colors is None else np.asarray(colors)
        with self.client.atomic():
            self.shape_pc.points = shown.astype(np.float32)
            if recolor:
                self.shape_pc.colors = self.layer_colors("shape")
            self.set_axes(wxyz, positions)
            self.set_gripper(drawing.gripper_segments(warped))

    def draw_observed(self, points: np.ndarray) -> np.ndarray:
        """The blue observed cloud ``(N, 3)``; returns the drawn subset ``(n <= N, 3)``."""
        shown = drawing.subsample(points, self.max_display_points)
        radius = drawing.framing(shown).radius
        self.observed_pc.points = shown.astype(np.float32)
        # sized for its own density (an upload may be far denser than the model)
        self._observed_size = min(drawing.point_size(radius, len(shown)), self.point_size())
        self.observed_pc.point_size = self._observed_size * self.style["observed"][0]
        self.observed_pc.visible = self.show_observed.value
        return shown

    def set_axes(self, wxyz: np.ndarray, positions: np.ndarray) -> None:
        """The warped grasp frames: one batched-axes node (re-made when the count changes)."""
        n = len(positions)
        if n == 0:
            wxyz, positions = np.array([[1.0, 0, 0, 0]]), np.zeros((1, 3))
        if n != self.axes_count or self.axes_node is None:
            length = 0.2 * self.radius
            self.axes_node = self.client.scene.add_batched_axes(
                "/grasps/axes", wxyz, positions, axes_length=length, axes_radius=0.05 * length
            )
            self.axes_count = n
        else:
            self.axes_node.batched_wxyzs = wxyz
            self.axes_node.batched_positions = positions
        self.axes_node.visible = n > 0 and self.show_grasps.value

    def set_gripper(self, segments: np.ndarray) -> None:
        """Gripper outlines ``(S, 2, 3)``: one line-segments node (re-made on a new count)."""
        n = len(segments)
        if n == 0:
            segments = np.zeros((1, 2, 3))
        if n != self.segment_count or self.gripper_node is None:
            self.gripper_node = self.client.scene.add_line_segments(
                "/grasps/gripper",
                segments,
                drawing.GRIPPER,
                thickness=2.0,
                thickness_units="screen",
            )
            self.segment_count = n
        else:
            self.gripper_node.points = segments
        self.gripper_node.visible = n > 0 and self.show_grasps.value

    def apply_visibility(self, has_model: bool, has_observed: bool) -> None:
        """Each layer shown iff its checkbox is on and it has something to show."""
        self.canonical_pc.visible = has_model and self.show_canonical.value
        self.shape_pc.visible = has_model and self.show_shape.value
        self.observed_pc.visible = has_observed and self.show_observed.value
        if self.axes_node is not None:
            self.axes_node.visible = self.axes_count > 0 and self.show_grasps.value
        if self.gripper_node is not None:
            self.gripper_node.visible = self.segment_count > 0 and self.show_grasps.value
        for node in (self.grid_node, self.up_node, self.up_label, self.grid_label):
            node.visible = self.show_grid.value

    # ------------------------------------------------------------------ grid and camera

    def place_grid(self, points: np.ndarray) -> None:
        """The ground grid (metres) under ``points (N, 3)``, the up axis at its corner."""
        size, cell, pos = grid_spec(points)
        scene = self.client.scene
        visible = getattr(self, "show_grid", None) is None or self.show_grid.value
        self.grid_cell = cell
        self.grid_node = scene.add_grid(
            "/grid", size, size, plane="xy", cell_size=cell, section_size=10 * cell,
            cell_color=(205, 205, 205), section_color=(150, 150, 150), position=pos,
            shadow_opacity=0.0, visible=visible,
        )
        corner = pos + np.array([-size / 2, -size / 2, 0.0])
        up = 0.25 * size
        self.up_node = scene.add_arrows(
            "/up", np.array([[corner, corner + [0.0, 0.0, up]]]), (40, 40, 40),
            shaft_radius=0.012 * up, head_radius=0.05 * up, head_length=0.15 * up,
            visible=visible,
        )
        self.up_label = scene.add_label("/up_label", "up (+z)", position=corner + [0, 0, up * 1.1],
                                        visible=visible)
        unit = "1 cm" if cell < 0.05 else "10 cm"
        self.grid_label = scene.add_label(
            "/grid_label", f"grid: {unit} squares, {10 * cell:g} m lines",
            position=corner + [size, 0.0, 0.0], visible=visible)

    def frame_camera(self, points: np.ndarray) -> None:
        """Point the client's camera so that all of ``points`` ``(N, 3)`` fill the view, and
        put the grid under them (from ``view_from``'s side when set)."""
        f = drawing.framing(points)
        cam = self.client.camera
        # the bounding sphere just inside the vertical field of view (with a 10% margin)
        half = 0.5 * float(getattr(cam, "fov", np.radians(75.0)))
        dist = 1.1 * f.radius / np.sin(half)
        direction = (f.position - f.center) / np.linalg.norm(f.position - f.center)
        if self.view_from is not None:
            direction = view_direction(f.center, self.view_from, direction)
        up = (0.0, 0.0, 1.0)
        with self.client.atomic():
            self.place_grid(points)
            cam.up_direction = up
            cam.position = f.center + dist * direction  # position first: keeps the direction
            cam.look_at = f.center

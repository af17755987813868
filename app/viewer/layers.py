"""The 3D scene of one browser tab: its layers, their "Show" checkboxes, and the camera.

Layers (colours from ``drawing``): the canonical shape (red), the shape at the latent or the
completed shape (green), the observed cloud (blue), and the warped grasps as one batched-axes
node plus gripper outlines. ``Layers`` also keeps what the drawing needs of the shown model:
its canonical ``(M, 3)``, the fixed display subset and the bounding radius. It owns no
per-client state beyond its scene handles; the session says what to draw.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from shapespace.app.viewer import drawing
from shapespace.app.viewer.frames import Rigid
from shapespace.core.grasps import Grasp


class Layers:
    """Scene nodes and visibility controls of one client (``client.scene``, ``client.gui``)."""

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

    # ------------------------------------------------------------------ building

    def add_controls(self, gui: Any, on_change: Callable[[], None]) -> None:
        """The "Show" folder: one checkbox per layer; ``on_change`` applies them."""
        with gui.add_folder("Show", expand_by_default=True):
            self.show_canonical = gui.add_checkbox("Canonical (red)", True)
            self.show_shape = gui.add_checkbox("Shape / completed (green)", True)
            self.show_observed = gui.add_checkbox("Observed (blue)", True)
            self.show_grasps = gui.add_checkbox("Grasps", True)
        for box in (self.show_canonical, self.show_shape, self.show_observed, self.show_grasps):
            box.on_update(lambda _: on_change())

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

    # ------------------------------------------------------------------ model

    def set_model(self, canonical: np.ndarray) -> None:
        """Keep the new model's canonical ``(M, 3)``, display subset and radius (no drawing)."""
        self.canonical = canonical
        self.shape_idx = drawing.display_indices(len(canonical), self.max_display_points)
        self.radius = drawing.framing(canonical).radius

    def restyle(self) -> None:
        """Point sizes and axis lengths for the model set by ``set_model``."""
        size = self.point_size()
        for pc in (self.shape_pc, self.observed_pc):
            pc.point_size = size
        self.canonical_pc.point_size = 0.8 * size  # the template shows through
        self.axes_count = -1  # re-make with this model's axis length
        self.segment_count = -1

    def point_size(self) -> float:
        n = len(self.canonical) if self.canonical is not None else 1000
        return drawing.point_size(self.radius, min(n, self.max_display_points))

    # ------------------------------------------------------------------ drawing

    def draw_canonical(self, frame: Rigid) -> None:
        """The red canonical in the displayed ``frame``."""
        pts = frame.apply(self.canonical)
        shown = pts if self.shape_idx is None else pts[self.shape_idx]
        self.canonical_pc.points = shown.astype(np.float32)

    def draw_shape(self, points: np.ndarray, warped: Sequence[Grasp]) -> None:
        """The green shape ``(M, 3)`` and the ``warped`` grasps' frames and outlines."""
        shown = points if self.shape_idx is None else points[self.shape_idx]
        wxyz, positions = drawing.pose_arrays(warped)
        with self.client.atomic():
            self.shape_pc.points = shown.astype(np.float32)
            self.set_axes(wxyz, positions)
            self.set_gripper(drawing.gripper_segments(warped))

    def draw_observed(self, points: np.ndarray) -> np.ndarray:
        """The blue observed cloud ``(N, 3)``; returns the drawn subset ``(n <= N, 3)``."""
        shown = drawing.subsample(points, self.max_display_points)
        radius = drawing.framing(shown).radius
        self.observed_pc.points = shown.astype(np.float32)
        # sized for its own density (an upload may be far denser than the model)
        self.observed_pc.point_size = min(drawing.point_size(radius, len(shown)), self.point_size())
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

    def frame_camera(self, points: np.ndarray) -> None:
        """Point the client's camera so that all of ``points`` ``(N, 3)`` are in view."""
        f = drawing.framing(points)
        cam = self.client.camera
        cam.up_direction = (0.0, 0.0, 1.0)
        cam.position = f.position  # position first: setting it keeps the viewing direction
        cam.look_at = f.center

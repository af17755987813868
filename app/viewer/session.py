"""One browser tab of the explorer: its panel, its scene and its state.

Every tab gets its own ``TabSession`` (built in ``on_client_connect`` on ``client.gui`` and
``client.scene``), so two tabs never fight over sliders or clouds. Everything a front end
shares with the REST API goes through the ``Service`` (interpolation, completion, parsing of
uploads, grasp load/save/warp); the slider path uses the service's in-process model
(``get_model``) with ``core.shape_space.deform`` because it must be fast and never solves.

Threads: viser runs plain ``def`` callbacks in a thread pool, concurrently. State lives under
``self._lock``; the scene update is coalesced (a burst of slider events gives one recompute
per finished one, always of the newest latent); setting many sliders at once is suspended and
followed by exactly one recompute.
"""

from __future__ import annotations

import copy
import json
import logging
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any

import numpy as np
import viser
from shapespace.app.viewer import drawing
from shapespace.app.viewer.frames import Rigid, visible_points
from shapespace.core.errors import ConflictError, NotFoundError, ShapespaceError
from shapespace.core.grasps import NAME_PATTERN, Grasp, grasps_from_json

log = logging.getLogger("shapespace.viewer")

NEW_INSTANCE = "new random instance"
NO_MODELS = "(no models loaded)"
NONE = "(none)"
SLIDER_STEPS = 300  # steps over the ±3σ range of one slider


class _Suspension(threading.local):
    """A per-thread depth counter. viser fires ``on_update`` in the thread that sets a value,
    so a per-thread flag suppresses exactly the callbacks of our own programmatic sets, never
    a client's edit that another pool thread handles at the same moment (a shared counter
    dropped such edits now and then)."""

    def __init__(self) -> None:
        self.depth = 0


@contextmanager
def _counting(counter: _Suspension) -> Iterator[None]:
    counter.depth += 1
    try:
        yield
    finally:
        counter.depth -= 1


class TabSession:
    """The state and the controls of one connected client (browser tab)."""

    def __init__(
        self,
        client: viser.ClientHandle,
        service: Any,
        *,
        max_display_points: int = drawing.MAX_DISPLAY_POINTS,
    ) -> None:
        self.client = client
        self.service = service
        self.max_display_points = int(max_display_points)
        self._lock = threading.RLock()
        self._update_lock = threading.Lock()
        self._dirty = False
        self._updating = False
        self._suspended = _Suspension()
        self._gizmo_generation = 0
        self._fitting = False
        self._saving = False
        self._closed = False

        # observable state (tests read these)
        self.recomputes = 0
        self.model_name: str | None = None
        self.model: Any = None
        self.info: dict[str, Any] = {}
        self.latent = np.zeros(0)
        self.frame = Rigid()
        self.observed: np.ndarray | None = None
        # where the sensor of a simulated view was, in the observed cloud's frame (passed to
        # the fit); None for uploads, whose sensor the fit estimates
        self.observed_viewpoint: np.ndarray | None = None
        self.result: dict[str, Any] | None = None
        self.grasps_json: list[dict[str, Any]] = []
        self.grasps_version = 0
        self.grasps_dirty = False
        self.conflict_version: int | None = None
        self.shape_points = np.zeros((0, 3))  # the displayed shape (observation frame), all M
        self.warped: tuple[Grasp, ...] = ()
        self.messages: list[str] = []  # every message shown in the panel, newest last

        self.sliders: list[Any] = []
        self.gizmos: list[Any] = []
        self._shape_idx: np.ndarray | None = None
        self._axes_count = -1
        self._segment_count = -1
        self._axes_node: Any = None
        self._gripper_node: Any = None
        self._canonical: np.ndarray | None = None
        self._radius = 0.1

        client.scene.set_up_direction("+z")
        client.scene.configure_environment_map(None)
        self._build_panel()
        self._build_scene()
        self._unlisten = service.add_listener(self._on_service_event)
        first = service.default_model_name()
        if first is not None:
            self.select_model(first)
        else:
            self.say("No models are loaded: train one (`shapespace train`) or POST /models.")

    # ------------------------------------------------------------------ panel

    def _build_panel(self) -> None:
        gui = self.client.gui
        names = self.service.model_names()
        self.model_dropdown = gui.add_dropdown(
            "Model", names or [NO_MODELS], hint="The loaded shape models"
        )
        self.model_dropdown.on_update(lambda _: self._guard(self._on_model_dropdown))
        self.legend = gui.add_html(drawing.legend_html())
        self.status = gui.add_markdown("")
        with gui.add_folder("Show", expand_by_default=True):
            self.show_canonical = gui.add_checkbox("Canonical (red)", True)
            self.show_shape = gui.add_checkbox("Shape / completed (green)", True)
            self.show_observed = gui.add_checkbox("Observed (blue)", True)
            self.show_grasps = gui.add_checkbox("Grasps", True)
        for box in (self.show_canonical, self.show_shape, self.show_observed, self.show_grasps):
            box.on_update(lambda _: self._apply_visibility())

        tabs = gui.add_tab_group()
        with tabs.add_tab("Explore"):
            self._build_explore(gui)
        with tabs.add_tab("Complete"):
            self._build_complete(gui)
        with tabs.add_tab("Annotate"):
            self._build_annotate(gui)

    def _build_explore(self, gui: Any) -> None:
        self.latent_folder = gui.add_folder("Latent components")
        self.mean_button = gui.add_button("Mean", hint="All components 0: the training mean")
        self.random_button = gui.add_button("Random", hint="A sample from the latent prior")
        self.reset_button = gui.add_button(
            "Reset", hint="Back to the canonical (undeformed) shape and the model frame"
        )
        self.mean_button.on_click(lambda _: self._guard(self.on_mean))
        self.random_button.on_click(lambda _: self._guard(self.on_random))
        self.reset_button.on_click(lambda _: self._guard(self.on_reset))
        with gui.add_folder("Interpolate"):
            self.interp_a = gui.add_dropdown("From", [NONE])
            self.interp_b = gui.add_dropdown("To", [NONE])
            self.interp_alpha = gui.add_slider("alpha", -0.5, 1.5, 0.01, 0.0)
        for h in (self.interp_a, self.interp_b, self.interp_alpha):
            h.on_update(lambda _: self._guard(self.on_interpolate))
        with gui.add_folder("Training instances"):
            self.instance_dropdown = gui.add_dropdown("Instance", [NONE])
            self.instance_button = gui.add_button("Show instance")
        self.instance_button.on_click(lambda _: self._guard(self.on_show_instance))
        self.explore_info = gui.add_markdown("")

    def _build_complete(self, gui: Any) -> None:
        self.upload = gui.add_upload_button(
            "Upload partial cloud", icon=viser.Icon.UPLOAD, hint="PLY, PCD, XYZ/TXT or NPY"
        )
        self.upload.on_upload(lambda _: self._guard(self.on_upload))
        with gui.add_folder("Simulate a view"):
            self.view_source = gui.add_dropdown("Source", [NEW_INSTANCE])
            self.view_azimuth = gui.add_slider("Azimuth (deg)", -180, 180, 5, -60)
            self.view_elevation = gui.add_slider("Elevation (deg)", -10, 80, 5, 30)
            self.view_noise = gui.add_slider("Noise (mm)", 0.0, 10.0, 0.5, 1.0)
            self.view_shift = gui.add_slider("Shift (cm)", 0.0, 5.0, 0.5, 1.0)
            self.view_tilt = gui.add_slider("Tilt (deg)", 0.0, 67.5, 2.5, 11.25)
            self.view_seed = gui.add_number("Seed", 0, min=0, max=2**31 - 1, step=1)
            self.view_button = gui.add_button("Make view")
        self.view_button.on_click(lambda _: self._guard(self.on_make_view))
        with gui.add_folder("Fit"):
            self.fit_energy = gui.add_dropdown("Energy", ["cpd", "paper"], initial_value="cpd")
            self.fit_scale = gui.add_checkbox("Estimate scale", True)
            self.complete_button = gui.add_button("Complete shape", disabled=True)
            self.progress = gui.add_progress_bar(0.0, visible=False, animated=True)
            self.fit_info = gui.add_markdown("Upload a cloud or make a view, then complete it.")
            self.download_button = gui.add_button(
                "Download result (PLY + JSON)", disabled=True, icon=viser.Icon.DOWNLOAD
            )
        self.complete_button.on_click(lambda _: self._guard(self.on_complete))
        self.download_button.on_click(lambda _: self._guard(self.on_download))

    def _build_annotate(self, gui: Any) -> None:
        self.grasp_dropdown = gui.add_dropdown("Grasp", [NONE])
        self.grasp_name = gui.add_text("Grasp name", "")
        self.add_grasp_button = gui.add_button("Add grasp")
        self.delete_grasp_button = gui.add_button("Delete grasp")
        with gui.add_folder("Pose"):
            self.pose_dropdown = gui.add_dropdown("Pose", [NONE])
            self.pose_name = gui.add_text("Pose name", "")
            self.pose_opening = gui.add_number("Opening (m)", 0.08, min=0.0, max=1.0, step=0.001)
            self.pose_position = gui.add_vector3("Position (m)", (0.0, 0.0, 0.0), step=0.001)
            self.pose_rpy = gui.add_vector3("Roll pitch yaw (deg)", (0.0, 0.0, 0.0), step=1.0)
            self.add_pose_button = gui.add_button("Add pose")
            self.remove_pose_button = gui.add_button("Remove pose")
            self.pose_up_button = gui.add_button("Move pose up")
            self.pose_down_button = gui.add_button("Move pose down")
        self.show_gizmos = gui.add_checkbox("Drag poses with gizmos", False)
        self.save_button = gui.add_button("Save grasps", icon=viser.Icon.DEVICE_FLOPPY)
        self.reload_button = gui.add_button("Reload grasps")
        self.overwrite_button = gui.add_button("Overwrite", visible=False, color="red")
        self.annotate_info = gui.add_markdown("")

        self.grasp_dropdown.on_update(lambda _: self._guard(self._on_grasp_selected))
        self.pose_dropdown.on_update(lambda _: self._guard(self._on_pose_selected))
        self.grasp_name.on_update(lambda _: self._guard(self._on_grasp_renamed))
        self.pose_name.on_update(lambda _: self._guard(self._on_pose_edited))
        self.pose_opening.on_update(lambda _: self._guard(self._on_pose_edited))
        self.pose_position.on_update(lambda _: self._guard(self._on_pose_edited))
        self.pose_rpy.on_update(lambda _: self._guard(self._on_pose_edited))
        self.show_gizmos.on_update(lambda _: self._guard(self._rebuild_gizmos))
        self.add_grasp_button.on_click(lambda _: self._guard(self.on_add_grasp))
        self.delete_grasp_button.on_click(lambda _: self._guard(self.on_delete_grasp))
        self.add_pose_button.on_click(lambda _: self._guard(self.on_add_pose))
        self.remove_pose_button.on_click(lambda _: self._guard(self.on_remove_pose))
        self.pose_up_button.on_click(lambda _: self._guard(lambda: self.on_move_pose(-1)))
        self.pose_down_button.on_click(lambda _: self._guard(lambda: self.on_move_pose(+1)))
        self.save_button.on_click(lambda _: self._guard(self.on_save))
        self.reload_button.on_click(lambda _: self._guard(self.on_reload))
        self.overwrite_button.on_click(lambda _: self._guard(self.on_overwrite))

    # ------------------------------------------------------------------ scene

    def _build_scene(self) -> None:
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
        self._set_axes(np.zeros((0, 4)), np.zeros((0, 3)))
        self._set_gripper(np.zeros((0, 2, 3)))

    def _point_size(self) -> float:
        n = len(self._canonical) if self._canonical is not None else 1000
        return drawing.point_size(self._radius, min(n, self.max_display_points))

    def _set_axes(self, wxyz: np.ndarray, positions: np.ndarray) -> None:
        """The warped grasp frames: one batched-axes node (re-made when the count changes)."""
        n = len(positions)
        if n == 0:
            wxyz, positions = np.array([[1.0, 0, 0, 0]]), np.zeros((1, 3))
        if n != self._axes_count or self._axes_node is None:
            length = 0.2 * self._radius
            self._axes_node = self.client.scene.add_batched_axes(
                "/grasps/axes", wxyz, positions, axes_length=length, axes_radius=0.05 * length
            )
            self._axes_count = n
        else:
            self._axes_node.batched_wxyzs = wxyz
            self._axes_node.batched_positions = positions
        self._axes_node.visible = n > 0 and self.show_grasps.value

    def _set_gripper(self, segments: np.ndarray) -> None:
        n = len(segments)
        if n == 0:
            segments = np.zeros((1, 2, 3))
        if n != self._segment_count or self._gripper_node is None:
            self._gripper_node = self.client.scene.add_line_segments(
                "/grasps/gripper",
                segments,
                drawing.GRIPPER,
                thickness=2.0,
                thickness_units="screen",
            )
            self._segment_count = n
        else:
            self._gripper_node.points = segments
        self._gripper_node.visible = n > 0 and self.show_grasps.value

    def _apply_visibility(self) -> None:
        with self.client.atomic():
            self.canonical_pc.visible = self.model is not None and self.show_canonical.value
            self.shape_pc.visible = self.model is not None and self.show_shape.value
            self.observed_pc.visible = self.observed is not None and self.show_observed.value
            if self._axes_node is not None:
                self._axes_node.visible = self._axes_count > 0 and self.show_grasps.value
            if self._gripper_node is not None:
                self._gripper_node.visible = self._segment_count > 0 and self.show_grasps.value
            for g in self.gizmos:
                g.visible = self.show_grasps.value

    def _frame_camera(self, points: np.ndarray) -> None:
        f = drawing.framing(points)
        cam = self.client.camera
        cam.up_direction = (0.0, 0.0, 1.0)
        cam.position = f.position  # position first: setting it keeps the viewing direction
        cam.look_at = f.center

    # ------------------------------------------------------------------ messages

    def say(self, text: str, *, error: bool = False, where: Any = None) -> None:
        """Show ``text`` in the status line (and in ``where``, a markdown handle)."""
        md = f"**Error:** {text}" if error else text
        self.messages.append(md)
        self.status.content = md
        if where is not None:
            where.content = md

    def _guard(self, fn: Callable[[], Any]) -> None:
        """Run a callback; a failure is reported in the panel, never kills the viewer."""
        if self._closed:
            return
        try:
            fn()
        except ShapespaceError as exc:
            self.say(str(exc), error=True)
        except Exception as exc:  # a bug: keep the tab alive and say so
            log.exception("viewer callback failed")
            self.say(f"internal error: {type(exc).__name__}: {exc}", error=True)

    # ------------------------------------------------------------------ model

    def _on_model_dropdown(self) -> None:
        if self._suspended.depth:
            return
        name = self.model_dropdown.value
        if name != self.model_name and name not in (NO_MODELS,):
            self.select_model(name)

    def select_model(self, name: str) -> None:
        """Show model ``name``: its canonical, sliders at the mean, its saved grasps."""
        from shapespace.core.shape_space import canonical_shape

        model = self.service.get_model(name)
        info = self.service.model_info(name)
        version, grasps = self.service.get_grasps(name)
        canonical = canonical_shape(model)
        with self._lock:
            self.model_name, self.model, self.info = name, model, info
            self.latent = np.zeros(model.q)
            self.frame = Rigid()
            self.result = None
            self.grasps_json = [dict(g) for g in grasps]
            self.grasps_version = int(version)
            self.grasps_dirty = False
            self.conflict_version = None
            self._canonical = canonical
            self._shape_idx = drawing.display_indices(len(canonical), self.max_display_points)
            self._radius = drawing.framing(canonical).radius
        instances = list(model.instances)
        with _counting(self._suspended), self.client.atomic():
            if self.model_dropdown.value != name:
                self.model_dropdown.value = name
            self._rebuild_sliders()
            for dd, initial in (
                (self.interp_a, instances[0]),
                (self.interp_b, instances[-1]),
                (self.instance_dropdown, instances[0]),
            ):
                dd.options = instances
                dd.value = initial
            self.view_source.options = [NEW_INSTANCE, *instances]
            size = self._point_size()
            for pc in (self.shape_pc, self.observed_pc):
                pc.point_size = size
            self.canonical_pc.point_size = 0.8 * size  # the template shows through
            self._axes_count = -1  # re-make with this model's axis length
            self._segment_count = -1
            self._draw_canonical()
            self._refresh_grasp_editor()
            self.download_button.disabled = True
        ev = ", ".join(f"{100 * v:.1f}%" for v in info["explained_variance"])
        self.explore_info.content = (
            f"**{name}** ({model.category}): {model.q} components ({ev}), "
            f"M = {model.points} points, {len(instances)} training instances."
        )
        self.say(f"Model **{name}** loaded.")
        poses = [p["position"] for g in self.grasps_json for p in g["poses"]]
        self._frame_camera(np.vstack([canonical, np.reshape(poses, (-1, 3))]))
        self.request_update()
        self._apply_visibility()

    def _rebuild_sliders(self) -> None:
        for s in self.sliders:
            s.remove()
        self.sliders = []
        std = np.asarray(self.info["latent_std"], dtype=float)
        ev = np.asarray(self.info["explained_variance"], dtype=float)
        with self.latent_folder:
            for k in range(self.model.q):
                step = float(f"{6.0 * max(float(std[k]), 1e-9) / SLIDER_STEPS:.2g}")
                lim = float(f"{step * SLIDER_STEPS / 2:.6g}")  # whole steps each side of 0
                s = self.client.gui.add_slider(
                    f"PC{k + 1} ({100 * ev[k]:.1f}%)",
                    -lim,
                    lim,
                    step,
                    0.0,
                    hint=f"Latent component {k + 1}; range ±3σ of the training latents",
                )
                s.on_update(lambda _, k=k, s=s: self._guard(lambda: self._on_slider(k, s)))
                self.sliders.append(s)

    def _clip(self, k: int, value: float) -> float:
        s = self.sliders[k]
        return float(np.clip(value, s.min, s.max))

    def _on_slider(self, k: int, slider: Any) -> None:
        if self._suspended.depth:
            return
        with self._lock:
            if k >= len(self.latent) or abs(slider.value - self._clip(k, self.latent[k])) < 1e-12:
                return  # an echo of a value set by the server
            self.latent[k] = float(slider.value)
        self.request_update()

    def set_latent(self, latent: Sequence[float]) -> None:
        """Set every slider (one message burst) and recompute the scene once."""
        x = np.asarray(latent, dtype=float).copy()
        with self._lock:
            self.latent = x
        with _counting(self._suspended), self.client.atomic():
            for k, s in enumerate(self.sliders):
                s.value = self._clip(k, x[k])
        self.request_update()

    # ------------------------------------------------------------------ recompute

    def request_update(self) -> None:
        """Recompute the shape and the grasps for the newest latent (coalesced)."""
        with self._update_lock:
            self._dirty = True
            if self._updating:
                return  # the running recompute loops once more
            self._updating = True
        try:
            while True:
                with self._update_lock:
                    if not self._dirty:
                        self._updating = False
                        return
                    self._dirty = False
                self._recompute()
        except BaseException:
            with self._update_lock:
                self._updating = False
            raise

    def _recompute(self) -> None:
        from shapespace.core.shape_space import deform

        with self._lock:
            model, x, frame, name = self.model, self.latent.copy(), self.frame, self.model_name
            grasps_json = copy.deepcopy(self.grasps_json)
        if model is None:
            return
        points = frame.apply(deform(model, x))
        warped = self._warp(name, x, frame, grasps_json)
        shown = points if self._shape_idx is None else points[self._shape_idx]
        wxyz, positions = drawing.pose_arrays(warped)
        with self.client.atomic():
            self.shape_pc.points = shown.astype(np.float32)
            self._set_axes(wxyz, positions)
            self._set_gripper(drawing.gripper_segments(warped))
        with self._lock:
            self.shape_points = points
            self.warped = warped
            self.recomputes += 1

    def _warp(
        self, name: str, x: np.ndarray, frame: Rigid, grasps_json: list[dict[str, Any]]
    ) -> tuple[Grasp, ...]:
        """The editor's grasps warped to latent ``x`` and the frame, through the service."""
        out = []
        for g in grasps_json:
            poses = self.service.warp(
                name,
                x,
                g["poses"],
                rotation=frame.wxyz,
                translation=frame.translation,
                scale=frame.scale,
            )
            out.append({"name": g["name"], "poses": poses})
        return grasps_from_json(out) if out else ()

    def _draw_canonical(self) -> None:
        pts = self.frame.apply(self._canonical)
        shown = pts if self._shape_idx is None else pts[self._shape_idx]
        self.canonical_pc.points = shown.astype(np.float32)

    # ------------------------------------------------------------------ explore

    def on_mean(self) -> None:
        if self.model is not None:
            self.set_latent(np.zeros(self.model.q))

    def on_random(self) -> None:
        from shapespace.core.shape_space import sample_latents

        if self.model is not None:
            rng = np.random.default_rng()
            self.set_latent(np.asarray(sample_latents(self.model, rng, 1))[0])

    def on_reset(self) -> None:
        """The canonical's own latent (no deformation), in the model frame."""
        from shapespace.core.shape_space import project

        if self.model is None:
            return
        with self._lock:
            self.frame = Rigid()
        self._draw_canonical()
        self.set_latent(project(self.model, np.zeros((self.model.points, 3))))

    def on_interpolate(self) -> None:
        if self._suspended.depth:
            return
        a, b = self.interp_a.value, self.interp_b.value
        if self.model is None or NONE in (a, b):
            return
        out = self.service.interpolate(self.model_name, a, b, float(self.interp_alpha.value))
        self.set_latent(out["latent"])
        self.explore_info.content = f"Interpolated {a} → {b} at α = {out['alpha']:.2f}."

    def on_show_instance(self) -> None:
        name = self.instance_dropdown.value
        if self.model is None or name == NONE:
            return
        latents = self.info["training_latents"]
        if name not in latents:
            raise NotFoundError(f"unknown instance {name!r}")
        self.set_latent(latents[name])
        self.explore_info.content = f"Training instance **{name}**."

    # ------------------------------------------------------------------ complete

    def set_observed(
        self, points: np.ndarray, label: str, viewpoint: np.ndarray | None = None
    ) -> None:
        """Show an observed cloud (blue); the model goes back to its own frame. ``viewpoint``
        ``(3,)``: the sensor position of a simulated view, in the cloud's frame."""
        pts = np.asarray(points, dtype=float)
        with self._lock:
            self.result = None
            self.frame = Rigid()
            self.observed_viewpoint = None if viewpoint is None else np.asarray(viewpoint, float)
        shown = drawing.subsample(pts, self.max_display_points)
        radius = drawing.framing(shown).radius
        with self.client.atomic():
            self.observed_pc.points = shown.astype(np.float32)
            # sized for its own density (an upload may be far denser than the model)
            self.observed_pc.point_size = min(
                drawing.point_size(radius, len(shown)), self._point_size()
            )
            self.observed_pc.visible = self.show_observed.value
            self._draw_canonical()
            self.complete_button.disabled = self.model is None
            self.download_button.disabled = True
        with self._lock:
            self.observed = pts  # after the display: observers see a finished state
        self.request_update()
        self._apply_visibility()
        note = "" if len(shown) == len(pts) else f" (showing {len(shown)})"
        self.fit_info.content = f"Observed: {label}, {len(pts)} points{note}."
        self.say(f"Observed cloud ready: {label}.")
        both = shown if self._canonical is None else np.vstack([shown, self._canonical])
        self._frame_camera(both)

    def on_upload(self) -> None:
        f = self.upload.value
        try:
            points, notes = self.service.parse_cloud(f.content, f.name)
        except ShapespaceError as exc:
            self.say(f"could not read {f.name!r}: {exc}", error=True, where=self.fit_info)
            return
        extra = f" ({'; '.join(notes)})" if notes else ""
        self.set_observed(points, f"{f.name}{extra}")

    def on_make_view(self) -> None:
        from shapespace.core.sampling import (
            add_noise,
            misalign,
            partial_view,
            random_axis_rotation,
            random_translation,
        )
        from shapespace.core.shape_space import deform

        if self.model is None:
            return
        seed = int(self.view_seed.value)
        rng = np.random.default_rng(seed)
        direction = drawing.direction_from_angles(
            self.view_azimuth.value, self.view_elevation.value
        )
        source = self.view_source.value
        if source == NEW_INSTANCE:
            from shapespace.core.categories import CATEGORIES

            category = CATEGORIES.get(self.model.category)
            if category is None:
                raise NotFoundError(
                    f"no generator for category {self.model.category!r}; use a training instance"
                )
            mesh = category.make_mesh(category.sample_params(rng))
            radius = float(np.linalg.norm(mesh.vertices - mesh.centroid, axis=1).max())
            eye = mesh.centroid + 4.0 * radius * direction
            points = partial_view(mesh, direction, distance=4.0 * radius)
            label = f"new {self.model.category} (seed {seed})"
        else:
            cloud = deform(self.model, self.info["training_latents"][source])
            center = cloud.mean(axis=0)
            radius = float(np.linalg.norm(cloud - center, axis=1).max())
            eye = center + 4.0 * radius * direction
            points = visible_points(cloud, eye)
            label = f"{source} (model reconstruction)"
        points = add_noise(points, self.view_noise.value / 1000.0, rng)
        rotation = random_axis_rotation(np.radians(self.view_tilt.value), rng)
        shift = random_translation(self.view_shift.value / 100, rng)
        center = points.mean(axis=0)  # misalign rotates about it; the sensor moves along
        points = misalign(points, rotation, shift)
        eye = rotation @ (eye - center) + center + shift
        self.set_observed(
            points,
            f"{label}, view ({self.view_azimuth.value:g}°, {self.view_elevation.value:g}°), "
            f"noise {self.view_noise.value:g} mm, shift {self.view_shift.value:g} cm, "
            f"tilt {self.view_tilt.value:g}°",
            viewpoint=eye,
        )

    def on_complete(self) -> None:
        with self._lock:
            if self._fitting or self.observed is None or self.model is None:
                return
            self._fitting = True
            observed, name, viewpoint = self.observed, self.model_name, self.observed_viewpoint
        options: dict[str, Any] = {
            "energy": self.fit_energy.value, "estimate_scale": bool(self.fit_scale.value)}
        if viewpoint is not None:  # a simulated view: its sensor is known
            options["viewpoint"] = [float(v) for v in viewpoint]
        stop = threading.Event()
        t0 = time.perf_counter()

        def tick() -> None:  # visible progress while the worker process fits
            while not stop.wait(0.5):
                self.fit_info.content = f"Fitting… {time.perf_counter() - t0:.1f} s"

        with self.client.atomic():
            self.complete_button.disabled = True
            self.progress.visible = True
            self.progress.value = 100.0
            self.fit_info.content = "Fitting…"
        ticker = threading.Thread(target=tick, daemon=True, name="viewer-fit-ticker")
        ticker.start()
        try:
            out = self.service.complete(name, observed, options)
        except ShapespaceError as exc:
            stop.set()
            ticker.join()
            self.say(f"completion failed: {exc}", error=True, where=self.fit_info)
            return
        finally:
            stop.set()
            with self.client.atomic():
                self.progress.visible = False
                self.complete_button.disabled = False
            with self._lock:
                self._fitting = False
        ticker.join()
        with self._lock:
            if self.model_name != name or self.observed is not observed:
                return  # the user moved on while it ran
            self.result = out
            self.frame = Rigid.from_fit(out["rotation"], out["translation"], out["scale"])
        with self.client.atomic():
            self._draw_canonical()
            self.download_button.disabled = False
        self.set_latent(out["latent"])
        notes = "".join(f"\n- {n}" for n in out["notes"])
        self.fit_info.content = (
            f"**Completed** in {out['seconds']:.2f} s: fit quality {out['fit_quality']:.3f}, "
            f"energy {out['energy']:.4g}, σ² {out['sigma2']:.3g}, {out['iterations']} "
            f"iterations, start {out['start']}, scale {out['scale']:.3f}.{notes}"
        )
        if out.get("ambiguous"):
            self.say("Completion done, but the pose is ambiguous from this view (see the "
                     "notes): check the grasps, or look from another side.")
        else:
            self.say("Completion done: observed (blue), completed (green), canonical (red).")

    def result_files(self) -> tuple[bytes, bytes]:
        """The completed cloud as PLY and the full result as JSON."""
        from shapespace.core.io import cloud_to_bytes

        if self.result is None:
            raise NotFoundError("nothing completed yet")
        ply = cloud_to_bytes(np.asarray(self.result["points"], dtype=float), "ply")
        doc = dict(self.result)
        doc["completed_ply"] = "completed.ply"
        return ply, (json.dumps(doc, indent=1) + "\n").encode()

    def on_download(self) -> None:
        ply, doc = self.result_files()
        self.client.send_file_download("completed.ply", ply, save_immediately=True)
        self.client.send_file_download("completion.json", doc, save_immediately=True)

    # ------------------------------------------------------------------ annotate

    def _selected_grasp(self) -> int | None:
        names = [g["name"] for g in self.grasps_json]
        v = self.grasp_dropdown.value
        return names.index(v) if v in names else None

    def _selected_pose(self) -> int | None:
        gi = self._selected_grasp()
        if gi is None:
            return None
        names = [p["name"] for p in self.grasps_json[gi]["poses"]]
        v = self.pose_dropdown.value
        return names.index(v) if v in names else None

    def _refresh_grasp_editor(self, grasp: str | None = None, pose: str | None = None) -> None:
        """Dropdowns and inputs from ``grasps_json``; then the gizmos."""
        with _counting(self._suspended), self.client.atomic():
            names = [g["name"] for g in self.grasps_json]
            self.grasp_dropdown.options = names or [NONE]
            self.grasp_dropdown.value = grasp if grasp in names else (names or [NONE])[0]
            gi = self._selected_grasp()
            self._sync_text(self.grasp_name, names[gi] if gi is not None else "")
            poses = self.grasps_json[gi]["poses"] if gi is not None else []
            pnames = [p["name"] for p in poses]
            self.pose_dropdown.options = pnames or [NONE]
            self.pose_dropdown.value = pose if pose in pnames else (pnames or [NONE])[0]
            self._fill_pose_inputs()
            for h in (self.delete_grasp_button, self.add_pose_button, self.grasp_name):
                h.disabled = gi is None
            pi = self._selected_pose()
            for h in (
                self.remove_pose_button,
                self.pose_up_button,
                self.pose_down_button,
                self.pose_name,
                self.pose_opening,
                self.pose_position,
                self.pose_rpy,
            ):
                h.disabled = pi is None
            self._show_version()
        self._rebuild_gizmos()

    def _fill_pose_inputs(self) -> None:
        gi, pi = self._selected_grasp(), self._selected_pose()
        if gi is None or pi is None:
            return
        p = self.grasps_json[gi]["poses"][pi]
        with _counting(self._suspended):
            self._sync_text(self.pose_name, p["name"])
            self.pose_opening.value = float(p.get("params", {}).get("opening", 0.08))
            self.pose_position.value = tuple(float(v) for v in p["position"])
            self.pose_rpy.value = tuple(
                round(float(v), 3) for v in drawing.quaternion_to_rpy(p["quaternion"])
            )

    def _sync_text(self, handle: Any, value: str) -> None:
        """Set a text input and make sure the browser shows it: viser sends nothing when the
        value is unchanged on the server, while the browser may still show a refused or a
        stale edit."""
        with _counting(self._suspended):
            if handle.value == value:
                handle.value = value + " "
            handle.value = value

    def _show_version(self, extra: str = "") -> None:
        state = "unsaved changes" if self.grasps_dirty else "saved"
        n = sum(len(g["poses"]) for g in self.grasps_json)
        self.annotate_info.content = (
            f"{len(self.grasps_json)} grasps, {n} poses — version {self.grasps_version}, "
            f"{state}.{(' ' + extra) if extra else ''}"
        )

    def _rebuild_gizmos(self) -> None:
        """One transform gizmo per control pose of the selected grasp (observation frame)."""
        for g in self.gizmos:
            g.remove()
        self.gizmos = []
        self._gizmo_generation += 1
        gi = self._selected_grasp()
        if gi is None or not self.show_gizmos.value or self.model is None:
            return
        generation = self._gizmo_generation
        scale = 0.6 * self._radius
        for j, p in enumerate(self.grasps_json[gi]["poses"]):
            pos, q = self.frame.apply_pose(p["position"], p["quaternion"])
            tc = self.client.scene.add_transform_controls(
                f"/edit/pose_{j}",
                scale=scale,
                depth_test=False,
                position=pos,
                wxyz=q,
                visible=self.show_grasps.value,
            )
            tc.on_update(
                lambda ev, j=j, gi=gi, tc=tc: self._guard(
                    lambda: self._on_gizmo(generation, gi, j, tc, ev)
                )
            )
            self.gizmos.append(tc)

    def _on_gizmo(self, generation: int, gi: int, j: int, tc: Any, event: Any) -> None:
        if generation != self._gizmo_generation:
            return  # a gizmo of an earlier layout
        self.move_pose(gi, j, np.asarray(tc.position), np.asarray(tc.wxyz), from_frame=True)
        if getattr(event, "phase", "end") in ("start", "end"):
            names = [p["name"] for p in self.grasps_json[gi]["poses"]]
            with _counting(self._suspended):
                self.pose_dropdown.value = names[j]
        self._fill_pose_inputs()

    def move_pose(
        self, gi: int, j: int, position: np.ndarray, wxyz: np.ndarray, *, from_frame: bool
    ) -> None:
        """Set pose ``j`` of grasp ``gi`` (given in the displayed frame if ``from_frame``)."""
        from shapespace.core.transforms import normalize_quaternion

        if from_frame:
            position, wxyz = self.frame.invert_pose(position, wxyz)
        with self._lock:
            p = self.grasps_json[gi]["poses"][j]
            p["position"] = [float(v) for v in position]
            p["quaternion"] = [float(v) for v in normalize_quaternion(wxyz)]
            self.grasps_dirty = True
        self._show_version()
        self.request_update()

    def _on_grasp_selected(self) -> None:
        if not self._suspended.depth:
            self._enable_gizmos()
            self._refresh_grasp_editor(self.grasp_dropdown.value)

    def _enable_gizmos(self) -> None:
        """Editing a grasp shows its gizmos (they are hidden while exploring)."""
        if not self.show_gizmos.value:
            with _counting(self._suspended):
                self.show_gizmos.value = True

    def _on_pose_selected(self) -> None:
        if self._suspended.depth:
            return
        self._fill_pose_inputs()

    def _valid_name(self, name: str, what: str) -> bool:
        if not NAME_PATTERN.match(name):
            self.say(
                f"{what} name {name!r}: use 1-64 letters, digits, spaces, '_', '-' or '.'",
                error=True,
                where=self.annotate_info,
            )
            return False
        return True

    def _on_grasp_renamed(self) -> None:
        if self._suspended.depth:
            return
        gi = self._selected_grasp()
        new = self.grasp_name.value.strip()
        if gi is None or new == self.grasps_json[gi]["name"]:
            return
        if not self._valid_name(new, "grasp"):
            self._sync_text(self.grasp_name, self.grasps_json[gi]["name"])
            return
        if new in [g["name"] for g in self.grasps_json]:
            self.say(f"a grasp named {new!r} exists already", error=True, where=self.annotate_info)
            self._sync_text(self.grasp_name, self.grasps_json[gi]["name"])
            return
        with self._lock:
            self.grasps_json[gi]["name"] = new
            self.grasps_dirty = True
        self._refresh_grasp_editor(new, self.pose_dropdown.value)

    def _on_pose_edited(self) -> None:
        if self._suspended.depth:
            return
        gi, pi = self._selected_grasp(), self._selected_pose()
        if gi is None or pi is None:
            return
        name = self.pose_name.value.strip()
        current = self.grasps_json[gi]["poses"][pi]["name"]
        if not self._valid_name(name, "pose"):
            self._sync_text(self.pose_name, current)
            return
        if name != current and name in [p["name"] for p in self.grasps_json[gi]["poses"]]:
            self.say(
                f"this grasp has a pose named {name!r} already",
                error=True,
                where=self.annotate_info,
            )
            self._sync_text(self.pose_name, current)
            return
        with self._lock:
            p = self.grasps_json[gi]["poses"][pi]
            renamed = name != p["name"]
            p["name"] = name
            params = dict(p.get("params", {}))
            params["opening"] = float(self.pose_opening.value)
            p["params"] = params
            p["position"] = [float(v) for v in self.pose_position.value]
            p["quaternion"] = [float(v) for v in drawing.rpy_to_quaternion(self.pose_rpy.value)]
            self.grasps_dirty = True
        if renamed:
            self._refresh_grasp_editor(self.grasp_dropdown.value, name)
        else:
            pos, q = self.frame.apply_pose(p["position"], p["quaternion"])
            if pi < len(self.gizmos):
                self.gizmos[pi].position, self.gizmos[pi].wxyz = pos, q
            self._show_version()
        self.request_update()

    def _unique(self, base: str, taken: Sequence[str]) -> str:
        k = 1
        while f"{base} {k}" in taken:
            k += 1
        return f"{base} {k}"

    def on_add_grasp(self) -> None:
        if self.model is None:
            return
        name = self._unique("grasp", [g["name"] for g in self.grasps_json])
        top = self._canonical[np.argmax(self._canonical[:, 2])]
        pose = {
            "name": "grasp",
            "position": [float(v) for v in top + np.array([0.0, 0.0, 0.1 * self._radius])],
            "quaternion": [0.0, 1.0, 0.0, 0.0],  # approach (+z of the gripper) downwards
            "params": {"opening": 0.08},
        }
        with self._lock:
            self.grasps_json.append({"name": name, "poses": [pose]})
            self.grasps_dirty = True
        self._enable_gizmos()
        self._refresh_grasp_editor(name)
        self.request_update()

    def on_delete_grasp(self) -> None:
        gi = self._selected_grasp()
        if gi is None:
            return
        with self._lock:
            del self.grasps_json[gi]
            self.grasps_dirty = True
        self._refresh_grasp_editor()
        self.request_update()

    def on_add_pose(self) -> None:
        gi = self._selected_grasp()
        if gi is None:
            return
        poses = self.grasps_json[gi]["poses"]
        pi = self._selected_pose()
        base = poses[pi if pi is not None else -1]
        new = {
            "name": self._unique("pose", [p["name"] for p in poses]),
            "position": list(
                np.asarray(base["position"])
                - 0.3 * self._radius * _approach_axis(base["quaternion"])
            ),
            "quaternion": list(base["quaternion"]),
            "params": dict(base.get("params", {})),
        }
        new["position"] = [float(v) for v in new["position"]]
        with self._lock:
            poses.insert((pi if pi is not None else len(poses) - 1) + 1, new)
            self.grasps_dirty = True
        self._refresh_grasp_editor(self.grasp_dropdown.value, new["name"])
        self.request_update()

    def on_remove_pose(self) -> None:
        gi, pi = self._selected_grasp(), self._selected_pose()
        if gi is None or pi is None:
            return
        if len(self.grasps_json[gi]["poses"]) == 1:
            self.say(
                "a grasp needs at least one pose; delete the grasp instead",
                error=True,
                where=self.annotate_info,
            )
            return
        with self._lock:
            del self.grasps_json[gi]["poses"][pi]
            self.grasps_dirty = True
        self._refresh_grasp_editor(self.grasp_dropdown.value)
        self.request_update()

    def on_move_pose(self, delta: int) -> None:
        gi, pi = self._selected_grasp(), self._selected_pose()
        if gi is None or pi is None:
            return
        poses = self.grasps_json[gi]["poses"]
        k = pi + delta
        if not 0 <= k < len(poses):
            return
        with self._lock:
            poses[pi], poses[k] = poses[k], poses[pi]
            self.grasps_dirty = True
        self._refresh_grasp_editor(self.grasp_dropdown.value, poses[k]["name"])
        self.request_update()

    def save_grasps(self, expected_version: int) -> None:
        """Save through the service (same path as PUT /models/{name}/grasps)."""
        name = self.model_name
        with self._lock:
            doc = {"grasps": copy.deepcopy(self.grasps_json)}
        self._saving = True  # our own save notifies the listener too
        try:
            version = self.service.put_grasps(name, doc, expected_version)
        except ConflictError:
            current, _ = self.service.get_grasps(name)
            with self._lock:
                self.conflict_version = int(current)
            self.overwrite_button.visible = True
            self.say(
                f"Not saved: someone else saved version {current} of the grasps of {name} "
                f"(you edited version {self.grasps_version}). Reload to see theirs (drops your "
                "changes) or Overwrite to replace them with yours.",
                error=True,
                where=self.annotate_info,
            )
            return
        finally:
            self._saving = False
        with self._lock:
            self.grasps_version = int(version)
            self.grasps_dirty = False
            self.conflict_version = None
        self.overwrite_button.visible = False
        self._show_version()
        self.say(f"Saved the grasps of {name} as version {version}.")

    def on_save(self) -> None:
        if self.model_name is not None:
            self.save_grasps(self.grasps_version)

    def on_overwrite(self) -> None:
        if self.model_name is not None and self.conflict_version is not None:
            self.save_grasps(self.conflict_version)

    def on_reload(self) -> None:
        if self.model_name is None:
            return
        version, grasps = self.service.get_grasps(self.model_name)
        with self._lock:
            self.grasps_json = [dict(g) for g in grasps]
            self.grasps_version = int(version)
            self.grasps_dirty = False
            self.conflict_version = None
        self.overwrite_button.visible = False
        self._refresh_grasp_editor(self.grasp_dropdown.value)
        self.request_update()
        self.say(f"Reloaded version {version} of the grasps of {self.model_name}.")

    def _on_service_event(self, event: str, name: str) -> None:
        """Another tab or the REST API saved grasps, or a model was added."""
        if self._closed:
            return
        try:
            if event == "model_added":
                names = self.service.model_names()
                current = self.model_dropdown.value
                self.model_dropdown.options = names
                if current in names:
                    self.model_dropdown.value = current
                first = self.service.default_model_name()
                if self.model is None and first is not None:
                    self.select_model(first)
            elif event == "grasps" and name == self.model_name and not self._saving:
                version, _ = self.service.get_grasps(name)
                if version == self.grasps_version:
                    return  # our own save
                if self.grasps_dirty:
                    self._show_version(
                        f"Someone else saved version {version}; reload or overwrite."
                    )
                else:
                    self.on_reload()
        except Exception:  # never let a listener break the service
            log.exception("viewer listener failed")

    # ------------------------------------------------------------------ lifecycle

    def close(self) -> None:
        self._closed = True
        self._unlisten()


def _approach_axis(wxyz: Sequence[float]) -> np.ndarray:
    from shapespace.core.transforms import quaternion_to_matrix

    return quaternion_to_matrix(np.asarray(wxyz, dtype=float))[:, 2]

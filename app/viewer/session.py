"""One browser tab of the explorer: the panel's tabs composed, and the state they share.

Every browser tab gets its own ``TabSession`` (built in ``on_client_connect`` on ``client.gui``
and ``client.scene``), so two tabs never fight over sliders or clouds. The session holds the
shared per-client state (model, latent, displayed frame, observed cloud, result, the grasp
document), the scene ``Layers``, the suspension of callbacks during programmatic updates, and
the recompute; the panel tabs are ``ExploreTab``, ``CompleteTab`` and ``AnnotateTab``
(one module each, seeing the session as ``tab.Session``).

Everything a front end shares with the REST API goes through the ``Service`` (interpolation,
completion, parsing of uploads, grasp load/save/warp); the slider path uses the service's
in-process model (``get_model``) with ``core.space.deform`` because it must be fast and
never solves.

Threads: viser runs plain ``def`` callbacks in a thread pool, concurrently. State lives under
``self.lock``; the scene update is coalesced (a burst of slider events gives one recompute
per finished one, always of the newest latent); setting many sliders at once is suspended and
followed by exactly one recompute.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from contextlib import AbstractContextManager
from typing import TYPE_CHECKING, Any

import numpy as np
import viser
from shapespace.app.viewer import drawing
from shapespace.app.viewer.annotate import AnnotateTab
from shapespace.app.viewer.complete import CompleteTab
from shapespace.app.viewer.explore import ExploreTab
from shapespace.app.viewer.frames import Rigid
from shapespace.app.viewer.layers import Layers
from shapespace.app.viewer.overlay import Reference, colorbar_html, distance_colors, scale_max_mm
from shapespace.app.viewer.surface_layer import POINTS_ONLY_NOTE
from shapespace.app.viewer.tab import Suspension, counting
from shapespace.core.data.grasps import Grasp
from shapespace.core.errors import ShapespaceError

if TYPE_CHECKING:
    from shapespace.app.service import Service

log = logging.getLogger("shapespace.viewer")

NO_MODELS = "(no models loaded)"


class TabSession:
    """The state and the controls of one connected client (browser tab)."""

    def __init__(
        self,
        client: viser.ClientHandle,
        service: Service,
        *,
        max_display_points: int = drawing.MAX_DISPLAY_POINTS,
    ) -> None:
        self.client = client
        self.service = service
        self.max_display_points = int(max_display_points)
        self.lock = threading.RLock()
        self._update_lock = threading.Lock()
        self._dirty = False
        self._updating = False
        self._suspended = Suspension()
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
        # error overlay references by kind ("observed", "true shape"), displayed frame
        self.references: dict[str, Reference] = {}
        self.error_median_mm: float | None = None  # of the last overlay drawn
        self.recompute_seconds: deque[float] = deque(maxlen=500)  # server side, per recompute
        # the editor's grasps prepared for warping, and what they were prepared from
        self._warp_key: tuple[Any, ...] | None = None
        self._prepared_warp: Any = None

        self.layers = Layers(client, self.max_display_points)
        client.scene.set_up_direction("+z")
        client.scene.configure_environment_map(None)
        self._build_panel()
        self.layers.add_nodes()
        self._unlisten = service.add_listener(self._on_service_event)
        first = service.default_model_name()
        if first is not None:
            self.select_model(first)
        else:
            self.say("No models are loaded: train one (`shapespace train`) or POST /models.")

    def _build_panel(self) -> None:
        gui = self.client.gui
        names = self.service.model_names()
        self.model_dropdown = gui.add_dropdown(
            "Model", names or [NO_MODELS], hint="The loaded shape models"
        )
        self.model_dropdown.on_update(lambda _: self.guard(self._on_model_dropdown))
        self.legend = gui.add_html(drawing.legend_html())
        self.status = gui.add_markdown("")
        self.layers.add_controls(gui, self.apply_visibility, lambda: self.guard(self.zoom_to_fit))
        self.layers.show_error.on_update(lambda _: self.guard(self._on_error_controls))
        self.layers.error_against.on_update(lambda _: self.guard(self._on_error_controls))
        self.layers.surface.show.on_update(lambda _: self.guard(self.request_update))
        tabs = gui.add_tab_group()
        with tabs.add_tab("Explore"):
            self.explore = ExploreTab(self, gui)
        with tabs.add_tab("Complete"):
            self.complete = CompleteTab(self, gui)
        with tabs.add_tab("Annotate"):
            self.annotate = AnnotateTab(self, gui)

    # ------------------------------------------------------------------ callbacks, messages

    @property
    def suspended(self) -> bool:
        """True while this thread is setting controls programmatically."""
        return self._suspended.depth > 0

    def suspend(self) -> AbstractContextManager[None]:
        """A block whose control updates fire no callbacks (in this thread)."""
        return counting(self._suspended)

    def say(self, text: str, *, error: bool = False, where: Any = None) -> None:
        """Show ``text`` in the status line (and in ``where``, a markdown handle)."""
        md = f"**Error:** {text}" if error else text
        self.messages.append(md)
        self.status.content = md
        if where is not None:
            where.content = md

    def guard(self, fn: Callable[[], Any]) -> None:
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

    def apply_visibility(self) -> None:
        """Show or hide every layer from the "Layers" checkboxes and the state."""
        with self.client.atomic():
            self.layers.apply_visibility(self.model is not None, self.observed is not None)
            self.annotate.set_gizmos_visible(self.layers.show_grasps.value)

    # ------------------------------------------------------------------ framing, overlay

    def zoom_to_fit(self) -> None:
        """Frame everything that is shown (canonical, shape, observed) and the grid."""
        L = self.layers
        with self.lock:
            parts = []
            if self.model is not None and L.show_shape.value and len(self.shape_points):
                parts.append(self.shape_points)
            if self.observed is not None and L.show_observed.value:
                parts.append(np.asarray(L.observed_pc.points, dtype=float))
            if self.model is not None and (L.show_canonical.value or not parts):
                parts.append(self.frame.apply(L.canonical))
        if parts:
            L.frame_camera(np.vstack(parts))

    def set_references(self, refs: dict[str, np.ndarray]) -> None:
        """The error overlay's reference clouds ``{kind: (N, 3)}`` (displayed frame)."""
        with self.lock:
            self.references = {k: Reference.of(v, k) for k, v in refs.items()}
        kinds = list(self.references) or ["observed"]
        with self.suspend():
            self.layers.error_against.options = kinds
            if self.layers.error_against.value not in kinds:
                self.layers.error_against.value = kinds[-1]  # the true shape when there is one
        self._on_error_controls()

    def _on_error_controls(self) -> None:
        if self.suspended:
            return
        self.request_update()

    def overlay_colors(self, points: np.ndarray) -> np.ndarray | None:
        """Error colours of the displayed subset of ``points (M, 3)``, or None (plain)."""
        L = self.layers
        ref = self.references.get(L.error_against.value) if L.show_error.value else None
        if ref is None:
            self.error_median_mm = None
            return None
        d = ref.distances(L.shown_shape(points))
        self.error_median_mm = float(np.median(d) * 1000.0)
        return distance_colors(d, scale_max_mm(L.radius))

    def vertex_colors(self, vertices: np.ndarray) -> np.ndarray | None:
        """Error colours of surface ``vertices (V, 3)`` on the points' colour bar, or None."""
        L = self.layers
        ref = self.references.get(L.error_against.value) if L.show_error.value else None
        if ref is None:
            return None
        return distance_colors(ref.distances(vertices), scale_max_mm(L.radius))

    def _surface(self, model: Any, x: np.ndarray, frame: Rigid) -> Any:
        """The completed mesh at latent ``x`` in the displayed ``frame`` (None: nothing
        completed, the layer off, or a points-only model, which the note says)."""
        from shapespace.core.space.surface import warp_surface

        surface = self.layers.surface
        with self.lock:
            done = self.result is not None
        if not done or model.surface is None:
            surface.say(POINTS_ONLY_NOTE if done else "")
            return None
        surface.say("")
        if not surface.show.value:
            return None
        return warp_surface(model, x, frame.wxyz, frame.translation, frame.scale)

    def _show_colorbar(self) -> None:
        L = self.layers
        on = L.show_error.value and self.error_median_mm is not None
        if on:
            L.colorbar.content = colorbar_html(
                scale_max_mm(L.radius), L.error_against.value, self.error_median_mm)
        if L.colorbar.visible != on:
            L.colorbar.visible = on

    # ------------------------------------------------------------------ model

    def _on_model_dropdown(self) -> None:
        if self.suspended:
            return
        name = self.model_dropdown.value
        if name != self.model_name and name not in (NO_MODELS,):
            self.select_model(name)

    def select_model(self, name: str) -> None:
        """Show model ``name``: its canonical, sliders at the mean, its saved grasps."""
        model = self.service.get_model(name)
        info = self.service.model_info(name)
        version, grasps = self.service.get_grasps(name)
        canonical = np.asarray(self.service.canonical(name)["points"], dtype=float)
        with self.lock:
            self.model_name, self.model, self.info = name, model, info
            self.latent = np.zeros(model.q)
            self.frame = Rigid()
            self.result = None
            self.grasps_json = [dict(g) for g in grasps]
            self.grasps_version = int(version)
            self.grasps_dirty = False
            self.conflict_version = None
            self.layers.set_model(canonical)
        with self.suspend(), self.client.atomic():
            if self.model_dropdown.value != name:
                self.model_dropdown.value = name
            self.layers.restyle()
            self.layers.draw_canonical(self.frame)
            for tab in (self.explore, self.complete, self.annotate):
                tab.on_model(name, model, info)
        self.say(f"Model **{name}** loaded.")
        self.set_references({})  # recomputes the scene
        self.apply_visibility()
        self.zoom_to_fit()

    def set_latent(self, latent: Sequence[float], *,
                   unless_changed: Callable[[], bool] | None = None) -> bool:
        """Set every slider (one message burst) and recompute the scene once; not when
        ``unless_changed()`` (called under ``self.lock`` with the write) is true. Whether
        it was set."""
        x = np.asarray(latent, dtype=float).copy()
        with self.lock:
            if unless_changed is not None and unless_changed():
                return False
            self.latent = x
        with self.suspend(), self.client.atomic():
            self.explore.show_latent(x)
        self.request_update()
        return True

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
        from shapespace.core.space import deform

        with self.lock:
            model, x, frame, name = self.model, self.latent.copy(), self.frame, self.model_name
            # a key, not a copy: the document changes only on edits, the latent on every move
            doc = json.dumps(self.grasps_json, sort_keys=True, default=float)
            grasps_key = (name, id(model), doc)
        if model is None:
            return
        t0 = time.perf_counter()
        model_points = deform(model, x)
        points = frame.apply(model_points)
        warped = self._warp(grasps_key, x, frame)
        mesh = self._surface(model, x, frame)
        with self.client.atomic():
            if mesh is None:
                self.layers.surface.clear()
            else:
                self.layers.surface.draw(mesh.vertices, mesh.faces,
                                         self.vertex_colors(mesh.vertices))
            self.layers.draw_shape(points, warped, self.overlay_colors(points))
            self._show_colorbar()
            self.explore.on_shape(model_points, x)
        with self.lock:
            self.shape_points = points
            self.warped = warped
            self.recomputes += 1
            self.recompute_seconds.append(time.perf_counter() - t0)

    def _warp(self, key: tuple[Any, ...], x: np.ndarray, frame: Rigid) -> tuple[Grasp, ...]:
        """The editor's grasps warped to latent ``x`` and the frame: prepared by the service
        once per (model, document) ``key``, then O(grasps × q) per slider move."""
        name, _, doc = key
        if key != self._warp_key:
            self._prepared_warp = self.service.prepare_warp(name, json.loads(doc))
            self._warp_key = key
        return self._prepared_warp.warp(
            x, rotation=frame.wxyz, translation=frame.translation, scale=frame.scale
        )

    # ------------------------------------------------------------------ service events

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
                self.complete.live.on_models()  # the Live camera folder's list too
                first = self.service.default_model_name()
                if self.model is None and first is not None:
                    self.select_model(first)
            elif event == "grasps":
                self.annotate.on_saved_elsewhere(name)
        except Exception:  # never let a listener break the service
            log.exception("viewer listener failed")

    # ------------------------------------------------------------------ lifecycle

    def close(self) -> None:
        self._closed = True
        self._unlisten()
        self.complete.close()

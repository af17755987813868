"""The Complete tab: an observed partial cloud (uploaded, a depth frame, or a simulated view
of a training or a new instance), its completion through the service, a grasp tried in
simulation, and the result's download.

Uploads are parsed and completed by the ``Service`` (as ``POST /models/{name}/complete``);
depth frames by ``Service.complete_depth`` (``depth_upload``): the fit comes back in the
camera frame and is shown table-down (``self.display``: camera → displayed frame, composed
with every fit frame); several frames (``look_again``) and the live feed (``live``) come
back in the base frame.
A simulated view uses ``core.data.categories`` (a new instance's mesh) and ``core.data.sampling``
(partial view, noise, misalignment); it keeps its sensor position, moved by the same
misalignment, and passes it to the fit as ``viewpoint``; uploads leave it to the fit.
A new instance's view also keeps its true mesh and the misalignment (mesh → view) for
**Try grasp** (``try_grasp``); uploads try grasps on the completed mesh (a model with a surface;
else the completed shape's convex hull).
"""

from __future__ import annotations

import json
import math
import re
import threading
import time
from typing import Any

import numpy as np
import viser
from shapespace.app.viewer import drawing
from shapespace.app.viewer.depth_upload import DepthUpload, mask_from_json
from shapespace.app.viewer.frames import Rigid, visible_points
from shapespace.app.viewer.live import LiveCamera
from shapespace.app.viewer.look_again import LookAgain
from shapespace.app.viewer.results import hypotheses, hypothesis_option, result_card_html
from shapespace.app.viewer.tab import Session
from shapespace.app.viewer.try_grasp import (
    TRUE_MESH,
    TrialObject,
    TryGrasp,
    hull_object,
    surface_object,
    view_transform,
)
from shapespace.core.errors import InvalidInputError, NotFoundError, ShapespaceError
from shapespace.core.fit.params import ORIENTATION_PRIOR

NEW_INSTANCE = "new random instance"


TRUE_SHAPE_POINTS = 4000  # samples of a simulated view's true surface (error overlay)


def placed_at(points: np.ndarray, canonical: np.ndarray | None) -> Rigid:
    """The frame that shows the model centred on an observed cloud ``(N, 3)`` before any
    fit (same orientation and size), so the two are framed together, not apart."""
    if canonical is None:
        return Rigid()
    c_obs = (points.min(axis=0) + points.max(axis=0)) / 2.0
    c_mod = (canonical.min(axis=0) + canonical.max(axis=0)) / 2.0
    return Rigid(translation=c_obs - c_mod)


class CompleteTab:
    """The controls of the Complete tab, built in the current GUI container."""

    def __init__(self, session: Session, gui: Any) -> None:
        self.s = session
        self._fitting = False
        guard = session.guard
        self.upload = gui.add_upload_button(
            "Upload partial cloud", icon=viser.Icon.UPLOAD, hint="PLY, PCD, XYZ/TXT or NPY"
        )
        self.upload.on_upload(lambda _: guard(self.on_upload))
        self.depth = DepthUpload(session, gui, self.on_depth_frame)
        self.kind: str | None = None  # "cloud", "view", "depth", "frames", "live": observed
        self.display = Rigid()  # the observation's frame -> the displayed one
        self.true_object: TrialObject | None = None  # a new instance's mesh, mesh -> view
        with gui.add_folder("Simulate a view"):
            self.view_source = gui.add_dropdown("Source", [NEW_INSTANCE])
            self.view_azimuth = gui.add_slider("Azimuth (deg)", -180, 180, 5, -60)
            self.view_elevation = gui.add_slider("Elevation (deg)", -10, 80, 5, 30)
            self.view_noise = gui.add_slider("Noise (mm)", 0.0, 10.0, 0.5, 1.0)
            self.view_shift = gui.add_slider("Shift (cm)", 0.0, 5.0, 0.5, 1.0)
            self.view_tilt = gui.add_slider("Tilt (deg)", 0.0, 67.5, 2.5, 11.25)
            self.view_seed = gui.add_number("Seed", 0, min=0, max=2**31 - 1, step=1)
            self.view_button = gui.add_button("Make view")
        self.view_button.on_click(lambda _: guard(self.on_make_view))
        self.look_again = LookAgain(session, gui, self)
        self.live = LiveCamera(session, gui, self)
        with gui.add_folder("Fit"):
            self.fit_energy = gui.add_dropdown("Energy", ["cpd", "paper"], initial_value="cpd")
            self.fit_scale = gui.add_checkbox("Estimate scale", True)
            self.fit_sensor = gui.add_text(
                "Sensor at (m)", "",
                hint="An uploaded cloud's sensor position, 'x y z' in the cloud's frame (0 0 0 "
                "for camera coordinates): the fit then keeps the shape out of what the sensor "
                "saw around the cloud. Empty: estimated. A simulated view's sensor is known")
            self.fit_prior = gui.add_checkbox(
                "Stands as canonical", False,
                hint="The object stands roughly like the model's canonical shape in the "
                "cloud's frame (a depth frame: in its camera pose's base frame; a simulated "
                "view: yes, up to its tilt): what the view leaves open, such as a hidden "
                "handle's side, is decided towards it")
            self.complete_button = gui.add_button("Complete shape", disabled=True)
            self.progress = gui.add_progress_bar(0.0, visible=False, animated=True)
            self.fit_info = gui.add_markdown("Upload a cloud or make a view, then complete it.")
            self.result_card = gui.add_html("", visible=False)
            self.hypothesis = gui.add_dropdown("Hypothesis", ["1: best fit"], visible=False,
                                               hint="Other poses that explain the view")
            self.download_button = gui.add_button(
                "Download result (PLY + JSON + mesh)", disabled=True, icon=viser.Icon.DOWNLOAD,
                hint="the completed points (PLY), the fit (JSON) and, when the model has a "
                "surface, the completed mesh (GLB)"
            )
        self.complete_button.on_click(lambda _: guard(self.on_complete))
        self.hypothesis.on_update(lambda _: guard(self.on_hypothesis))
        self.alternatives: list[Any] = []
        self.download_button.on_click(lambda _: guard(self.on_download))
        with gui.add_folder("Try grasp"):
            self.trial = TryGrasp(session, gui, self.trial_object, self.shown_fit)
        self.trial.grasp.on_update(lambda _: guard(self.trial.refresh))
        self.shown = 0  # the hypothesis shown (0: the result)

    def close(self) -> None:
        self.trial.playback.pause()
        self.live.close()

    def on_model(self, name: str, model: Any, info: dict[str, Any]) -> None:
        """Views of this model's instances; no result to download yet."""
        self.view_source.options = [NEW_INSTANCE, *model.instances]
        self.download_button.disabled = True
        self.trial.on_model([str(g["name"]) for g in self.s.grasps_json])
        self.live.on_model(name)

    # ------------------------------------------------------------------ observed cloud

    def set_observed(
        self, points: np.ndarray, label: str, viewpoint: np.ndarray | None = None,
        true_shape: np.ndarray | None = None, kind: str = "cloud",
        true_object: TrialObject | None = None,
    ) -> None:
        """Show an observed cloud (blue) with the model centred on it (unfitted), and frame
        both. ``viewpoint (3,)``: the sensor position of a simulated view, ``true_shape
        (K, 3)``: its true surface, both in the cloud's frame; ``kind``: ``cloud``,
        ``view``, ``depth`` or ``live``; ``true_object``: the view's mesh for Try grasp."""
        s, layers = self.s, self.s.layers
        pts = np.asarray(points, dtype=float)
        if kind not in ("depth", "frames"):
            self.depth.hide()
        self.display = Rigid.from_matrix(self.depth.display) if kind == "depth" else Rigid()
        # a depth frame is framed from its camera's side (the side it saw)
        layers.view_from = self.depth.display[:3, 3].copy() if kind == "depth" else (
            layers.view_from if kind == "frames" else None)
        self.trial.playback.clear()
        self.look_again.on_observed(kind)
        self.live.on_observed(kind)
        with s.lock:
            s.result = None
            self.kind, self.true_object = kind, true_object
            s.frame = placed_at(pts, layers.canonical)
            s.observed_viewpoint = None if viewpoint is None else np.asarray(viewpoint, float)
        with s.client.atomic():
            shown = layers.draw_observed(pts)
            if layers.canonical is not None:
                layers.draw_canonical(s.frame)
            self.complete_button.disabled = s.model is None
            self.download_button.disabled = True
            self.result_card.visible = False
            self.hypothesis.visible = False
        with s.lock:
            s.observed = pts  # after the display: observers see a finished state
        refs = {"observed": pts}
        if true_shape is not None:
            refs["true shape"] = np.asarray(true_shape, dtype=float)
        s.set_references(refs)  # recomputes the scene
        s.apply_visibility()
        note = "" if len(shown) == len(pts) else f" (showing {len(shown)})"
        self.fit_info.content = f"Observed: {label}, {len(pts)} points{note}."
        self.trial.refresh()
        s.say(f"Observed cloud ready: {label}.")
        s.zoom_to_fit()

    def on_upload(self) -> None:
        f = self.upload.value
        try:
            points, notes = self.s.service.parse_cloud(f.content, f.name)
        except ShapespaceError as exc:
            self.s.say(f"could not read {f.name!r}: {exc}", error=True, where=self.fit_info)
            return
        extra = f" ({'; '.join(notes)})" if notes else ""
        self.set_observed(points, f"{f.name}{extra}")

    def on_depth_frame(self, points: np.ndarray, label: str) -> None:
        """A depth frame was uploaded: its back-projected points (displayed frame)."""
        self.set_observed(points, label, kind="depth")

    def on_make_view(self) -> None:
        from shapespace.core.data.sampling import (
            add_noise,
            misalign,
            partial_view,
            random_axis_rotation,
            random_translation,
        )
        from shapespace.core.space import deform

        model = self.s.model
        if model is None:
            return
        seed = int(self.view_seed.value)
        rng = np.random.default_rng(seed)
        direction = drawing.direction_from_angles(
            self.view_azimuth.value, self.view_elevation.value
        )
        source = self.view_source.value
        if source == NEW_INSTANCE:
            from shapespace.core.data.categories import CATEGORIES

            category = CATEGORIES.get(model.category)
            if category is None:
                raise NotFoundError(
                    f"no generator for category {model.category!r}; use a training instance"
                )
            from shapespace.core.data.sampling import full_view

            mesh = category.make_mesh(category.sample_params(rng))
            true_mesh = (np.asarray(mesh.vertices, float), np.asarray(mesh.faces))
            radius = float(np.linalg.norm(mesh.vertices - mesh.centroid, axis=1).max())
            eye = mesh.centroid + 4.0 * radius * direction
            points = partial_view(mesh, direction, distance=4.0 * radius)
            truth = full_view(mesh, n_points=TRUE_SHAPE_POINTS)
            label = f"new {model.category} (seed {seed})"
        else:
            cloud = deform(model, self.s.info["training_latents"][source])
            center = cloud.mean(axis=0)
            radius = float(np.linalg.norm(cloud - center, axis=1).max())
            eye = center + 4.0 * radius * direction
            points = visible_points(cloud, eye)
            truth = cloud
            true_mesh = None
            label = f"{source} (model reconstruction)"
        points = add_noise(points, self.view_noise.value / 1000.0, rng)
        rotation = random_axis_rotation(np.radians(self.view_tilt.value), rng)
        shift = random_translation(self.view_shift.value / 100, rng)
        center = points.mean(axis=0)  # misalign rotates about it; the sensor moves along
        points = misalign(points, rotation, shift)
        eye = rotation @ (eye - center) + center + shift
        truth = (truth - center) @ rotation.T + center + shift  # the same rigid motion
        true_object = None if true_mesh is None else TrialObject(
            *true_mesh, view_transform(rotation, center, shift), TRUE_MESH)
        self.set_observed(
            points,
            f"{label}, view ({self.view_azimuth.value:g}°, {self.view_elevation.value:g}°), "
            f"noise {self.view_noise.value:g} mm, shift {self.view_shift.value:g} cm, "
            f"tilt {self.view_tilt.value:g}°",
            viewpoint=eye,
            true_shape=truth,
            kind="view",
            true_object=true_object,
        )

    # ------------------------------------------------------------------ fit

    def fit_options(self, kind: str | None, viewpoint: Any) -> dict[str, Any] | None:
        """The fit's options from the panel (None: an error was said)."""
        s = self.s
        options: dict[str, Any] = {
            "energy": self.fit_energy.value, "estimate_scale": bool(self.fit_scale.value)}
        if viewpoint is not None:  # a simulated view: its sensor is known
            options["viewpoint"] = [float(v) for v in viewpoint]
        elif kind == "cloud":
            try:
                sensor = sensor_position(self.fit_sensor.value)
            except InvalidInputError as exc:
                s.say(str(exc), error=True, where=self.fit_info)
                return None
            if sensor is not None:
                options["viewpoint"] = sensor
        if self.fit_prior.value and kind == "depth" and self.depth.frame.camera_pose is None:
            s.say("Stands as canonical: a depth frame needs its camera pose (the preference "
                  "is the robot base's); not used")
        elif self.fit_prior.value:
            options["rotation_prior"] = ORIENTATION_PRIOR
        return options

    def on_complete(self) -> None:
        kind = self.kind
        if kind == "frames":
            self.look_again.refit()
            return
        self.run_fit(kind, lambda name, observed, options: (
            self.depth.complete(name, options) if kind == "depth"
            else self.s.service.complete(name, observed, options)))

    def run_fit(self, kind: str | None, call: Any,
                show: Any = None) -> dict[str, Any] | None:
        """Run ``call(name, observed, options)`` (a completion through the service) with
        progress in the panel, then show its answer (``show(out)`` first, for what only this
        kind of observation has); the answer, or None."""
        s = self.s
        with s.lock:
            if self._fitting or s.observed is None or s.model is None:
                return None
            self._fitting = True
            observed, name, viewpoint = s.observed, s.model_name, s.observed_viewpoint
        options = self.fit_options(kind, viewpoint)
        if options is None:
            with s.lock:
                self._fitting = False
            return None
        stop = threading.Event()
        t0 = time.perf_counter()

        def tick() -> None:  # visible progress while the worker process fits
            while not stop.wait(0.5):
                self.fit_info.content = f"Fitting… {time.perf_counter() - t0:.1f} s"

        with s.client.atomic():
            self.complete_button.disabled = True
            self.progress.visible = True
            self.progress.value = 100.0
            self.fit_info.content = "Fitting…"
        ticker = threading.Thread(target=tick, daemon=True, name="viewer-fit-ticker")
        ticker.start()
        try:
            out = call(name, observed, options)
        except ShapespaceError as exc:
            stop.set()
            ticker.join()
            s.say(f"completion failed: {exc}", error=True, where=self.fit_info)
            return None
        finally:
            stop.set()
            with s.client.atomic():
                self.progress.visible = False
                self.complete_button.disabled = False
            with s.lock:
                self._fitting = False
        ticker.join()
        with s.lock:
            if s.model_name != name or s.observed is not observed:
                return None  # the user moved on while it ran
        if kind == "depth":
            self.show_depth_result(out)
        if show is not None:
            show(out)
        with s.lock:
            s.result = out
        self.alternatives = hypotheses(out)
        with s.suspend(), s.client.atomic():
            options = [hypothesis_option(k, h) for k, h in enumerate(self.alternatives)]
            self.hypothesis.options = options
            self.hypothesis.value = options[0]
            self.hypothesis.visible = len(options) > 1
            self.download_button.disabled = False
            self.result_card.content = result_card_html(out)
            self.result_card.visible = True
            self.fit_info.content = ""
        self.show_hypothesis(0)
        self.trial.refresh()
        where = "in the base frame" if out.get("camera_pose") is not None else (
            "table down (the support plane's up)" if out.get("up") is not None else
            "image up")
        if kind == "frames":
            s.say(f"Fused result: {out.get('frames')} depth frames fitted together, in the "
                  "base frame (each camera an orange frustum).")
        elif kind == "depth" and self.depth.draw_next_view(out):
            s.say(f"Depth frame completed, shown {where}; the fit is flagged: the green "
                  "frustum is the view that would best settle it (next_view in the download"
                  "; Take this view on a simulated scene).")
        elif kind == "depth":
            s.say(f"Depth frame completed, shown {where}: the mask used is red in the "
                  "image, the camera is the orange frustum.")
        elif out.get("ambiguous"):
            s.say("Completion done, but the pose is ambiguous from this view (see the "
                  "notes): check the grasps, or look from another side.")
        else:
            s.say("Completion done: observed (blue), completed (green), canonical (red).")
        self.look_again.on_result(kind, out)
        return out

    def show_depth_result(self, out: dict[str, Any]) -> None:
        """The mask the fit used: tinted in the image, and the blue points it selects."""
        mask = mask_from_json(out["mask"])
        self.depth.show_image(mask)
        self.display = Rigid.from_matrix(self.depth.show_result(out))
        self.s.layers.view_from = self.depth.display[:3, 3].copy()
        pts = self.depth.masked_points(mask)
        s = self.s
        with s.client.atomic():
            s.layers.draw_observed(pts)
        with s.lock:
            s.observed = pts
        refs = {"observed": pts}
        if "true shape" in s.references:  # a simulated scene's
            refs["true shape"] = s.references["true shape"].points
        s.set_references(refs)
        s.apply_visibility()

    def trial_object(self) -> tuple[TrialObject | None, str]:
        """What Try grasp runs on now, or ``(None, why not)``."""
        s = self.s
        with s.lock:
            kind, result, true_object = self.kind, s.result, self.true_object
        if kind == "view":
            if true_object is None:
                return None, ("A view of a training instance has no mesh (the model keeps "
                              "clouds only): make a view of a new random instance.")
            return true_object, ""
        if result is None:
            return None, "Complete the shape first."
        if kind == "live":
            return None, "Stop the live feed and complete a frame to try a grasp."
        up = result.get("up") if kind in ("depth", "frames") else None
        if up is not None:  # the answer's frame -> the displayed one
            up = self.display.rotation @ np.asarray(up, dtype=float)
        if kind == "depth" and up is None:
            return None, ("The up direction of this frame is unknown (no camera pose, no "
                          "table found): the simulation needs gravity.")
        up = (0.0, 0.0, 1.0) if up is None else up
        model = s.service.get_model(s.model_name)
        if model.surface is not None:  # the shown hypothesis's completed mesh
            return surface_object(model, self.shown_fit(), up), ""
        with s.lock:  # the shown hypothesis's completed shape (observation frame)
            shape = np.asarray(s.shape_points if len(s.shape_points) else result["points"])
        return hull_object(shape, up), ""

    def shown_fit(self) -> dict[str, Any]:
        """The shown hypothesis as a fit ``{latent, rotation, translation, scale}`` in the
        displayed frame (the frame of ``trial_object``)."""
        h = self.alternatives[self.shown]
        f = self.display.after(Rigid.from_fit(h.rotation, h.translation, h.scale))
        return {"latent": h.latent.tolist(), "rotation": f.wxyz.tolist(),
                "translation": f.translation.tolist(), "scale": float(f.scale)}

    def show_hypothesis(self, k: int) -> None:
        """Show alternative ``k`` (0: the result) in 3D: its frame, latent, grasps."""
        s = self.s
        h = self.alternatives[k]
        self.shown = k
        with s.lock:
            s.frame = self.display.after(Rigid.from_fit(h.rotation, h.translation, h.scale))
        s.layers.draw_canonical(s.frame)
        s.set_latent(h.latent)
        s.zoom_to_fit()

    def on_hypothesis(self) -> None:
        if self.s.suspended or not self.alternatives:
            return
        options = list(self.hypothesis.options)
        if self.hypothesis.value in options:
            self.show_hypothesis(options.index(self.hypothesis.value))

    # ------------------------------------------------------------------ download

    def result_files(self) -> tuple[bytes, bytes]:
        """The completed cloud as PLY and the full result as JSON."""
        from shapespace.core.data.io import cloud_to_bytes

        result = self.s.result
        if result is None:
            raise NotFoundError("nothing completed yet")
        ply = cloud_to_bytes(np.asarray(result["points"], dtype=float), "ply")
        doc = dict(result)
        doc["completed_ply"] = "completed.ply"
        return ply, (json.dumps(doc, indent=1) + "\n").encode()

    def mesh_file(self) -> bytes | None:
        """The completed mesh as GLB (``None`` for a model with points only)."""
        result, model = self.s.result, self.s.model
        if result is None or model is None or model.surface is None:
            return None
        data, _ = self.s.service.completed_mesh(self.s.model_name, result, "glb")
        return data

    def on_download(self) -> None:
        ply, doc = self.result_files()
        self.s.client.send_file_download("completed.ply", ply, save_immediately=True)
        self.s.client.send_file_download("completion.json", doc, save_immediately=True)
        mesh = self.mesh_file()
        if mesh is not None:
            self.s.client.send_file_download("completed_mesh.glb", mesh, save_immediately=True)


def sensor_position(text: str) -> list[float] | None:
    """The "Sensor at" field: ``[x, y, z]`` metres from ``"x y z"`` (spaces or commas), or
    ``None`` when empty; ``InvalidInputError`` for anything else."""
    parts = [p for p in re.split(r"[\s,;]+", text.strip().strip("[]()")) if p]
    if not parts:
        return None
    try:
        xyz = [float(p) for p in parts]
    except ValueError:
        xyz = []
    if len(xyz) != 3 or not all(math.isfinite(v) for v in xyz):
        raise InvalidInputError(f"Sensor at: expected three numbers 'x y z' in metres, got "
                                f"{text.strip()[:40]!r}")
    return xyz

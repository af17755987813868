"""The Complete tab's **Try grasp**: one of the model's grasps, placed by the shown fit, run
in MuJoCo through ``Service.grasp_trial`` and played back (``playback.Playback``).

What the trial runs on (``TrialObject``) is said in the panel every time:

- a simulated view of a new instance: its **true mesh** (the mesh the view was cut from),
  with ``to_observation`` = the view's misalignment (mesh → view frame, ``view_transform``);
- an uploaded cloud or depth frame: the true object is unknown, so the trial runs on the
  **completed mesh** (``surface_object``: the model's closed surface through the shown fit)
  when the model has a surface, else on the **convex hull of the completed shape**
  (``hull_object``), turned so that the fit's up direction is +z (the trial's gravity is
  along the mesh's -z). A hull fills a mug's cup and the hole of its handle, so a grasp that
  would hold the real object may fail on it.
- a view of a training instance has no mesh (the model keeps clouds only): no trial.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from shapespace.app.viewer.playback import Playback
from shapespace.app.viewer.tab import NONE, Session
from shapespace.core.errors import InvalidInputError, ShapespaceError

TRUE_MESH = "the true mesh of the simulated instance"
HULL = "the convex hull of the completed shape (not the real object)"
SURFACE = "the completed mesh (the model's surface through the fit; not the real object)"


@dataclass(frozen=True)
class TrialObject:
    """A mesh to try grasps on: ``vertices (V, 3)``, ``faces (F, 3)`` in its own z-up frame,
    ``to_observation (4, 4)`` mesh → the observation's (displayed) frame, and ``label``."""

    vertices: np.ndarray
    faces: np.ndarray
    to_observation: np.ndarray
    label: str

    def ply_bytes(self) -> bytes:
        import trimesh

        mesh = trimesh.Trimesh(self.vertices, self.faces, process=False)
        return mesh.export(file_type="ply")


def view_transform(rotation: np.ndarray, center: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """The 4×4 of ``core.data.sampling.misalign``'s ``x' = R (x - c) + c + t``."""
    R = np.asarray(rotation, dtype=float)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(center, float) - R @ np.asarray(center, float) + np.asarray(shift, float)
    return T


def upright_transform(up: Any) -> np.ndarray:
    """A rigid 4×4 (observation → upright) that turns ``up`` onto +z about the origin."""
    from shapespace.core.transforms import upright_rotation

    T = np.eye(4)
    T[:3, :3] = upright_rotation(up)
    return T


def hull_object(points: np.ndarray, up: Any = (0.0, 0.0, 1.0)) -> TrialObject:
    """The convex hull of a completed shape ``(M, 3)`` (observation frame) as a trial
    object in the upright frame of ``up`` (observation frame; default +z)."""
    import trimesh

    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 4 or not np.all(np.isfinite(pts)):
        raise InvalidInputError("the completed shape has too few points for a hull")
    U = upright_transform(up)
    hull = trimesh.PointCloud(pts @ U[:3, :3].T).convex_hull
    return TrialObject(np.asarray(hull.vertices, float), np.asarray(hull.faces, np.int64),
                       np.linalg.inv(U), HULL)


def surface_object(model: Any, fit: dict[str, Any], up: Any = (0.0, 0.0, 1.0)) -> TrialObject:
    """The completed mesh of ``fit`` (``{latent, rotation, translation, scale}``, observation
    frame; ``core.space.surface.warp_surface``) as a trial object in the upright frame of
    ``up`` (observation frame; default +z)."""
    from shapespace.core.space.surface import warp_surface

    mesh = warp_surface(model, np.asarray(fit["latent"], float),
                        np.asarray(fit["rotation"], float),
                        np.asarray(fit["translation"], float), float(fit["scale"]))
    U = upright_transform(up)
    return TrialObject(np.asarray(mesh.vertices, float) @ U[:3, :3].T,
                       np.asarray(mesh.faces, np.int64), np.linalg.inv(U), SURFACE)


class TryGrasp:
    """The grasp dropdown, the Try grasp button and the playback (current GUI container).

    ``source()`` → the ``TrialObject`` for the current observation or a reason why there is
    none; ``fit()`` → the shown hypothesis ``{latent, rotation, translation, scale}``."""

    def __init__(self, session: Session, gui: Any, source: Any, fit: Any) -> None:
        self.s = session
        self._source, self._fit = source, fit
        self._running = False
        self.grasp = gui.add_dropdown("Grasp to try", [NONE], hint="One of the model's grasps")
        self.button = gui.add_button("Try grasp", disabled=True,
                                     hint="Run the grasp in the physics simulation")
        self.info = gui.add_markdown("")
        self.playback = Playback(session.client, gui,
                                 lambda exc: session.say(f"playback: {exc}", error=True))
        self.button.on_click(lambda _: session.guard(self.on_try))
        self.last: dict[str, Any] | None = None  # the last trial's answer (tests read it)
        self.last_object: TrialObject | None = None

    def on_model(self, names: list[str]) -> None:
        """The model's saved grasps; a new model clears the playback."""
        self.grasp.options = names or [NONE]
        self.grasp.value = (names or [NONE])[0]
        self.playback.clear()
        self.refresh()

    def refresh(self) -> None:
        """Enable the button when there is a fit, a grasp and an object; say why not."""
        obj, why = self._source()
        ready = self.s.result is not None and self.grasp.value != NONE and obj is not None
        self.button.disabled = not ready or self._running
        if self._running:
            return
        if self.s.result is None:
            self.info.content = "Complete a view first, then try a grasp in simulation."
        elif obj is None:
            self.info.content = why
        elif self.grasp.value == NONE:
            self.info.content = "This model has no saved grasps."
        else:
            self.info.content = f"Try grasp runs on {obj.label}."

    def on_try(self) -> None:
        from shapespace.app.service import TrialInput

        s = self.s
        with s.lock:
            if self._running or s.result is None:
                return
            self._running = True
            name, result = s.model_name, s.result
        try:
            obj, why = self._source()
            if obj is None:
                raise InvalidInputError(why)
            grasp = self.grasp.value
            self.button.disabled = True
            path = s.service.new_upload_path()
            stop = threading.Event()
            t0 = time.perf_counter()

            def tick() -> None:
                while not stop.wait(0.5):
                    self.info.content = (f"Simulating *{grasp}* on {obj.label}… "
                                         f"{time.perf_counter() - t0:.0f} s")

            ticker = threading.Thread(target=tick, daemon=True, name="viewer-trial-ticker")
            ticker.start()
            try:
                path.write_bytes(obj.ply_bytes())
                out = s.service.grasp_trial(name, TrialInput(
                    mesh=path, mesh_name="object.ply", grasp=grasp, fit=self._fit(),
                    to_observation=obj.to_observation.tolist()))
            finally:
                stop.set()
                ticker.join()
                path.unlink(missing_ok=True)
        except ShapespaceError as exc:
            self._running = False
            self.refresh()
            s.say(f"grasp trial failed: {exc}", error=True, where=self.info)
            return
        finally:
            self._running = False
        if s.result is not result or s.model_name != name:
            self.refresh()
            return  # the user moved on
        self.last, self.last_object = out, obj
        self.refresh()
        self.info.content = f"Ran on {obj.label} ({float(out['seconds']):.1f} s to simulate)."
        self.playback.load(out, obj.vertices, obj.faces, obj.to_observation, obj.label)
        s.say(f"Grasp trial: {out['outcome']} ({out['cause'].replace('_', ' ')}).")

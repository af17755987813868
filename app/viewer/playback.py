"""Playback of a grasp trial (``Service.grasp_trial``) in the 3D scene: the gripper's boxes
(``core.grasping.physics.gripper.gripper_boxes``), its fingers and the object mesh, moved along the
recorded trajectory, with a play/pause button, a time slider and the outcome in words.

The trial runs in the mesh's frame (gravity along its -z, the table under its lowest point);
the scene shows it in the displayed frame through one parent node ``/trial`` whose pose is the
mesh → displayed frame transform, so every body below it is posed in mesh coordinates exactly
as recorded. Bodies: ``/trial/object`` (the mesh at ``object_pos``/``object_quat``: a vertex
``v`` is at ``R(q) v + p``), ``/trial/hand`` (the hand frame = the grasp pose frame), its
fingers ``/trial/hand/finger_left`` at ``-q_left`` and ``/trial/hand/finger_right`` at
``+q_right`` along the hand's x (the MJCF's slide joints), and a thin table box.

Pure parts (``Trajectory``, ``outcome_markdown``, ``matrix_pose``) have no viser state.
"""

from __future__ import annotations

import html
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from shapespace.core.errors import InvalidInputError
from shapespace.core.transforms import matrix_to_quaternion

FPS = 25.0  # playback frames per second (real time)
OBJECT_COLOR = (120, 160, 200)
HAND_COLOR = (90, 94, 107)
PAD_COLOR = (38, 38, 38)
TABLE_COLOR = (200, 185, 160)

CAUSE_WORDS = {
    "success": "the gripper lifted the object and held it",
    "collision": "the hand hit the object or the table before it reached the grasp pose",
    "empty_closure": "the fingers closed without both touching the object",
    "slip": "the object slipped out of the fingers while being lifted or held",
}


@dataclass(frozen=True)
class Trajectory:
    """A trial's recorded motion (``T`` samples, mesh frame): ``times (T,)`` s,
    ``hand_pos (T, 3)``, ``hand_quat (T, 4)`` wxyz, ``fingers (T, 2)`` pad offsets (m),
    ``object_pos (T, 3)``, ``object_quat (T, 4)``."""

    times: np.ndarray
    hand_pos: np.ndarray
    hand_quat: np.ndarray
    fingers: np.ndarray
    object_pos: np.ndarray
    object_quat: np.ndarray

    @classmethod
    def from_json(cls, doc: dict[str, Any]) -> Trajectory:
        """From the ``trajectory`` of ``Service.grasp_trial``; ``InvalidInputError`` on
        missing, ragged or non-finite arrays."""
        widths = {"times": None, "hand_pos": 3, "hand_quat": 4, "fingers": 2,
                  "object_pos": 3, "object_quat": 4}
        arrays = {}
        for key, width in widths.items():
            try:
                a = np.asarray(doc[key], dtype=float)
            except (KeyError, TypeError, ValueError) as exc:
                raise InvalidInputError(f"trajectory: bad or missing {key!r}") from exc
            want = (len(a),) if width is None else (len(a), width)
            if a.shape != want or not np.all(np.isfinite(a)):
                raise InvalidInputError(f"trajectory: {key!r} has shape {a.shape}")
            arrays[key] = a
        n = {len(a) for a in arrays.values()}
        if len(n) != 1 or n == {0}:
            raise InvalidInputError("trajectory: arrays of different lengths or empty")
        return cls(**arrays)

    @property
    def duration(self) -> float:
        return float(self.times[-1])

    def index_at(self, t: float) -> int:
        """The last sample at or before time ``t`` (clamped to the recording)."""
        k = int(np.searchsorted(self.times, float(t), side="right")) - 1
        return int(np.clip(k, 0, len(self.times) - 1))


def matrix_pose(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(wxyz (4,), position (3,))`` of a rigid 4×4."""
    T = np.asarray(T, dtype=float)
    return matrix_to_quaternion(T[:3, :3]), T[:3, 3].copy()


def phase_at(phases: list[dict[str, Any]], t: float) -> str:
    """The name of the trial phase running at time ``t`` (``phases``: ``[{name, time}]``)."""
    name = ""
    for p in phases:
        if float(p["time"]) <= t + 1e-9:
            name = str(p["name"])
    return name


def outcome_markdown(result: dict[str, Any], label: str) -> str:
    """The outcome of a trial in plain words (``label``: what it was run on)."""
    ok = result.get("outcome") == "success"
    cause = str(result.get("cause", ""))
    words = CAUSE_WORDS.get(cause, cause.replace("_", " "))
    detail = str(result.get("detail") or "")
    lifted = 100.0 * float(result.get("lifted", 0.0))
    head = "**Success**" if ok else "**Failure**"
    text = (f"{head} — grasp *{html.escape(str(result.get('grasp', '')))}* on "
            f"{html.escape(label)}: {words}")
    if detail and detail != cause:
        text += f" ({html.escape(detail)})"
    text += f". Lifted {lifted:.1f} cm; simulated {float(result.get('sim_time', 0.0)):.1f} s."
    return text


class Playback:
    """The playback controls (built in the current GUI container) and the trial's scene
    nodes of one client."""

    def __init__(self, client: Any, gui: Any, on_error: Any) -> None:
        self.client = client
        self._on_error = on_error
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.trajectory: Trajectory | None = None
        self.phases: list[dict[str, Any]] = []
        self.result: dict[str, Any] | None = None
        self.shown_index = -1  # the sample drawn last (tests read it)
        self.outcome = gui.add_markdown("", visible=False)
        self.play_button = gui.add_button("Play", visible=False, hint="Play / pause the trial")
        self.time_slider = gui.add_slider("Trial time (s)", 0.0, 1.0, 0.02, 0.0, visible=False)
        self.phase_info = gui.add_markdown("", visible=False)
        self.play_button.on_click(lambda _: self._guard(self.toggle))
        self.time_slider.on_update(lambda _: self._guard(self._on_slider))
        self._setting = threading.local()
        self.nodes: dict[str, Any] = {}

    def _guard(self, fn: Any) -> None:
        try:
            fn()
        except Exception as exc:  # keep the tab alive
            self._on_error(exc)

    @property
    def playing(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # ------------------------------------------------------------------ scene

    def load(self, result: dict[str, Any], vertices: np.ndarray, faces: np.ndarray,
             to_display: np.ndarray, label: str) -> None:
        """Show trial ``result`` (``Service.grasp_trial``) of the mesh ``vertices (V, 3)``,
        ``faces (F, 3)`` (mesh frame); ``to_display`` (4, 4): mesh → displayed frame."""
        from shapespace.core.grasping.physics.gripper import gripper_boxes

        traj = Trajectory.from_json(result["trajectory"])
        self.pause()
        scene = self.client.scene
        wxyz, pos = matrix_pose(to_display)
        v = np.asarray(vertices, dtype=np.float32)
        lo, hi = v.min(axis=0), v.max(axis=0)
        size = float(max(hi[0] - lo[0], hi[1] - lo[1]) * 2.5 + 0.3)
        with self.client.atomic():
            self.nodes["root"] = scene.add_frame("/trial", show_axes=False, wxyz=wxyz,
                                                 position=pos)
            self.nodes["table"] = scene.add_box(
                "/trial/table", TABLE_COLOR, (size, size, 0.004), opacity=0.5,
                position=((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2] - 0.002))
            self.nodes["object"] = scene.add_mesh_simple(
                "/trial/object", v, np.asarray(faces, dtype=np.int32), color=OBJECT_COLOR,
                flat_shading=True, side="double")
            self.nodes["hand"] = scene.add_frame("/trial/hand", show_axes=False)
            for body in ("finger_left", "finger_right"):
                self.nodes[body] = scene.add_frame(f"/trial/hand/{body}", show_axes=False)
            for box in gripper_boxes():
                parent = "/trial/hand" if box.body == "hand" else f"/trial/hand/{box.body}"
                color = PAD_COLOR if box.name.startswith("pad") else HAND_COLOR
                scene.add_box(f"{parent}/{box.name}", color, tuple(2.0 * box.half_size),
                              position=tuple(box.position))
            self.outcome.content = outcome_markdown(result, label)
            self.outcome.visible = True
            self.time_slider.max = max(traj.duration, 0.02)
            self.play_button.visible = self.time_slider.visible = True
            self.phase_info.visible = True
        with self._lock:
            self.trajectory, self.phases, self.result = traj, list(result.get("phases", [])), result
        self.set_time(0.0)
        self.play()

    def clear(self) -> None:
        """Remove the trial from the scene and hide the controls."""
        self.pause()
        root = self.nodes.pop("root", None)
        self.nodes.clear()
        with self._lock:
            self.trajectory, self.result = None, None
        if root is not None:
            root.remove()  # removes its children too
        with self.client.atomic():
            for h in (self.outcome, self.play_button, self.time_slider, self.phase_info):
                h.visible = False

    def show_index(self, k: int) -> None:
        """Pose every body at sample ``k``."""
        traj = self.trajectory
        if traj is None or not self.nodes:
            return
        ql, qr = traj.fingers[k]
        with self.client.atomic():
            self.nodes["object"].position = traj.object_pos[k]
            self.nodes["object"].wxyz = traj.object_quat[k]
            self.nodes["hand"].position = traj.hand_pos[k]
            self.nodes["hand"].wxyz = traj.hand_quat[k]
            self.nodes["finger_left"].position = (-float(ql), 0.0, 0.0)
            self.nodes["finger_right"].position = (float(qr), 0.0, 0.0)
            t = float(traj.times[k])
            self.phase_info.content = f"t = {t:.2f} s · {phase_at(self.phases, t) or 'start'}"
        self.shown_index = k

    def set_time(self, t: float) -> None:
        """Move the slider (without pausing) and draw the sample at ``t``."""
        traj = self.trajectory
        if traj is None:
            return
        self._setting.on = True
        try:
            self.time_slider.value = float(np.clip(t, 0.0, traj.duration))
        finally:
            self._setting.on = False
        self.show_index(traj.index_at(t))

    def _on_slider(self) -> None:
        if getattr(self._setting, "on", False) or self.trajectory is None:
            return
        self.pause()  # the user scrubs: stop the clock
        self.show_index(self.trajectory.index_at(self.time_slider.value))

    # ------------------------------------------------------------------ clock

    def toggle(self) -> None:
        if self.playing:
            self.pause()
        else:
            if self.trajectory is not None and self.time_slider.value >= self.trajectory.duration:
                self.set_time(0.0)  # at the end: play again from the start
            self.play()

    def play(self) -> None:
        if self.trajectory is None or self.playing:
            return
        self._stop = stop = threading.Event()
        self.play_button.label = "Pause"
        self._thread = threading.Thread(target=self._run, args=(stop,), daemon=True,
                                        name="viewer-trial-playback")
        self._thread.start()

    def pause(self) -> None:
        self._stop.set()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=2.0)
        self._thread = None
        self.play_button.label = "Play"

    def _run(self, stop: threading.Event) -> None:
        t0 = time.perf_counter() - float(self.time_slider.value)
        try:
            while not stop.wait(1.0 / FPS):
                traj = self.trajectory
                if traj is None:
                    return
                t = time.perf_counter() - t0
                self.set_time(t)
                if t >= traj.duration:
                    break
        except Exception as exc:  # a closed client: nothing to draw on
            self._on_error(exc)
        finally:
            if not stop.is_set():
                self.play_button.label = "Play"

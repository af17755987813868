"""The Annotate tab: the grasp editor (grasps, their ordered control poses, numeric inputs and
drag gizmos) and saving through the service with optimistic versions.

The document edited is the session's ``grasps_json`` (model frame, the JSON of
``GET /models/{name}/grasps``); poses are shown in the session's displayed ``frame`` and
edits from gizmos are mapped back. A save is ``Service.put_grasps`` with the version the
edit started from: when someone else saved meanwhile, the tab offers Reload or Overwrite.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import Any

import numpy as np
import viser
from shapespace.app.viewer import drawing
from shapespace.app.viewer.tab import NONE, Session
from shapespace.core.data.grasps import NAME_PATTERN
from shapespace.core.errors import ConflictError
from shapespace.core.transforms import normalize_quaternion, quaternion_to_matrix


def unique_name(base: str, taken: Sequence[str]) -> str:
    """``"base k"`` with the smallest ``k >= 1`` not in ``taken``."""
    k = 1
    while f"{base} {k}" in taken:
        k += 1
    return f"{base} {k}"


def approach_axis(wxyz: Sequence[float]) -> np.ndarray:
    """The approach direction ``(3,)`` of a pose: the +z axis of its rotation."""
    return quaternion_to_matrix(np.asarray(wxyz, dtype=float))[:, 2]


class AnnotateTab:
    """The controls of the Annotate tab, built in the current GUI container."""

    def __init__(self, session: Session, gui: Any) -> None:
        self.s = session
        self.gizmos: list[Any] = []
        self._gizmo_generation = 0
        self.saving = False  # our own save notifies the service's listeners too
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

        guard = session.guard
        self.grasp_dropdown.on_update(lambda _: guard(self._on_grasp_selected))
        self.pose_dropdown.on_update(lambda _: guard(self._on_pose_selected))
        self.grasp_name.on_update(lambda _: guard(self._on_grasp_renamed))
        for h in (self.pose_name, self.pose_opening, self.pose_position, self.pose_rpy):
            h.on_update(lambda _: guard(self._on_pose_edited))
        self.show_gizmos.on_update(lambda _: guard(self._rebuild_gizmos))
        self.add_grasp_button.on_click(lambda _: guard(self.on_add_grasp))
        self.delete_grasp_button.on_click(lambda _: guard(self.on_delete_grasp))
        self.add_pose_button.on_click(lambda _: guard(self.on_add_pose))
        self.remove_pose_button.on_click(lambda _: guard(self.on_remove_pose))
        self.pose_up_button.on_click(lambda _: guard(lambda: self.on_move_pose(-1)))
        self.pose_down_button.on_click(lambda _: guard(lambda: self.on_move_pose(+1)))
        self.save_button.on_click(lambda _: guard(self.on_save))
        self.reload_button.on_click(lambda _: guard(self.on_reload))
        self.overwrite_button.on_click(lambda _: guard(self.on_overwrite))

    def on_model(self, name: str, model: Any, info: dict[str, Any]) -> None:
        """The editor shows the new model's saved grasps (the session loaded them)."""
        self.refresh()

    def set_gizmos_visible(self, visible: bool) -> None:
        for g in self.gizmos:
            g.visible = visible

    # ------------------------------------------------------------------ selection

    def selected_grasp(self) -> int | None:
        """Index of the grasp chosen in the dropdown, or None."""
        names = [g["name"] for g in self.s.grasps_json]
        v = self.grasp_dropdown.value
        return names.index(v) if v in names else None

    def selected_pose(self) -> int | None:
        """Index of the pose chosen in the dropdown (within the selected grasp), or None."""
        gi = self.selected_grasp()
        if gi is None:
            return None
        names = [p["name"] for p in self.s.grasps_json[gi]["poses"]]
        v = self.pose_dropdown.value
        return names.index(v) if v in names else None

    def refresh(self, grasp: str | None = None, pose: str | None = None) -> None:
        """Dropdowns and inputs from ``grasps_json``; then the gizmos."""
        s = self.s
        with s.suspend(), s.client.atomic():
            names = [g["name"] for g in s.grasps_json]
            self.grasp_dropdown.options = names or [NONE]
            self.grasp_dropdown.value = grasp if grasp in names else (names or [NONE])[0]
            gi = self.selected_grasp()
            self._sync_text(self.grasp_name, names[gi] if gi is not None else "")
            poses = s.grasps_json[gi]["poses"] if gi is not None else []
            pnames = [p["name"] for p in poses]
            self.pose_dropdown.options = pnames or [NONE]
            self.pose_dropdown.value = pose if pose in pnames else (pnames or [NONE])[0]
            self._fill_pose_inputs()
            for h in (self.delete_grasp_button, self.add_pose_button, self.grasp_name):
                h.disabled = gi is None
            pi = self.selected_pose()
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
            self.show_version()
        self._rebuild_gizmos()

    def _fill_pose_inputs(self) -> None:
        gi, pi = self.selected_grasp(), self.selected_pose()
        if gi is None or pi is None:
            return
        p = self.s.grasps_json[gi]["poses"][pi]
        with self.s.suspend():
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
        with self.s.suspend():
            if handle.value == value:
                handle.value = value + " "
            handle.value = value

    def show_version(self, extra: str = "") -> None:
        """The editor's state line: counts, version, saved or not (plus ``extra``)."""
        s = self.s
        state = "unsaved changes" if s.grasps_dirty else "saved"
        n = sum(len(g["poses"]) for g in s.grasps_json)
        self.annotate_info.content = (
            f"{len(s.grasps_json)} grasps, {n} poses — version {s.grasps_version}, "
            f"{state}.{(' ' + extra) if extra else ''}"
        )

    # ------------------------------------------------------------------ gizmos

    def _rebuild_gizmos(self) -> None:
        """One transform gizmo per control pose of the selected grasp (displayed frame)."""
        s = self.s
        for g in self.gizmos:
            g.remove()
        self.gizmos = []
        self._gizmo_generation += 1
        gi = self.selected_grasp()
        if gi is None or not self.show_gizmos.value or s.model is None:
            return
        generation = self._gizmo_generation
        scale = 0.6 * s.layers.radius
        for j, p in enumerate(s.grasps_json[gi]["poses"]):
            pos, q = s.frame.apply_pose(p["position"], p["quaternion"])
            tc = s.client.scene.add_transform_controls(
                f"/edit/pose_{j}",
                scale=scale,
                depth_test=False,
                position=pos,
                wxyz=q,
                visible=s.layers.show_grasps.value,
            )
            tc.on_update(
                lambda ev, j=j, gi=gi, tc=tc: s.guard(
                    lambda: self._on_gizmo(generation, gi, j, tc, ev)
                )
            )
            self.gizmos.append(tc)

    def _on_gizmo(self, generation: int, gi: int, j: int, tc: Any, event: Any) -> None:
        if generation != self._gizmo_generation:
            return  # a gizmo of an earlier layout
        self.move_pose(gi, j, np.asarray(tc.position), np.asarray(tc.wxyz), from_frame=True)
        if getattr(event, "phase", "end") in ("start", "end"):
            names = [p["name"] for p in self.s.grasps_json[gi]["poses"]]
            with self.s.suspend():
                self.pose_dropdown.value = names[j]
        self._fill_pose_inputs()

    def move_pose(
        self, gi: int, j: int, position: np.ndarray, wxyz: np.ndarray, *, from_frame: bool
    ) -> None:
        """Set pose ``j`` of grasp ``gi`` (given in the displayed frame if ``from_frame``)."""
        s = self.s
        if from_frame:
            position, wxyz = s.frame.invert_pose(position, wxyz)
        with s.lock:
            p = s.grasps_json[gi]["poses"][j]
            p["position"] = [float(v) for v in position]
            p["quaternion"] = [float(v) for v in normalize_quaternion(wxyz)]
            s.grasps_dirty = True
        self.show_version()
        s.request_update()

    def _enable_gizmos(self) -> None:
        """Editing a grasp shows its gizmos (they are hidden while exploring)."""
        if not self.show_gizmos.value:
            with self.s.suspend():
                self.show_gizmos.value = True

    # ------------------------------------------------------------------ edits

    def _on_grasp_selected(self) -> None:
        if not self.s.suspended:
            self._enable_gizmos()
            self.refresh(self.grasp_dropdown.value)

    def _on_pose_selected(self) -> None:
        if not self.s.suspended:
            self._fill_pose_inputs()

    def _valid_name(self, name: str, what: str) -> bool:
        if not NAME_PATTERN.match(name):
            self.s.say(
                f"{what} name {name!r}: use 1-64 letters, digits, spaces, '_', '-' or '.'",
                error=True,
                where=self.annotate_info,
            )
            return False
        return True

    def _on_grasp_renamed(self) -> None:
        s = self.s
        if s.suspended:
            return
        gi = self.selected_grasp()
        new = self.grasp_name.value.strip()
        if gi is None or new == s.grasps_json[gi]["name"]:
            return
        if not self._valid_name(new, "grasp"):
            self._sync_text(self.grasp_name, s.grasps_json[gi]["name"])
            return
        if new in [g["name"] for g in s.grasps_json]:
            s.say(f"a grasp named {new!r} exists already", error=True, where=self.annotate_info)
            self._sync_text(self.grasp_name, s.grasps_json[gi]["name"])
            return
        with s.lock:
            s.grasps_json[gi]["name"] = new
            s.grasps_dirty = True
        self.refresh(new, self.pose_dropdown.value)

    def _on_pose_edited(self) -> None:
        s = self.s
        if s.suspended:
            return
        gi, pi = self.selected_grasp(), self.selected_pose()
        if gi is None or pi is None:
            return
        name = self.pose_name.value.strip()
        current = s.grasps_json[gi]["poses"][pi]["name"]
        if not self._valid_name(name, "pose"):
            self._sync_text(self.pose_name, current)
            return
        if name != current and name in [p["name"] for p in s.grasps_json[gi]["poses"]]:
            s.say(
                f"this grasp has a pose named {name!r} already",
                error=True,
                where=self.annotate_info,
            )
            self._sync_text(self.pose_name, current)
            return
        with s.lock:
            p = s.grasps_json[gi]["poses"][pi]
            renamed = name != p["name"]
            p["name"] = name
            params = dict(p.get("params", {}))
            params["opening"] = float(self.pose_opening.value)
            p["params"] = params
            p["position"] = [float(v) for v in self.pose_position.value]
            p["quaternion"] = [float(v) for v in drawing.rpy_to_quaternion(self.pose_rpy.value)]
            s.grasps_dirty = True
        if renamed:
            self.refresh(self.grasp_dropdown.value, name)
        else:
            pos, q = s.frame.apply_pose(p["position"], p["quaternion"])
            if pi < len(self.gizmos):
                self.gizmos[pi].position, self.gizmos[pi].wxyz = pos, q
            self.show_version()
        s.request_update()

    def on_add_grasp(self) -> None:
        s = self.s
        if s.model is None:
            return
        name = unique_name("grasp", [g["name"] for g in s.grasps_json])
        canonical, radius = s.layers.canonical, s.layers.radius
        top = canonical[np.argmax(canonical[:, 2])]
        pose = {
            "name": "grasp",
            "position": [float(v) for v in top + np.array([0.0, 0.0, 0.1 * radius])],
            "quaternion": [0.0, 1.0, 0.0, 0.0],  # approach (+z of the gripper) downwards
            "params": {"opening": 0.08},
        }
        with s.lock:
            s.grasps_json.append({"name": name, "poses": [pose]})
            s.grasps_dirty = True
        self._enable_gizmos()
        self.refresh(name)
        s.request_update()

    def on_delete_grasp(self) -> None:
        s = self.s
        gi = self.selected_grasp()
        if gi is None:
            return
        with s.lock:
            del s.grasps_json[gi]
            s.grasps_dirty = True
        self.refresh()
        s.request_update()

    def on_add_pose(self) -> None:
        s = self.s
        gi = self.selected_grasp()
        if gi is None:
            return
        poses = s.grasps_json[gi]["poses"]
        pi = self.selected_pose()
        base = poses[pi if pi is not None else -1]
        position = (
            np.asarray(base["position"])
            - 0.3 * s.layers.radius * approach_axis(base["quaternion"])
        )
        new = {
            "name": unique_name("pose", [p["name"] for p in poses]),
            "position": [float(v) for v in position],
            "quaternion": list(base["quaternion"]),
            "params": dict(base.get("params", {})),
        }
        with s.lock:
            poses.insert((pi if pi is not None else len(poses) - 1) + 1, new)
            s.grasps_dirty = True
        self.refresh(self.grasp_dropdown.value, new["name"])
        s.request_update()

    def on_remove_pose(self) -> None:
        s = self.s
        gi, pi = self.selected_grasp(), self.selected_pose()
        if gi is None or pi is None:
            return
        if len(s.grasps_json[gi]["poses"]) == 1:
            s.say(
                "a grasp needs at least one pose; delete the grasp instead",
                error=True,
                where=self.annotate_info,
            )
            return
        with s.lock:
            del s.grasps_json[gi]["poses"][pi]
            s.grasps_dirty = True
        self.refresh(self.grasp_dropdown.value)
        s.request_update()

    def on_move_pose(self, delta: int) -> None:
        s = self.s
        gi, pi = self.selected_grasp(), self.selected_pose()
        if gi is None or pi is None:
            return
        poses = s.grasps_json[gi]["poses"]
        k = pi + delta
        if not 0 <= k < len(poses):
            return
        with s.lock:
            poses[pi], poses[k] = poses[k], poses[pi]
            s.grasps_dirty = True
        self.refresh(self.grasp_dropdown.value, poses[k]["name"])
        s.request_update()

    # ------------------------------------------------------------------ save / reload

    def save_grasps(self, expected_version: int) -> None:
        """Save through the service (same path as PUT /models/{name}/grasps)."""
        s = self.s
        name = s.model_name
        with s.lock:
            doc = {"grasps": copy.deepcopy(s.grasps_json)}
        self.saving = True
        try:
            version = s.service.put_grasps(name, doc, expected_version)
        except ConflictError:
            current, _ = s.service.get_grasps(name)
            with s.lock:
                s.conflict_version = int(current)
            self.overwrite_button.visible = True
            s.say(
                f"Not saved: someone else saved version {current} of the grasps of {name} "
                f"(you edited version {s.grasps_version}). Reload to see theirs (drops your "
                "changes) or Overwrite to replace them with yours.",
                error=True,
                where=self.annotate_info,
            )
            return
        finally:
            self.saving = False
        with s.lock:
            s.grasps_version = int(version)
            s.grasps_dirty = False
            s.conflict_version = None
        self.overwrite_button.visible = False
        self.show_version()
        s.say(f"Saved the grasps of {name} as version {version}.")

    def on_save(self) -> None:
        if self.s.model_name is not None:
            self.save_grasps(self.s.grasps_version)

    def on_overwrite(self) -> None:
        if self.s.model_name is not None and self.s.conflict_version is not None:
            self.save_grasps(self.s.conflict_version)

    def on_reload(self) -> None:
        s = self.s
        if s.model_name is None:
            return
        version, grasps = s.service.get_grasps(s.model_name)
        with s.lock:
            s.grasps_json = [dict(g) for g in grasps]
            s.grasps_version = int(version)
            s.grasps_dirty = False
            s.conflict_version = None
        self.overwrite_button.visible = False
        self.refresh(self.grasp_dropdown.value)
        s.request_update()
        s.say(f"Reloaded version {version} of the grasps of {s.model_name}.")

    def on_saved_elsewhere(self, name: str) -> None:
        """Another tab or the REST API saved the grasps of model ``name``."""
        s = self.s
        if name != s.model_name or self.saving:
            return
        version, _ = s.service.get_grasps(name)
        if version == s.grasps_version:
            return  # our own save
        if s.grasps_dirty:
            self.show_version(f"Someone else saved version {version}; reload or overwrite.")
        else:
            self.on_reload()

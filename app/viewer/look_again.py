"""The Complete tab's "Look again": several depth frames fitted as one, and the proposed view
taken on a simulated scene.

- **Simulate a depth frame**: a new random instance of the model's category placed on a table
  (``core.perception.depth_sim``: Kinect-class noise), seen from the "Simulate a view"
  azimuth and elevation at ``SIM_DISTANCE``, with its camera pose (camera → the table's
  world frame, z up). It becomes the shown depth frame (as if uploaded: PNG, intrinsics,
  pose) and is completed like one; its true surface is the error overlay's "true shape".
- **Take this view**: a flagged completion of a simulated frame proposes a next camera
  (``next_view``, the green frustum). The scene is rendered from there and both frames are
  fitted as one observation by ``Service.complete_depth`` with two frames — the path of REST's
  repeated parts (``core.perception.frames.complete_frames``) — and the fused result is shown
  in the base frame, each camera an orange frustum.
- **Add frame to the set / Fit the set together**: uploaded frames, each with its camera pose,
  collected one by one and fitted as one (at most the service's frame limit).

The fused view's blue points are the frames' points within ``NEAR_M`` of the completed shape
and above its foot (display only: the fit segments each frame itself).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from shapespace.app.viewer import drawing
from shapespace.app.viewer.depth_upload import Frame, frustum_fov, transform_points
from shapespace.core.errors import InvalidInputError, NotFoundError

SIM_DISTANCE = 0.6  # m from the simulated object's centre to the camera
SIM_NAME = "simulated.png"
NEAR_M = 0.015  # fused display: frame points this close to the completed shape are shown
TABLE_GAP_M = 0.004  # fused display: points this little above the shape's foot are table
TRUE_SHAPE_POINTS = 4000
MAX_SET = 8  # frames in one set (the service's limit per request)


def sim_camera_pose(center: np.ndarray, azimuth_deg: float, elevation_deg: float,
                    distance: float = SIM_DISTANCE) -> np.ndarray:
    """Camera → world ``(4, 4)`` of a camera at ``distance`` from ``center (3,)`` in the
    direction of (azimuth about +z, elevation), looking at it, image up towards +z."""
    from shapespace.core.perception.camera import look_at

    eye = np.asarray(center, float) + distance * drawing.direction_from_angles(
        azimuth_deg, elevation_deg)
    return look_at(eye, center)


@dataclass(frozen=True, eq=False)
class SimScene:
    """A simulated table scene: the placed ``mesh`` (world frame, table at z = 0), its
    ``label`` and the seed of its sensor noise."""

    mesh: Any
    label: str
    seed: int

    def frame(self, camera_pose: np.ndarray, k: int = 0) -> Frame:
        """The scene's depth frame from ``camera_pose`` (camera → world) as upload bytes:
        16-bit PNG in millimetres, the Kinect intrinsics as JSON, the pose."""
        from shapespace.core.perception import depth_sim

        rendered = depth_sim.render_frame(self.mesh, camera_pose,
                                          rng=np.random.default_rng([self.seed, k]))
        intr = depth_sim.KINECT
        cam = {"fx": intr.fx, "fy": intr.fy, "cx": intr.cx, "cy": intr.cy,
               "width": intr.width, "height": intr.height}
        return Frame(depth=depth_sim.depth_png(rendered.depth), depth_name=SIM_NAME,
                     intrinsics=json.dumps(cam).encode(), intrinsics_name="kinect.json",
                     camera_pose=np.asarray(camera_pose, float).tolist(),
                     pose_name="simulated camera pose", depth_scale=0.001)

    def true_shape(self) -> np.ndarray:
        """Samples ``(K, 3)`` of the object's true surface (world frame)."""
        from shapespace.core.data.sampling import full_view

        return full_view(self.mesh, n_points=TRUE_SHAPE_POINTS)


def near(points: np.ndarray, shape: np.ndarray, radius: float = NEAR_M) -> np.ndarray:
    """The rows of ``points (N, 3)`` within ``radius`` of ``shape (M, 3)``."""
    from scipy.spatial import cKDTree

    d, _ = cKDTree(np.asarray(shape, float)).query(np.asarray(points, float), k=1)
    return np.asarray(points, float)[d <= radius]


class LookAgain:
    """The "Look again" folder of the Complete tab (``tab``: the ``CompleteTab``)."""

    def __init__(self, session: Any, gui: Any, tab: Any) -> None:
        self.s = session
        self.tab = tab
        self.scene: SimScene | None = None
        self.scene_frame: Frame | None = None  # the simulated frame shown now
        self.set: list[Frame] = []  # uploaded frames collected for one fit
        self.fitted: list[Frame] = []  # the frames of the shown fused fit
        self.frustums: list[Any] = []
        self.proposal: np.ndarray | None = None  # (4, 4) next camera of the shown fit
        self.proposed: Any = None  # its green frustum, for a fused fit (base frame)
        self.last: dict[str, Any] | None = None  # the last fused answer
        guard = session.guard
        with gui.add_folder("Look again", expand_by_default=False):
            self.sim_button = gui.add_button(
                "Simulate a depth frame",
                hint="A new random instance on a table, seen from the Simulate-a-view azimuth "
                "and elevation (and seed) by a Kinect-class camera with a known pose")
            self.take_button = gui.add_button(
                "Take this view", disabled=True,
                hint="Render the simulated scene from the proposed (green) camera and fit "
                "both frames together")
            self.add_button = gui.add_button(
                "Add frame to the set", disabled=True,
                hint="Keep the shown depth frame (it needs a camera pose) for a fit of "
                "several frames")
            self.fit_set_button = gui.add_button("Fit the set together", disabled=True)
            self.clear_set_button = gui.add_button("Clear the set", disabled=True)
            self.info = gui.add_markdown(
                "Several depth frames of one object, each with its camera pose, fitted as "
                "one; on a simulated scene, the proposed next view taken.")
        self.sim_button.on_click(lambda _: guard(self.on_simulate))
        self.take_button.on_click(lambda _: guard(self.on_take))
        self.add_button.on_click(lambda _: guard(self.on_add))
        self.fit_set_button.on_click(lambda _: guard(self.on_fit_set))
        self.clear_set_button.on_click(lambda _: guard(self.on_clear_set))

    # ------------------------------------------------------------------ simulated scene

    def on_simulate(self) -> None:
        """A new simulated scene and its first frame, shown as the depth frame."""
        from shapespace.core.data.categories import CATEGORIES
        from shapespace.core.perception import depth_sim

        model, t = self.s.model, self.tab
        if model is None:
            return
        category = CATEGORIES.get(model.category)
        if category is None:
            raise NotFoundError(f"no generator for category {model.category!r}: a simulated "
                                "scene needs one")
        seed = int(t.view_seed.value)
        mesh = category.make_mesh(category.sample_params(np.random.default_rng(seed)))
        placed, _ = depth_sim.place_on_table(mesh)
        self.scene = SimScene(placed, f"new {model.category} on a table (seed {seed})", seed)
        center = placed.bounds.mean(axis=0)
        pose = sim_camera_pose(center, t.view_azimuth.value, t.view_elevation.value)
        self.show_frame(self.scene.frame(pose))

    def show_frame(self, frame: Frame) -> None:
        """Make ``frame`` the shown depth frame (as an upload would) with the scene's truth."""
        depth = self.tab.depth
        depth.frame = frame
        self.scene_frame = frame
        depth.show()
        if self.scene is not None and self.tab.kind == "depth":
            self.s.set_references({"observed": self.s.observed,
                                   "true shape": self.scene.true_shape()})
        self.refresh()

    def on_take(self) -> None:
        """Render the proposed view of the simulated scene; fit both frames together."""
        if self.scene is None or self.scene_frame is None or self.proposal is None:
            raise InvalidInputError("Take this view needs a flagged completion of a "
                                    "simulated depth frame (Simulate a depth frame first)")
        before = self.fitted if self.tab.kind == "frames" else [self.scene_frame]
        if len(before) >= MAX_SET:
            raise InvalidInputError(f"at most {MAX_SET} frames are fitted together")
        taken = self.scene.frame(self.proposal, k=len(before))
        self.fit([*before, taken], "the simulated frame and the proposed view"
                 if len(before) == 1 else f"{len(before)} frames and the proposed view")

    # ------------------------------------------------------------------ uploaded set

    def on_add(self) -> None:
        depth = self.tab.depth
        f = depth.frame
        if f.depth is None or f.camera_pose is None:
            raise InvalidInputError("a frame of the set needs its depth image and its camera "
                                    "pose (they meet only in the base frame)")
        if len(self.set) >= MAX_SET:
            raise InvalidInputError(f"a set holds at most {MAX_SET} frames")
        text, name = depth.intrinsics_text()
        if not text:
            raise InvalidInputError("upload or type the frame's intrinsics first")
        self.set.append(replace(f, intrinsics=text.encode(), intrinsics_name=name,
                                depth_scale=float(depth.scale.value if f.depth_scale is None
                                                  else f.depth_scale)))
        self.refresh()

    def on_fit_set(self) -> None:
        if len(self.set) < 2:
            raise InvalidInputError("add at least two frames (each with its camera pose)")
        self.fit(list(self.set), f"{len(self.set)} uploaded frames")

    def on_clear_set(self) -> None:
        self.set = []
        self.refresh()

    # ------------------------------------------------------------------ the fused fit

    def fit(self, frames: list[Frame], label: str) -> None:
        """Show ``frames`` in the base frame and fit them as one through the service."""
        from shapespace.core.perception.camera import back_project, parse_intrinsics, read_depth

        clouds, cams = [], []
        for f in frames:
            depth = read_depth(f.depth, f.depth_name, float(f.depth_scale or 0.001))
            intr = parse_intrinsics(f.intrinsics.decode("utf-8", errors="replace"),
                                    f.intrinsics_name).with_size(depth.shape[1],
                                                                 depth.shape[0])
            pose = np.asarray(f.camera_pose, dtype=float)
            clouds.append(transform_points(pose, back_project(depth, intr)[0]))
            cams.append((pose, intr))
        self.fitted, self._clouds = list(frames), clouds
        t, s = self.tab, self.s
        s.layers.view_from = cams[0][0][:3, 3].copy()
        t.set_observed(np.vstack(clouds), f"{len(frames)} depth frames ({label})",
                       kind="frames")
        self._draw_cameras(cams)
        if self.scene is not None and frames[0] is self.scene_frame:
            s.set_references({"observed": s.observed, "true shape": self.scene.true_shape()})
        self.refit()

    def refit(self) -> None:
        """Fit the shown frames (again: "Complete shape" on a fused view)."""
        frames = self.fitted
        if not frames:
            return
        self.tab.run_fit("frames", lambda name, _obs, options: self.tab.depth.complete_frames(
            name, frames, options), show=self._show_fused)

    def _show_fused(self, out: dict[str, Any]) -> None:
        """The blue points: the frames' points on the completed shape (base frame)."""
        s = self.s
        shape = np.asarray(out["points"], dtype=float)
        pts = np.vstack([near(c, shape) for c in self._clouds])
        pts = pts[pts[:, 2] > shape[:, 2].min() + TABLE_GAP_M]  # not the table round it
        if len(pts) < 10:
            pts = np.vstack(self._clouds)
        with s.client.atomic():
            s.layers.draw_observed(pts)
        with s.lock:
            s.observed = pts
        refs = {"observed": pts}
        if "true shape" in s.references:
            refs["true shape"] = s.references["true shape"].points
        s.set_references(refs)
        s.apply_visibility()
        self.last = out

    def _draw_cameras(self, cams: list[tuple[np.ndarray, Any]]) -> None:
        """Every frame's camera as a small orange frustum (no picture), the single frame's
        and the proposal's removed."""
        from shapespace.core.transforms import matrix_to_quaternion

        depth = self.tab.depth
        for node in (depth.frustum, depth.next_frustum, *self.frustums):
            if node is not None:
                node.remove()
        depth.frustum = depth.next_frustum = None
        self.frustums = []
        for k, (pose, intr) in enumerate(cams):
            fov, aspect = frustum_fov(intr.fy, intr.width, intr.height)
            self.frustums.append(self.s.client.scene.add_camera_frustum(
                f"/frames/{k}", fov, aspect, scale=0.05, color=(230, 120, 20),
                thickness=0.0015, wxyz=tuple(float(v) for v in matrix_to_quaternion(
                    pose[:3, :3])), position=tuple(float(v) for v in pose[:3, 3])))

    # ------------------------------------------------------------------ state

    def on_result(self, kind: str | None, out: dict[str, Any]) -> None:
        """A completion was shown: offer the proposed view of a simulated frame."""
        self.proposal = None
        nv = out.get("next_view")
        simulated = self.scene is not None and self.scene_frame is not None and (
            (kind == "depth" and self.tab.depth.frame is self.scene_frame)
            or (kind == "frames" and self.fitted and self.fitted[0] is self.scene_frame))
        if nv and simulated:
            self.proposal = np.asarray(nv["camera_pose"], dtype=float)
        if nv and kind == "frames":  # still flagged: where to look next (base frame)
            self._draw_proposal(np.asarray(nv["camera_pose"], dtype=float))
        self.refresh()

    def _draw_proposal(self, pose: np.ndarray) -> None:
        from shapespace.core.transforms import matrix_to_quaternion

        intr = self.tab.depth.intrinsics
        fov, aspect = (0.8, 4 / 3) if intr is None else frustum_fov(intr.fy, intr.width,
                                                                    intr.height)
        if self.proposed is not None:
            self.proposed.remove()
        self.proposed = self.s.client.scene.add_camera_frustum(
            "/next_view_fused", fov, aspect, scale=0.05, color=(40, 200, 60), thickness=0.002,
            wxyz=tuple(float(v) for v in matrix_to_quaternion(pose[:3, :3])),
            position=tuple(float(v) for v in pose[:3, 3]))

    def on_observed(self, kind: str | None) -> None:
        """Another observation replaced the shown one."""
        if kind != "frames":
            for node in self.frustums:
                node.remove()
            self.frustums = []
            self.fitted = []
        if kind not in ("depth", "frames"):
            self.scene_frame = None
        self.proposal = None
        if self.proposed is not None:
            self.proposed.remove()
            self.proposed = None
        self.refresh()

    def refresh(self) -> None:
        """Buttons and the note from the state."""
        depth = self.tab.depth
        self.take_button.disabled = self.proposal is None
        self.add_button.disabled = depth.frame.depth is None or depth.frame.camera_pose is None
        self.fit_set_button.disabled = len(self.set) < 2
        self.clear_set_button.disabled = not self.set
        bits = []
        if self.set:
            bits.append(f"The set holds {len(self.set)} frame(s).")
        if self.proposal is not None:
            bits.append("The fit is flagged: **Take this view** renders the green camera's "
                        "view and fits both frames together.")
        elif self.tab.kind == "frames" and self.last is not None:
            bits.append(f"Fused result of {self.last.get('frames')} frames, base frame.")
        if bits:
            self.info.content = " ".join(bits)

"""The Complete tab's "Live camera" folder: the server's live source (a RealSense camera, or
a recording replayed as one, chosen by the operator: ``shapespace serve --live-source ...``)
fitted frame after frame through ``Service.live_feed``, the newest completed frame drawn in
the robot's base frame as it arrives.

The panel picks the model, every N-th frame and at most how many a second, and starts and
stops the feed; the service fits in its worker processes (the fit of ``shapespace track``,
so the grasps drawn are ``track``'s), off viser's callback threads, dropping frames when the
fit is slower than the camera. Each result is drawn by the tab's own drawing (no second
copy): the observed points (blue) and the model's canonical through the session's layers,
the completed shape, surface and warped grasp frames by the session's recompute at the
fit's latent in its base-frame pose (``Rigid``: the fit ``canonical → base``), the camera as
the depth frame's frustum (``DepthUpload.draw_frustum``), and the verdict with the frames
a second as a label in the scene and as text in the folder. A frame that cannot be fitted
is counted and said there; without a source, without ``pyrealsense2`` or without a camera,
the folder says so.

Pure part: :func:`status_text`.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np
from shapespace.app.viewer.frames import Rigid
from shapespace.app.viewer.tab import NONE, Session
from shapespace.core.errors import ShapespaceError

LABEL = "/live/verdict"
NO_SOURCE_NOTE = ("No live source. Start the server with `shapespace serve --live-source "
                  "realsense --camera-pose FILE` (an Intel RealSense camera, `pip install "
                  "'shapespace[realsense]'`) or `--live-source BAG --depth-topic T "
                  "--info-topic T --base-frame F` (a recording replayed as a camera).")


def verdict_line(result: Any) -> str:
    """``frame N: ok`` or ``frame N: suspect (reasons)``, with the fit quality."""
    word = "suspect" if result.suspect else ("ambiguous" if result.ambiguous else "ok")
    why = f" ({'; '.join(result.reasons)})" if result.suspect and result.reasons else ""
    return f"frame {result.index}: {word}{why}, fit quality {result.fit_quality:.2f}"


def status_text(stats: Any, result: Any = None, source: str = "") -> str:
    """The folder's markdown for a feed's ``stats`` (``service.live.LiveStats``) and its
    newest ``result`` (a ``FrameResult``, or ``None``)."""
    lines = []
    if stats.state == "failed":
        lines.append(f"**Error:** {stats.message}")
    elif stats.state == "ended":
        lines.append(f"Ended: {stats.message}.")
    elif stats.state == "stopped":
        lines.append("Stopped.")
    elif stats.state == "starting":
        lines.append(f"Starting: {source}…")
    if result is not None:
        flag = "**suspect**" if result.suspect else "ok"
        lines.append(f"**Frame {result.index}**: {flag}"
                     + (f": {'; '.join(result.reasons)}" if result.suspect else "")
                     + f"; fit quality {result.fit_quality:.2f}, {result.seconds:.2f} s per "
                     f"fit, {stats.fps:.1f} frames/s shown.")
    lines.append(f"Received {stats.received}, fitted {stats.fitted}, dropped {stats.dropped} "
                 f"(fit slower than the camera), skipped {stats.skipped}"
                 + (f" (last: frame {stats.last_skip[0]}: {stats.last_skip[1]})"
                    if stats.last_skip else "") + ".")
    return "\n\n".join(lines)


class LiveCamera:
    """The "Live camera" folder of the Complete tab (``tab``: the ``CompleteTab``)."""

    def __init__(self, session: Session, gui: Any, tab: Any) -> None:
        from shapespace.app.service.live import MAX_EVERY, MAX_RATE_HZ

        self.s, self.tab = session, tab
        self.feed: Any = None
        self.model_name: str | None = None  # the model the feed fits
        self.shown = 0  # frames drawn by this feed (tests read it)
        self.last: Any = None  # the newest LiveUpdate with a result
        self.label: Any = None
        self._gen = 0  # the feed whose updates are drawn; older feeds' are ignored
        self._lock = threading.Lock()
        self._closed = False
        guard = session.guard
        names = session.service.model_names()
        with gui.add_folder("Live camera", expand_by_default=False):
            self.model = gui.add_dropdown(
                "Live model", names or [NONE],
                hint="The model fitted to every live frame (the panel's model follows it)")
            self.every = gui.add_number("Fit every N-th frame", 1, min=1, max=MAX_EVERY,
                                        step=1)
            self.rate = gui.add_number(
                "At most frames/s", 0.0, min=0.0, max=MAX_RATE_HZ, step=0.5,
                hint="0: as fast as the fits go (frames that come while a fit runs are "
                "dropped, never queued)")
            self.start_button = gui.add_button("Start live feed", disabled=self.source is None)
            self.stop_button = gui.add_button("Stop live feed", disabled=True)
            self.info = gui.add_markdown(NO_SOURCE_NOTE if self.source is None else
                                         f"Source: {self.source.describe()}.")
        self.start_button.on_click(lambda _: guard(self.on_start))
        self.stop_button.on_click(lambda _: guard(self.on_stop))
        self.every.on_update(lambda _: guard(self._on_pace))
        self.rate.on_update(lambda _: guard(self._on_pace))

    @property
    def source(self) -> Any:
        """The server's live source (``service.live_source.LiveSource``), or ``None``."""
        return self.s.service.live_source

    # ------------------------------------------------------------------ controls

    def pace(self) -> tuple[int, float | None]:
        """``(every, rate_hz)`` from the panel (rate 0: none)."""
        rate = float(self.rate.value)
        return int(self.every.value), (rate if rate > 0 else None)

    def on_start(self) -> None:
        """Start fitting the live source with the chosen model (in the service's workers)."""
        s = self.s
        if self.source is None:
            self.info.content = NO_SOURCE_NOTE
            return
        if self.running:
            return
        name = self.model.value
        if name != s.model_name:
            s.select_model(name)
        every, rate = self.pace()
        with self._lock:
            self._gen += 1
            gen = self._gen
            self.model_name, self.shown, self.last = name, 0, None
        self.info.content = f"Starting: {self.source.describe()}…"
        try:
            self.feed = s.service.live_feed(name, lambda u: self._on_update(gen, u),
                                            every=every, rate_hz=rate)
        except ShapespaceError as exc:  # busy (other tabs' feeds), unknown model: said here
            self.info.content = f"**Error:** {exc}"
            raise
        finally:
            self._buttons()

    def on_stop(self) -> None:
        self.stop()
        if self.feed is not None:
            self.info.content = status_text(self.feed.stats, None if self.last is None
                                            else self.last.result)

    def stop(self) -> None:
        """Stop the feed (its threads exit after the fit in flight); no more drawing."""
        with self._lock:
            self._gen += 1
            feed = self.feed
        if feed is not None:
            feed.stop()
        if not self._closed:  # a closed tab's controls are gone
            self._buttons()

    @property
    def running(self) -> bool:
        return self.feed is not None and self.feed.running

    def _buttons(self) -> None:
        running = self.running
        with self.s.client.atomic():
            self.start_button.disabled = self.source is None or running
            self.stop_button.disabled = not running

    def _on_pace(self) -> None:
        if self.running:
            self.feed.configure(*self.pace())

    # ------------------------------------------------------------------ tab hooks

    def on_models(self, name: str | None = None) -> None:
        """The model list refreshed (a model added while serving), showing ``name`` (by
        default the one chosen)."""
        names = self.s.service.model_names()
        current = self.model.value if name is None else name
        with self.s.suspend():
            self.model.options = names or [NONE]
            if current in names:
                self.model.value = current

    def on_model(self, name: str) -> None:
        """The panel shows another model: the list refreshed; a feed of another one stops."""
        self.on_models(name)
        if self.running and name != self.model_name:
            self.stop()
            self.info.content = "Live feed stopped: the panel's model changed."

    def on_observed(self, kind: str | None) -> None:
        """Another observation replaced the live one: the feed stops."""
        if kind != "live" and self.running:
            self.stop()
            self.info.content = "Live feed stopped: another observation is shown."

    def close(self) -> None:
        """The browser tab went away."""
        self._closed = True
        self.stop()

    # ------------------------------------------------------------------ results

    def _on_update(self, gen: int, update: Any) -> None:
        """A feed thread's update: the newest result drawn, the text updated."""
        if not self._current(gen):
            return
        if update.result is not None:
            self.show(update, gen)
        with self._lock:  # a stop meanwhile wrote its own text: kept
            if self._closed or gen != self._gen:
                return
            self.info.content = status_text(update.stats, None if self.last is None
                                            else self.last.result, self.source.describe())
        if update.stats.state in ("ended", "failed"):
            self._buttons()

    def _current(self, gen: int) -> bool:
        """Feed ``gen``'s updates are still drawn (not stopped, the tab open)."""
        with self._lock:
            return not self._closed and gen == self._gen

    def _mine(self, gen: int) -> bool:
        """The panel still shows feed ``gen``'s model and the feed is current (the caller
        holds ``s.lock``: a model change cannot come between this and its writes)."""
        return self.s.model_name == self.model_name and self._current(gen)

    def show(self, update: Any, gen: int) -> None:
        """Draw a completed frame of feed ``gen`` in the base frame (module docstring)."""
        s, t = self.s, self.tab
        r, frame = update.result, update.frame
        with s.lock:
            if not self._mine(gen):
                return
        observed = np.asarray(r.observed, dtype=float)  # never empty: the fit's points
        if self.shown == 0:  # the live view replaces whatever the tab showed
            t.set_observed(observed, f"live: {self.source.describe()}", kind="live")
        fit = Rigid.from_fit(r.rotation, r.translation, r.scale)
        pose = np.asarray(r.camera_pose, dtype=float)
        with s.lock:  # checked again with the writes: select_model may have run meanwhile
            if not self._mine(gen):
                return
            s.frame, s.observed, s.observed_viewpoint = fit, observed, None
            s.result = live_answer(r)
        depth = t.depth
        depth.intrinsics, depth.depth, depth.display = frame.intrinsics, frame.depth, pose
        with s.client.atomic():
            s.layers.view_from = pose[:3, 3].copy()
            s.layers.draw_observed(observed)
            s.layers.draw_canonical(fit)
            depth.draw_frustum()
            self._draw_label(r, update.stats)
        with s.suspend():
            s.set_references({"observed": observed})
        # the completed shape, surface and grasps, base frame; the latent written only while
        # the model is still this feed's (checked under the session's lock with the write)
        if not s.set_latent(r.latent, unless_changed=lambda: not self._mine(gen)):
            return
        s.apply_visibility()
        if self.shown == 0:
            with s.client.atomic():
                t.result_card.visible = False
                t.hypothesis.visible = False
            t.trial.refresh()
            s.zoom_to_fit()
            s.say("Live feed: the newest completed frame in the base frame (observed blue, "
                  "completed green, the camera orange).")
        self.shown += 1
        self.last = update

    def _draw_label(self, result: Any, stats: Any) -> None:
        """The verdict and the frames a second above the completed shape."""
        top = np.asarray(result.completed, dtype=float)
        where = np.array([*(top.min(axis=0) + top.max(axis=0))[:2] / 2.0,
                          top[:, 2].max() + 0.03])
        self.label = self.s.client.scene.add_label(
            LABEL, f"{verdict_line(result)} · {stats.fps:.1f} frames/s",
            position=tuple(float(v) for v in where))


def live_answer(result: Any) -> dict[str, Any]:
    """A live frame's result as the session's ``result`` (the base frame's fit, its
    verdict): what says that a completion is shown."""
    return {**result.verdict(), "frame": "base", "live": True,
            "camera_pose": np.asarray(result.camera_pose, float).tolist(),
            "latent": np.asarray(result.latent, float).tolist(),
            "rotation": np.asarray(result.rotation, float).tolist(),
            "translation": np.asarray(result.translation, float).tolist(),
            "scale": float(result.scale)}

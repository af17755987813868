"""The Explore tab: one slider per latent component in standard deviations (with what the
component does to the shape in mm), mean / random / reset, interpolation between training
instances, a jump to any training instance, and the latent map.

A slider edit only changes the session's latent (slider value × the component's spread) and
asks for a (coalesced) recompute; the recompute itself (``core.space.deform``, never a
solve) is the session's, which then calls ``on_shape`` here (sizes, map marker).
Interpolation goes through the service; random latents and the canonical's own latent come
from ``core.space`` on the service's in-process model, like ``deform``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from shapespace.app.viewer.frames import Rigid
from shapespace.app.viewer.latent_map import LatentMap
from shapespace.app.viewer.tab import NONE, Session
from shapespace.core.errors import NotFoundError

SIGMA_LIMIT = 3.0  # sliders span ±3σ of the training latents
SIGMA_STEP = 0.02
DIMENSIONS = ("width (x)", "depth (y)", "height (z)")


def slider_range(std: float) -> tuple[float, float]:
    """``(limit, step)`` of a slider in latent units for a component of spread ``std``
    (kept for callers that think in latent units: ±3σ in 300 steps)."""
    step = float(f"{6.0 * max(float(std), 1e-9) / 300:.2g}")
    lim = float(f"{step * 300 / 2:.6g}")
    return lim, step


def extents(points: np.ndarray) -> np.ndarray:
    """Bounding-box sizes ``(3,)`` of ``points (M, 3)`` (m)."""
    return np.ptp(np.asarray(points, dtype=float), axis=0)


def component_effects(model: Any, std: np.ndarray) -> np.ndarray:
    """``(q, 3)``: the change in bounding-box width, depth and height (m) from −1σ to +1σ of
    each component, halved (the size change per σ), measured on the deformed shapes."""
    from shapespace.core.space import deform

    q = len(std)
    out = np.zeros((q, 3))
    for k in range(q):
        e = np.zeros(q)
        e[k] = std[k]
        out[k] = (extents(deform(model, e)) - extents(deform(model, -e))) / 2.0
    return out


def effect_words(effect_m: np.ndarray) -> tuple[str, str]:
    """``(dominant dimension, hint)`` of one component's ``effect (3,)`` per σ."""
    k = int(np.argmax(np.abs(effect_m)))
    hint = "+1σ: " + ", ".join(
        f"{name.split()[0]} {1000 * v:+.1f} mm"
        for name, v in zip(DIMENSIONS, effect_m, strict=True)
    )
    return DIMENSIONS[k].split()[0], hint


class ExploreTab:
    """The controls of the Explore tab, built in the current GUI container."""

    def __init__(self, session: Session, gui: Any) -> None:
        self.s = session
        self.sliders: list[Any] = []
        self.std = np.ones(0)
        self.effects = np.zeros((0, 3))
        self.mean_size: np.ndarray | None = None
        guard = session.guard
        self.latent_folder = gui.add_folder("Latent components (σ)")
        self.mean_button = gui.add_button("Mean", hint="All components 0: the training mean")
        self.random_button = gui.add_button("Random", hint="A sample from the latent prior")
        self.reset_button = gui.add_button(
            "Reset", hint="Back to the canonical (undeformed) shape and the model frame"
        )
        self.mean_button.on_click(lambda _: guard(self.on_mean))
        self.random_button.on_click(lambda _: guard(self.on_random))
        self.reset_button.on_click(lambda _: guard(self.on_reset))
        self.size_info = gui.add_markdown("")
        with gui.add_folder("Latent map"):
            self.map = LatentMap(session.client, self.jump_to, guard)
        with gui.add_folder("Interpolate"):
            self.interp_a = gui.add_dropdown("From", [NONE])
            self.interp_b = gui.add_dropdown("To", [NONE])
            self.interp_alpha = gui.add_slider("alpha", -0.5, 1.5, 0.01, 0.0)
        for h in (self.interp_a, self.interp_b, self.interp_alpha):
            h.on_update(lambda _: guard(self.on_interpolate))
        with gui.add_folder("Training instances"):
            self.instance_dropdown = gui.add_dropdown("Instance", [NONE])
            self.instance_button = gui.add_button("Show instance")
        self.instance_button.on_click(lambda _: guard(self.on_show_instance))
        self.explore_info = gui.add_markdown("")

    # ------------------------------------------------------------------ model

    def on_model(self, name: str, model: Any, info: dict[str, Any]) -> None:
        """New sliders at the mean, the instance lists and the map of model ``name``."""
        from shapespace.core.space import deform

        self.std = np.maximum(np.asarray(info["latent_std"], dtype=float), 1e-12)
        self.effects = component_effects(model, self.std)
        self.mean_size = extents(deform(model, np.zeros(model.q)))
        self._rebuild_sliders(model.q, info)
        instances = list(model.instances)
        for dd, initial in (
            (self.interp_a, instances[0]),
            (self.interp_b, instances[-1]),
            (self.instance_dropdown, instances[0]),
        ):
            dd.options = instances
            dd.value = initial
        latents = info["training_latents"]
        self.map.set_model(instances, np.array([latents[i] for i in instances]), self.std)
        ev = ", ".join(f"{100 * v:.1f}%" for v in info["explained_variance"])
        self.explore_info.content = (
            f"**{name}** ({model.category}): {model.q} components ({ev}), "
            f"M = {model.points} points, {len(instances)} training instances. "
            "Sliders are in standard deviations (σ) of the training shapes."
            + _copy_line(info)
        )

    def _rebuild_sliders(self, q: int, info: dict[str, Any]) -> None:
        for s in self.sliders:
            s.remove()
        self.sliders = []
        ev = np.asarray(info["explained_variance"], dtype=float)
        with self.latent_folder:
            for k in range(q):
                dim, hint = effect_words(self.effects[k])
                s = self.s.client.gui.add_slider(
                    f"PC{k + 1} ({variance_label(ev[k])}) {dim}",
                    -SIGMA_LIMIT,
                    SIGMA_LIMIT,
                    SIGMA_STEP,
                    0.0,
                    hint=f"Component {k + 1} in σ of the training latents; {hint}",
                )
                s.on_update(lambda _, k=k, s=s: self.s.guard(lambda: self._on_slider(k, s)))
                self.sliders.append(s)

    # ------------------------------------------------------------------ sliders

    def to_sigma(self, k: int, value: float) -> float:
        """Latent value of component ``k`` in σ, clipped to the slider's range."""
        return float(np.clip(value / self.std[k], -SIGMA_LIMIT, SIGMA_LIMIT))

    def clip(self, k: int, value: float) -> float:
        """Latent ``value`` of component ``k`` clipped to what its slider can show."""
        return self.to_sigma(k, value) * float(self.std[k])

    def show_latent(self, x: Sequence[float]) -> None:
        """Move every slider to ``x`` ``(q,)`` (the caller suspends callbacks)."""
        for k, s in enumerate(self.sliders):
            s.value = round(self.to_sigma(k, x[k]), 6)

    def _on_slider(self, k: int, slider: Any) -> None:
        s = self.s
        if s.suspended:
            return
        value = float(slider.value) * float(self.std[k])
        with s.lock:
            if k >= len(s.latent) or abs(slider.value - self.to_sigma(k, s.latent[k])) < 1e-9:
                return  # an echo of a value set by the server
            s.latent[k] = value
        s.request_update()

    def on_shape(self, model_points: np.ndarray, x: np.ndarray) -> None:
        """After a recompute: the shape's sizes (model frame) and the map marker."""
        size = extents(model_points) * 1000.0
        text = " × ".join(f"{v:.0f}" for v in size)
        if self.mean_size is not None:
            d = size - self.mean_size * 1000.0
            text += " mm (mean " + ", ".join(f"{v:+.0f}" for v in d) + ")"
        self.size_info.content = f"Size width × depth × height: {text}"
        self.map.show(x)

    # ------------------------------------------------------------------ buttons

    def on_mean(self) -> None:
        if self.s.model is not None:
            self.s.set_latent(np.zeros(self.s.model.q))

    def on_random(self) -> None:
        from shapespace.core.space import sample_latents

        if self.s.model is not None:
            rng = np.random.default_rng()
            self.s.set_latent(np.asarray(sample_latents(self.s.model, rng, 1))[0])

    def on_reset(self) -> None:
        """The canonical's own latent (no deformation), in the model frame."""
        from shapespace.core.space import project

        s = self.s
        if s.model is None:
            return
        with s.lock:
            s.frame = Rigid()
        s.layers.draw_canonical(s.frame)
        s.set_latent(project(s.model, np.zeros((s.model.points, 3))))
        s.zoom_to_fit()

    def on_interpolate(self) -> None:
        s = self.s
        if s.suspended:
            return
        a, b = self.interp_a.value, self.interp_b.value
        if s.model is None or NONE in (a, b):
            return
        out = s.service.interpolate(s.model_name, a, b, float(self.interp_alpha.value))
        latents = s.info["training_latents"]
        self.map.set_path(np.asarray(latents[a]), np.asarray(latents[b]))
        s.set_latent(out["latent"])
        self.explore_info.content = f"Interpolated {a} → {b} at α = {out['alpha']:.2f}."

    def on_show_instance(self) -> None:
        self.jump_to(self.instance_dropdown.value)

    def jump_to(self, name: str) -> None:
        """Show training instance ``name`` (from the dropdown or a click on the map)."""
        s = self.s
        if s.model is None or name == NONE:
            return
        latents = s.info["training_latents"]
        if name not in latents:
            raise NotFoundError(f"unknown instance {name!r}")
        s.set_latent(latents[name])
        self.explore_info.content = f"Training instance **{name}**."
        s.zoom_to_fit()


def variance_label(ratio: float) -> str:
    """A component's share of the variance as a slider shows it: whole percent from 1 % up,
    one decimal below (``0.004`` -> ``"0.4%"``, never a misleading ``"0%"``)."""
    pct = 100.0 * float(ratio)
    return f"{pct:.0f}%" if round(pct) >= 1 else f"{pct:.1f}%"


def _copy_line(info: dict[str, Any]) -> str:
    """Which copy of the model is shown: the read-only shipped one, or the user's (where
    grasp saves go; a save of a shipped model makes the user's copy first)."""
    source, folder = info.get("source"), info.get("folder")
    if source == "shipped":
        return (f"\n\nShowing the **shipped** copy (read-only, `{folder}`); saving grasps "
                "makes your own copy in your models folder.")
    if source == "user":
        return (f"\n\nShowing **your** copy (`{folder}`); `shapespace models reset "
                f"{info.get('name', 'NAME')}` drops it (the shipped model, if there is one, "
                "is shown again after a restart).")
    return ""

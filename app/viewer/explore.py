"""The Explore tab: one slider per latent component, mean / random / reset, interpolation
between training instances, and a jump to any training instance.

A slider edit only changes the session's latent and asks for a (coalesced) recompute; the
recompute itself (``core.shape_space.deform``, never a solve) is the session's. Interpolation
goes through the service; random latents and the canonical's own latent come from
``core.shape_space`` on the service's in-process model, like ``deform``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from shapespace.app.viewer.frames import Rigid
from shapespace.app.viewer.tab import NONE, Session
from shapespace.core.errors import NotFoundError

SLIDER_STEPS = 300  # steps over the ±3σ range of one slider


def slider_range(std: float) -> tuple[float, float]:
    """``(limit, step)`` of a slider for a component of spread ``std``: ±3σ in whole steps
    (``SLIDER_STEPS`` of them, the step rounded to 2 significant digits)."""
    step = float(f"{6.0 * max(float(std), 1e-9) / SLIDER_STEPS:.2g}")
    lim = float(f"{step * SLIDER_STEPS / 2:.6g}")  # whole steps each side of 0
    return lim, step


class ExploreTab:
    """The controls of the Explore tab, built in the current GUI container."""

    def __init__(self, session: Session, gui: Any) -> None:
        self.s = session
        self.sliders: list[Any] = []
        guard = session.guard
        self.latent_folder = gui.add_folder("Latent components")
        self.mean_button = gui.add_button("Mean", hint="All components 0: the training mean")
        self.random_button = gui.add_button("Random", hint="A sample from the latent prior")
        self.reset_button = gui.add_button(
            "Reset", hint="Back to the canonical (undeformed) shape and the model frame"
        )
        self.mean_button.on_click(lambda _: guard(self.on_mean))
        self.random_button.on_click(lambda _: guard(self.on_random))
        self.reset_button.on_click(lambda _: guard(self.on_reset))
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
        """New sliders at the mean and the instance lists of model ``name``."""
        self._rebuild_sliders(model.q, info)
        instances = list(model.instances)
        for dd, initial in (
            (self.interp_a, instances[0]),
            (self.interp_b, instances[-1]),
            (self.instance_dropdown, instances[0]),
        ):
            dd.options = instances
            dd.value = initial
        ev = ", ".join(f"{100 * v:.1f}%" for v in info["explained_variance"])
        self.explore_info.content = (
            f"**{name}** ({model.category}): {model.q} components ({ev}), "
            f"M = {model.points} points, {len(instances)} training instances."
        )

    def _rebuild_sliders(self, q: int, info: dict[str, Any]) -> None:
        for s in self.sliders:
            s.remove()
        self.sliders = []
        std = np.asarray(info["latent_std"], dtype=float)
        ev = np.asarray(info["explained_variance"], dtype=float)
        with self.latent_folder:
            for k in range(q):
                lim, step = slider_range(std[k])
                s = self.s.client.gui.add_slider(
                    f"PC{k + 1} ({100 * ev[k]:.1f}%)",
                    -lim,
                    lim,
                    step,
                    0.0,
                    hint=f"Latent component {k + 1}; range ±3σ of the training latents",
                )
                s.on_update(lambda _, k=k, s=s: self.s.guard(lambda: self._on_slider(k, s)))
                self.sliders.append(s)

    # ------------------------------------------------------------------ sliders

    def clip(self, k: int, value: float) -> float:
        """``value`` clipped to the range of slider ``k``."""
        s = self.sliders[k]
        return float(np.clip(value, s.min, s.max))

    def show_latent(self, x: Sequence[float]) -> None:
        """Move every slider to ``x`` ``(q,)`` (the caller suspends callbacks)."""
        for k, s in enumerate(self.sliders):
            s.value = self.clip(k, x[k])

    def _on_slider(self, k: int, slider: Any) -> None:
        s = self.s
        if s.suspended:
            return
        with s.lock:
            if k >= len(s.latent) or abs(slider.value - self.clip(k, s.latent[k])) < 1e-12:
                return  # an echo of a value set by the server
            s.latent[k] = float(slider.value)
        s.request_update()

    # ------------------------------------------------------------------ buttons

    def on_mean(self) -> None:
        if self.s.model is not None:
            self.s.set_latent(np.zeros(self.s.model.q))

    def on_random(self) -> None:
        from shapespace.core.shape_space import sample_latents

        if self.s.model is not None:
            rng = np.random.default_rng()
            self.s.set_latent(np.asarray(sample_latents(self.s.model, rng, 1))[0])

    def on_reset(self) -> None:
        """The canonical's own latent (no deformation), in the model frame."""
        from shapespace.core.shape_space import project

        s = self.s
        if s.model is None:
            return
        with s.lock:
            s.frame = Rigid()
        s.layers.draw_canonical(s.frame)
        s.set_latent(project(s.model, np.zeros((s.model.points, 3))))

    def on_interpolate(self) -> None:
        s = self.s
        if s.suspended:
            return
        a, b = self.interp_a.value, self.interp_b.value
        if s.model is None or NONE in (a, b):
            return
        out = s.service.interpolate(s.model_name, a, b, float(self.interp_alpha.value))
        s.set_latent(out["latent"])
        self.explore_info.content = f"Interpolated {a} → {b} at α = {out['alpha']:.2f}."

    def on_show_instance(self) -> None:
        s = self.s
        name = self.instance_dropdown.value
        if s.model is None or name == NONE:
            return
        latents = s.info["training_latents"]
        if name not in latents:
            raise NotFoundError(f"unknown instance {name!r}")
        s.set_latent(latents[name])
        self.explore_info.content = f"Training instance **{name}**."

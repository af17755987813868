"""The latent map: the training instances on two chosen components, in standard deviations.

A uPlot chart (bundled with viser; plotly is not a dependency) of the training latents on
components ``(i, j)`` divided by their spreads, so the prior's ±1/2/3σ ellipses are circles;
the current shape is a red marker that follows the sliders, and the interpolation path is
drawn from A to B. uPlot's "aligned" data shares one ascending x array between all series,
so every series is sampled on the union of the x values it needs, NaN elsewhere (the canvas
skips NaN points: circles and the path are drawn over their own x range only).

Clicks: viser sends no plot clicks to the server, so a small script (run in the page through
``viser_internals.run_page_script``) listens on the chart it registers under
``window.__viserTestpoints.uplots[uuid]``, turns the click into data coordinates with
``posToVal`` and types them into the "Map pick" text box, whose ordinary update reaches the
server; the nearest instance within ``PICK_RADIUS`` σ is then shown.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from shapespace.app.viewer.viser_internals import handle_uuid, run_page_script

RINGS = (1.0, 2.0, 3.0)
CIRCLE_SAMPLES = 121  # x samples of a ring over [-3, 3]
PATH_SAMPLES = 25
PICK_RADIUS = 0.4  # σ: a click farther than this from every instance picks nothing
LIMIT = 3.6  # σ: the plotted square
PICK_LABEL = "Map pick"


@dataclass(frozen=True)
class MapData:
    """What the chart shows, in σ units: ``instances (n, 2)`` and their ``names``, the
    ``marker (2,)``, the ``path (P, 2)`` (or empty)."""

    names: tuple[str, ...]
    instances: np.ndarray
    marker: np.ndarray
    path: np.ndarray


def to_sigma(latents: np.ndarray, std: np.ndarray, axes: tuple[int, int]) -> np.ndarray:
    """Latents ``(n, q)`` (or ``(q,)``) to map coordinates ``(n, 2)`` (or ``(2,)``) in σ."""
    x = np.asarray(latents, dtype=float)
    s = np.maximum(np.asarray(std, dtype=float), 1e-12)
    return x[..., list(axes)] / s[list(axes)]


def series_arrays(data: MapData) -> tuple[np.ndarray, ...]:
    """The chart's arrays: ``(x, ring1+, ring1-, ring2+, ring2-, ring3+, ring3-, path,
    instances, marker)``, each ``(X,)`` on the shared ascending ``x``."""
    t = np.linspace(-RINGS[-1], RINGS[-1], CIRCLE_SAMPLES)
    # instances sharing an x would share a slot: nudge them apart by a hair
    inst_x = data.instances[:, 0] + np.arange(len(data.instances)) * 1e-9
    path = data.path if len(data.path) else np.zeros((0, 2))
    xs = np.unique(np.concatenate([t, inst_x, [data.marker[0]], path[:, 0]]))
    cols: list[np.ndarray] = [xs]
    for r in RINGS:
        inside = np.abs(xs) <= r + 1e-12
        h = np.sqrt(np.clip(r * r - xs**2, 0.0, None))
        cols += [np.where(inside, h, np.nan), np.where(inside, -h, np.nan)]

    def at(px: np.ndarray, py: np.ndarray) -> np.ndarray:
        out = np.full(len(xs), np.nan)
        out[np.searchsorted(xs, px)] = py
        return out

    if len(path) >= 2 and np.ptp(path[:, 0]) > 1e-9:
        lo, hi = np.sort(path[[0, -1], 0])
        inside = (xs >= lo - 1e-12) & (xs <= hi + 1e-12)
        order = np.argsort(path[:, 0])
        y = np.interp(xs, path[order, 0], path[order, 1])
        cols.append(np.where(inside, y, np.nan))
    else:  # a vertical path cannot be drawn on a shared x: mark its ends
        cols.append(at(path[:, 0], path[:, 1]) if len(path) else np.full(len(xs), np.nan))
    cols.append(at(inst_x, data.instances[:, 1]))
    cols.append(at(np.array([data.marker[0]]), np.array([data.marker[1]])))
    return tuple(cols)


def series_specs(xlabel: str) -> tuple[dict[str, Any], ...]:
    """uPlot series options matching ``series_arrays``."""
    ring = {"stroke": "#b9b9b9", "width": 1, "points": {"show": False}}
    specs: list[dict[str, Any]] = [{"label": xlabel}]
    for r in RINGS:
        specs += [{"label": f"{r:g}σ", **ring}, {"label": f"{r:g}σ", **ring}]
    specs.append({"label": "A → B", "stroke": "#3a6fd8", "width": 2, "points": {"show": False}})
    specs.append({"label": "training instances", "stroke": "#333", "width": 0,
                  "points": {"show": True, "size": 8, "fill": "#333", "stroke": "#333"}})
    specs.append({"label": "current shape", "stroke": "#e0302a", "width": 0,
                  "points": {"show": True, "size": 13, "fill": "#e0302a", "stroke": "#fff"}})
    return tuple(specs)


def nearest_instance(data: MapData, point: np.ndarray, radius: float = PICK_RADIUS) -> str | None:
    """The name of the instance nearest to ``point (2,)`` (σ units) within ``radius``."""
    if not len(data.instances):
        return None
    d = np.linalg.norm(data.instances - np.asarray(point, dtype=float), axis=1)
    k = int(np.argmin(d))
    return data.names[k] if d[k] <= radius else None


def parse_pick(text: str) -> np.ndarray | None:
    """``"x,y[,nonce]"`` typed by the page's script to ``(2,)``; None if it is not that."""
    parts = str(text).split(",")
    if len(parts) < 2:
        return None
    try:
        p = np.array([float(parts[0]), float(parts[1])])
    except ValueError:
        return None
    return p if np.all(np.isfinite(p)) else None


def click_script(uuid: str, label: str = PICK_LABEL) -> str:
    """The page script that forwards clicks on chart ``uuid`` to the ``label`` text box."""
    return (
        "(function(){const uuid=" + json.dumps(uuid) + ",label=" + json.dumps(label) + ";"
        "function box(){const l=Array.from(document.querySelectorAll('label'))"
        ".find(e=>e.textContent.trim()===label);if(!l)return null;"
        "let n=l;for(let i=0;i<4&&n;i++){n=n.parentElement;"
        "const inp=n&&n.querySelector('input');if(inp)return inp;}return null;}"
        "function hook(){const reg=window.__viserTestpoints&&window.__viserTestpoints.uplots;"
        "const tp=reg&&reg[uuid];if(!tp||tp.chart.__shapespacePick)return;const u=tp.chart;"
        "u.__shapespacePick=true;u.over.addEventListener('click',function(e){"
        "const x=u.posToVal(e.offsetX,'x'),y=u.posToVal(e.offsetY,'y');const inp=box();"
        "if(!inp)return;const set=Object.getOwnPropertyDescriptor("
        "HTMLInputElement.prototype,'value').set;"
        "set.call(inp,x.toFixed(4)+','+y.toFixed(4)+','+Date.now());"
        "inp.dispatchEvent(new Event('input',{bubbles:true}));});}"
        "setInterval(hook,300);hook();})();"
    )


class LatentMap:
    """The map's controls in the current GUI container of ``client``; ``on_pick(name)`` is
    called with the instance a click chose."""

    def __init__(self, client: Any, on_pick: Callable[[str], None], guard: Callable) -> None:
        self.client = client
        self.on_pick = on_pick
        self.names: tuple[str, ...] = ()
        self.latents = np.zeros((0, 1))
        self.std = np.ones(1)
        self.axes = (0, 1)
        self.current = np.zeros(1)
        self.path_ends: tuple[np.ndarray, np.ndarray] | None = None
        self.data: MapData | None = None
        gui = client.gui
        self.x_dropdown = gui.add_dropdown("Map x", ["PC1"])
        self.y_dropdown = gui.add_dropdown("Map y", ["PC1"])
        self.chart = gui.add_uplot(
            (np.zeros(2), np.zeros(2)), ({"label": "x"}, {"label": "y"}), aspect=1.0
        )
        self.pick = gui.add_text(PICK_LABEL, "", hint="Click an instance on the map to show it")
        self.x_dropdown.on_update(lambda _: guard(self._on_axes))
        self.y_dropdown.on_update(lambda _: guard(self._on_axes))
        self.pick.on_update(lambda _: guard(self._on_pick))
        run_page_script(client, click_script(handle_uuid(self.chart)))

    @property
    def uuid(self) -> str:
        return handle_uuid(self.chart)

    def set_model(self, names: list[str], latents: np.ndarray, std: np.ndarray) -> None:
        """A new model: its instances ``(n, q)``, spreads ``(q,)``; axes PC1 × PC2."""
        self.names = tuple(names)
        self.latents = np.asarray(latents, dtype=float).reshape(len(names), -1)
        self.std = np.asarray(std, dtype=float)
        q = len(self.std)
        options = [f"PC{k + 1}" for k in range(q)]
        self.axes = (0, 1 if q > 1 else 0)
        self.current = np.zeros(q)
        self.path_ends = None
        self.x_dropdown.options = options
        self.y_dropdown.options = options
        self.x_dropdown.value = options[self.axes[0]]
        self.y_dropdown.value = options[self.axes[1]]
        self.redraw(full=True)

    def _on_axes(self) -> None:
        try:
            axes = (int(self.x_dropdown.value[2:]) - 1, int(self.y_dropdown.value[2:]) - 1)
        except ValueError:
            return
        if axes != self.axes and max(axes) < len(self.std):
            self.axes = axes
            self.redraw(full=True)

    def show(self, latent: np.ndarray) -> None:
        """Move the marker to ``latent (q,)``."""
        self.current = np.asarray(latent, dtype=float)
        self.redraw()

    def set_path(self, a: np.ndarray | None, b: np.ndarray | None) -> None:
        """Draw the interpolation path between latents ``a`` and ``b`` (None: no path)."""
        self.path_ends = None if a is None or b is None else (np.asarray(a), np.asarray(b))
        self.redraw()

    def redraw(self, full: bool = False) -> None:
        if len(self.current) != len(self.std):
            return
        path = np.zeros((0, 2))
        if self.path_ends is not None:
            a, b = (to_sigma(v, self.std, self.axes) for v in self.path_ends)
            path = a + np.linspace(0.0, 1.0, PATH_SAMPLES)[:, None] * (b - a)
        self.data = MapData(
            self.names, to_sigma(self.latents, self.std, self.axes),
            to_sigma(self.current, self.std, self.axes), path,
        )
        arrays = series_arrays(self.data)
        if full:
            xl, yl = (f"PC{k + 1} (σ)" for k in self.axes)
            lim = (-LIMIT, LIMIT)
            with self.client.atomic():
                self.chart.series = series_specs(xl)
                self.chart.scales = {"x": {"time": False, "range": lim}, "y": {"range": lim}}
                self.chart.axes = ({"label": xl}, {"label": yl})
                self.chart.legend = {"show": False}
                self.chart.cursor = {"drag": {"x": False, "y": False}, "points": {"show": False}}
                self.chart.data = arrays
        else:
            self.chart.data = arrays

    def _on_pick(self) -> None:
        point = parse_pick(self.pick.value)
        name = None
        if point is not None and self.data is not None:
            name = nearest_instance(self.data, point)
        elif self.pick.value in self.names:  # typed by hand
            name = self.pick.value
        if name is not None:
            self.on_pick(name)

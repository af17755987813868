"""The error overlay: distances of the displayed shape to a reference cloud, as colours.

The reference is the observed cloud (how far each completed point is from anything seen) or,
for a simulated view, the true shape (the real completion error). Distances come from a
KD-tree built once per reference, so recolouring the shape on a slider move costs one query
(~1 ms at M = 2000). Colours run white-yellow-red-black ("hot", reversed) over ``0 .. vmax``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

# colour stops of the scale (position in 0..1, RGB): near = pale yellow, far = dark red
STOPS = np.array([0.0, 0.35, 0.7, 1.0])
STOP_RGB = np.array([[255, 245, 170], [250, 170, 40], [215, 40, 30], [90, 0, 20]], dtype=float)


@dataclass(frozen=True)
class Reference:
    """A reference cloud for the overlay: ``points (N, 3)`` in the displayed frame, its
    KD-tree, and what it is (``"observed"`` or ``"true shape"``)."""

    points: np.ndarray
    tree: cKDTree
    kind: str

    @staticmethod
    def of(points: np.ndarray, kind: str) -> Reference:
        pts = np.asarray(points, dtype=float)
        return Reference(pts, cKDTree(pts), kind)

    def distances(self, points: np.ndarray) -> np.ndarray:
        """Distance in metres ``(M,)`` of each of ``points (M, 3)`` to its nearest reference
        point."""
        d, _ = self.tree.query(np.asarray(points, dtype=float), k=1)
        return np.asarray(d, dtype=float)


def nice_ceil(value: float) -> float:
    """The smallest of 1, 2, 5 × 10^k that is ``>= value`` (``value > 0``)."""
    value = max(float(value), 1e-12)
    k = np.floor(np.log10(value))
    for m in (1.0, 2.0, 5.0, 10.0):
        if m * 10**k >= value * (1 - 1e-9):
            return float(m * 10**k)
    return float(10 ** (k + 1))


def scale_max_mm(radius_m: float) -> float:
    """Top of the colour bar in mm for an object of bounding ``radius_m``: about a tenth of
    the radius (a mug: 10 mm), a round number so bars compare between fits."""
    return nice_ceil(100.0 * float(radius_m))


def distance_colors(distances_m: np.ndarray, vmax_mm: float) -> np.ndarray:
    """``(M, 3)`` uint8 colours of distances ``(M,)`` in metres on the ``0 .. vmax_mm`` bar
    (beyond it: the darkest colour)."""
    t = np.clip(np.asarray(distances_m, dtype=float) * 1000.0 / float(vmax_mm), 0.0, 1.0)
    rgb = np.stack([np.interp(t, STOPS, STOP_RGB[:, c]) for c in range(3)], axis=1)
    return np.round(rgb).astype(np.uint8)


def colorbar_html(vmax_mm: float, kind: str, median_mm: float | None = None) -> str:
    """The colour bar of the overlay with ticks in mm (and the median distance, when given)."""
    stops = ", ".join(
        f"rgb({int(r)},{int(g)},{int(b)}) {100 * p:.0f}%"
        for p, (r, g, b) in zip(STOPS, STOP_RGB, strict=True)
    )
    ticks = "".join(
        f'<span>{v:g}</span>' for v in np.linspace(0.0, float(vmax_mm), 5)
    )
    median = "" if median_mm is None else f" · median {median_mm:.1f} mm"
    return (
        '<div style="font-size:0.8em;padding:2px 0">'
        f"<div>Error colours: distance to the {kind} (mm){median}</div>"
        f'<div style="height:10px;border-radius:2px;background:linear-gradient(to right, {stops})">'
        "</div>"
        f'<div style="display:flex;justify-content:space-between">{ticks}</div>'
        "</div>"
    )

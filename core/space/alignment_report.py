"""The write-up of a folder's alignment: one line per instance, and a contact sheet.

``report_text`` is a markdown page (a table: unit and scale, up and where it came from, yaw,
energy, symmetric?, outlier, notes) that reads as plain text too; ``contact_sheet`` draws
every aligned instance from the side and from above (matplotlib), the outliers' titles in
red, so a person sees at a glance which one came out turned.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from shapespace.core.data.io import atomic_write_bytes, atomic_write_text
from shapespace.core.space.alignment import Alignment

__all__ = ["OVERRIDES_EXAMPLE", "alignment_record", "contact_sheet", "mesh_line", "report_text",
           "write_outputs", "write_report"]

OVERRIDES_EXAMPLE = ('{"<name>": {"skip": true}, "<name>": {"scale": 0.001}, '
                     '"<name>": {"up": [0, 1, 0]}, "<name>": {"rotation": [1, 0, 0, 0]}}')


def _vec(v: np.ndarray) -> str:
    return "[" + ", ".join(f"{x:+.2f}" for x in v) + "]"


def report_text(alignment: Alignment, *, drop_outliers: bool = False,
                overrides_path: str | None = None) -> str:
    """The alignment as a markdown page (one table row per instance)."""
    lines = [
        "# Alignment",
        "",
        f"canonical: `{alignment.canonical}`; units: "
        f"{'MIXED' if alignment.mixed_units else 'one unit'}; outlier energy above "
        f"{alignment.energy_threshold:.3f}",
        "",
    ]
    lines += [f"- {n}" for n in alignment.notes]
    if alignment.notes:
        lines.append("")
    lines += [
        "| mesh | unit | scale | up (file frame) | up from | yaw ° | energy | symmetric | "
        "status | notes |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for m in alignment.meshes:
        if m.skipped:
            status = "skipped"
        elif m.outlier:
            status = "OUTLIER, dropped" if drop_outliers else "OUTLIER, kept"
        else:
            status = "ok"
        energy = "–" if not math.isfinite(m.energy) else f"{m.energy:.3f}"
        scale = "–" if not math.isfinite(m.scale) else f"{m.scale:g}"
        lines.append(
            f"| {m.name} | {m.unit} | {scale} | {_vec(m.up)} | {m.up_source} | "
            f"{m.yaw_deg:.1f} | {energy} | {'yes' if m.symmetric else 'no'} | {status} | "
            f"{'; '.join(m.notes)} |")
    lines += [
        "",
        "energy: RMS nearest-neighbour distance to the canonical after the registration, in "
        "units of the canonical's RMS radius (sizes and proportions matched first).",
        "",
        "To correct an instance, write "
        f"{f'`{overrides_path}`' if overrides_path else 'an overrides file'} (JSON; rotation "
        f"[w, x, y, z] or 3×3, from the file's frame) and run again: `{OVERRIDES_EXAMPLE}`",
        "",
    ]
    return "\n".join(lines)


def mesh_line(m: Any, drop_outliers: bool = False) -> str:
    """One instance's alignment in a line: unit, up, yaw, energy, status and notes."""
    if m.skipped:
        return f"{m.name}: skipped (override file)"
    status = ("OUTLIER, dropped" if drop_outliers else "OUTLIER, kept") if m.outlier else "ok"
    sym = "symmetric about up, " if m.symmetric else ""
    notes = f" — {'; '.join(m.notes)}" if m.notes else ""
    return (f"{m.name}: {m.unit} (×{m.scale:g}), up {_vec(m.up)} from {m.up_source}, yaw "
            f"{m.yaw_deg:.1f}°, {sym}energy {m.energy:.3f}: {status}{notes}")


def alignment_record(alignment: Alignment, drop_outliers: bool = False) -> dict[str, Any]:
    """The alignment as JSON-ready data: the folder's findings and, per instance, the 4×4
    similarity applied (``matrix``), unit, up, energy, flags, notes and its ``line``."""
    return {
        "canonical": alignment.canonical,
        "mixed_units": alignment.mixed_units,
        "energy_threshold": alignment.energy_threshold,
        "outliers": alignment.outliers(),
        "notes": list(alignment.notes),
        "meshes": {
            m.name: {"unit": m.unit, "scale": None if m.skipped else m.scale,
                     "matrix": None if m.skipped else m.matrix().tolist(),
                     "up": m.up.tolist(), "up_source": m.up_source, "yaw_deg": m.yaw_deg,
                     "energy": None if m.skipped else m.energy, "symmetric": m.symmetric,
                     "outlier": m.outlier, "skipped": m.skipped, "notes": list(m.notes),
                     "line": mesh_line(m, drop_outliers)}
            for m in alignment.meshes
        },
    }


def write_outputs(alignment: Alignment, aligned: Mapping[str, np.ndarray],
                  out: str | os.PathLike, *, drop_outliers: bool = False,
                  overrides_path: str | None = None) -> str:
    """``alignment.md``, ``contact_sheet.png`` and ``alignment.json`` in the folder ``out``
    (each written atomically); returns the report's text."""
    import json

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    text = report_text(alignment, drop_outliers=drop_outliers, overrides_path=overrides_path)
    atomic_write_text(out / "alignment.md", text)
    contact_sheet(alignment, aligned, out / "contact_sheet.png")
    atomic_write_text(out / "alignment.json",
                      json.dumps(alignment_record(alignment, drop_outliers), indent=2) + "\n")
    return text


def write_report(alignment: Alignment, path: str | os.PathLike, **kwargs: Any) -> Path:
    """``report_text`` written atomically to ``path``."""
    return atomic_write_text(path, report_text(alignment, **kwargs))


def contact_sheet(alignment: Alignment, aligned: Mapping[str, np.ndarray],
                  path: str | os.PathLike, max_points: int = 1500) -> Path:
    """A PNG of every aligned cloud ``{name: (N, 3)}`` metres, side (x–z) and top (x–y).

    Two panels per instance, in a grid; every panel in the same metric scale, the canonical
    drawn faint behind each; titles say the energy, outliers in red.
    """
    import matplotlib

    matplotlib.use("Agg")
    import io

    import matplotlib.pyplot as plt

    names = [m.name for m in alignment.meshes if m.name in aligned]
    by = alignment.by_name()
    rng = np.random.default_rng(0)

    def thin(p: np.ndarray) -> np.ndarray:
        return p[rng.choice(len(p), max_points, replace=False)] if len(p) > max_points else p

    pts = {n: thin(np.asarray(aligned[n])) for n in names}
    ref = pts.get(alignment.canonical)
    allp = np.concatenate(list(pts.values()))
    half = float(np.percentile(np.abs(allp[:, :2]), 99)) * 1.15 or 0.1
    ztop = float(np.percentile(allp[:, 2], 99)) * 1.1 or 0.1
    cols = min(4, len(names))
    rows = math.ceil(len(names) / cols)
    fig, axes = plt.subplots(rows, 2 * cols, figsize=(3.2 * cols, 1.9 * rows), squeeze=False)
    for ax in axes.ravel():
        ax.set_axis_off()
    for i, n in enumerate(names):
        r, c = divmod(i, cols)
        side, top = axes[r, 2 * c], axes[r, 2 * c + 1]
        p = pts[n]
        for ax, (a, b), lim in ((side, (0, 2), (-0.05 * ztop, ztop)),
                                (top, (0, 1), (-half, half))):
            if ref is not None and n != alignment.canonical:
                ax.scatter(ref[:, a], ref[:, b], s=0.3, c="#cccccc", linewidths=0)
            ax.scatter(p[:, a], p[:, b], s=0.6, c=p[:, 2], cmap="viridis", linewidths=0)
            ax.set_xlim(-half, half)
            ax.set_ylim(*lim)
            ax.set_aspect("equal")
        m = by[n]
        flag = " OUTLIER" if m.outlier else (" (canonical)" if n == alignment.canonical else "")
        energy = f"e={m.energy:.3f}" if math.isfinite(m.energy) else ""
        side.set_title(f"{n}{flag}", fontsize=7, color="red" if m.outlier else "black",
                       loc="left")
        top.set_title(f"{energy}{' sym' if m.symmetric else ''}", fontsize=7,
                      color="red" if m.outlier else "black", loc="left")
    fig.suptitle("aligned instances: side (x–z) | top (x–y); grey: the canonical", fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())

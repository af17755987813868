"""Small helpers shared by the benchmark scripts: timing, peak memory, Markdown tables.

- ``measure(fn, *args, **kwargs) -> Measured``: wall seconds and the peak of memory allocated
  by Python/numpy during the call (``tracemalloc``; C++ allocations such as k-d trees are not
  counted), plus the process's peak RSS so far.
- ``markdown_table(header, rows) -> str``; ``write_result(path, text)`` (atomic; a Markdown
  page gains a ``Recorded: DATE on MACHINE`` line under its title when it has none, which
  ``scripts/readme_figures.py`` prints beside every figure it copies into the README);
  ``machine_note()``: that MACHINE text;
  ``write_table_report(path, title, intro, header, rows, script)``: a one-table report.
- ``fmt_seconds``, ``fmt_ratio``: consistent number formatting.
- ``true_surface(mesh)``: the outer surface a completion is scored against (a procedural
  object's overlapping parts unioned; a scan as it is); ``completion_errors(model, result,
  samples, solid, obj_to_cam)``: a fit's completed mesh against it, and the former point
  metric.
- ``reason_table(rows, wrong)``: which verdict reasons flag which fits (each reason's false
  alarms and catches, and those it alone raised), from rows with a ``reasons`` text.
"""

from __future__ import annotations

import datetime as _dt
import os
import platform
import re
import resource
import sys
import time
import tracemalloc
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as ``python benchmarks/x.py`` from anywhere
    sys.path.insert(0, str(ROOT))


@dataclass(frozen=True)
class Measured:
    """One timed call: its ``value``, ``seconds``, traced peak MiB and process peak RSS MiB."""

    value: Any
    seconds: float
    peak_mib: float
    max_rss_mib: float


def max_rss_mib() -> float:
    """Peak resident set size of this process so far (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def measure(fn: Callable[..., Any], *args: Any, trace_memory: bool = True, **kwargs: Any
            ) -> Measured:
    """Call ``fn(*args, **kwargs)`` once and measure it (see module docstring)."""
    if trace_memory:
        tracemalloc.start()
    t0 = time.perf_counter()
    try:
        value = fn(*args, **kwargs)
        seconds = time.perf_counter() - t0
        peak = tracemalloc.get_traced_memory()[1] / 2**20 if trace_memory else float("nan")
    finally:
        if trace_memory:
            tracemalloc.stop()
    return Measured(value, seconds, peak, max_rss_mib())


def fmt_seconds(s: float | None) -> str:
    if s is None:
        return "–"
    return f"{s:.2f}" if s < 100 else f"{s:.0f}"


def fmt_ratio(a: float | None, b: float | None) -> str:
    """``b / a`` as ``"12.3×"`` (how many times faster ``a`` is than ``b``)."""
    if a is None or b is None or a <= 0:
        return "–"
    return f"{b / a:.1f}×"


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def machine_note() -> str:
    """What ran a benchmark, for its ``Recorded:`` line: architecture, CPUs, CPU model and
    the load average when the page is written (these machines are shared: a load near the
    CPU count means the timings were taken on a busy machine)."""
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return (f"{platform.machine()}, {os.cpu_count()} CPUs ({_cpu_model()}), "
            f"load average {load:.1f}")


RECORDED = re.compile(r"^Recorded: \d{4}-\d{2}-\d{2} on .+$", re.M)


def with_recorded(text: str, today: _dt.date | None = None) -> str:
    """``text`` (a Markdown page) with a ``Recorded: DATE on MACHINE`` line after its first
    line, unless it has one already (a script that writes its own is left alone)."""
    if RECORDED.search(text):
        return text
    day = (today or _dt.datetime.now(_dt.UTC).date()).isoformat()
    first, sep, rest = text.partition("\n")
    return f"{first}\n\nRecorded: {day} on {machine_note()}\n{sep}{rest}"


def write_result(path: str | Path, text: str) -> Path:
    """Write ``text`` atomically (``core.data.io.atomic_write_text``), creating the folder;
    a ``.md`` page gets its ``Recorded:`` line (:func:`with_recorded`)."""
    from shapespace.core.data.io import atomic_write_text

    path = Path(path)
    if path.suffix == ".md":
        text = with_recorded(text)
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write_text(path, text)


def write_table_report(path: str | Path, title: str, intro: str, header: Sequence[str],
                       rows: Sequence[Sequence[object]], script: str) -> str:
    """A one-table Markdown report (title, intro, table, the command that wrote it) written
    to ``path`` and returned; ``script`` is the benchmark's file name."""
    text = "\n".join([
        f"# {title}", "", intro, "", markdown_table(header, rows), "",
        f"Command: `flock /tmp/shapespace-heavy.lock python benchmarks/{script}` (this "
        "machine: 2 shared cores).", ""])
    write_result(path, text)
    return text


def true_surface(mesh: Any) -> Any:
    """The object's outer surface (a ``trimesh.Trimesh``), what a completion is scored
    against: a procedural object's closed parts unioned into one solid (exact:
    ``repair_mesh``'s ``union``; a drill's parts overlap, and about a fifth of their area
    lies inside the drill, where no completion and no camera reaches); a scan's single sheet,
    which a repair would remesh and move, as it is."""
    from shapespace.core.data.repair import repair_mesh
    from shapespace.core.errors import InvalidInputError

    try:
        repaired = repair_mesh(mesh, max_faces=10**7)  # never simplified: exact
    except InvalidInputError:  # not a solid at all: score against it as it is
        return mesh
    return repaired.mesh if repaired.method in ("none", "union") else mesh


def completion_errors(model: Any, result: Any, samples: Any, solid: Any,
                      obj_to_cam: Any) -> tuple[Any, float]:
    """How far a fit's completion is from the object, with the object placed in the fit's
    frame by ``obj_to_cam (4, 4)``: the completed mesh (``completed_mesh(model, result)``)
    against the outer surface ``solid`` (:func:`true_surface`, object frame), both ways
    (``core.metrics.surface_distances``), and the former point metric, metres: RMS of the raw
    parts' ``samples (N, 3)`` (object frame) to the nearest of ``result.completed``."""
    import numpy as np
    from scipy.spatial import cKDTree
    from shapespace.core.metrics import surface_distances
    from shapespace.core.space.surface import completed_mesh

    surface = surface_distances(solid.copy().apply_transform(obj_to_cam),
                                completed_mesh(model, result).to_trimesh())
    true_cam = np.asarray(samples) @ obj_to_cam[:3, :3].T + obj_to_cam[:3, 3]
    d = cKDTree(result.completed).query(true_cam)[0]
    return surface, float(np.sqrt(np.mean(d**2)))


# the verdict's reasons (core.fit.confidence, core.perception.depth), told apart by their words
REASON_KINDS = (
    ("energy gap", "explains the view almost as well"),
    ("fit quality", "observed points lie on the completed shape"),
    ("coverage", "the view shows only"),
    ("free space", "saw through"),
    ("contact", "the surface it stands on"),
    ("kept for standing", "explains the view clearly better"),
    ("box edge", "runs into the box"),
    ("extrapolation", "outside the shapes the model was trained on"),
)


def reason_kinds(reasons: str) -> set[str]:
    """The kinds (``REASON_KINDS``) of a fit's ``reasons`` joined by `` | ``; ``other`` for
    words none matches."""
    kinds = set()
    for text in filter(None, (x.strip() for x in str(reasons or "").split(" | "))):
        kinds |= {k for k, words in REASON_KINDS if words in text} or {"other"}
    return kinds


def reason_table(rows: Sequence[dict], wrong: Callable[[dict], bool]) -> str:
    """A Markdown table: for each reason kind, the right fits it flags (false alarms; of
    them, with no other reason) and the wrong fits it flags (of them, by it alone). ``rows``
    of fits that ran, each with ``suspect`` and ``reasons`` (`` | ``-joined)."""
    kinds = [(r, reason_kinds(r.get("reasons", ""))) for r in rows if r.get("suspect")]
    table = []
    for name in [k for k, _ in REASON_KINDS] + ["other"]:
        right = [ks for r, ks in kinds if name in ks and not wrong(r)]
        bad = [ks for r, ks in kinds if name in ks and wrong(r)]
        if right or bad:
            table.append([name, len(right), sum(len(ks) == 1 for ks in right),
                          len(bad), sum(len(ks) == 1 for ks in bad)])
    return markdown_table(["reason", "right fits flagged", "… by it alone",
                           "wrong fits flagged", "… by it alone"], table)

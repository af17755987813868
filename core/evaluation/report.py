"""How the experiments are written up: ``fits.csv`` (and back), ``summary.md`` and the figures.

Rows are dicts with :data:`CSV_COLUMNS` keys (one per trial, see ``core.evaluation.fits``);
everything here is a pure function of the rows, the
:class:`~core.evaluation.experiments.EvalParams` and the
run's
``info``, so a finished run's report can be redone from its CSV alone.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
from shapespace.core.evaluation.experiments import PI, SWEEPS, EvalParams

CSV_COLUMNS = (
    "model", "instance", "method", "view", "view_type", "perturbation", "level",
    "error", "chamfer", "rms_mm", "success", "grasp_position_mm", "grasp_orientation_deg",
    "grasp_final_mm", "grasp_final_deg", "seconds", "observed_points", "start", "failed",
    # the completed mesh against the true mesh (CLS with a model that has a surface), mm
    "surface_rms_mm", "surface_t2c_rms_mm", "surface_t2c_p95_mm", "surface_c2t_rms_mm",
    "surface_c2t_p95_mm", "surface_folded",
)  # fmt: skip

# Colours/styles of the paper's Fig. 7 (CLS dotted blue, CPD red) plus the variants.
STYLE = {
    "cls": dict(color="tab:blue", linestyle=":", marker="o", linewidth=2.2),
    "cls-paper": dict(color="tab:cyan", linestyle="-.", marker="^", linewidth=1.6),
    "cls-cpd": dict(color="tab:cyan", linestyle="-.", marker="^", linewidth=1.6),
    "cls-so3": dict(color="navy", linestyle=(0, (1, 3)), marker="v", linewidth=1.6),
    "cpd": dict(color="tab:red", linestyle="-", marker="s", linewidth=2.0),
    "cpd+rigid": dict(color="darkorange", linestyle="--", marker="D", linewidth=1.6),
}


# --------------------------------------------------------------------------------------------
# the CSV


def _fmt(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return "" if math.isnan(v) else repr(v)
    return str(v)


def rows_to_csv(rows: Sequence[Mapping[str, Any]]) -> str:
    """The CSV text of ``rows``: :data:`CSV_COLUMNS`, floats as ``repr``, missing cells empty."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for r in rows:
        w.writerow([_fmt(r.get(c)) for c in CSV_COLUMNS])
    return buf.getvalue()


_FLOAT_COLUMNS = ("level", "error", "chamfer", "rms_mm", "grasp_position_mm",
                  "grasp_orientation_deg", "grasp_final_mm", "grasp_final_deg", "seconds",
                  "surface_rms_mm", "surface_t2c_rms_mm", "surface_t2c_p95_mm",
                  "surface_c2t_rms_mm", "surface_c2t_p95_mm")


def rows_from_csv(text: str) -> list[dict[str, Any]]:
    """Rows of a ``fits.csv`` with numbers parsed (empty cells are left out)."""
    rows = []
    for r in csv.DictReader(io.StringIO(text)):
        row: dict[str, Any] = {}
        for k, v in r.items():
            if v == "":
                continue
            if k in _FLOAT_COLUMNS:
                row[k] = float(v)
            elif k in ("success", "observed_points", "surface_folded"):
                row[k] = int(v)
            else:
                row[k] = v
        rows.append(row)
    return rows


# --------------------------------------------------------------------------------------------
# the summary


def _values(rows: Sequence[Mapping[str, Any]], key: str) -> np.ndarray:
    v = [r.get(key) for r in rows]
    a = np.array([x for x in v if isinstance(x, (int, float)) and not math.isnan(x)], float)
    return a


def _mean(rows: Sequence[Mapping[str, Any]], key: str, factor: float = 1.0) -> float:
    a = _values(rows, key)
    return float(a.mean() * factor) if len(a) else math.nan


def _median(rows: Sequence[Mapping[str, Any]], key: str, factor: float = 1.0) -> float:
    a = _values(rows, key)
    return float(np.median(a) * factor) if len(a) else math.nan


def _num(v: float, digits: int = 3) -> str:
    if v is None or not math.isfinite(v):
        return "–"
    if v == 0:
        return "0"
    if abs(v) >= 1000 or abs(v) < 0.01:
        return f"{v:.{digits - 1}e}"
    return f"{v:.{digits}g}"


def _level_label(kind: str, level: float) -> str:
    if kind == "none":
        return "clean"
    if kind == "noise":
        return f"σ={1000 * level:g} mm"
    if kind == "translation":
        return f"{1000 * level:g} mm"
    if kind in ("rotation", "yaw"):
        k = level / (PI / 16)
        if abs(k - round(k)) < 1e-9:
            n, d = int(round(k)), 16
            g = math.gcd(n, d)
            n, d = n // g, d // g
            return "0" if n == 0 else (f"{'' if n == 1 else n}π" + ("" if d == 1 else f"/{d}"))
        return f"{math.degrees(level):.1f}°"
    if kind == "occlusion":
        return f"{100 * level:g}% kept"
    return f"{level:g}"


def _select(rows, **kw) -> list[Mapping[str, Any]]:
    return [r for r in rows if all(r.get(k) == v for k, v in kw.items())]


def _kept_rate(rows: Sequence[Mapping[str, Any]], sel: Sequence[Mapping[str, Any]]) -> float:
    """Fraction of ``sel`` whose error is at most twice that of the clean fit of the same
    instance, view and method."""
    clean = {
        (r["instance"], r["view"], r["method"]): r.get("error")
        for r in rows
        if r.get("perturbation") == "none"
    }
    ok = []
    for r in sel:
        e0, e = clean.get((r["instance"], r["view"], r["method"])), r.get("error")
        if isinstance(e0, float) and isinstance(e, float):
            ok.append(e <= 2.0 * e0)
    return float(np.mean(ok)) if ok else math.nan


def _group_table(
    rows: Sequence[Mapping[str, Any]], view_types: Sequence[str],
    groups: Sequence[tuple[str, str]], methods: Sequence[str],
    cell: Callable[[list[Mapping[str, Any]]], str],
) -> list[str]:
    """Markdown lines of a view × condition-group table, one column per method; ``cell``
    formats the rows of one (view, group, method)."""
    lines = ["| view | condition | " + " | ".join(methods) + " |",
             "|" + "---|" * (2 + len(methods))]
    for vt in view_types:
        for label, kind in groups:
            cells = [cell(_select(rows, view_type=vt, perturbation=kind, method=m))
                     for m in methods]
            lines.append(f"| {vt} | {label} | " + " | ".join(cells) + " |")
    return lines


def _surface_lines(rows, view_types, groups, methods) -> list[str]:
    """The completed *mesh* against the true mesh (rows with surface columns only)."""
    with_surface = [m for m in methods if _select(rows, method=m)
                    and any("surface_rms_mm" in r for r in _select(rows, method=m))]
    if not with_surface:
        return []
    L = ["## Completed surface: median distance to the true surface (mm)\n",
         "The model's closed canonical surface through the fitted field against the true "
         "mesh, both ways (RMS of the two directions' RMS) [95th percentile true → completed]; "
         "the clean full view is the model's floor. Points metrics above see mostly the "
         "spacing of the M dots.\n"]
    L += _group_table(rows, view_types, groups, with_surface,
                      lambda sel: f"{_num(_median(sel, 'surface_rms_mm'))} "
                      f"[{_num(_median(sel, 'surface_t2c_p95_mm'))}]")
    L.append("")
    return L


def summary_markdown(
    rows: Sequence[Mapping[str, Any]], params: EvalParams, info: Mapping[str, Any]
) -> str:
    """The Markdown report: headline, goals, per-sweep tables, grasps, timing."""
    methods = [m for m in params.methods]
    mm2 = 1e6  # m² -> mm²
    view_types = [v for v in ("full", "partial") if _select(rows, view_type=v)]
    L: list[str] = []
    L.append(f"# Evaluation: model `{info.get('model')}`\n")
    L.append(
        f"Test instances ({len(info.get('instances', []))}): "
        f"{', '.join(info.get('instances', []))}. Views: "
        f"{'full + ' if params.full_view else ''}{params.partial_views} partial. "
        f"Fits: {len(rows)} ({sum(1 for r in rows if r.get('failed'))} failed). "
        f"Methods: {', '.join(methods)}. Seed {params.seed}; wall time "
        f"{info.get('seconds', 0):.0f} s on {info.get('workers')} worker(s).\n"
    )
    L.append(
        "Error = the paper's E (mean over the noiseless full ground truth of the squared "
        "distance to the nearest predicted point), shown in **mm²** (1 mm² = 1e-6 m²; "
        "√E is an RMS distance in mm). Noise level = per-coordinate standard deviation σ "
        "in metres (the paper's \"noise factor\"). Success (\"recovers the shape\") = √E ≤ "
        f"{100 * params.success_fraction:g}% of the ground truth's RMS radius. CPD: "
        f"β={params.cpd_beta:g}, λ={params.cpd_lam:g}, w={params.cpd_w:g}, in the shared "
        "normalised frame (source centroid, RMS radius), canonical shape in metres as source; "
        "`cpd+rigid`: rigid CPD with scale first.\n"
    )
    floor = info.get("floor") or {}
    vals = [v for v, _ in floor.values() if isinstance(v, float) and math.isfinite(v)]
    if floor:
        rad = float(np.mean([r for _, r in floor.values()]))
        L.append(
            (f"Sampling floor: a perfect prediction of M = {info.get('points')} points still "
             f"scores E ≈ {_num(float(np.mean(vals)) * mm2)} mm² (mean over instances: the "
             "ground truth against itself voxel-downsampled to M points). " if vals else "")
            + f"Ground-truth RMS radius: {_num(rad * 1000)} mm, so success means √E ≤ "
            f"{_num(rad * 1000 * params.success_fraction)} mm.\n"
        )

    # headline
    L.append("## Headline: mean error (mm²) [median] per condition group\n")
    groups = [("clean", "none")] + [(s, s) for s in SWEEPS if params.levels(s)]
    hdr = "| view | condition | " + " | ".join(methods)
    has_ratio = "cls" in methods and "cpd" in methods
    hdr += " | CLS/CPD (mean) |" if has_ratio else " |"
    L.append(hdr)
    L.append("|" + "---|" * (2 + len(methods) + (1 if has_ratio else 0)))
    for vt in view_types:
        for label, kind in groups:
            cells = []
            means = {}
            for m in methods:
                sel = _select(rows, view_type=vt, perturbation=kind, method=m)
                means[m] = _mean(sel, "error", mm2)
                cells.append(f"{_num(means[m])} [{_num(_median(sel, 'error', mm2))}]")
            line = f"| {vt} | {label} | " + " | ".join(cells)
            if has_ratio:
                ratio = means["cls"] / means["cpd"] if means["cpd"] > 0 else math.nan
                line += f" | {_num(ratio, 2)} |"
            else:
                line += " |"
            L.append(line)
    L.append("")

    L.append(
        "Symmetric Chamfer (mm², mean): unlike E it also charges predicted points far from "
        "the object (a handle on the wrong side, say), which E from the ground truth hardly "
        "sees when the true handle is small.\n"
    )
    L += _group_table(rows, view_types, groups, methods,
                      lambda sel: _num(_mean(sel, "chamfer", mm2)))
    L.append("")

    L += _surface_lines(rows, view_types, groups, methods)

    # all fits of a view type, and success rates
    L.append("## Over all conditions: mean error (mm²), success rate, seconds per fit\n")
    L.append("| view | method | mean error | median error | success | grasp pos. (mm) | "
             "grasp orient. (°) | final pose (mm / °) | final pose, median (mm / °) | "
             "s/fit (mean) |")
    L.append("|---|---|---|---|---|---|---|---|---|---|")
    for vt in view_types:
        for m in methods:
            sel = _select(rows, view_type=vt, method=m)
            L.append(
                f"| {vt} | {m} | {_num(_mean(sel, 'error', mm2))} | "
                f"{_num(_median(sel, 'error', mm2))} | {_num(_mean(sel, 'success'), 2)} | "
                f"{_num(_mean(sel, 'grasp_position_mm'))} | "
                f"{_num(_mean(sel, 'grasp_orientation_deg'))} | "
                f"{_num(_mean(sel, 'grasp_final_mm'))} / {_num(_mean(sel, 'grasp_final_deg'))} | "
                f"{_num(_median(sel, 'grasp_final_mm'))} / "
                f"{_num(_median(sel, 'grasp_final_deg'))} | {_num(_mean(sel, 'seconds'))} |"
            )
    L.append("")

    # goals
    if has_ratio:
        L.append("## Goals\n")
        part = _select(rows, view_type="partial")
        if part:
            c = _mean(_select(part, method="cls"), "error")
            p = _mean(_select(part, method="cpd"), "error")
            cc = _mean(_select(part, method="cls", perturbation="none"), "error")
            pc = _mean(_select(part, method="cpd", perturbation="none"), "error")
            L.append(
                f"- Partial views, all conditions: CLS/CPD mean error = {_num(c / p, 2)} "
                f"(goal ≤ 0.5: {'met' if c <= 0.5 * p else 'not met'}); clean partial views "
                f"only: {_num(cc / pc, 2)}."
            )
        full_clean = _select(rows, view_type="full", perturbation="none")
        if full_clean:
            c = _mean(_select(full_clean, method="cls"), "error")
            p = _mean(_select(full_clean, method="cpd"), "error")
            L.append(
                f"- Clean full views (the paper: CPD wins): CLS {_num(c * mm2)} mm² vs CPD "
                f"{_num(p * mm2)} mm² (CLS/CPD = {_num(c / p, 2)})."
            )
        for kind in ("rotation", "yaw"):
            if not _select(rows, perturbation=kind):
                continue
            L.append(
                f"- {kind.capitalize()} misalignment per angle: success rate (√E ≤ "
                f"{100 * params.success_fraction:g}% of the RMS radius) ‖ rate of fits that "
                "keep their quality (E ≤ 2 × the same method's E on the same view unrotated):"
            )
            L.append("")
            L.append("| view | angle | " + " | ".join(methods) + " |")
            L.append("|" + "---|" * (2 + len(methods)))
            for vt in view_types:
                for lv in params.levels(kind):
                    cells = []
                    for m in methods:
                        sel = _select(rows, view_type=vt, method=m, perturbation=kind,
                                      level=float(lv))
                        cells.append(f"{_num(_mean(sel, 'success'), 2)} ‖ "
                                     f"{_num(_kept_rate(rows, sel), 2)}")
                    L.append(f"| {vt} | {_level_label(kind, lv)} | " + " | ".join(cells) + " |")
            L.append("")
        L.append("")

    # per sweep
    L.append("## Mean error (mm²) per sweep level\n")
    for s in SWEEPS:
        levels = params.levels(s)
        if not levels:
            continue
        L.append(f"### {s}\n")
        cols = [(vt, m) for vt in view_types for m in methods]
        L.append("| level | " + " | ".join(f"{vt}: {m}" for vt, m in cols) + " |")
        L.append("|" + "---|" * (1 + len(cols)))
        for kind, lv in [("none", 0.0)] + [(s, float(v)) for v in levels]:
            cells = [
                _num(_mean(_select(rows, view_type=vt, method=m, perturbation=kind, level=lv),
                           "error", mm2))
                for vt, m in cols
            ]
            L.append(f"| {_level_label(kind, lv)} | " + " | ".join(cells) + " |")
        L.append("")

    # grasps per condition group
    if any(r.get("grasp_position_mm") is not None for r in rows):
        L.append(
            "## Grasp transfer errors per condition group\n\nMean position error (mm) / "
            "orientation error (°), over all poses of every grasp (approach and pre-grasp "
            "poses included) and, after the bar, over the final grasp pose of each grasp only. "
            "CLS: `warp_poses` with the fit's latent and transform; CPD: its displacement "
            "field (`NonrigidResult.warp`), frames through the field's Jacobian (central "
            "differences) and the nearest rotation, after the rigid step for `cpd+rigid`.\n"
        )
        L += _group_table(
            rows, view_types, groups, methods,
            lambda sel: (f"{_num(_mean(sel, 'grasp_position_mm'))} / "
                         f"{_num(_mean(sel, 'grasp_orientation_deg'))} ‖ "
                         f"{_num(_mean(sel, 'grasp_final_mm'))} / "
                         f"{_num(_mean(sel, 'grasp_final_deg'))}"))
        L.append("")
        ref = info.get("grasp_reference") or {}
        if ref:
            L.append(
                "Reference without shape adaptation (the model's canonical grasps placed at "
                "the true pose, against each instance's ground truth), all poses ‖ final "
                "pose:\n"
            )
            L.append("| instance | position (mm) | orientation (°) | final position (mm) | "
                     "final orientation (°) |")
            L.append("|---|---|---|---|---|")
            for name, (a, b, c, d) in ref.items():
                L.append(f"| {name} | {_num(a)} | {_num(b)} | {_num(c)} | {_num(d)} |")
            vals = np.array(list(ref.values()))
            L.append("| mean | " + " | ".join(_num(float(v)) for v in vals.mean(0)) + " |")
            L.append("")

    failed = [r for r in rows if r.get("failed")]
    if failed:
        L.append("## Failed fits\n")
        for r in failed[:20]:
            L.append(f"- {r['instance']} {r['view']} {r['perturbation']} {r['level']:g} "
                     f"{r['method']}: {r['failed']}")
        L.append("")
    return "\n".join(L)


# --------------------------------------------------------------------------------------------
# the figures


_SWEEP_AXIS = {
    "noise": ("noise σ (mm)", lambda v: 1000 * v, 0.0),
    "translation": ("translation (mm)", lambda v: 1000 * v, 0.0),
    "rotation": ("rotation angle (°)", math.degrees, 0.0),
    "occlusion": ("fraction of the view kept (%)", lambda v: 100 * v, 1.0),
    "yaw": ("rotation about the up axis (°)", math.degrees, 0.0),
}


def _plain_log_labels(ax) -> None:
    """Log y axis labelled 20, 50, 100 (not 2×10¹); minor labels only on short ranges."""
    from matplotlib.ticker import FuncFormatter, NullFormatter

    fmt = FuncFormatter(lambda v, _pos: f"{v:g}")
    ax.yaxis.set_major_formatter(fmt)
    lo, hi = ax.get_ylim()
    short = lo > 0 and hi / lo < 30
    ax.yaxis.set_minor_formatter(fmt if short else NullFormatter())


def sweep_figure(rows, params: EvalParams, sweeps: Sequence[str], title: str) -> bytes:
    """A grid: rows = full / partial views, columns = ``sweeps``; mean error vs level."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    view_types = [v for v in ("full", "partial") if _select(rows, view_type=v)]
    fig, axes = plt.subplots(
        len(view_types), len(sweeps), figsize=(4.2 * len(sweeps), 3.4 * len(view_types)),
        squeeze=False,
    )
    for r, vt in enumerate(view_types):
        for c, s in enumerate(sweeps):
            ax = axes[r][c]
            label, conv, clean_level = _SWEEP_AXIS[s]
            levels = [("none", 0.0, clean_level)] + [(s, float(v), float(v))
                                                      for v in params.levels(s)]
            levels.sort(key=lambda t: conv(t[2]))
            for m in params.methods:
                xs, ys = [], []
                for kind, lv, xv in levels:
                    e = _mean(_select(rows, view_type=vt, method=m, perturbation=kind, level=lv),
                              "error", 1e6)
                    if math.isfinite(e) and e > 0:
                        xs.append(conv(xv))
                        ys.append(e)
                if xs:
                    ax.plot(xs, ys, label=m, markersize=4, **STYLE[m])
            ax.set_yscale("log")
            _plain_log_labels(ax)
            ax.set_xlabel(label)
            ax.set_ylabel("mean error E (mm²)")
            ax.set_title(f"{'full' if vt == 'full' else 'partial'} views: {s}")
            ax.grid(True, which="both", alpha=0.3)
            if s == "occlusion":
                ax.invert_xaxis()
            if r == 0 and c == 0:
                ax.legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()

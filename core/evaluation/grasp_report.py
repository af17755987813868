"""The write-up of the grasp trials (``core.evaluation.grasp_trials``): CSV, ``summary.md``, a
figure.

``trials.csv`` holds one row per trial with :data:`CSV_COLUMNS` (outcomes only, so the same
seed gives the same file byte for byte); ``timings.csv`` the same keys with the seconds
(:data:`TIMING_COLUMNS`). The summary reports success rates per method on partial views,
per condition and per view, the failure causes, the failed CLS cases, the goals of the grasp trials
and the simulation time per trial. Rows of several models (a mug and a drill run) can be
written up together.
"""

from __future__ import annotations

import csv
import io
import math
from collections import Counter
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

KEYS = ("model", "instance", "view", "perturbation", "level", "method", "grasp")
CSV_COLUMNS = KEYS + ("success", "cause", "detail", "lifted", "grip_opening", "position_mm",
                      "orientation_deg", "travel_opening_mm", "truth_width_mm", "fit_quality",
                      "ambiguous", "stands", "handle_in_view")
TIMING_COLUMNS = KEYS + ("sim_seconds", "fit_seconds")
CAUSE_ORDER = ("success", "collision", "empty_closure", "slip", "fit_failed", "error")
STYLE = {"cls": "#1f77b4", "cls-prior": "#aec7e8", "truth": "#2ca02c", "rigid": "#9467bd",
         "cpd": "#d62728", "cls-full": "#17becf", "cls-look-again": "#ff7f0e",
         "cls-refined": "#08306b", "rigid-refined": "#54278f"}
LABEL = {"cls": "CLS (partial)", "cls-prior": "CLS (partial, orientation prior)",
         "truth": "ground truth", "rigid": "rigid pose only", "cpd": "CPD",
         "cls-full": "CLS (full view)", "cls-look-again": "CLS (partial, + proposed view)",
         "cls-refined": "CLS, refined on the completed mesh",
         "rigid-refined": "rigid pose, refined on the canonical mesh"}
CLS_METHODS = ("cls", "cls-prior", "cls-refined")  # the product on partial views: the goals
_SETTING = {"cls": "", "cls-prior": " (orientation prior)", "cls-refined": " (refined)"}
_FLOATS = ("level", "lifted", "grip_opening", "position_mm", "orientation_deg", "fit_quality",
           "travel_opening_mm", "truth_width_mm", "sim_seconds", "fit_seconds")
HIDDEN_MM = 20.0  # a failed grasp this far off on a view CLS flags ambiguous: pose not seen
_INTS = ("success", "ambiguous", "stands", "handle_in_view")


def _fmt(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return "" if math.isnan(v) else repr(v)
    return str(v)


def rows_to_csv(rows: Sequence[Mapping[str, Any]], columns: Sequence[str] = CSV_COLUMNS) -> str:
    """CSV text of ``rows`` (floats as ``repr``, missing cells empty)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for r in rows:
        w.writerow([_fmt(r.get(c)) for c in columns])
    return buf.getvalue()


def rows_from_csv(text: str) -> list[dict[str, Any]]:
    """Rows of a ``trials.csv`` (or ``timings.csv``) with numbers parsed, empty cells left out."""
    out = []
    for r in csv.DictReader(io.StringIO(text)):
        row: dict[str, Any] = {}
        for k, v in r.items():
            if v == "":
                continue
            row[k] = float(v) if k in _FLOATS else int(v) if k in _INTS else v
        out.append(row)
    return out


def condition_label(kind: str, level: float) -> str:
    """``"clean"``, ``"noise 4 mm"``, ``"translation 3 cm"``, ``"rotation 22.5°"``, ..."""
    if kind == "none":
        return "clean"
    if kind == "noise":
        return f"noise {level * 1000:g} mm"
    if kind == "translation":
        return f"translation {level * 100:g} cm"
    if kind in ("rotation", "yaw"):
        return f"{kind} {math.degrees(level):.3g}°"
    return f"{kind} {level:g}"


def _rate(rows: Sequence[Mapping[str, Any]]) -> float:
    return float(np.mean([r.get("success", 0) for r in rows])) if rows else float("nan")


def _cell(rows: Sequence[Mapping[str, Any]]) -> str:
    if not rows:
        return "–"
    return f"{_rate(rows):.2f} ({sum(int(r.get('success', 0)) for r in rows)}/{len(rows)})"


def _ordered(values) -> list:
    seen: list = []
    for v in values:
        if v not in seen:
            seen.append(v)
    return seen


def _groups(rows):
    """``(model, grasp)`` pairs in the rows' order."""
    return _ordered((r["model"], r["grasp"]) for r in rows)


def _table(header: Sequence[str], body: Sequence[Sequence[Any]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    return lines + ["| " + " | ".join(str(c) for c in row) + " |" for row in body]


def headline(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """Markdown lines: success rate per (model, grasp) and method over every case."""
    methods = _ordered(r["method"] for r in rows)
    body = []
    for model, grasp in _groups(rows):
        sel = [r for r in rows if r["model"] == model and r["grasp"] == grasp]
        body.append([model, grasp, *(_cell([r for r in sel if r["method"] == m])
                                     for m in methods)])
    return _table(["model", "grasp", *(LABEL.get(m, m) for m in methods)], body)


def goals(rows: Sequence[Mapping[str, Any]],
          timings: Sequence[Mapping[str, Any]] = ()) -> list[tuple[str, str, bool | None]]:
    """The grasp trials' goals measured on ``rows``: ``(goal, measured, met)``. Objects that
    do not stand on the table by themselves (``stands`` = 0: they fall over before any hand
    comes near, so no grasp is tested) are left out and named."""
    out: list[tuple[str, str, bool | None]] = []
    fallen = _ordered(r["instance"] for r in rows if r.get("stands") == 0)
    if fallen:
        out.append(("left out: objects that fall over by themselves", ", ".join(fallen), None))
        rows = [r for r in rows if r.get("stands") != 0]

    def sel(**kw):
        return [r for r in rows if all(r.get(k) == v for k, v in kw.items())]

    present = [m for m in CLS_METHODS if sel(method=m)]
    for model, grasp in _groups(rows):
        if grasp != "handle":
            continue
        for m in present:
            cls = _rate(sel(model=model, grasp=grasp, method=m))
            if math.isnan(cls):
                continue
            out.append((f"{model} handle: CLS success on partial views ≥ 0.9{_SETTING[m]}",
                        f"{cls:.2f}", cls >= 0.9))
            seen = [r for r in sel(model=model, grasp=grasp, method=m)
                    if r.get("ambiguous") == 0]
            if seen:  # where the view fixes the pose (CLS's own flag): what is left
                out.append((f"{model} handle, views CLS does not flag ambiguous{_SETTING[m]} "
                            "(not a goal)", f"{_rate(seen):.2f} ({len(seen)} trials)", None))
    for model in _ordered(r["model"] for r in rows):
        # refined grasps where the view shows the handle: every grasp >= 0.9, and against
        # the rigid pose refined the same way
        for grasp in _ordered(r["grasp"] for r in sel(model=model, method="cls-refined")):
            seen = sel(model=model, grasp=grasp, method="cls-refined", handle_in_view=1)
            if seen:
                out.append((f"{model} {grasp}: CLS refined, views that show the handle, ≥ 0.9",
                            f"{_rate(seen):.2f} ({len(seen)} trials)", _rate(seen) >= 0.9))
            rigid = sel(model=model, grasp=grasp, method="rigid-refined", handle_in_view=1)
            if seen and rigid:
                d = _rate(seen) - _rate(rigid)
                out.append((f"{model} {grasp}: CLS refined − rigid refined, views that show "
                            "the handle (not a goal)",
                            f"{_rate(seen):.2f} − {_rate(rigid):.2f} = {d:+.2f}", None))
    for model in _ordered(r["model"] for r in rows):
        # the gap on the (instance, grasp) pairs that have a ground truth
        pairs = {(r["instance"], r["grasp"]) for r in sel(model=model, method="truth")}
        t = sel(model=model, method="truth")
        for m in present:
            cls, cpd = _rate(sel(model=model, method=m)), _rate(sel(model=model, method="cpd"))
            if not (math.isnan(cls) or math.isnan(cpd)):
                out.append((f"{model}: CLS ≥ CPD + 0.3 (all grasps){_SETTING[m]}",
                            f"{cls:.2f} vs {cpd:.2f} (+{cls - cpd:.2f})", cls >= cpd + 0.3))
            c = [r for r in sel(model=model, method=m) if (r["instance"], r["grasp"]) in pairs]
            if c and t:
                gap = _rate(t) - _rate(c)
                out.append((f"{model}: ground truth − CLS ≤ 0.05{_SETTING[m]}",
                            f"{_rate(t):.2f} − {_rate(c):.2f} = {gap:.2f}", gap <= 0.05))
    sims = [r["sim_seconds"] for r in timings if r.get("sim_seconds") is not None]
    if sims:
        out.append(("one trial ≤ 2 s of simulation on one core",
                    f"mean {np.mean(sims):.2f} s, max {np.max(sims):.2f} s", max(sims) <= 2.0))
    return out


def summary_markdown(rows: Sequence[Mapping[str, Any]], info: Mapping[str, Any],
                     timings: Sequence[Mapping[str, Any]] = ()) -> str:
    """``summary.md`` of the trial rows (``info``: ``core.evaluation.grasp_trials.run_info``)."""
    methods = _ordered(r["method"] for r in rows)
    conds = _ordered((r["perturbation"], float(r["level"])) for r in rows)
    trial = info.get("trial", {})
    lines = [
        f"# Grasp trials: {', '.join(info.get('models', []))}", "",
        f"Instances ({len(info.get('instances', {}))}): "
        + "; ".join(f"`{k}` ({v})" for k, v in info.get("instances", {}).items()) + ". "
        f"Single partial views: {info.get('partial_views')} per instance; conditions: "
        + ", ".join(condition_label(k, v) for k, v in conds) + f". Seed {info.get('seed')}; "
        f"{len(rows)} trials in {info.get('seconds', 0):.0f} s on {info.get('workers')} "
        "worker(s).", "",
        "Each method predicts the model's grasps from the same observation; every grasp runs "
        "in MuJoCo on the **true** mesh (core.grasping.physics: approach → pre-grasp → grasp → "
        "close "
        f"at {trial.get('grip_force', '?')} N → lift {trial.get('lift_height', '?')} m → "
        + ("shake → " if trial.get("shake") else "") + f"hold {trial.get('hold_time', '?')} s;"
        f" friction {trial.get('friction', '?')}, density {trial.get('density', '?')} kg/m³). "
        "Success: lifted ≥ 10 cm and touching both fingers at the end. Ground-truth grasps do "
        "not depend on the view (one trial per instance and grasp, counted in every case).",
        "",
    ]
    fallen = _ordered(r["instance"] for r in rows if r.get("stands") == 0)
    if fallen:
        lines += [f"**Objects that do not stand** (tilt > 10° left alone on the table, uniform "
                  f"density): {', '.join(fallen)}. They fall over before the hand arrives, so "
                  "every method 'collides' there (the hand-pushed check sees the object move); "
                  "the tables count them, the goals leave them out.", ""]
    lines += [

        "## Success rate per method (all partial views and conditions)", "",
        *headline(rows), "",
        "## Per condition", "",
    ]
    for model, grasp in _groups(rows):
        sel = [r for r in rows if r["model"] == model and r["grasp"] == grasp]
        body = [[condition_label(k, v), *(_cell([r for r in sel if r["method"] == m
                                                 and r["perturbation"] == k
                                                 and float(r["level"]) == v]) for m in methods)]
                for k, v in conds]
        lines += [f"**{model} / {grasp}**", "",
                  *_table(["condition", *(LABEL.get(m, m) for m in methods)], body), ""]
    lines += ["## CLS per view (all conditions)", "",
              "Which side the camera sees decides what a partial view tells about the shape "
              "(a mug seen from the side away from its handle shows no handle).", ""]
    views = _ordered(r["view"] for r in rows)
    body = []
    for model, grasp in _groups(rows):
        for m in (m for m in CLS_METHODS if m in methods):
            sel = [r for r in rows if r["model"] == model and r["grasp"] == grasp
                   and r["method"] == m]
            body.append([model, grasp, LABEL[m],
                         *(_cell([r for r in sel if r["view"] == v]) for v in views)])
    lines += [*_table(["model", "grasp", "method", *views], body), ""]
    lines += ["## Failure causes", ""]
    body = []
    for m in methods:
        c = Counter(r.get("cause", "") for r in rows if r["method"] == m)
        body.append([LABEL.get(m, m), *(c.get(k, 0) for k in CAUSE_ORDER)])
    lines += [*_table(["method", *CAUSE_ORDER], body), ""]
    clearance = 1000.0 * float(trial.get("clearance", 0.0))
    for m in (m for m in CLS_METHODS if m in methods):
        lines += _failures(m, [r for r in rows if r["method"] == m and not r.get("success")],
                           clearance)
    lines += ["## Goals", ""]
    lines += [*_table(["goal", "measured", "met"],
                      [[g, v, "–" if ok is None else ("yes" if ok else "**no**")]
                       for g, v, ok in goals(rows, timings)]), ""]
    if timings:
        sims = [r["sim_seconds"] for r in timings if r.get("sim_seconds") is not None]
        fits = {m: [r["fit_seconds"] for r in timings if r["method"] == m
                    and r.get("fit_seconds") is not None] for m in methods}
        lines += ["## Time", "",
                  f"Simulation per trial (wall clock, one core): mean {np.mean(sims):.2f} s, "
                  f"median {np.median(sims):.2f} s, max {np.max(sims):.2f} s over {len(sims)} "
                  "trials (collision hulls cached by mesh hash, not counted). Fit per view "
                  "(mean s): " + ", ".join(f"{m} {np.mean(v):.2f}" for m, v in fits.items() if v)
                  + ".", ""]
    return "\n".join(lines)


def _failures(method: str, failed: Sequence[Mapping[str, Any]], clearance: float) -> list[str]:
    """Markdown lines: the failed trials of a CLS ``method``, by reason and case by case."""
    if not failed:
        return []
    name = LABEL[method]
    reasons = Counter(failure_reason(r, clearance) for r in failed)
    lines = [f"{name} failures by reason: " + ", ".join(f"{k}: {v}" for k, v in
                                                       reasons.most_common()) + ". *"
             + REASONS["pose not in view"] + "*; *" + REASONS["jaw too narrow"] + "*.", ""]
    lines += [f"{name} failures ({len(failed)}; grasp-pose error against the ground truth in "
              "the instance's frame, jaw symmetry folded; `ambiguous`: CLS's own flag that "
              "the view does not fix the pose):", ""]
    body = [[r["model"], r["instance"], r["view"],
             condition_label(r["perturbation"], float(r["level"])), r["grasp"],
             r.get("cause", ""), _num(r.get("position_mm")), _num(r.get("orientation_deg")),
             f"{_num(r.get('travel_opening_mm'))} / {_num(r.get('truth_width_mm'))}",
             "yes" if r.get("ambiguous") else "no", _num(r.get("fit_quality"), 2),
             failure_reason(r, clearance), r.get("detail", "")] for r in failed[:40]]
    lines += [*_table(["model", "instance", "view", "condition", "grasp", "cause", "mm", "°",
                       "jaw / width (mm)", "ambiguous", "fit quality", "reason", "detail"],
                      body), ""]
    if len(failed) > 40:
        lines += [f"… and {len(failed) - 40} more in trials.csv.", ""]
    return lines


REASONS = {
    "pose not in view": f"pose not in view: CLS flagged the view ambiguous and the grasp is "
    f"> {HIDDEN_MM:g} mm off (e.g. a mug seen from the side away from its handle)",
    "jaw too narrow": "jaw too narrow: the warped opening the hand travels with, plus the "
    "trial's clearance, is narrower than the ground-truth grasp's opening (the part's width)",
}


def failure_reason(row: Mapping[str, Any], clearance_mm: float) -> str:
    """Why a failed trial of a fitted method failed, as far as the row tells: ``"pose not
    in view"``, ``"jaw too narrow"`` or its cause."""
    if row.get("cause") in ("fit_failed", "error"):
        return str(row["cause"])
    if row.get("ambiguous") and (row.get("position_mm") or 0.0) > HIDDEN_MM:
        return "pose not in view"
    travel, width = row.get("travel_opening_mm"), row.get("truth_width_mm")
    if travel is not None and width is not None and travel + clearance_mm < width:
        return "jaw too narrow"
    return str(row.get("cause", "unknown"))


def _num(v: Any, digits: int = 1) -> str:
    return "–" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


def success_figure(rows: Sequence[Mapping[str, Any]]) -> bytes:
    """PNG: success rate per method (bars) and condition (groups), one panel per
    ``(model, grasp)``; objects that do not stand by themselves are left out (as in the
    goals) and named in the panel's title."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fallen = {r["model"]: [] for r in rows}
    for r in rows:
        if r.get("stands") == 0 and r["instance"] not in fallen[r["model"]]:
            fallen[r["model"]].append(r["instance"])
    rows = [r for r in rows if r.get("stands") != 0]
    groups = _groups(rows)
    methods = _ordered(r["method"] for r in rows)
    conds = _ordered((r["perturbation"], float(r["level"])) for r in rows)
    fig, axes = plt.subplots(1, len(groups), figsize=(4.2 * len(groups) + 0.8, 3.6),
                             squeeze=False, sharey=True)
    width = 0.8 / max(1, len(methods))
    for ax, (model, grasp) in zip(axes[0], groups, strict=True):
        sel = [r for r in rows if r["model"] == model and r["grasp"] == grasp]
        for j, m in enumerate(methods):
            ys = [_rate([r for r in sel if r["method"] == m and r["perturbation"] == k
                         and float(r["level"]) == v]) for k, v in conds]
            xs = np.arange(len(conds)) + (j - (len(methods) - 1) / 2) * width
            ax.bar(xs, np.nan_to_num(ys), width, color=STYLE.get(m), label=LABEL.get(m, m))
        ax.set_xticks(np.arange(len(conds)))
        ax.set_xticklabels([condition_label(k, v) for k, v in conds], rotation=30, ha="right",
                           fontsize=8)
        left = f"\n(left out, fall over: {', '.join(fallen[model])})" if fallen[model] else ""
        ax.set_title(f"{model} / {grasp}{left}", fontsize=10)
        ax.set_ylim(0, 1.05)
        ax.axhline(0.9, color="0.5", lw=0.8, ls="--")
    axes[0][0].set_ylabel("success rate (partial views)")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, fontsize=8, loc="lower center", ncol=len(methods),
               frameon=False)
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()


def write_report(rows: Sequence[Mapping[str, Any]], info: Mapping[str, Any], out: Path,
                 timings: Sequence[Mapping[str, Any]] | None = None) -> tuple[Path, Path]:
    """``summary.md`` and ``success.png`` into ``out`` (``timings``: the rows, default)."""
    from shapespace.core.data.io import atomic_write_bytes, atomic_write_text

    t = rows if timings is None else timings
    out = Path(out)
    s = atomic_write_text(out / "summary.md", summary_markdown(rows, info, t))
    f = atomic_write_bytes(out / "success.png", success_figure(rows))
    return Path(s), Path(f)

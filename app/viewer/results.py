"""The completion result in plain words: a verdict badge, a card with units, the alternative
hypotheses of an ambiguous view. Pure functions of the service's ``complete`` dict.

Verdict thresholds (``verdict``) on ``fit_quality`` (the fraction of observed points within
the engine's quality distance of the completed shape):

- **good**: ≥ 0.90 and the pose is not ambiguous. On the shipped models' held-out views a
  correct fit explains nearly all points (the evaluation's typical values are 0.95–1.0);
  0.9 leaves room for sensor noise and clutter at the cloud's edge.
- **wrong-looking**: < 0.80. That is the engine's own ``InferenceParams.retry_quality``:
  below it the engine treats its upright fit as failed and retries with tilted starts; a
  result still below it after the retry has not explained a fifth of what was seen.
- **doubtful**: in between, or whenever the engine flags the pose as ambiguous (another pose
  > 30° away explains the view almost as well: the grasps may be on the wrong side).

A fit the engine judges ``suspect`` (``core.fit.confidence.assess``) is never shown as good; its
``reasons`` are listed on the card.
"""

from __future__ import annotations

import html
import math
import re
from dataclasses import dataclass
from typing import Any

import numpy as np

GOOD_QUALITY = 0.90
WRONG_QUALITY = 0.80  # = core.fit.params.InferenceParams.retry_quality

BADGE_COLORS = {"good": "#1e8c3a", "doubtful": "#c98a00", "wrong-looking": "#c0282d"}


@dataclass(frozen=True)
class Verdict:
    """``label`` (good / doubtful / wrong-looking) and the reason in words."""

    label: str
    reason: str


@dataclass(frozen=True)
class Hypothesis:
    """One pose-and-shape explanation of the view: ``latent (q,)``, ``rotation`` wxyz,
    ``translation (3,)``, ``scale``, and what the engine said of it."""

    label: str
    latent: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    scale: float
    energy: float | None = None
    fit_quality: float | None = None
    energy_gap: float | None = None  # per point, above the best fit's


def verdict(fit_quality: float, ambiguous: bool) -> Verdict:
    """The badge of a fit (thresholds: see the module docstring)."""
    q = float(fit_quality)
    pct = f"{100 * q:.0f}% of the observed points lie on the completed shape"
    if not math.isfinite(q) or q < WRONG_QUALITY:
        return Verdict("wrong-looking", f"only {pct}")
    if ambiguous:
        return Verdict("doubtful", f"{pct}, but another pose explains the view almost as well")
    if q < GOOD_QUALITY:
        return Verdict("doubtful", pct)
    return Verdict("good", pct)


def points_used(out: dict[str, Any]) -> tuple[int, int]:
    """``(used, observed)``: how many observed points the fit used, and how many came in.

    TODO(Service.complete): return ``"points_used"``; until then the engine's downsampling
    note is read ("downsampled N observed points to n (...)"), else all points were used.
    """
    observed = int(out.get("observed_points", 0))
    if "points_used" in out:
        return int(out["points_used"]), observed
    for note in out.get("notes", ()):
        m = re.search(r"downsampled (\d+) observed points to (\d+)", str(note))
        if m:
            return int(m.group(2)), int(m.group(1))
    return observed, observed


def hypotheses(out: dict[str, Any]) -> list[Hypothesis]:
    """The result itself first, then its alternatives: ``out["alternatives"]`` (what
    ``Service.complete`` returns for an ambiguous view) or ``out["hypotheses"]``, a list of
    dicts with ``latent``, ``rotation``, ``translation``, ``scale``; optional ``energy`` or
    ``energy_gap``, ``fit_quality``, ``label`` or ``start``. Malformed ones are skipped;
    none: one entry."""
    first = Hypothesis(
        "best fit", np.asarray(out["latent"], float), np.asarray(out["rotation"], float),
        np.asarray(out["translation"], float), float(out["scale"]),
        _num(out.get("energy")), _num(out.get("fit_quality")),
    )
    found = [first]
    for i, h in enumerate(out.get("alternatives") or out.get("hypotheses") or (), start=2):
        try:
            latent = np.asarray(h["latent"], float)
            rotation = np.asarray(h["rotation"], float)
            translation = np.asarray(h["translation"], float)
            scale = float(h.get("scale", 1.0))
        except (KeyError, TypeError, ValueError):
            continue
        if (latent.shape != first.latent.shape or rotation.shape != (4,)
                or translation.shape != (3,) or not np.all(np.isfinite(
                    np.concatenate([latent, rotation, translation, [scale]])))):
            continue
        label = str(h.get("label") or h.get("start") or f"alternative {i - 1}")
        energy = _num(h.get("energy"))
        gap = _num(h.get("energy_gap"))
        found.append(Hypothesis(label, latent, rotation, translation, scale,
                                energy, _num(h.get("fit_quality")), gap))
    return found


def hypothesis_option(k: int, h: Hypothesis) -> str:
    """The dropdown text of hypothesis ``k`` (0 = the result)."""
    bits = [f"{k + 1}: {h.label}"]
    if h.fit_quality is not None:
        bits.append(f"{100 * h.fit_quality:.0f}% on shape")
    if h.energy is not None:
        bits.append(f"E {h.energy:.3g}")
    if h.energy_gap is not None:
        bits.append(f"energy +{h.energy_gap:.3g}")
    return " · ".join(bits)


def _num(v: Any) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def result_card_html(out: dict[str, Any]) -> str:
    """The result card: badge, what was fitted in plain words with units, notes folded."""
    v = verdict(out["fit_quality"], bool(out.get("ambiguous")))
    reasons = [str(r) for r in out.get("reasons") or ()]
    if out.get("suspect") and v.label == "good":  # the engine's judgement overrides
        v = Verdict("doubtful", "the engine flags this fit as probably wrong")
    used, observed = points_used(out)
    sigma_mm = 1000.0 * math.sqrt(max(float(out["sigma2"]), 0.0))
    ms = 1000.0 * float(out["seconds"])
    color = BADGE_COLORS[v.label]
    notes = "".join(f"<li>{html.escape(str(n))}</li>" for n in out.get("notes", ()))
    rows = [
        ("Verdict", f"{html.escape(v.reason)}"),
        ("Residual spread σ", f"{sigma_mm:.1f} mm"),
        ("Time", f"{ms:.0f} ms ({int(out['iterations'])} iterations)"),
        ("Points used", f"{used} of {observed} observed"),
        ("Scale", f"{100 * float(out['scale']):.0f}% of the model"),
    ]
    if out.get("suspect"):
        rows.append(("Suspect", "; ".join(html.escape(r) for r in reasons)
                     or "the fit is probably wrong"))
    if out.get("source"):
        rows.append(("Model", f"{html.escape(str(out.get('model')))}, "
                              f"{html.escape(str(out['source']))} copy"))
    if out.get("frame"):
        rows.append(("Frame", html.escape(str(out["frame"])) + (
            " (base frame too: see the download)" if out.get("base") else "")))
    if out.get("ambiguous"):
        rows.append(("Pose", "ambiguous from this view: check the grasps, or look from "
                             "another side"))
    table = "".join(
        f'<tr><td style="color:#666;padding-right:8px;vertical-align:top">{k}</td>'
        f"<td>{val}</td></tr>" for k, val in rows
    )
    return (
        '<div style="font-size:0.85em">'
        f'<div style="margin:2px 0 4px"><b>Completed</b> '
        f'<span class="shapespace-badge" data-verdict="{v.label}" style="background:{color};'
        'color:white;border-radius:10px;padding:1px 8px;font-weight:600">'
        f"{v.label}</span></div>"
        f"<table>{table}</table>"
        f"<details><summary>details</summary><div>fit quality {float(out['fit_quality']):.3f},"
        f" energy {float(out['energy']):.4g}, start {html.escape(str(out['start']))}</div>"
        f"<ul style='margin:2px 0;padding-left:16px'>{notes}</ul></details>"
        "</div>"
    )

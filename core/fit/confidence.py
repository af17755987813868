"""Is a fit probably wrong? A calibrated flag from what the fit itself can see.

What makes a completion untrustworthy, each with a measurable symptom:

- *the pose is not determined by the view* (a mug seen from the side away from its handle):
  a clearly different pose explains the points almost as well — the energy gap to the best
  distinct alternative is small;
- *the model does not explain the points* (wrong pose basin, clutter, another category): few
  observed points lie near the completed surface — low ``fit_quality``;
- *the view shows too little of the shape* (a tall drill seen from straight above): the
  completed shape is mostly far from any observed point, so its unseen part is the prior's
  guess — low coverage (below ``COVERAGE_SUSPECT``, a third). With a depth frame and its
  support plane the unseen part is checked as well — it must not lie where the camera saw
  through, and must stand on the table — so when both checks pass low coverage alone flags
  only below ``DEPTH_COVERAGE_SUSPECT`` (a fifth) and is said in a note between the two
  (``Assessment.notes``). Chosen on the calibration pages (``bench_depth.py`` seed 1000,
  ``bench_real.py --seed 2000 --drills 8``), where a third flagged 29 right fits (top-down
  drill views the prior completes well, 27 for no other reason) and caught no wrong fit the
  other reasons missed; the lowest right fit there read 0.25 (seed 3000's coverages were
  seen too before choosing: not a clean held-out check of this rule);
- *the completion sits where the camera saw through* (a mug's handle put to the side the
  camera could see, where it saw the table behind): with a depth frame, part of the completed
  shape lies in front of the measured depth at its pixel — a free-space violation;
- *the completion does not stand where the object stands* (a drill seen from straight above,
  completed too short or too tall): with the support plane the frame was segmented on, the
  completed shape's lowest point floats above it or sinks into it;
- *the model extrapolates* (a drill fitted back to front, its chuck where the battery is): a
  latent coordinate lies further from the training instances' mean than ``LATENT_SUSPECT``
  (3.5) of its standard deviations, beyond every training instance (the shipped drill and
  mug models' training instances reach 2.6 and 2.9). Calibrated on the stereo frames of
  other objects, ``python benchmarks/bench_real.py --seed 2000 --drills 8``
  (``benchmarks/results/real_seed2000.md``): there it alone flags two back-to-front drill
  fits (178° off, 9.8 and 10.2 mm by the point metric of then: the other reasons missed
  them) and no right fit; on the same instances in other scene draws no right fit's
  coordinate exceeded 3.1 (mugs and drills), the back-to-front ones read 4.4 and 4.6. But on
  Kinect-class frames of the real YCB mug seen from above (``benchmarks/bench_depth.py``)
  right fits (RMS ~7 mm, 4° off) read 4.0–4.3: a real mug outside the procedural family is
  fitted well by an extreme shape coordinate. So a depth frame's completion says it in a
  *note* (``extrapolation``), and only ``assess(..., latent_std=...)`` makes it a reason to
  distrust the fit.

What the verdict means, with the fit's own ``ambiguous``: ``ambiguous`` (energy gap below the
fit's ``ambiguity_gap``, 0.15 per point) says the view leaves the pose open, so the fit lists the
other poses (``alternatives``) and chooses among them by free space or the orientation prior;
``suspect`` says the fit is probably wrong. An ambiguous fit is suspect when its gap is below
``GAP_SUSPECT`` (0.10) or another reason holds. Between 0.10 and 0.15 it is not: on the
calibration frames none of those fits was wrong (``scripts/readme_figures.py``, region
``verdict``, counts them from ``benchmarks/results/depth*.csv``), and flagging them would raise
the false alarms by half or more (9 → 16 % and 10 → 15 % of the right fits on the
pages of 2026-12-21) without catching a wrong one.

The thresholds are judged against the noise the frame itself shows at the object's
distance when the caller knows it (``noise``: a depth frame's support-plane residuals,
scaled to the object's depth): an observed point counts as explained within
``NOISE_SIGMAS`` × that noise when that is wider than the fixed distance, and the contact
and free-space tolerances widen by the same multiple. So a fit on a noisy stereo frame at
0.9 m is not flagged for noise the camera made, while the fixed thresholds still hold on
clean frames. The thresholds were chosen on rendered depth frames of held-out instances
(objects of
seed 1000: ``python benchmarks/bench_depth.py``) so that wrong fits (rotation > 15° or RMS >
10 mm, by the point metric of then) are flagged while right ones mostly are not, and checked
on frames of other objects (``--seed 3000``); both pages, rerun since with the completed
surface's RMS as the measure, are ``benchmarks/results/depth*.md``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

# calibrated on benchmarks/bench_depth.py (see the module docstring and depth.md)
GAP_SUSPECT = 0.10  # energy per point; the fit's own ``ambiguity_gap`` (0.15) warns earlier
QUALITY_SUSPECT = 0.7
COVERAGE_SUSPECT = 0.33
# with a depth frame and its support plane the unseen part is checked too (free space, contact),
# so a low coverage alone flags only below this (calibration: module docstring)
DEPTH_COVERAGE_SUSPECT = 0.2
COVERAGE_DISTANCE = 0.1  # of the model's RMS radius (as the fit quality's distance)
FREE_SPACE_SUSPECT = 0.15  # fraction of the completed points (calibrated: see the module docstring)
CONTACT_SUSPECT = 0.015  # metres between the completed shape's lowest point and the support
NOISE_SIGMAS = 3.0  # an observed point within this many noise σ of the shape is explained
LATENT_SUSPECT = 3.5  # latent standard deviations (a coordinate): beyond the training span


@dataclass(frozen=True)
class Assessment:
    """``suspect``: the fit is probably wrong; ``reasons`` say why in plain words;
    ``coverage`` the fraction of the completed shape near an observed point;
    ``free_space`` the fraction in front of a depth frame's measurement (``None`` without
    a frame); ``contact`` the height (metres) of the completed shape's lowest point above
    the support plane (``None`` without one; < 0: it sinks into it); ``notes`` what was
    seen but does not make the fit suspect (a low coverage the frame's checks vouch for)."""

    suspect: bool
    reasons: tuple[str, ...]
    coverage: float
    free_space: float | None = None
    contact: float | None = None
    notes: tuple[str, ...] = ()


def coverage(completed: np.ndarray, observed: np.ndarray, distance: float) -> float:
    """Fraction of ``completed (M, 3)`` within ``distance`` of some ``observed (N, 3)``."""
    # built once per verdict and queried once: the unbalanced, uncompacted tree builds in
    # about half the time and answers the same exact distances
    tree = cKDTree(np.asarray(observed, dtype=float), balanced_tree=False, compact_nodes=False)
    d, _ = tree.query(np.asarray(completed, dtype=float), distance_upper_bound=distance)
    return float(np.isfinite(d).mean())


def explained(completed: np.ndarray, observed: np.ndarray, distance: float,
              max_points: int = 2000) -> float:
    """Fraction of ``observed (N, 3)`` (an evenly strided subset of at most ``max_points``)
    within ``distance`` of ``completed (M, 3)``."""
    obs = np.asarray(observed, dtype=float)
    obs = obs[:: max(1, len(obs) // max_points)]
    d, _ = cKDTree(np.asarray(completed, dtype=float)).query(obs, distance_upper_bound=distance)
    return float(np.isfinite(d).mean())


def assess(result, observed: np.ndarray, model_scale: float,
           gap: float = GAP_SUSPECT, quality: float = QUALITY_SUSPECT,
           min_coverage: float | None = None, *, free_space: float | None = None,
           max_free_space: float = FREE_SPACE_SUSPECT, plane=None,
           max_contact: float = CONTACT_SUSPECT, noise: float | None = None,
           extra_reasons: tuple[str, ...] = (), latent_std: np.ndarray | None = None,
           max_latent: float = LATENT_SUSPECT) -> Assessment:
    """Judge an :class:`~shapespace.core.fit.inference.InferenceResult` fitted to ``observed``.

    ``model_scale`` is the model's RMS radius in metres (``model.scale``); distances are
    scaled by the fitted ``result.scale`` too. With the ``depth`` frame ``(H, W)`` and its
    ``intrinsics`` that ``observed`` came from (the result in the camera frame), the
    free-space check runs too; with the support ``plane`` it stood on
    (``core.perception.segmentation.Plane``, same frame), the contact check. ``noise``: the
    depth noise σ (metres) at the object, as the frame shows it (module docstring); the
    ``free_space`` fraction should have been measured with the same widened margin.
    ``extra_reasons``: what the caller saw that makes the fit suspect (a segment cut by its
    box; a resting pose kept for standing that explains the view clearly worse than
    another: ``core.perception.depth``), reported first. ``latent_std (q,)``: the model's
    latent standard deviations (``model.latent_std``); with it a ``result.latent``
    coordinate beyond ``max_latent`` of them is flagged (the model extrapolates: module
    docstring). ``min_coverage``: default ``COVERAGE_SUSPECT``, or
    ``DEPTH_COVERAGE_SUSPECT`` when ``free_space`` and ``plane`` were both given and both
    checks passed (they vouch for the unseen part); a coverage between the two is then said
    in ``notes``.
    """
    reasons = list(extra_reasons)
    sigma = 0.0 if noise is None or not np.isfinite(noise) else max(float(noise), 0.0)
    if result.energy_gap is not None and result.energy_gap < gap:
        reasons.append(f"another pose explains the view almost as well (energy gap "
                       f"{result.energy_gap:.3f} < {gap:g}): the view may hide what fixes "
                       "the orientation")
    fit_quality = float(result.fit_quality)
    near = 0.1 * model_scale  # the fit's own quality distance (InferenceParams default)
    if fit_quality < quality and NOISE_SIGMAS * sigma > near:
        fit_quality = max(fit_quality, explained(result.completed, observed,
                                                 NOISE_SIGMAS * sigma))
    if fit_quality < quality:
        within = f" (within {NOISE_SIGMAS:g} x its {sigma * 1000:.1f} mm noise)" if sigma else ""
        reasons.append(f"only {fit_quality:.0%} of the observed points lie on the "
                       f"completed shape{within}")
    cov = coverage(result.completed, observed,
                   COVERAGE_DISTANCE * model_scale * float(result.scale))
    free = None if free_space is None else float(free_space)
    seen_through = free is not None and free > max_free_space
    contact = None
    if plane is not None:
        contact = float(np.min(plane.height(np.asarray(result.completed, dtype=float))))
    off_support = contact is not None and abs(contact) > max_contact + NOISE_SIGMAS * sigma
    # the unseen part is vouched for only when the frame checked it and it passed both checks
    vouched = free is not None and contact is not None and not (seen_through or off_support)
    if min_coverage is None:
        min_coverage = DEPTH_COVERAGE_SUSPECT if vouched else COVERAGE_SUSPECT
    notes = []
    if cov < min_coverage:
        reasons.append(f"the view shows only {cov:.0%} of the shape: the rest is the model's "
                       "guess")
    elif vouched and cov < COVERAGE_SUSPECT:
        notes.append(f"the view shows only {cov:.0%} of the shape: the rest is the model's "
                     "guess, and it keeps out of where the camera saw through and stands on "
                     "the support")
    if seen_through:
        reasons.append(f"{free:.0%} of the completed shape lies where the camera saw "
                       "through to something behind it")
    if off_support:
        where = "floats" if contact > 0 else "sinks"
        reasons.append(f"the completed shape {where} {abs(contact) * 1000:.0f} mm "
                       f"{'above' if contact > 0 else 'into'} the surface it stands on: "
                       "its size along the view is probably wrong")
    if latent_std is not None:
        words = extrapolation(result.latent, latent_std, max_latent)
        if words is not None:
            reasons.append(words)
    return Assessment(bool(reasons), tuple(reasons), cov, free, contact, tuple(notes))


def extrapolation(latent: np.ndarray, latent_std: np.ndarray,
                  max_latent: float = LATENT_SUSPECT) -> str | None:
    """Words for a ``latent (q,)`` with a coordinate beyond ``max_latent`` of the model's
    ``latent_std (q,)`` (the model extrapolates: module docstring); ``None`` within."""
    z = np.abs(np.asarray(latent, dtype=float) / np.asarray(latent_std, dtype=float))
    k = int(np.argmax(z)) if z.size else 0
    if not z.size or not z[k] > max_latent:
        return None
    return (f"the completed shape lies outside the shapes the model was trained on (its shape "
            f"coordinate {k + 1} is {z[k]:.1f} standard deviations from the mean, beyond "
            f"{max_latent:g}): the model is extrapolating, so the shape and perhaps the pose "
            "are guesses")

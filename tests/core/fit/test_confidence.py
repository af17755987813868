"""core.fit.confidence: coverage against a closed form, and each reason of the flag on its own."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from shapespace.core.fit.confidence import assess, coverage


def test_coverage_closed_form():
    grid = np.stack(np.meshgrid(np.arange(10.0), [0.0], [0.0]), -1).reshape(-1, 3)
    seen = grid[:3] + [0.0, 0.05, 0.0]  # 3 of 10 points have an observation 0.05 away
    assert coverage(grid, seen, 0.1) == 0.3
    assert coverage(grid, seen, 0.01) == 0.0


@dataclass(frozen=True)
class _Fit:
    completed: np.ndarray
    energy_gap: float | None
    fit_quality: float
    scale: float = 1.0


def test_each_reason_raises_the_flag():
    shape = np.random.default_rng(0).normal(size=(500, 3))
    good = _Fit(shape, 0.5, 0.95)
    assert not assess(good, shape, model_scale=1.0).suspect
    assert assess(_Fit(shape, 0.01, 0.95), shape, 1.0).reasons[0].startswith("another pose")
    assert "observed points" in assess(_Fit(shape, None, 0.3), shape, 1.0).reasons[0]
    few = assess(good, shape[:50], 1.0)  # a view of a tenth of the shape
    assert few.suspect and "shows only" in few.reasons[0]


def test_free_space_violation_closed_form():
    """A wall 1 m away fills the image; the left half of the image has no reading. Points in
    front of the wall by more than the margin violate; behind it, within the margin, outside
    the image or over a missing reading they do not."""
    from shapespace.core.perception.camera import make_intrinsics
    from shapespace.core.perception.free_space import free_space_violation

    K = make_intrinsics(500.0, 500.0, 320.0, 240.0, 640, 480)
    depth = np.full((480, 640), 1.0)
    depth[:, :320] = 0.0  # no reading
    def at(u, v, z):  # the camera-frame point seen at pixel (u, v) at depth z
        return [(u - 320.0) * z / 500.0, (v - 240.0) * z / 500.0, z]
    pts = np.array([
        at(400, 100, 0.90),  # in front of the wall: seen through
        at(500, 400, 0.50),  # in front: seen through
        at(400, 100, 1.20),  # behind the wall: occluded, fine
        at(400, 100, 0.99),  # within the 15 mm margin
        at(100, 100, 0.50),  # over a pixel without a reading: unknown
        at(900, 100, 0.50),  # outside the image
        [0.0, 0.0, -1.0],  # behind the camera
        at(600, 300, 0.70),  # seen through
    ])
    assert free_space_violation(pts, depth, K) == 3 / 8
    assert free_space_violation(pts, depth, K, margin=0.2) == 2 / 8  # 0.9 is within 0.2


def test_free_space_raises_the_flag_with_a_frame():
    from shapespace.core.perception.camera import make_intrinsics

    K = make_intrinsics(500.0, 500.0, 320.0, 240.0, 640, 480)
    rng = np.random.default_rng(1)
    shape = rng.normal(0, 0.05, (400, 3)) + [0.0, 0.0, 1.0]
    depth = np.full((480, 640), 1.5)  # the camera saw a wall well behind the shape
    from shapespace.core.perception.free_space import free_space_violation

    verdict = assess(_Fit(shape, 0.5, 0.95), shape, 1.0,
                     free_space=free_space_violation(shape, depth, K))
    assert verdict.suspect and verdict.free_space > 0.9
    assert "saw through" in verdict.reasons[-1]
    behind = np.full((480, 640), 0.5)  # a wall in front: the whole shape is occluded
    ok = assess(_Fit(shape, 0.5, 0.95), shape, 1.0,
                free_space=free_space_violation(shape, behind, K))
    assert ok.free_space == 0.0 and not ok.suspect
    assert assess(_Fit(shape, 0.5, 0.95), shape, 1.0).free_space is None


def test_free_space_forgives_a_silhouette_a_few_pixels_off():
    """A near surface (0.5 m) ends at u = 400; beyond it the wall (1 m). A point at 0.5 m seen
    2 pixels past the edge is the surface's own rim (not counted); 10 pixels past, it is."""
    from shapespace.core.perception.camera import make_intrinsics
    from shapespace.core.perception.free_space import free_space_violation

    K = make_intrinsics(500.0, 500.0, 320.0, 240.0, 640, 480)
    depth = np.full((480, 640), 1.0)
    depth[:, :401] = 0.5
    def at(u, z):
        return [(u - 320.0) * z / 500.0, 0.0, z]
    assert free_space_violation(np.array([at(402, 0.5)]), depth, K) == 0.0
    assert free_space_violation(np.array([at(410, 0.5)]), depth, K) == 1.0
    assert free_space_violation(np.array([at(402, 0.5)]), depth, K, window=0) == 1.0


def test_contact_with_the_support_plane():
    """A shape whose lowest point is 3 cm above (or 2 cm into) the table it stands on is
    flagged with the distance; one resting on it (within 15 mm) is not."""
    from shapespace.core.perception.segmentation import Plane

    table = Plane(np.array([0.0, 0.0, 1.0]), 0.0, 0.001)  # z = 0, camera side up
    rng = np.random.default_rng(2)
    shape = rng.uniform([-0.04, -0.04, 0.0], [0.04, 0.04, 0.1], (400, 3))
    resting = assess(_Fit(shape + [0, 0, 0.005], 0.5, 0.95), shape, 1.0, plane=table)
    assert not resting.suspect and resting.contact == pytest.approx(shape[:, 2].min() + 0.005)
    floating = assess(_Fit(shape + [0, 0, 0.03], 0.5, 0.95), shape, 1.0, plane=table)
    assert floating.suspect and "floats 30 mm above" in floating.reasons[-1]
    sinking = assess(_Fit(shape - [0, 0, 0.02], 0.5, 0.95), shape, 1.0, plane=table)
    assert sinking.suspect and "sinks 20 mm into" in sinking.reasons[-1]
    assert assess(_Fit(shape, 0.5, 0.95), shape, 1.0).contact is None


def test_a_depth_frame_flags_low_coverage_only_below_its_own_threshold():
    """A view of 28 % of the shape (points on the shape, so the fit explains them): flagged
    from a cloud alone, or with only one of the frame's checks, or when a check fails; with a
    depth frame's free space and support plane both checked and passed, said in a note and
    not flagged; a view of 10 % is flagged either way."""
    from shapespace.core.fit.confidence import COVERAGE_SUSPECT, DEPTH_COVERAGE_SUSPECT
    from shapespace.core.perception.segmentation import Plane

    table = Plane(np.array([0.0, 0.0, 1.0]), 0.0, 0.001)
    x = np.arange(100) * 0.01  # a row of points 1 cm apart standing on the table
    shape = np.stack([x, np.zeros_like(x), np.zeros_like(x)], axis=1)
    fit = _Fit(shape, 0.5, 0.95)
    seen = shape[:28]  # coverage 0.28 at the 0.1 distance: nearest unseen point is 1 cm off
    assert DEPTH_COVERAGE_SUSPECT < 0.28 < COVERAGE_SUSPECT
    alone = assess(fit, seen, 0.05)  # distance 0.1 × 0.05 = 5 mm
    assert alone.suspect and "shows only 28%" in alone.reasons[0] and not alone.notes
    assert assess(fit, seen, 0.05, plane=table).suspect  # no free space: still flagged
    assert assess(fit, seen, 0.05, free_space=0.0).suspect  # no plane: still flagged
    checked = assess(fit, seen, 0.05, free_space=0.0, plane=table)
    assert not checked.suspect and checked.coverage == pytest.approx(0.28)
    assert len(checked.notes) == 1 and "shows only 28%" in checked.notes[0]
    # a failed check vouches for nothing: the low coverage is a reason beside it
    seen_through = assess(fit, seen, 0.05, free_space=0.5, plane=table)
    assert "shows only 28%" in seen_through.reasons[0]
    assert "saw through" in seen_through.reasons[1]
    assert not seen_through.notes
    floating = assess(_Fit(shape + [0, 0, 0.05], 0.5, 0.95), seen + [0, 0, 0.05], 0.05,
                      free_space=0.0, plane=table)
    assert "shows only 28%" in floating.reasons[0] and "floats" in floating.reasons[1]
    # an explicit threshold is the caller's: a reason, never a note beside it
    strict = assess(fit, seen, 0.05, free_space=0.0, plane=table, min_coverage=COVERAGE_SUSPECT)
    assert strict.suspect and not strict.notes
    tenth = assess(fit, shape[:10], 0.05, free_space=0.0, plane=table)
    assert tenth.suspect and "shows only 10%" in tenth.reasons[0] and not tenth.notes


def test_the_verdict_meaning_ambiguous_is_suspect_below_the_calibrated_gap():
    """``ambiguous`` is decided at an energy gap < 0.15 (the fit's ``ambiguity_gap``), the
    flag at < 0.10 (``GAP_SUSPECT``, calibrated): between them an ambiguous fit is not suspect
    (the README says when and why, from the benchmark's rows)."""
    from shapespace.core.fit.confidence import GAP_SUSPECT
    from shapespace.core.fit.params import InferenceParams

    assert GAP_SUSPECT < InferenceParams().ambiguity_gap
    shape = np.random.default_rng(0).normal(size=(500, 3))
    assert assess(_Fit(shape, 0.09, 0.95), shape, 1.0).suspect
    assert not assess(_Fit(shape, 0.12, 0.95), shape, 1.0).suspect


def test_infer_carries_its_verdict_and_each_note_once():
    """The Python result's ``suspect``/``reasons``/``coverage`` are ``assess`` of the cloud it
    was given (the same figures the front ends print), its notes each once."""
    from shapespace.core.data.categories import CATEGORIES
    from shapespace.core.data.sampling import full_view
    from shapespace.core.fit import InferenceParams, infer
    from shapespace.core.space import load_model

    try:
        model = load_model("mug")
    except Exception:  # noqa: BLE001 - models not built
        pytest.skip("models/mug not built")
    mug = CATEGORIES["mug"]
    mesh = mug.make_mesh(mug.sample_params(np.random.default_rng(1003)))
    pts = full_view(mesh, 600)
    half = pts[pts[:, 0] > np.median(pts[:, 0])]  # a cut half: partial
    fit = infer(model, half, InferenceParams(starts=4))
    ref = assess(fit, half, float(model.scale))
    assert (fit.suspect, fit.reasons, fit.coverage) == (ref.suspect, ref.reasons, ref.coverage)
    assert fit.observed_points == len(half)
    assert len(fit.notes) == len(set(fit.notes))
    assert not any("of the shape near the points" in n for n in fit.notes)
    d = fit.to_dict(model)
    assert (d["suspect"], d["reasons"], d["coverage"]) == (
        fit.suspect, list(fit.reasons), fit.coverage)


def test_quality_is_judged_against_the_frames_noise():
    """Observed points scattered 10 mm off a unit-scale shape (fixed distance 0.1): with the
    frame's noise σ = 5 mm they are explained (within 3 σ), without it they are not."""
    rng = np.random.default_rng(1)
    shape = rng.normal(size=(3000, 3)) * 0.05
    seen = shape[:1000] + rng.normal(size=(1000, 3)) * 0.006
    fit = _Fit(shape, 0.5, 0.2)
    assert any("observed points" in r for r in assess(fit, seen, model_scale=0.05).reasons)
    calm = assess(fit, seen, model_scale=0.05, noise=0.005)
    assert not any("observed points" in r for r in calm.reasons)
    assert assess(fit, seen, 0.05, noise=0.005, extra_reasons=("cut",)).reasons[0] == "cut"


@dataclass(frozen=True)
class _LatentFit(_Fit):
    latent: np.ndarray = field(default_factory=lambda: np.zeros(8))


def test_a_latent_beyond_the_training_span_is_flagged():
    """The shipped drill model: its training instances' latents pass; the mean shape with one
    coordinate moved to 4.4 of its standard deviations (as a back-to-front drill fit read) is
    flagged as extrapolation, naming the coordinate; 3 standard deviations (the training
    instances' reach) are not."""
    from shapespace.core.fit.confidence import LATENT_SUSPECT
    from shapespace.core.space import load_model

    model = load_model(Path(__file__).resolve().parents[3] / "models" / "drill")
    std = np.asarray(model.latent_std, dtype=float)
    shape = np.random.default_rng(0).normal(size=(500, 3))
    for z in np.asarray(model.training_latents, dtype=float):
        assert not assess(_LatentFit(shape, 0.5, 0.95, latent=z), shape, 1.0,
                          latent_std=std).suspect
    out = np.zeros_like(std)
    out[2] = -4.4 * std[2]
    far = assess(_LatentFit(shape, 0.5, 0.95, latent=out), shape, 1.0, latent_std=std)
    assert far.suspect and len(far.reasons) == 1
    assert "outside the shapes the model was trained on" in far.reasons[0]
    assert "coordinate 3 is 4.4 standard deviations" in far.reasons[0]
    near = out.copy()
    near[2] = -3.0 * std[2]
    assert 3.0 < LATENT_SUSPECT
    assert not assess(_LatentFit(shape, 0.5, 0.95, latent=near), shape, 1.0,
                      latent_std=std).suspect
    # without the model's spread the check does not run (a cloud without its model)
    assert not assess(_LatentFit(shape, 0.5, 0.95, latent=out), shape, 1.0).suspect

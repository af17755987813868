"""core.confidence: coverage against a closed form, and each reason of the flag on its own."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from shapespace.core.confidence import assess, coverage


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

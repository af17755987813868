"""Tests of core/fit/params.py: the fit's options, its result type and the input checks
(clear ``InvalidInputError`` messages, never a crash), and that ``core.fit.inference`` still
exports them (the service and the CLI import them from there)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from shapespace.core.errors import InvalidInputError
from shapespace.core.fit.params import (
    MIN_POINTS,
    InferenceParams,
    validate_observation,
    validate_params,
    validate_viewpoint,
)


def test_inference_still_exports_the_public_names():
    from shapespace.core.fit import inference
    from shapespace.core.fit import params as inference_params

    for name in ("InferenceParams", "InferenceResult", "validate_observation",
                 "validate_viewpoint", "validate_params"):
        assert getattr(inference, name) is getattr(inference_params, name)
    assert callable(inference.infer) and callable(inference.noise_estimate)


def test_validate_observation_copies_and_checks(rng):
    pts = rng.normal(size=(MIN_POINTS, 3)).astype(np.float32)
    out = validate_observation(pts)
    assert out.dtype == np.float64 and out.shape == (MIN_POINTS, 3)
    out[0, 0] = 99.0
    assert pts[0, 0] != 99.0  # a copy, not a view
    for bad, msg in [(np.zeros((MIN_POINTS - 1, 3)) + np.arange(3), "at least"),
                     (np.zeros((20, 4)), r"\(N, 3\)"), ("abc", r"\(N, 3\)|numeric"),
                     (np.zeros((0, 3)), "empty"), (np.ones((20, 3)), "zero extent")]:
        with pytest.raises(InvalidInputError, match=msg):
            validate_observation(bad)


def test_validate_viewpoint():
    assert validate_viewpoint([1, 2, 3]) == (1.0, 2.0, 3.0)
    assert all(isinstance(v, float) for v in validate_viewpoint(np.arange(3)))
    for bad in ((0.0, 1.0), (0.0, math.nan, 1.0), "xyz", None, {"a": 1}):
        with pytest.raises(InvalidInputError, match="viewpoint"):
            validate_viewpoint(bad)


@pytest.mark.parametrize(
    "over, word",
    [
        ({"energy": "x"}, "energy"), ({"w": 1.0}, "w"), ({"starts": 0}, "starts"),
        ({"max_points": 5}, "max_points"), ({"prior": -1.0}, "prior"),
        ({"rotations": "pitch"}, "rotations"), ({"scale_bounds": (2.0, 3.0)}, "scale_bounds"),
        ({"model_points": 3}, "model_points"), ({"coarse_points": 3}, "coarse_points"),
        ({"finalists": 0}, "finalists"), ({"retry_quality": 1.5}, "retry_quality"),
        ({"retry_margin": math.inf}, "retry_margin"), ({"ambiguity_gap": -1}, "ambiguity_gap"),
        ({"tolerance": -1}, "tolerance"), ({"start_sigma": 0.0}, "start_sigma"),
        ({"occlusion_coverage": 0.0}, "occlusion_coverage"), ({"viewpoint": (1, 2)}, "viewpoint"),
        ({"up": (0.0, 0.0, 0.0)}, "up"),
    ],
)
def test_each_bad_option_is_named(over, word):
    validate_params(InferenceParams())  # the defaults are valid
    with pytest.raises(InvalidInputError, match=word):
        validate_params(InferenceParams(**over))

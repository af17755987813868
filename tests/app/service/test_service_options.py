"""app/service/options.py: CompleteOptions / TrainingOptions validation and their mapping onto
the core parameter dataclasses."""

from __future__ import annotations

import pytest
from shapespace.app.service import CompleteOptions, TrainingOptions
from shapespace.app.service.options import complete_options, training_options
from shapespace.core.errors import InvalidInputError


def test_retry_option_maps_to_the_inference_parameter() -> None:
    from dataclasses import replace

    from shapespace.core.fit.inference import InferenceParams

    assert CompleteOptions(retry=False).validated().as_params() == {"retry_quality": None}
    assert CompleteOptions(retry=True).validated().as_params() == {}
    assert CompleteOptions(starts=4).as_params() == {"starts": 4}
    # the overrides are real InferenceParams fields (the fit worker applies them by name)
    params = replace(InferenceParams(), **CompleteOptions(retry=False).as_params())
    assert params.retry_quality is None
    opts = CompleteOptions(occlusion=False, viewpoint=[1, 2, 3]).validated()
    params = replace(InferenceParams(), **opts.as_params())
    assert params.occlusion is False and params.viewpoint == (1.0, 2.0, 3.0)



def test_options_from_json_objects() -> None:
    assert complete_options(None) == CompleteOptions()
    assert complete_options({"starts": 3, "energy": None}) == CompleteOptions(starts=3)
    assert training_options({"points": 60}) == TrainingOptions(points=60)
    for bad in ([("starts", 3)], {"bogus": 1}, {"starts": 0}):
        with pytest.raises(InvalidInputError):
            complete_options(bad)
    for bad in ("points", {"bogus": 1}, {"points": 10}, {"variance": 0.0}, {"canonical": "A"}):
        with pytest.raises(InvalidInputError):
            training_options(bad)

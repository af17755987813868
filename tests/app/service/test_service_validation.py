"""app/service/validation.py and events.py: name and size checks, listeners."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from shapespace.app.service import PayloadTooLargeError
from shapespace.app.service.events import Listeners
from shapespace.app.service.validation import (
    check_upload_size,
    is_job_id,
    is_name,
    validate_category,
    validate_latent,
    validate_model_name,
    validate_rigid,
)
from shapespace.core.errors import InvalidInputError


@pytest.mark.parametrize("good", ["a", "mug", "a_b-9", "0" * 64])
def test_good_names(good: str) -> None:
    assert is_name(good) and validate_model_name(good) == good and validate_category(good) == good


@pytest.mark.parametrize("bad", ["", "A", "_a", "-a", "a/b", "../a", "a.b", "a" * 65, None, 3])
def test_bad_names(bad) -> None:
    assert not is_name(bad)
    with pytest.raises(InvalidInputError):
        validate_model_name(bad)
    with pytest.raises(InvalidInputError):
        validate_category(bad)


def test_job_ids() -> None:
    assert is_job_id("0123456789abcdef" * 2)
    for bad in ("0" * 31, "0" * 33, "G" * 32, "../x", None):
        assert not is_job_id(bad)


def test_upload_size_limit_is_inclusive() -> None:
    check_upload_size(100, 100, "x")
    with pytest.raises(PayloadTooLargeError, match="the upload has 101 bytes; the limit is 100"):
        check_upload_size(101, 100, "the upload has 101 bytes")


def test_latent_and_rigid_checks() -> None:
    np.testing.assert_array_equal(validate_latent(2, [1, 2]), [1.0, 2.0])
    for bad in ([1.0], [1e5, 0.0], [True, 0.0], [float("inf"), 0.0]):
        with pytest.raises(InvalidInputError):
            validate_latent(2, bad)
    q, t, s = validate_rigid([2, 0, 0, 0], [0, 0, 1], 2)
    assert q.tolist() == [2.0, 0, 0, 0] and t.tolist() == [0, 0, 1.0] and s == 2.0
    for bad in (([0, 0, 0, 0], [0, 0, 0], 1), ([1, 0, 0, 0], [0, 0, 2e6], 1),
                ([1, 0, 0, 0], [0, 0, 0], -1)):
        with pytest.raises(InvalidInputError):
            validate_rigid(*bad)


def test_a_broken_listener_is_logged_and_the_others_still_run(caplog) -> None:
    events = Listeners()
    seen: list[tuple[str, str]] = []

    def broken(event: str, name: str) -> None:
        raise RuntimeError("boom")

    events.add(broken)
    remove = events.add(lambda e, n: seen.append((e, n)))
    with caplog.at_level(logging.ERROR, logger="shapespace.service"):
        events.notify("grasps", "blob")
    assert seen == [("grasps", "blob")]
    assert "boom" in caplog.text
    remove()
    events.notify("grasps", "blob")
    assert seen == [("grasps", "blob")]


@pytest.mark.parametrize("bad", [[10**400, 0, 0], [0, 0, 0], [True, 0, 0], "0 0 1", [1, 2],
                                 [float("nan"), 0, 1], [float("inf"), 0, 0], None])
def test_direction_refuses_what_is_not_a_direction(bad):
    from shapespace.app.service.validation import validate_direction

    with pytest.raises(InvalidInputError, match="up must be"):
        validate_direction(bad, "up")


def test_direction_keeps_large_finite_components():
    from shapespace.app.service.validation import validate_direction

    # squared, 1e200 overflows; its length does not
    assert validate_direction([1e200, 0, 0]) == (1e200, 0.0, 0.0)
    assert validate_direction((0, 0, 2)) == (0.0, 0.0, 2.0)

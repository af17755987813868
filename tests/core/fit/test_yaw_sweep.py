"""core.fit.yaw_sweep: its two small geometric helpers against closed forms (the sweep itself is
checked end to end in tests/core/fit/test_inference.py and tests/core/perception/test_depth.py,
against the
true handle of a held-out mug)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from shapespace.core.fit.yaw_sweep import circular_runs, longest_circular_run, yaw_about, yaw_in_arc
from shapespace.core.transforms import axis_angle_to_matrix


@pytest.mark.parametrize("degrees", [0.0, 10.0, 90.0, 179.0, 181.0, 300.0])
def test_yaw_about_reads_the_angle_of_a_rotation_about_the_axis(degrees):
    axis = np.array([0.2, -0.3, 0.9])
    axis /= np.linalg.norm(axis)
    Q = axis_angle_to_matrix(axis, math.radians(degrees))
    assert math.degrees(yaw_about(axis, Q)) == pytest.approx(degrees % 360.0, abs=1e-9)


def test_longest_circular_run_wraps_round():
    f = np.array([True, True, False, True, True, True, False, False, True, True])
    assert longest_circular_run(f) == (8, 4)  # 8, 9, 0, 1 beat 3, 4, 5
    assert longest_circular_run(np.array([False, True, True, True, False])) == (1, 3)
    assert longest_circular_run(np.ones(5, bool)) == (0, 5)
    assert longest_circular_run(np.array([False, False, True])) == (2, 1)


def test_circular_runs_lists_every_run_by_start():
    f = np.array([True, True, False, True, True, True, False, False, True, True])
    assert circular_runs(f) == [(3, 3), (8, 4)]
    assert circular_runs(np.zeros(4, bool)) == []
    assert circular_runs(np.ones(3, bool)) == [(0, 3)]
    assert circular_runs(np.array([True, False, True])) == [(2, 2)]  # 2, 0 wrap round


@pytest.mark.parametrize(("angle", "expected"), [
    (20.0, 20.0),    # inside the arc 10°…70°
    (80.0, 70.0),    # past its end: the end
    (0.0, 10.0),     # before its start: the start
    (200.0, 70.0),   # nearer its end (130° past it) than its start (170° before it)
    (230.0, 10.0),   # nearer its start
])
def test_yaw_in_arc_clips_to_the_nearer_end(angle, expected):
    got = yaw_in_arc(math.radians(angle), math.radians(10.0), math.radians(60.0))
    assert math.degrees(got) == pytest.approx(expected)


def test_yaw_in_arc_wraps_past_zero():
    # the arc 350°…20° holds 5°; 100° is nearer to its end at 20°
    first, span = math.radians(350.0), math.radians(30.0)
    assert math.degrees(yaw_in_arc(math.radians(5.0), first, span)) == pytest.approx(5.0)
    assert math.degrees(yaw_in_arc(math.radians(100.0), first, span)) == pytest.approx(20.0)

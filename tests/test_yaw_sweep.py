"""core.yaw_sweep: its two small geometric helpers against closed forms (the sweep itself is
checked end to end in tests/test_inference.py and tests/test_perception.py, against the
true handle of a held-out mug)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from shapespace.core.transforms import axis_angle_to_matrix
from shapespace.core.yaw_sweep import longest_circular_run, yaw_about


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

"""The tf tree against closed forms: chains, inverses, slerp half-way, static edges, errors."""

from __future__ import annotations

import numpy as np
import pytest
from shapespace.core.errors import InvalidInputError
from shapespace.core.robot.tf_tree import TfTree, interpolate, transform_matrix
from shapespace.core.transforms import axis_angle_to_matrix, matrix_to_quaternion

Z = np.array([0.0, 0.0, 1.0])


def _rz(angle, t=(0, 0, 0)):
    return transform_matrix(t, matrix_to_quaternion(axis_angle_to_matrix(Z, angle)))


def test_interpolation_is_slerp_and_lerp():
    T = interpolate(_rz(0.0, (0, 0, 0)), _rz(1.2, (1.0, 2.0, 0)), 0.25)
    assert np.allclose(T, _rz(0.3, (0.25, 0.5, 0.0)), atol=1e-12)


def test_chain_through_static_and_dynamic_edges():
    tf = TfTree()
    tf.add("base", "mount", 0, transform_matrix((1, 0, 0), (1, 0, 0, 0)), static=True)
    tf.add("/mount", "cam", 100, _rz(0.0))
    tf.add("mount", "cam", 200, _rz(np.pi / 2))
    tf.add("base", "other", 0, transform_matrix((0, 5, 0), (1, 0, 0, 0)), static=True)
    # half-way: 45° about z, then 1 m along x
    T = tf.lookup("base", "cam", 150)
    assert np.allclose(T, _rz(np.pi / 4, (1, 0, 0)), atol=1e-12)
    p = T @ [1.0, 0.0, 0.0, 1.0]
    assert np.allclose(p[:3], [1 + np.sqrt(0.5), np.sqrt(0.5), 0])
    # across branches and back: other <- base <- mount <- cam, and the inverse
    T2 = tf.lookup("other", "cam", 200)
    assert np.allclose(T2, transform_matrix((1, -5, 0), (1, 0, 0, 0)) @ _rz(np.pi / 2))
    assert np.allclose(tf.lookup("cam", "other", 200), np.linalg.inv(T2))


def test_errors_name_the_edge_and_the_frames():
    tf = TfTree(tolerance_ns=10)
    tf.add("base", "cam", 100, _rz(0.0))
    tf.add("base", "cam", 200, _rz(0.1))
    assert np.allclose(tf.lookup("base", "cam", 205), _rz(0.1))  # within the tolerance
    with pytest.raises(InvalidInputError, match="base -> cam"):
        tf.lookup("base", "cam", 300)
    with pytest.raises(InvalidInputError, match="not in the tf tree"):
        tf.lookup("world", "cam", 150)
    tf.add("map", "odom", 0, np.eye(4), static=True)
    with pytest.raises(InvalidInputError, match="not connected"):
        tf.lookup("map", "cam", 150)
    with pytest.raises(InvalidInputError, match="4x4"):
        tf.add("a", "b", 0, np.full((4, 4), np.nan))


def test_the_cache_is_bounded():
    tf = TfTree(cache_ns=1000, max_samples=50)
    for s in range(0, 10_000, 10):
        tf.add("base", "cam", s, _rz(s * 1e-4))
    edge = tf._edges["cam"]
    assert len(edge.stamps) <= 50 and edge.stamps[-1] == 9990

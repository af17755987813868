"""Stable faces of a convex hull against closed forms: a box (six faces, shares the solid
angle of each face from the centre over 4π), a tall cylinder (its caps' solid angle), an
oblique prism whose caps cannot hold it; bad input refused."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from shapespace.core.data.stable_poses import solid_angles, stable_faces
from shapespace.core.errors import InvalidInputError


def _rect_solid_angle(p: float, q: float, d: float) -> float:
    """A rectangle of half-sides p, q seen from distance d on its axis."""
    return 4.0 * math.asin(p * q / math.sqrt((p * p + d * d) * (q * q + d * d)))


def test_box_rests_on_six_faces_in_proportion_to_their_solid_angle():
    half = np.array([0.05, 0.1, 0.2])
    corners = np.array(list(itertools.product(*[(-h, h) for h in half]))) + [1.0, -2.0, 0.5]
    ups, shares = stable_faces(corners)
    assert ups.shape == (6, 3)
    assert shares.sum() == pytest.approx(1.0, abs=1e-9)
    for axis in range(3):
        others = [h for k, h in enumerate(half) if k != axis]
        want = _rect_solid_angle(others[0], others[1], half[axis]) / (4 * math.pi)
        for sign in (1.0, -1.0):
            e = np.zeros(3)
            e[axis] = sign
            k = int(np.argmax(ups @ e))
            assert ups[k] @ e == pytest.approx(1.0, abs=1e-9)
            assert shares[k] == pytest.approx(want, rel=1e-9)
    # grouped within 10° (a box's faces are 90° apart): the same six, the largest seed first
    ups10, shares10 = stable_faces(corners, tolerance_deg=10.0, contact=0.02)
    assert len(ups10) == 6 and abs(ups10[0][0]) == pytest.approx(1.0)
    np.testing.assert_allclose(np.sort(shares10), np.sort(shares), rtol=1e-9)


def test_tall_cylinder_caps_take_their_solid_angle():
    r, h, n = 0.05, 0.3, 256
    t = np.linspace(0.0, 2 * math.pi, n, endpoint=False)
    ring = np.column_stack([r * np.cos(t), r * np.sin(t)])
    pts = np.vstack([np.column_stack([ring, np.full(n, -h / 2)]),
                     np.column_stack([ring, np.full(n, h / 2)])])
    ups, shares = stable_faces(pts)
    cap = 2 * math.pi * (1 - (h / 2) / math.hypot(h / 2, r)) / (4 * math.pi)
    for z in (1.0, -1.0):
        k = int(np.argmax(ups @ [0.0, 0.0, z]))
        assert ups[k][2] == pytest.approx(z)
        assert shares[k] == pytest.approx(cap, rel=2e-3)  # a 256-gon for the circle
    side = shares[np.abs(ups[:, 2]) < 1e-9]
    assert len(side) == n  # every flat of the prism holds it
    assert side.sum() == pytest.approx(1 - 2 * cap, rel=2e-3)


def test_an_oblique_prism_cannot_stand_on_its_caps():
    base = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], dtype=float)
    top = base + [3.0, 0.0, 1.0]  # centre of mass at x = 2: off both caps
    ups, shares = stable_faces(np.vstack([base, top]))
    assert len(ups) > 0
    assert np.all(np.abs(ups[:, 2]) < 0.99)
    assert shares.sum() < 1.0  # the caps' drops topple onto other faces


def test_solid_angle_of_an_octant():
    tri = np.array([[[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]])
    assert solid_angles(tri, np.zeros(3))[0] == pytest.approx(math.pi / 2)


@pytest.mark.parametrize("bad", [np.zeros((3, 3)), np.zeros((5, 2)),
                                 np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.0]]),
                                 np.full((6, 3), np.nan)])
def test_bad_points_are_refused(bad):
    with pytest.raises(InvalidInputError):
        stable_faces(bad)


def test_a_lower_centre_of_mass_favours_the_foot():
    # a cone frustum: the hull's solid centre vs a centre near the wide foot
    t = np.linspace(0.0, 2 * math.pi, 64, endpoint=False)
    foot = np.column_stack([0.05 * np.cos(t), 0.05 * np.sin(t), np.zeros(64)])
    rim = np.column_stack([0.04 * np.cos(t), 0.04 * np.sin(t), np.full(64, 0.1)])
    pts = np.vstack([foot, rim])

    def share(c, z):
        ups, shares = stable_faces(pts, centre=c)
        return float(shares[int(np.argmax(ups @ [0.0, 0.0, z]))])

    low = np.array([0.0, 0.0, 0.01])
    assert share(low, 1.0) > share(None, 1.0)  # more drops land on the foot
    assert share(low, -1.0) < share(None, -1.0)
    want = 2 * math.pi * (1 - 0.01 / math.hypot(0.01, 0.05)) / (4 * math.pi)
    assert share(low, 1.0) == pytest.approx(want, rel=2e-3)


def test_a_sampled_foot_holds_once_its_triangles_are_grouped():
    # a cylinder's surface sampled at random: its flat foot is many nearly coplanar
    # triangles of the hull; grouped within 10°, the foot is one face under the centre
    rng = np.random.default_rng(0)
    t = rng.uniform(0, 2 * math.pi, 400)
    rad = 0.04 * np.sqrt(rng.uniform(0, 1, 400))
    z = rng.normal(0.0, 2e-4, 400)  # a scan's noise on the foot
    foot = np.column_stack([rad * np.cos(t), rad * np.sin(t), z])
    s = rng.uniform(0, 2 * math.pi, 400)
    wall = np.column_stack([0.04 * np.cos(s), 0.04 * np.sin(s), rng.uniform(0, 0.1, 400)])
    pts = np.vstack([foot, wall])
    ups, shares = stable_faces(pts, tolerance_deg=10.0)
    k = int(np.argmax(ups @ [0.0, 0.0, 1.0]))
    assert ups[k][2] > math.cos(math.radians(2.0))
    want = 2 * math.pi * (1 - 0.05 / math.hypot(0.05, 0.04)) / (4 * math.pi)
    assert shares[k] == pytest.approx(want, rel=0.05)

"""core.perception.next_view: coarse z-buffer renders against the pinhole closed form, the
disagreement score against hand-worked maps, and the proposal on shapes whose telling side
is known."""

from __future__ import annotations

import numpy as np
import pytest
from shapespace.core.errors import InvalidInputError
from shapespace.core.perception.camera import look_at, make_intrinsics
from shapespace.core.perception.next_view import (
    CAP,
    Reach,
    candidate_poses,
    depth_disagreement,
    hypotheses,
    propose_view,
    render_points,
)

INTR = make_intrinsics(525.0, 525.0, 319.5, 239.5, 640, 480)


def test_render_points_matches_the_pinhole_projection_and_keeps_the_nearest():
    pose = np.eye(4)  # camera at the base origin looking along +z
    pts = np.array([[[0.05, -0.02, 1.0], [0.1, -0.04, 2.0], [-0.1, 0.03, 0.8]]])  # 2nd: behind 1st
    D = render_points(pts, pose[None], INTR, width=80)
    assert D.shape == (1, 1, 60, 80)
    f = 80 / 640
    fx, cx, cy = 525.0 * f, 320.0 * f - 0.5, 240.0 * f - 0.5  # pixel centres rescaled
    for x, y, z in ([0.05, -0.02, 1.0], [-0.1, 0.03, 0.8]):
        u, v = round(fx * x / z + cx), round(fx * y / z + cy)
        assert D[0, 0, v, u] == pytest.approx(z)  # the nearer of the two on its pixel
    assert np.isfinite(D).sum() == 2


def test_candidate_poses_look_at_the_centre_from_the_reachable_set():
    c = np.array([0.1, -0.2, 0.05])
    poses, where = candidate_poses(c, Reach(elevations=3, azimuths=8), 0.7)
    assert poses.shape == (24, 4, 4)
    for T, (az, el, d) in zip(poses, where, strict=True):
        ref = look_at(c + d * np.array([np.cos(np.radians(el)) * np.cos(np.radians(az)),
                                        np.cos(np.radians(el)) * np.sin(np.radians(az)),
                                        np.sin(np.radians(el))]), c)
        np.testing.assert_allclose(T, ref, atol=1e-12)
    assert sorted(set(np.round(where[:, 1], 6))) == [10.0, 40.0, 70.0]
    np.testing.assert_allclose(where[:, 2], 0.7)


def test_reach_is_checked():
    for bad in (Reach(distance=(0.5, 0.2)), Reach(elevation_deg=(10, 95)),
                Reach(azimuth_deg=(0, 400)), Reach(azimuths=0)):
        with pytest.raises(InvalidInputError):
            bad.check()


def test_depth_disagreement_by_hand():
    inf = np.inf
    a = np.array([[1.0, 1.0, inf, inf]])
    b = np.array([[1.02, inf, 1.0, inf]])
    D = np.stack([a, b])[None].reshape(1, 2, 1, 4)
    # pixels covered: 3; pair (a, b) drawn with probability 2 p q: |0.02|, CAP, CAP
    p = np.array([0.25, 0.75])
    expect = 2 * 0.25 * 0.75 * (0.02 + 2 * CAP) / 3
    assert depth_disagreement(D, p)[0] == pytest.approx(expect)
    assert depth_disagreement(D, np.array([1.0, 0.0]))[0] == 0.0  # one sure hypothesis


def _body_and_bump(bump: bool):
    rng = np.random.default_rng(0)
    u = rng.normal(size=(3000, 3))
    body = 0.04 * u / np.linalg.norm(u, axis=1, keepdims=True) + [0, 0, 0.05]
    if not bump:
        return body
    v = rng.normal(size=(400, 3))
    return np.vstack([body, 0.012 * v / np.linalg.norm(v, axis=1, keepdims=True)
                      + [0.055, 0, 0.05]])


def test_the_proposal_looks_where_the_hypotheses_differ():
    # two hypotheses: a ball with a bump towards +x, and the ball alone; the views from -x
    # (where the camera is) cannot tell them apart, those that see the bump (from the sides,
    # in silhouette, or from +x, in front of the ball) can
    with_bump, without = _body_and_bump(True), _body_and_bump(False)[: 3400]
    without = np.vstack([without, without[:400]])  # same point count
    S = np.stack([with_bump, without])
    current = look_at([-0.7, 0.0, 0.3], [0, 0, 0.05])  # from -x: the bump hidden
    nv = propose_view(S, np.array([0.5, 0.5]), current, INTR)
    assert abs(nv.azimuth_deg % 360 - 180.0) > 60.0, nv.azimuth_deg
    rel = nv.poses[:, :3, 3] - S[0].mean(0)
    behind = np.abs(np.degrees(np.arctan2(rel[:, 1], rel[:, 0])) % 360 - 180) < 1  # from -x
    # from behind at 10° and 30° elevation the ball hides the bump (from higher up it shows)
    assert behind.sum() == 4 and nv.gains[behind][:2].max() < nv.gain / 10
    assert nv.distance == pytest.approx(np.linalg.norm(current[:3, 3] - S[0].mean(0)))
    d = nv.to_dict()
    assert np.asarray(d["camera_pose"]).shape == (4, 4) and d["gain"] == pytest.approx(nv.gain)


def test_hypotheses_weigh_free_space_and_turn_about_up():
    class R:  # a result without alternatives
        completed = _body_and_bump(True)
        alternatives = ()

    S, w = hypotheses(R, turns_deg=(90.0,))
    assert S.shape == (2, 3400, 3)
    c = R.completed.mean(0)
    turned = (R.completed - c) @ np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]]).T + c
    np.testing.assert_allclose(S[1], turned, atol=1e-12)
    np.testing.assert_allclose(w, [0.5, 0.5])
    # a free-space check that rules the turned one out (2 % of it seen through: e^-1 less)
    S, w = hypotheses(R, turns_deg=(90.0,),
                      free_space=lambda s: 0.0 if np.allclose(s, R.completed) else 0.02)
    np.testing.assert_allclose(w, [np.e / (1 + np.e), 1 / (1 + np.e)])

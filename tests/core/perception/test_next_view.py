"""core.perception.next_view: coarse z-buffer renders against the pinhole closed form, the
disagreement score against hand-worked maps, and the proposal on shapes whose telling side
is known."""

from __future__ import annotations

import numpy as np
import pytest
from shapespace.core.data.grasps import Grasp, Pose
from shapespace.core.errors import InvalidInputError
from shapespace.core.perception.camera import look_at, make_intrinsics
from shapespace.core.perception.next_view import (
    CAP,
    UNEXPLAINED_SCALE,
    Reach,
    candidate_poses,
    depth_disagreement,
    fit_grasp_doubt,
    grasp_doubt,
    hypotheses,
    propose_next_view,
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


@pytest.mark.parametrize("H", [1, 2, 4])
def test_depth_disagreement_of_several_hypotheses_is_the_expectation_over_all_pairs(H):
    # against the definition summed pixel by pixel over every ordered pair (i, j)
    rng = np.random.default_rng(H)
    V = 3
    D = rng.uniform(0.5, 0.6, size=(V, H, 5, 6))
    D[rng.random(D.shape) < 0.5] = np.inf
    p = rng.random(H)
    q = p / p.sum()
    expect = np.zeros(V)
    for v in range(V):
        pix = [k for k in range(30) if np.isfinite(D[v, :, :, :].reshape(H, -1)[:, k]).any()]
        for k in pix:
            z = D[v].reshape(H, -1)[:, k]
            for i in range(H):
                for j in range(H):
                    both, one = np.isfinite(z[i]) and np.isfinite(z[j]), \
                        np.isfinite(z[i]) != np.isfinite(z[j])
                    d = min(abs(z[i] - z[j]), CAP) if both else (CAP if one else 0.0)
                    expect[v] += q[i] * q[j] * d / len(pix)
    np.testing.assert_allclose(depth_disagreement(D, p), expect, rtol=1e-12)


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


def test_hypotheses_weigh_the_points_a_turn_leaves_unexplained():
    class R:
        completed = _body_and_bump(True)
        alternatives = ()

    # the observed points: the bump and the ball's -x half; the result explains them all
    Y = R.completed[(R.completed[:, 0] > 0.045) | (R.completed[:, 0] < -0.01)][::3]
    S, w = hypotheses(R, turns_deg=(90.0,), observed=Y, explained=0.004)
    # brute force: the fraction of Y farther than 4 mm from every point of the turned shape
    d = np.sqrt(((Y[:, None, :] - S[1][None, :, :]) ** 2).sum(-1)).min(1)
    delta = float((d > 0.004).mean())
    assert delta > 0.05  # the bump's points (and the off-centre turn moves the ball too)
    np.testing.assert_allclose(w, np.array([1.0, np.exp(-delta / UNEXPLAINED_SCALE)])
                               / (1.0 + np.exp(-delta / UNEXPLAINED_SCALE)))
    # without the points, or when the turn explains them as well, the weights are even
    np.testing.assert_allclose(hypotheses(R, turns_deg=(90.0,))[1], [0.5, 0.5])
    body = _body_and_bump(False)
    R.completed = body
    # (a ball turned about its centre is the same ball: points ~2.6 mm apart, 8 mm explains)
    np.testing.assert_allclose(hypotheses(R, turns_deg=(90.0,), observed=body[::5],
                                          explained=0.008)[1], [0.5, 0.5], atol=1e-9)


def test_grasp_doubt_by_hand():
    rng = np.random.default_rng(1)
    base = rng.uniform(-0.05, 0.05, size=(1000, 3))
    moved = base.copy()
    far = base[:, 0] > 0.0  # the +x half moves
    moved[far] += [0.0, 0.02, 0.0]  # 20 mm
    nudged = base + [0.004, 0.0, 0.0]  # everything 4 mm: within the 10 mm that is one grasp
    S = np.stack([base, moved, nudged])
    p = np.array([0.5, 0.3, 0.2])
    g = base[np.argmin(np.linalg.norm(base - [0.05, 0.0, 0.0], axis=1))]  # on the moved part
    h = base[np.argmin(np.linalg.norm(base - [-0.05, 0.0, 0.0], axis=1))]  # far from it
    # the grasp near +x: its 8 nearest points all moved; those of the one near -x did not
    near8 = np.argsort(np.linalg.norm(base - g, axis=1))[:8]
    assert far[near8].all() and not far[np.argsort(np.linalg.norm(base - h, axis=1))[:8]].any()
    assert grasp_doubt(S, p, g[None]) == pytest.approx(0.3)
    assert grasp_doubt(S, p, h[None]) == pytest.approx(0.0)
    assert grasp_doubt(S, p, np.stack([h, g])) == pytest.approx(0.3)  # the most doubtful
    assert grasp_doubt(S, p, np.zeros((0, 3))) == 0.0
    assert grasp_doubt(S, p, g[None], distance=0.003) == pytest.approx(0.5)  # nudged counts


def test_fit_grasp_doubt_by_hand_and_as_the_proposal_reports_it():
    # a ring of radius 15 mm about the up axis through its centre, and a column on the axis:
    # turned about up by θ every ring point moves 2 r sin(θ/2) (7.8 mm for 30°, 15 mm for
    # 60°, 21 mm for 90°), every column point not at all
    a = np.linspace(0.0, 2 * np.pi, 720, endpoint=False)
    ring = np.stack([0.015 * np.cos(a), 0.015 * np.sin(a), np.full_like(a, 0.05)], axis=1)
    column = np.stack([np.zeros(40), np.zeros(40), np.linspace(0.0, 0.1, 40)], axis=1)

    class R:  # a result without alternatives: itself and its six turns, even weights
        completed = np.vstack([ring, column])
        alternatives = ()

    def grasp(p):
        return Grasp("g", (Pose("close", np.asarray(p, dtype=float), np.array([1.0, 0, 0, 0])),))

    on_ring, on_axis = grasp(ring[0]), grasp(column[20])
    # 4 of the 7 hypotheses (the ±60° and ±90° turns) move the ring's grasp beyond 10 mm
    assert fit_grasp_doubt(R, [on_ring]) == pytest.approx(4 / 7)
    assert fit_grasp_doubt(R, [on_axis]) == pytest.approx(0.0)
    assert fit_grasp_doubt(R, [on_axis, on_ring]) == pytest.approx(4 / 7)  # the most doubtful
    # a free space that sees through every turn (2 %: e^-1 each), not through the result
    free = lambda s: 0.0 if np.allclose(s, R.completed) else 0.02  # noqa: E731
    expect = 4 * np.exp(-1) / (1 + 6 * np.exp(-1))
    assert fit_grasp_doubt(R, [on_ring], free_space=free) == pytest.approx(expect)
    # the result's own free space given: not computed again
    assert fit_grasp_doubt(R, [on_ring], free_space=free, result_free_space=0.02) \
        == pytest.approx(4 / 7)
    # a ball with a bump (the grasp on it), the bump seen: the turns leave it unexplained,
    # so the points make them less likely and the doubt smaller
    R.completed = _body_and_bump(True)
    on_bump = grasp(R.completed[-1])
    seen = R.completed[(R.completed[:, 0] > 0.045) | (R.completed[:, 0] < -0.01)][::3]
    blind = fit_grasp_doubt(R, [on_bump])
    with_points = fit_grasp_doubt(R, [on_bump], observed=seen, explained=0.004)
    assert blind > 0.5 and with_points < blind / 10
    # the doubt the proposal gives its view is this one, for the same arguments (one rule)
    cam = look_at([-0.7, 0.0, 0.3], [0.0, 0.0, 0.05])
    for kw in ({}, {"free_space": free}, {"observed": seen, "explained": 0.004}):
        nv = propose_next_view(R, cam, INTR, grasps=[on_bump], **kw)
        assert nv.doubt == fit_grasp_doubt(R, [on_bump], **kw)


def test_fit_grasp_doubt_refuses_no_grasps_and_reads_zero_for_an_empty_list():
    """``None`` for the grasps is a clear error, not a TypeError from inside; an empty list
    has nothing in doubt."""
    class R:
        completed = np.random.default_rng(0).normal(size=(50, 3)) * 0.03
        alternatives = ()
        energy_gap = None

    with pytest.raises(InvalidInputError, match="needs the grasps"):
        fit_grasp_doubt(R, None)
    assert fit_grasp_doubt(R, []) == 0.0

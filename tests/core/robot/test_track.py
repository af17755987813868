"""The track loop: warm-started fits agree with cold ones on a recorded bag (grasps within a
few millimetres, same verdicts), a warm fit that explains the frame worse than its source
is redone cold (then equal to the cold fit exactly), runs repeat with several workers, the
reader thread hands on errors after the frames before them, and colours come from the
colour image under each point."""

from __future__ import annotations

import numpy as np
import pytest
from _robot_bags import TOPICS
from shapespace.core.errors import UnsupportedFormatError
from shapespace.core.fit.inference import InferenceParams
from shapespace.core.perception.camera import make_intrinsics
from shapespace.core.robot import read_frames
from shapespace.core.robot.track import WarmStart, fit_frame, point_colors, prefetch, track
from shapespace.core.space import load_model
from shapespace.core.space.store import SHIPPED_MODELS_DIR
from shapespace.core.transforms import (
    axis_angle_to_matrix,
    matrix_to_quaternion,
    quaternion_angle,
    quaternion_to_matrix,
)

MODEL = SHIPPED_MODELS_DIR / "mug"


def _poses(result):
    return [p for g in result.grasps for p in g.poses]


@pytest.fixture(scope="module")
def runs(live_bag):
    cold = track(MODEL, read_frames(live_bag, TOPICS), "base_link", params=InferenceParams(),
                 keep=True)
    warm = track(MODEL, read_frames(live_bag, TOPICS), "base_link", params=InferenceParams(),
                 keep=True, warm=WarmStart())
    return cold, warm


@pytest.mark.slow
def test_warm_fits_agree_with_cold_ones(runs):
    cold, warm = runs
    assert cold.fitted == warm.fitted == 4 and cold.warm == 0
    assert warm.warm + warm.fallbacks == 3  # every frame after the first started warm
    assert warm.results[0].start == "cold"
    for c, w in zip(cold.results, warm.results, strict=True):
        assert (c.suspect, c.reasons) == (w.suspect, w.reasons)
        for p, q in zip(_poses(c), _poses(w), strict=True):
            assert np.linalg.norm(np.asarray(p.position) - q.position) < 0.005
            assert np.degrees(quaternion_angle(p.quaternion, q.quaternion)) < 3.0
    for r in warm.results[1:]:
        if r.start.startswith("warm"):
            assert r.start == f"warm from frame {r.index - 1}"
            assert r.verdict()["start"] == r.start


@pytest.mark.slow
def test_a_warm_fit_worse_than_its_source_is_redone_cold(live_bag, runs):
    cold, _ = runs
    model = load_model(MODEL)
    frame = list(read_frames(live_bag, TOPICS))[2]
    source = cold.results[1]
    # a source that explained its frame far better than any fit can: the warm fit is worse
    better = type(source)(**{**source.__dict__, "energy": -1e9})
    got = fit_frame(model, frame, "base_link", InferenceParams(), warm=WarmStart(),
                    previous=better)
    assert got.start.startswith("cold (warm fit energy")
    want = cold.results[2]
    for p, q in zip(_poses(want), _poses(got), strict=True):
        assert np.allclose(p.position, q.position, atol=1e-9)
    # a source turned half a turn about the vertical: the warm fit ends far from it
    half = axis_angle_to_matrix(np.array([0.0, 0.0, 1.0]), np.pi)
    turned = type(source)(**{**source.__dict__, "rotation": matrix_to_quaternion(
        half @ quaternion_to_matrix(source.rotation))})
    got = fit_frame(model, frame, "base_link", InferenceParams(), warm=WarmStart(),
                    previous=turned)
    assert got.start.startswith("cold (")


@pytest.mark.slow
def test_two_workers_repeat_exactly(live_bag, runs):
    _, warm = runs
    again = track(MODEL, read_frames(live_bag, TOPICS), "base_link", params=InferenceParams(),
                  keep=True, warm=WarmStart(), workers=2)
    # lag 3 with two workers: frames 0-2 cold, frame 3 from frame 0, whatever the timing
    assert [r.start.split(" (")[0] for r in again.results[:3]] == ["cold"] * 3
    last = again.results[3].start
    assert last == "warm from frame 0" or last.startswith("cold (")
    assert [r.index for r in again.results] == [r.index for r in warm.results]


def test_prefetch_keeps_order_and_raises_after_the_items_before():
    def items():
        yield from range(5)
        raise UnsupportedFormatError("broken after message 5")

    got = []
    with pytest.raises(UnsupportedFormatError, match="broken after message 5"):
        for x in prefetch(items(), size=2):
            got.append(x)
    assert got == [0, 1, 2, 3, 4]
    stream = prefetch(iter(range(10_000)), size=2)
    assert next(stream) == 0
    stream.close()  # the thread stops (join returns) instead of reading everything


def test_point_colors_are_the_pixels_under_the_points():
    intr = make_intrinsics(50.0, 50.0, 19.5, 14.5, 40, 30)
    color = np.zeros((30, 40, 3), np.uint8)
    color[..., 0] = np.arange(40)[None]  # red = column
    color[..., 1] = np.arange(30)[:, None]  # green = row
    u, v, z = np.array([3, 20, 39]), np.array([0, 14, 29]), np.array([0.5, 1.0, 2.0])
    pts = np.stack([(u + 0.5 - 19.5) * z / 50.0, (v + 0.5 - 14.5) * z / 50.0, z], 1)
    got = point_colors(pts, intr, color, (30, 40))
    assert got[:, 0].tolist() == u.tolist() and got[:, 1].tolist() == v.tolist()
    # a colour image of twice the size (registered, same view): the same pixels, scaled
    big = np.repeat(np.repeat(color, 2, axis=0), 2, axis=1)
    assert np.array_equal(point_colors(pts, intr, big, (30, 40)), got)

"""Where a live feed's frames come from and wait (``app/service/live_source.py``): the frame
buffer keeps the newest frames and counts the ones it drops; a recording replayed as a
camera (a ROS 2 bag written with rosbags) reads its checksums once, not on every pass, and
refuses a replay speed outside its bounds.
"""

from __future__ import annotations

import threading

import pytest
from _robot_bags import TOPICS
from shapespace.app.service.live_source import FrameBuffer, LiveSource
from shapespace.core.errors import InvalidInputError


def test_the_buffer_keeps_the_newest_frames():
    buf = FrameBuffer(2)
    assert [buf.put(k) for k in range(5)] == [False, False, True, True, True]
    assert (buf.dropped, len(buf), buf.most_held) == (3, 2, 2)
    assert [buf.get(0.0), buf.get(0.0), buf.get(0.0)] == [3, 4, None]
    buf.close()
    assert buf.finished and buf.get(5.0) is None  # closed: no wait
    with pytest.raises(InvalidInputError):
        FrameBuffer(0)


@pytest.mark.parametrize("speed", [0.0, 0.005, 101.0])
def test_a_replay_speed_out_of_bounds_is_refused(live_bag, speed):
    with pytest.raises(InvalidInputError, match="replay speed"):
        LiveSource.recording(live_bag, TOPICS, speed=speed)


def test_a_replay_checks_the_recordings_checksums_once(live_bag):
    """``check()`` reads the checksums; the feed's passes after it do not read them again
    (``read_frames(verify=False)``), a source never checked reads them on its first pass."""
    checked = LiveSource.recording(live_bag, TOPICS, speed=100.0)
    checked.check()
    assert checked._verified.is_set()
    fresh = LiveSource.recording(live_bag, TOPICS, speed=100.0)
    assert not fresh._verified.is_set()
    assert len(list(fresh.frames(threading.Event()))) == 4
    assert fresh._verified.is_set()

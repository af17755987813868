"""The service's live feed on a recording replayed as a camera (a ROS 2 bag written with
rosbags: rendered frames of a held-out mug, the camera moving on a tf tree): every result it
hands on equals ``shapespace track``'s on the same frame (grasps, completed shape, verdict),
and its base-frame fit is the completed shape through the model's field (closed form); a
consumer slower than the camera makes the bounded buffer drop frames, each counted, none
queued; frames that cannot be fitted are skipped with their reason; a looped recording runs
until stopped and stop ends the threads; without a source or a camera, clear messages.
"""

from __future__ import annotations

import json
import os
import shutil
import threading
import time

import numpy as np
import pytest
from _robot_bags import TOPICS
from shapespace.app.service import GRASPS_FILE, LiveFeed, LiveSource, Service, ServiceBusyError
from shapespace.core.errors import InvalidInputError, NotFoundError
from shapespace.core.robot import FrameTopics
from shapespace.core.space import deform
from shapespace.core.space.store import SHIPPED_MODELS_DIR
from shapespace.core.transforms import quaternion_to_matrix

MODEL = "mug"  # the model live_track (conftest.py) tracks with


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    svc = Service(tmp_path_factory.mktemp("models"), shipped_dir=SHIPPED_MODELS_DIR,
                  max_concurrent_fits=1, fit_timeout_s=60, queue_timeout_s=60)
    yield svc
    svc.close()


def _run(service, source, on_update=None, timeout=120.0, **kw):
    """A feed run to its end: (updates, feed)."""
    got: list = []

    def take(update):
        got.append(update)
        if on_update is not None:
            on_update(update)

    service.live_source = source
    feed = service.live_feed(MODEL, take, **kw)
    assert feed.join(timeout), "the feed did not end"
    return got, feed


def _poses(result):
    return [p for g in result.grasps for p in g.poses]


def test_every_live_result_equals_tracks(service, live_bag, live_track):
    assert live_track.fitted == 4
    tracked = {r.index: r for r in live_track.results}  # ``shapespace track``'s, by index
    source = LiveSource.recording(live_bag, TOPICS, speed=0.25)  # 2.5 Hz: the fits keep up
    got, feed = _run(service, source)
    results = [u.result for u in got if u.result is not None]
    assert len(results) >= 2
    assert got[-1].stats.state == "ended" and got[0].stats.state == "running"
    model = service.get_model(MODEL)
    for r in results:
        want = tracked[r.index]
        assert (r.suspect, r.reasons, r.camera_frame) == (want.suspect, want.reasons,
                                                          want.camera_frame)
        np.testing.assert_allclose(r.camera_pose, want.camera_pose, atol=1e-12)
        np.testing.assert_allclose(r.completed, want.completed, atol=1e-9)
        assert len(_poses(r)) == len(_poses(want)) > 0
        for p, q in zip(_poses(r), _poses(want), strict=True):
            np.testing.assert_allclose(p.position, q.position, atol=1e-9)
            np.testing.assert_allclose(p.quaternion, q.quaternion, atol=1e-9)
        # the base-frame fit: completed = s R deform(latent) + t (closed form)
        R = quaternion_to_matrix(r.rotation)
        shape = r.scale * deform(model, r.latent) @ R.T + r.translation
        np.testing.assert_allclose(shape, r.completed, atol=1e-9)
    s = feed.stats
    assert s.received == s.taken == 4
    assert s.fitted + s.dropped + s.skipped + s.stale == 4


def test_a_slow_consumer_drops_frames_and_counts_them(service, live_bag):
    source = LiveSource.recording(live_bag, TOPICS, speed=20.0)  # 200 Hz: far faster than a fit
    busy = threading.Event()

    def slow(update):  # the viewer drawing for half a second
        if update.result is not None:
            busy.set()
            time.sleep(0.5)

    got, feed = _run(service, source, slow)
    s = feed.stats
    assert busy.is_set() and s.state == "ended"
    assert s.received == s.taken == 4
    assert s.dropped >= 1  # frames came while the fit (and the consumer) ran
    assert s.fitted + s.dropped + s.skipped + s.stale == 4  # every frame accounted for
    assert feed.buffer.most_held == feed.buffer.capacity == 1  # never more waited
    assert s.fitted == sum(u.result is not None for u in got)


def test_every_n_takes_every_other_frame(service, live_bag):
    source = LiveSource.recording(live_bag, TOPICS, speed=0.25)
    got, feed = _run(service, source, every=2)
    assert feed.stats.received == 4 and feed.stats.taken == 2
    indices = [u.result.index for u in got if u.result is not None]
    assert indices and set(indices) <= {0, 2}


def test_frames_without_a_pose_are_skipped_with_their_reason(service, live_bag):
    topics = FrameTopics(TOPICS.depth, TOPICS.info, "world")  # not in the tf tree
    got, feed = _run(service, LiveSource.recording(live_bag, topics, speed=20.0))
    s = feed.stats
    assert s.state == "ended" and s.fitted == 0 and s.skipped + s.dropped == 4
    assert s.skipped >= 1 and "'world'" in s.last_skip[1]


def test_a_looped_recording_runs_until_stopped(service, live_bag):
    source = LiveSource.recording(live_bag, TOPICS, speed=2.0, loop=True)  # 20 Hz, 4 frames
    service.live_source = source
    got: list = []
    feed = service.live_feed(MODEL, got.append)
    wait = time.monotonic() + 30
    while feed.stats.received < 10 and time.monotonic() < wait:  # past its end twice
        time.sleep(0.05)
    assert feed.running and feed.stats.received >= 10
    assert feed.stop(timeout=60.0) and not feed.running
    n, received = len(got), feed.stats.received
    time.sleep(0.3)
    assert (len(got), feed.stats.received) == (n, received)  # nothing after stop
    assert feed.stats.state == "stopped" and feed.stats.fitted >= 1
    s = feed.stats
    assert s.taken == received and s.fitted + s.dropped + s.skipped + s.stale <= received


def test_without_a_camera_or_a_source_the_messages_say_so(service, live_bag):
    got, feed = _run(service, LiveSource.realsense(np.eye(4).tolist()), timeout=30.0)
    assert feed.stats.state == "failed" and got[-1].stats.state == "failed"
    assert ("pyrealsense2" in feed.stats.message
            or "no RealSense camera" in feed.stats.message), feed.stats.message
    service.live_source = None
    with pytest.raises(NotFoundError, match="--live-source"):
        service.live_feed(MODEL, print)
    with pytest.raises(InvalidInputError, match="its topics"):  # the topics it has
        LiveSource.recording(live_bag, FrameTopics("/nope", TOPICS.info, "base_link")).check()
    service.live_source = LiveSource.recording(live_bag, TOPICS)
    with pytest.raises(InvalidInputError, match="every"):
        service.live_feed(MODEL, print, every=0)
    with pytest.raises(NotFoundError):
        service.live_feed("no_such_model", print)


def _wait(what, timeout=60.0):
    end = time.monotonic() + timeout
    while not what():
        assert time.monotonic() < end, "timed out"
        time.sleep(0.02)


def _alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:  # a zombie (exited, not yet reaped) is not alive
        return f.read().rsplit(")", 1)[1].split()[0] != "Z"


def _children():
    """PIDs of this process's live child processes (the fit workers)."""
    me, out = str(os.getpid()), set()
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if fields[1] == me and fields[0] != "Z":
                out.add(int(d))
    return out


def test_close_stops_a_running_feed_before_the_workers(live_bag, tmp_path, caplog):
    """A fit in flight when the service closes: the feed stops first, no fit worker is
    started again after the close (none is alive after it), nothing logs a traceback."""
    before = _children()
    svc = Service(tmp_path / "models", shipped_dir=SHIPPED_MODELS_DIR, max_concurrent_fits=1,
                  fit_timeout_s=60, queue_timeout_s=60,
                  live_source=LiveSource.recording(live_bag, TOPICS, speed=20.0, loop=True))
    feed = svc.live_feed(MODEL, lambda u: None)
    _wait(lambda: feed.stats.fitted >= 1)
    _wait(lambda: svc.busy()["running_fits"] == 1)  # the next fit is in flight
    pids = {w.pid for w in svc._pool.workers} - {None}
    with caplog.at_level("WARNING", logger="shapespace.service"):
        svc.close()
        assert not feed.running and feed.stats.state == "stopped"
        assert feed.join(5.0)  # its threads ended within the close
        time.sleep(0.5)
    assert pids and not any(_alive(p) for p in pids)
    assert all(w.pid is None for w in svc._pool.workers)
    assert _children() - before == set(), "a fit worker outlived the close"
    assert not [r for r in caplog.records if r.exc_info or r.levelname == "ERROR"]


def test_a_failing_fit_is_a_skip_said_in_the_panel(live_bag):
    """A fit that raises something unexpected (a bug) is counted as a skipped frame with
    ``internal error: ...``, never a fit thread that ends while the feed says running."""
    def broken(frame):
        raise RuntimeError("boom")

    got: list = []
    feed = LiveFeed(broken, LiveSource.recording(live_bag, TOPICS, speed=20.0), got.append).start()
    assert feed.join(60.0)
    s = feed.stats
    assert s.state == "ended" and got[-1].stats.state == "ended"
    assert s.skipped >= 1 and s.last_skip[1] == "internal error: RuntimeError: boom"
    assert s.skipped + s.dropped == 4


def _user_copy(tmp_path):
    models = tmp_path / "models"
    models.mkdir()
    shutil.copytree(SHIPPED_MODELS_DIR / MODEL, models / MODEL)
    return models


def test_a_rewritten_model_is_fitted_from_the_next_frame(live_bag, tmp_path):
    """The model's folder rewritten while the feed runs (refresh loads a new entry): the
    next results carry the new folder's grasps, not the old entry's."""
    models = _user_copy(tmp_path)
    grasps = json.loads((models / MODEL / GRASPS_FILE).read_text())
    assert len(grasps["grasps"]) >= 2
    with Service(models, max_concurrent_fits=1, fit_timeout_s=60, queue_timeout_s=60,
                 live_source=LiveSource.recording(live_bag, TOPICS, speed=2.0, loop=True)) as svc:
        got: list = []
        feed = svc.live_feed(MODEL, got.append)
        # a fit is counted before its result is handed on: wait for the result itself
        _wait(lambda: any(u.result is not None for u in got))
        first = [u.result for u in got if u.result is not None][0]
        assert len(first.grasps) == len(grasps["grasps"])
        # the folder rewritten (as a training run rewrites it): one grasp, new arrays
        one = {**grasps, "grasps": grasps["grasps"][:1]}
        (models / MODEL / GRASPS_FILE).write_text(json.dumps(one))
        arrays = models / MODEL / "arrays.npz"
        os.utime(arrays, (arrays.stat().st_atime, arrays.stat().st_mtime + 5))
        assert svc.refresh_models() == [MODEL]
        n = len(got)
        _wait(lambda: sum(u.result is not None for u in got[n:]) >= 2)
        feed.stop(timeout=60.0)
        late = [u.result for u in got[n:] if u.result is not None][-1]
        assert len(late.grasps) == 1


def test_a_removed_model_ends_the_feed_with_a_message(live_bag, tmp_path):
    models = _user_copy(tmp_path)
    with Service(models, max_concurrent_fits=1, fit_timeout_s=60, queue_timeout_s=60,
                 live_source=LiveSource.recording(live_bag, TOPICS, speed=2.0, loop=True)) as svc:
        got: list = []
        feed = svc.live_feed(MODEL, got.append)
        _wait(lambda: feed.stats.fitted >= 1)
        shutil.rmtree(models / MODEL)
        assert feed.join(60.0), "the feed went on without its model"
        s = feed.stats
        assert s.state == "failed" and got[-1].stats.state == "failed"
        assert f"model {MODEL!r} was removed" in s.message, s.message


def test_feeds_are_bounded_to_leave_a_worker_for_other_fits(live_bag, tmp_path):
    """With 2 fit workers one feed runs; a second is refused (busy) until the first stops."""
    with Service(tmp_path / "models", shipped_dir=SHIPPED_MODELS_DIR, max_concurrent_fits=2,
                 fit_timeout_s=60, queue_timeout_s=60,
                 live_source=LiveSource.recording(live_bag, TOPICS, speed=0.5, loop=True)) as svc:
        feed = svc.live_feed(MODEL, lambda u: None)
        with pytest.raises(ServiceBusyError, match="1 live feed already running"):
            svc.live_feed(MODEL, lambda u: None)
        assert feed.stop(timeout=60.0)
        svc.live_feed(MODEL, lambda u: None).stop()  # room again

"""The viewer's live feed in a real headless Chromium against the real app ``shapespace
serve`` runs, its live source a ROS 2 bag (written with rosbags: rendered frames of a
held-out mug, the camera moving on a tf tree) replayed as a camera, looped: Start in the
Complete tab's Live camera folder draws the newest completed frames in the base frame
(observed points, completed shape and surface, grasp frames where ``shapespace track`` puts
them, the camera's frustum at its pose, the verdict label), and Stop ends the feed: no frame
is drawn after it. A RealSense source without ``pyrealsense2`` (or a camera) is an error in
the panel; closing the browser tab stops a running feed.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest
from _robot_bags import TOPICS
from shapespace.core.space.store import SHIPPED_MODELS_DIR

from tests.app.viewer.test_viewer_browser import (
    CHROMIUM,
    CHROMIUM_FLAGS,
    SHOTS,
    _free_port,
    button,
    settle,
    shot,
    tab,
    wait_for,
)

pytestmark = pytest.mark.browser

MODEL = "mug"  # the model live_track (conftest.py) tracks with
SPEED = 0.1  # a frame a second, looped: the feed runs until Stop is pressed


@pytest.fixture(scope="module")
def source(live_bag):
    from shapespace.app.service import LiveSource

    out = LiveSource.recording(live_bag, TOPICS, speed=SPEED, loop=True)
    out.check()
    return out


@pytest.fixture(scope="module")
def live_app(source, tmp_path_factory):
    """The app of ``shapespace serve --live-source BAG ...`` (uvicorn in a thread)."""
    import uvicorn
    from shapespace.app.cli.serve import create_serving_app
    app = create_serving_app(tmp_path_factory.mktemp("models"), shipped_dir=SHIPPED_MODELS_DIR,
                             viewer_port=0, live_source=source, default_model=MODEL)
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=_free_port(),
                                           log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    wait_for(lambda: server.started, 30, "uvicorn to start")
    app.state.service.warm_up()
    yield app.state.viewer, app.state.service
    server.should_exit = True
    thread.join(timeout=20)


@pytest.fixture(scope="module")
def page_session(live_app):
    from playwright.sync_api import sync_playwright

    live_app, _ = live_app
    SHOTS.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), headless=True,
                                     args=CHROMIUM_FLAGS)
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        page.route("**/*", lambda r: r.continue_() if r.request.url.startswith(
            ("http://127.0.0.1", "ws://127.0.0.1", "data:", "blob:")) else r.abort())
        page.goto(f"http://127.0.0.1:{live_app.port}/?hideViserLogo")
        session = wait_for(lambda: next(iter(live_app.sessions.values()), None), 30,
                           "a session")
        page.get_by_text("Connected").wait_for(timeout=30_000)
        session.client.get_render(120, 160)  # the scene has rendered
        close = page.locator(".mantine-Notification-closeButton")
        if close.count():
            close.first.click()
        yield page, session, live_app
        browser.close()


def open_live(page) -> None:
    """The Complete tab with its Live camera folder open (each test can run on its own)."""
    tab(page, "Complete")
    if not button(page, "Start live feed").is_visible():
        page.get_by_text("Live camera", exact=True).first.click()  # open the folder
    button(page, "Start live feed").wait_for(timeout=5000)


def _poses(result):
    return [p for g in result.grasps for p in g.poses]


def test_live_feed_draws_tracks_results_and_stops(page_session, live_track):
    page, session, _ = page_session
    tracked = {r.index: r for r in live_track.results}  # ``shapespace track``'s, by index
    live = session.complete.live
    assert session.model_name == MODEL
    open_live(page)
    page.get_by_text("replayed at 0.1×, looped").wait_for(timeout=5000)  # the source, named
    button(page, "Start live feed").click()
    wait_for(lambda: live.shown >= 2, 60, "two live frames drawn")
    page.get_by_text("frames/s shown").first.wait_for(timeout=10_000)
    assert live.running and live.start_button.disabled
    shot(page, "live_feed_running")
    button(page, "Stop live feed").click()
    wait_for(lambda: not live.running, 10, "the feed to stop")
    assert live.feed.join(60.0), "the feed's threads did not end"
    settle(session)
    drawn, result = live.shown, live.last.result
    stats = live.feed.stats
    assert stats.state == "stopped" and stats.fitted >= 2
    want = tracked[result.index]

    # grasp frames where track puts them (base frame), within 1 mm
    L = session.layers
    got = np.asarray(L.axes_node.batched_positions, dtype=float)
    expected = np.array([p.position for p in _poses(want)])
    assert got.shape == expected.shape and len(expected) > 0
    assert np.abs(got - expected).max() < 1e-3
    assert L.axes_node.visible
    # the completed shape (green points and surface) and the observed points, base frame
    np.testing.assert_allclose(session.shape_points, want.completed, atol=1e-6)
    assert L.shape_pc.visible and L.surface.node is not None
    assert np.abs(L.surface.vertices - want.mesh_vertices).max() < 1e-6
    from scipy.spatial import cKDTree

    d, _ = cKDTree(want.observed).query(np.asarray(L.observed_pc.points, float))
    assert len(d) > 100 and d.max() < 1e-5  # every blue point is one track saw
    assert L.observed_pc.visible
    # the camera's frustum at its pose, the verdict label over the shape
    frustum = session.complete.depth.frustum
    np.testing.assert_allclose(frustum.position, want.camera_pose[:3, 3], atol=1e-6)
    assert live.label.text.startswith(f"frame {result.index}: ")
    assert "frames/s" in live.label.text
    img = session.client.get_render(240, 320)
    green = (img[..., 1] > 120) & (img[..., 0] < 140) & (img[..., 2] < 140)
    assert green.sum() > 100, "the completed shape is not in view"
    page.get_by_text("Stopped.").wait_for(timeout=5000)
    shot(page, "live_feed_stopped")

    received = stats.received
    page.wait_for_timeout(1500)  # the source would have sent another frame
    assert live.shown == drawn and live.feed.stats.received == received
    assert not live.start_button.disabled and live.stop_button.disabled


def test_without_a_camera_the_panel_says_so(page_session, live_app, source):
    from shapespace.app.service import LiveSource

    page, session, _ = page_session
    live = session.complete.live
    _, service = live_app
    service.live_source = LiveSource.realsense(np.eye(4).tolist())  # as --live-source realsense
    try:
        open_live(page)
        button(page, "Start live feed").click()
        wait_for(lambda: live.feed.stats.state == "failed", 30, "the camera to fail")
        text = live.feed.stats.message
        assert "pyrealsense2" in text or "no RealSense camera" in text, text
        page.get_by_text(text).wait_for(timeout=5000)  # in the panel, as an error
        wait_for(lambda: not live.start_button.disabled and live.stop_button.disabled, 5,
                 "Start offered again")
    finally:
        service.live_source = source


def test_a_feed_beyond_the_bound_is_refused_in_the_panel(page_session, live_app):
    """Another tab's feed holds the one feed 2 fit workers allow: Start says busy."""
    page, session, _ = page_session
    live = session.complete.live
    _, service = live_app
    open_live(page)
    other = service.live_feed(MODEL, lambda u: None)  # as another tab's Start
    try:
        button(page, "Start live feed").click()
        wait_for(lambda: "already running" in live.info.content, 10, "the refusal")
        page.get_by_text("1 live feed already running").first.wait_for(timeout=5000)
        assert not live.running and not live.start_button.disabled
    finally:
        assert other.stop(timeout=60.0)


def test_a_model_added_while_serving_joins_the_live_list(page_session, live_app):
    import shutil

    _, session, _ = page_session
    _, service = live_app
    shutil.copytree(SHIPPED_MODELS_DIR / MODEL, service.models_dir / "mug_added")
    assert service.refresh_models() == ["mug_added"]
    live = session.complete.live
    wait_for(lambda: "mug_added" in live.model.options, 10, "the Live model list")
    assert live.model.value == MODEL and session.model_name == MODEL


def test_closing_the_tab_stops_the_feed(page_session, live_app):
    page, session, viewer = page_session
    live = session.complete.live
    open_live(page)
    button(page, "Start live feed").click()
    wait_for(lambda: live.shown >= 1, 60, "a live frame drawn")
    feed = live.feed
    page.close()
    # the disconnect drops the session from the list first and closes it (the feed) after
    wait_for(lambda: session.client.client_id not in viewer.sessions and not feed.running, 10,
             "the disconnect to stop the feed")
    assert not feed.running and feed.join(60.0), "the feed's threads did not end"
    assert feed.stats.state == "stopped"

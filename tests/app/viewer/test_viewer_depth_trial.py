# ruff: noqa: F811 - the fixtures imported from test_viewer_browser are test arguments
"""The Complete tab in a real headless Chromium: Try grasp on a
simulated view plays the MuJoCo trial back and says its outcome; an uploaded depth frame is
shown as an image with its mask, the camera as a frustum, and completed in the camera frame.

Shares the fixtures of ``test_viewer_browser`` (the served app, one page).
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from tests.app.viewer.test_viewer_browser import (  # noqa: F401 - fixtures
    app_server,
    browser_page,
    button,
    choose,
    models_dir,
    set_checkbox,
    shot,
    tab,
    text_box,
    upload_file,
    wait_for,
)

pytestmark = pytest.mark.browser


def _node_position(node) -> np.ndarray:
    return np.asarray(node.position, dtype=float).copy()


def test_try_grasp_on_a_simulated_view_plays_back(browser_page):
    from shapespace.core.transforms import quaternion_to_matrix

    page, session, _ = browser_page
    tab(page, "Complete")
    choose(page, "Source", "new random instance")
    wait_for(lambda: session.complete.view_source.value == "new random instance", 5, "source")
    old = session.observed
    button(page, "Make view").click()
    wait_for(lambda: session.observed is not old, 30, "the view")
    trial = session.complete.trial
    assert session.complete.true_object is not None
    assert trial.button.disabled  # nothing completed yet
    button(page, "Complete shape").click()
    wait_for(lambda: session.result is not None, 90, "the completion")
    page.get_by_text("Try grasp runs on the true mesh").first.wait_for(timeout=10_000)
    names = [g["name"] for g in session.result["grasps"]]
    grasp = "handle" if "handle" in names else names[0]
    choose(page, "Grasp to try", grasp)
    wait_for(lambda: trial.grasp.value == grasp, 5, "the grasp")
    button(page, "Try grasp").click()
    wait_for(lambda: trial.last is not None, 180, "the trial")
    out = trial.last
    assert out["outcome"] in ("success", "failure") and out["grasp"] == grasp
    # the outcome in plain words in the panel
    head = "Success" if out["outcome"] == "success" else "Failure"
    page.get_by_text(f"{head} — grasp").first.wait_for(timeout=10_000)
    # the playback runs: the slider and the bodies move
    pb = trial.playback
    first = pb.shown_index
    wait_for(lambda: pb.shown_index > first + 10, 10, "the playback to advance")
    travel = next(p["time"] for p in out["phases"] if p["name"] == "close")
    wait_for(lambda: pb.trajectory.times[pb.shown_index] > travel, 15, "the hand to travel")
    assert pb.time_slider.value > 0.0
    page.get_by_text("t = ").first.wait_for(timeout=5000)
    # scrubbing pauses; Play plays from there, Pause stops the clock
    pb.time_slider.value = 0.0  # as a client edit would (fires on_update)
    # (generous waits: a click travels through a browser drawing the playback at 25 frames/s,
    # which on a loaded 2-core machine can take seconds)
    wait_for(lambda: not pb.playing and pb.shown_index == 0, 15, "the scrub to pause")
    button(page, "Play").click()
    wait_for(lambda: pb.playing, 15, "play")
    button(page, "Pause").click()
    wait_for(lambda: not pb.playing, 15, "the pause")
    k = pb.shown_index
    time.sleep(0.5)
    assert pb.shown_index == k
    # independent check: at the close phase the hand is at the warped grasp pose of the
    # shown fit (view frame), mapped into the mesh frame by the view's misalignment
    T = np.asarray(trial.last_object.to_observation)
    close = next(p["time"] for p in out["phases"] if p["name"] == "close")
    kc = pb.trajectory.index_at(close)
    want = next(p for g in session.result["grasps"] if g["name"] == grasp
                for p in g["poses"] if p["name"] == "grasp")
    hand_view = T[:3, :3] @ pb.trajectory.hand_pos[kc] + T[:3, 3]
    assert np.linalg.norm(hand_view - np.asarray(want["position"])) < 0.005
    R_view = T[:3, :3] @ quaternion_to_matrix(pb.trajectory.hand_quat[kc])
    R_want = quaternion_to_matrix(np.asarray(want["quaternion"]))
    assert np.degrees(np.arccos(np.clip((np.trace(R_view.T @ R_want) - 1) / 2, -1, 1))) < 3
    # scrubbing the slider shows that moment
    pb.time_slider.value = close  # as a client edit would (fires on_update)
    wait_for(lambda: pb.shown_index == kc, 5, "the scrubbed sample")
    # the hand node is drawn where it was recorded, 10 cm from where it started
    np.testing.assert_allclose(_node_position(pb.nodes["hand"]), pb.trajectory.hand_pos[kc],
                               atol=1e-6)
    assert np.linalg.norm(pb.trajectory.hand_pos[kc] - pb.trajectory.hand_pos[0]) > 0.05
    pb.time_slider.value = 0.0
    wait_for(lambda: pb.shown_index == 0, 5, "the start")
    np.testing.assert_allclose(_node_position(pb.nodes["hand"]), pb.trajectory.hand_pos[0],
                               atol=1e-6)
    pb.time_slider.value = close
    wait_for(lambda: pb.shown_index == kc, 5, "the grasp moment again")
    shot(page, "10_try_grasp")


def test_stands_as_canonical_puts_a_hidden_handle_on_its_true_side(browser_page):
    """A new mug seen from 26° off straight behind its handle (no tilt, noise or shift): the
    view hides the handle. With "Stands as canonical" ticked, the fit keeps the free yaw
    nearest to the canonical one (its note says so) and the warped handle grasp lands on the
    true mesh's handle side (+x of the body's axis, the generator's convention)."""
    page, session, _ = browser_page
    c = session.complete
    tab(page, "Complete")
    choose(page, "Source", "new random instance")
    wait_for(lambda: c.view_source.value == "new random instance", 5, "source")
    before = [(h, h.value) for h in (c.view_azimuth, c.view_elevation, c.view_noise,
                                     c.view_shift, c.view_tilt)]
    try:
        for h, v in ((c.view_azimuth, -155.0), (c.view_elevation, 5.0), (c.view_noise, 0.0),
                     (c.view_shift, 0.0), (c.view_tilt, 0.0)):
            h.value = v  # as a client edit would
        set_checkbox(page, c.fit_prior, "Stands as canonical", True)
        old = session.observed
        button(page, "Make view").click()
        wait_for(lambda: session.observed is not old, 30, "the view")
        # the view's callback ends with its "ready" message; a click before it, or while an
        # earlier fit still runs, may be taken for the earlier observation or ignored
        wait_for(lambda: any("Observed cloud ready" in m for m in session.messages[-3:])
                 and not c._fitting and not c.complete_button.disabled, 30, "the view shown")
        old_result = session.result
        button(page, "Complete shape").click()
        wait_for(lambda: session.result is not None and session.result is not old_result, 90,
                 lambda: f"the completion (the panel says {c.fit_info.content!r}; the last "
                 f"messages: {session.messages[-3:]!r})")
        notes = " ".join(session.result["notes"])
        assert "nearest to the canonical orientation" in notes, notes
        vertices = np.asarray(c.true_object.vertices, dtype=float)
        base = vertices[vertices[:, 2] < vertices[:, 2].min() + 0.003]  # the body's foot
        axis = base[:, :2].mean(axis=0)
        (g,) = [g for g in session.result["grasps"] if g["name"] == "handle"]
        T = np.asarray(c.true_object.to_observation)  # mesh -> view (identity: no tilt)
        p = np.linalg.solve(T[:3, :3], np.asarray(g["poses"][-1]["position"]) - T[:3, 3])
        x, y = p[:2] - axis
        assert abs(np.degrees(np.arctan2(y, x))) < 15.0
    finally:
        set_checkbox(page, c.fit_prior, "Stands as canonical", False)
        for h, v in before:
            h.value = v


def test_sensor_position_of_an_uploaded_cloud_reaches_the_fit(browser_page, tmp_path):
    """An uploaded cloud in camera coordinates of a mug seen from behind its handle: typing
    the sensor's position ("0 0 0") into "Sensor at" gives the fit the viewpoint (its note
    says so, and it sweeps the hidden handle's yaw by free space); a malformed entry is
    reported in the panel and fits nothing."""
    from shapespace.core.data.categories import CATEGORIES, instance_params
    from shapespace.core.data.io import cloud_to_bytes
    from shapespace.core.data.sampling import partial_view, view_eye

    page, session, _ = browser_page
    c = session.complete
    mesh = CATEGORIES["mug"].make_mesh(instance_params("mug", 2, 1000))  # handle at +x
    d = np.array([-1.0, 0.0, 0.1])
    pts = partial_view(mesh, d) - view_eye(mesh, d)  # camera coordinates: the sensor at 0
    path = tmp_path / "behind.ply"
    path.write_bytes(cloud_to_bytes(pts, "ply"))
    tab(page, "Complete")
    upload_file(page, path)
    wait_for(lambda: session.observed is not None and len(session.observed) == len(pts)
             and "Observed cloud ready" in session.messages[-1], 20, "the upload")
    box = text_box(page, "Sensor at (m)")
    try:
        box.fill("0 0")
        box.press("Enter")
        wait_for(lambda: c.fit_sensor.value == "0 0", 5, "the sensor field")
        button(page, "Complete shape").click()
        page.get_by_text("Sensor at: expected three numbers").first.wait_for(timeout=10_000)
        assert session.result is None
        box.fill("0, 0, 0")
        box.press("Enter")
        wait_for(lambda: c.fit_sensor.value == "0, 0, 0", 5, "the sensor field")
        button(page, "Complete shape").click()
        wait_for(lambda: session.result is not None, 90, "the completion")
        notes = " ".join(session.result["notes"])
        assert "given viewpoint)" in notes and "free space:" in notes, notes
    finally:
        c.fit_sensor.value = ""


@pytest.fixture(scope="module")
def frame_files(tmp_path_factory):
    """A rendered Kinect-like frame of a held-out mug on a table, seen from the side and
    above, with its intrinsics and camera pose (as a robot would save them)."""
    from shapespace.core.data.categories import CATEGORIES
    from shapespace.core.perception import depth_sim
    from shapespace.core.perception.camera import look_at

    tmp = tmp_path_factory.mktemp("depth")
    mug = CATEGORIES["mug"]
    params = mug.sample_params(np.random.default_rng(1001))
    placed, _ = depth_sim.place_on_table(mug.make_mesh(params), xy=(0.02, 0.01))
    pose = look_at((0.35, -0.30, 0.45), (0.0, 0.0, 0.05))
    frame = depth_sim.render_frame(placed, pose, rng=np.random.default_rng(3))
    (tmp / "d.png").write_bytes(depth_sim.depth_png(frame.depth))
    intr = depth_sim.KINECT
    (tmp / "cam.json").write_text(json.dumps(
        {"width": intr.width, "height": intr.height, "k": intr.matrix.ravel().tolist()}))
    (tmp / "pose.json").write_text(json.dumps({"matrix": pose.tolist()}))
    return tmp, frame


def test_depth_frame_upload_shows_image_frustum_and_completes(browser_page, frame_files):
    page, session, _ = browser_page
    tmp, frame = frame_files
    tab(page, "Complete")
    page.get_by_text("Depth frame", exact=True).first.click()  # open the folder
    depth = session.complete.depth
    upload_file(page, tmp / "d.png", "Upload depth image")
    wait_for(lambda: depth.frame.depth is not None, 10, "the depth upload")
    upload_file(page, tmp / "pose.json", "Upload camera pose (optional)")
    wait_for(lambda: depth.frame.camera_pose is not None, 10, "the pose upload")
    old = session.observed
    upload_file(page, tmp / "cam.json", "Upload intrinsics")
    wait_for(lambda: session.observed is not old and session.complete.kind == "depth", 20,
             "the frame to be shown")
    # the frame is an image in the panel and the camera a frustum where its pose puts it:
    # with a camera pose the scene is the base frame (the table down)
    assert depth.image.visible and depth.frustum is not None
    np.testing.assert_allclose(depth.frustum.position, frame.camera_pose[:3, 3], atol=1e-6)
    img = page.locator("img[src^='data:'], img[src^='blob:']")
    wait_for(lambda: img.count() > 0, 10, "the frame image in the page")
    h, w = frame.depth.shape
    valid = np.isfinite(frame.depth) & (frame.depth > 0)
    assert len(session.observed) == int(valid.sum())  # every valid pixel, back-projected
    button(page, "Complete shape").click()
    wait_for(lambda: session.result is not None, 90, "the depth completion")
    out = session.result
    assert out["frame"] == "camera" and out["base"]["frame"] == "base"
    assert out["up_source"] == "camera pose"
    # the mask used: red in the image, and the blue points are exactly its pixels
    mask_px = int(out["mask"]["pixels"])
    assert len(session.observed) == mask_px and 0.1 * h * w > mask_px > 100
    # the observed mug pixels in the image are tinted red
    shown = np.asarray(depth.image.image)
    assert shown.shape[:2] == (h, w)
    from shapespace.app.viewer.depth_upload import mask_from_json

    m = mask_from_json(out["mask"])
    red = (shown[..., 0].astype(int) - shown[..., 1]) > 60
    assert red[m].mean() > 0.95 and red[~m].mean() < 0.01
    # the completed shape is drawn in the camera frame, around the observed points
    centre = session.observed.mean(axis=0)
    wait_for(lambda: np.linalg.norm(session.shape_points.mean(axis=0) - centre) < 0.05, 10,
             "the completed shape on the observed points")
    in_camera = np.linalg.solve(frame.camera_pose[:3, :3], centre - frame.camera_pose[:3, 3])
    assert in_camera[2] > 0.3  # in front of the camera
    assert abs(centre[2] - 0.05) < 0.06  # on the table (z = 0) of the base frame
    card = session.complete.result_card.content
    assert "shapespace-badge" in card
    page.get_by_text("Depth frame completed").first.wait_for(timeout=5000)
    # the trial on an upload runs on the completed mesh (the model has a surface), and says so
    session.complete.trial.refresh()
    assert "the completed mesh" in session.complete.trial.info.content
    shot(page, "11_depth_frame")

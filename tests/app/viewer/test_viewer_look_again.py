# ruff: noqa: F811 - the fixtures imported from test_viewer_browser are test arguments
"""Look again, surfaces and real frames in a real headless Chromium against the real app:
a simulated depth scene completed, flagged, its proposed view taken and both frames fitted as
one (the fused result shown in the base frame); the completed shape drawn as a shaded surface
with the error colours on it; a real depth frame (``../shared/data/real``, skipped when
absent) shown table-down, framed on the completed mug with the camera's picture out of the
way, its colour image in the panel.

Shares the fixtures of ``test_viewer_browser`` (the served app, one page).
"""

from __future__ import annotations

import numpy as np
import pytest

from tests.app.viewer.test_viewer_browser import (  # noqa: F401 - fixtures
    app_server,
    browser_page,
    button,
    models_dir,
    set_checkbox,
    shot,
    tab,
    upload_file,
    wait_for,
)
from tests.conftest import SHARED

pytestmark = pytest.mark.browser

REAL = SHARED / "data" / "real" / "6dof_graspnet"


def _segment_distance(p: np.ndarray, q: np.ndarray, c: np.ndarray) -> float:
    """Distance from point ``c`` to the segment ``p``–``q`` (closed form)."""
    d = q - p
    t = float(np.clip(np.dot(c - p, d) / np.dot(d, d), 0.0, 1.0))
    return float(np.linalg.norm(p + t * d - c))


def _frustum_radius(node) -> float:
    """Radius about its apex of the sphere holding a viser frustum and its picture: the far
    corners are at scale · (±tan(fov/2)·aspect, ±tan(fov/2), 1)."""
    y = np.tan(0.5 * float(node.fov))
    return float(node.scale) * float(np.sqrt(1.0 + y**2 + (y * float(node.aspect))**2))


def _check_framing(session, frustums) -> None:
    """The client's camera looks at the completed shape from a sensible distance, and no
    camera frustum (with or without its picture) stands between it and the object."""
    shape = np.asarray(session.shape_points, dtype=float)
    centre = (shape.min(axis=0) + shape.max(axis=0)) / 2.0
    radius = float(np.linalg.norm(shape.max(axis=0) - shape.min(axis=0)) / 2.0)
    cam = session.client.camera

    def settled() -> bool:
        return np.linalg.norm(np.asarray(cam.look_at, float) - centre) < 0.5 * radius

    wait_for(settled, 10, "the camera to look at the completed shape")
    position = np.asarray(cam.position, dtype=float)
    dist = float(np.linalg.norm(position - np.asarray(cam.look_at, float)))
    assert 1.2 * radius < dist < 8.0 * radius, (dist, radius)
    for node in frustums:
        apex = np.asarray(node.position, dtype=float)
        assert _segment_distance(position, centre, apex) > _frustum_radius(node), node


def test_take_this_view_fits_both_frames_and_shows_the_fused_result(browser_page):
    """A mug seen from behind its handle (the body hides it) in a simulated scene: the
    completion is flagged with a proposed camera; Take this view renders it and both frames
    are fitted as one in the base frame. The fused handle grasp lies on the true handle's
    side (+x of the placed mug's axis, the generator's convention)."""
    page, session, _ = browser_page
    c = session.complete
    la = c.look_again
    tab(page, "Complete")
    page.get_by_text("Look again", exact=True).first.click()  # open the folder
    before = [(h, h.value) for h in (c.view_azimuth, c.view_elevation, c.view_seed)]
    try:
        for h, v in ((c.view_azimuth, 180.0), (c.view_elevation, 30.0), (c.view_seed, 0)):
            h.value = v  # as a client edit would
        button(page, "Simulate a depth frame").click()
        wait_for(lambda: c.kind == "depth" and la.scene_frame is not None
                 and c.depth.frame is la.scene_frame and "true shape" in session.references,
                 30, "the simulated frame")
        pose = np.asarray(la.scene_frame.camera_pose, dtype=float)
        # the scene stands in the base frame: the camera where its pose says, no picture
        np.testing.assert_allclose(c.depth.frustum.position, pose[:3, 3], atol=1e-6)
        assert c.depth.picture_image() is None and not c.depth.picture.value
        button(page, "Complete shape").click()
        wait_for(lambda: session.result is not None, 90, "the first completion")
        first = session.result
        assert first["frame"] == "camera" and first["suspect"], first["reasons"]
        assert first["next_view"] is not None
        wait_for(lambda: c.depth.next_frustum is not None, 10, "the proposed camera drawn")
        proposal = np.asarray(first["next_view"]["camera_pose"], dtype=float)
        # the green frustum stands at the proposed camera (base frame)
        np.testing.assert_allclose(c.depth.next_frustum.position, proposal[:3, 3], atol=1e-6)
        take = button(page, "Take this view")
        wait_for(lambda: take.is_enabled(), 10, "Take this view to be offered")
        take.click()
        wait_for(lambda: session.result is not None and session.result is not first
                 and session.result.get("frame") == "base", 120, "the fused completion")
        out = session.result
        assert out["frames"] == 2 and c.kind == "frames"
        np.testing.assert_allclose(la.fitted[1].camera_pose, proposal, atol=1e-12)
        page.get_by_text("Fused result: 2 depth frames").first.wait_for(timeout=10_000)
        # two cameras drawn where their poses are
        positions = sorted(tuple(np.round(f.position, 6)) for f in la.frustums)
        assert positions == sorted(tuple(np.round(p[:3, 3], 6)) for p in (pose, proposal))
        # the shown shape is the fused one (base frame), on the true mug
        wait_for(lambda: np.linalg.norm(session.shape_points.mean(axis=0)
                                        - np.mean(out["points"], axis=0)) < 1e-6, 10,
                 "the fused shape drawn")
        truth = session.references["true shape"].points
        from scipy.spatial import cKDTree

        d, _ = cKDTree(truth).query(session.shape_points)
        assert np.median(d) < 0.006, np.median(d)
        verts = np.asarray(la.scene.mesh.vertices)
        base = verts[verts[:, 2] < verts[:, 2].min() + 0.003]  # the body's foot
        axis = base[:, :2].mean(axis=0)
        (g,) = [g for g in out["grasps"] if g["name"] == "handle"]
        x, y = np.asarray(g["poses"][-1]["position"])[:2] - axis
        assert abs(np.degrees(np.arctan2(y, x))) < 20.0
        _check_framing(session, la.frustums)
        shot(page, "20_look_again_fused")
    finally:
        for h, v in before:
            h.value = v


def test_the_completed_shape_is_a_surface_with_error_colours(browser_page):
    """Continues from the fused result: a shaded surface through the fit (on the true mug),
    points an optional layer; with error colours each vertex coloured as the points layer
    colours a point at the same distance."""
    from shapespace.app.viewer.overlay import distance_colors, scale_max_mm

    page, session, _ = browser_page
    L = session.layers
    surface = L.surface
    assert session.result is not None and session.model.surface is not None
    wait_for(lambda: surface.node is not None, 10, "the surface")
    assert len(surface.faces) == len(session.model.surface.faces)
    truth = session.references["true shape"].points
    from scipy.spatial import cKDTree

    d_true, _ = cKDTree(truth).query(surface.vertices)
    assert np.median(d_true) < 0.006
    # the points are an optional layer; the surface stays
    set_checkbox(page, L.show_shape, "Shape / completed (green)", False)
    wait_for(lambda: not L.shape_pc.visible, 5, "the points hidden")
    assert surface.node is not None
    n = session.recomputes
    set_checkbox(page, L.show_error, "Error colours", True)
    # the recompute draws the surface's colours first, the points' after: wait for its end
    wait_for(lambda: surface.colors is not None and session.recomputes > n, 10,
             "the error colours on the surface and the points")
    ref = session.references[L.error_against.value]
    d, _ = cKDTree(ref.points).query(surface.vertices)
    want = distance_colors(d, scale_max_mm(L.radius))
    np.testing.assert_array_equal(surface.colors, want)
    # the same scale as the points: a point at a vertex's place gets that vertex's colour
    shown = L.shown_shape(session.shape_points)
    pc_colors = np.asarray(L.shape_pc.colors).reshape(-1, 3)
    dp, _ = cKDTree(ref.points).query(shown)
    np.testing.assert_array_equal(pc_colors, distance_colors(dp, scale_max_mm(L.radius)))
    assert len(np.unique(surface.colors, axis=0)) > 3  # coloured, not one colour
    shot(page, "21_surface_error_colours")
    set_checkbox(page, surface.show, "Completed surface", False)
    wait_for(lambda: surface.node is None, 5, "the surface off")
    set_checkbox(page, surface.show, "Completed surface", True)
    set_checkbox(page, L.show_error, "Error colours", False)
    set_checkbox(page, L.show_shape, "Shape / completed (green)", True)
    wait_for(lambda: surface.node is not None and surface.colors is None, 10, "plain again")


def test_a_real_frame_is_shown_table_down_and_framed_on_the_object(browser_page):
    """A real RealSense-class frame (no camera pose) with its published mask and colour
    image: after the completion the scene stands on the support plane (its up is +z), the
    client camera looks at the completed mug from a sensible distance, and the camera's
    frustum (its picture off by default) is not between them."""
    if not (REAL / "blue_mug_depth.npy").exists():
        pytest.skip(f"{REAL} not available")
    page, session, _ = browser_page
    c = session.complete
    depth = c.depth
    tab(page, "Complete")
    page.get_by_text("Depth frame", exact=True).first.click()  # open the folder
    upload_file(page, REAL / "blue_mug_rgb.png", "Upload colour image (optional)")
    wait_for(lambda: depth.rgb is not None and depth.rgb_image.visible, 10, "the colour image")
    assert depth.rgb.shape[:2] == (480, 640)
    # a fresh frame (no old pose) before the mask: a mask upload shows the frame it joins, so
    # the earlier test's simulated frame would be shown with it meanwhile (a stray observation)
    depth.frame = depth.frame.__class__()
    upload_file(page, REAL / "blue_mug_mask.png", "Upload mask (optional)")
    wait_for(lambda: depth.frame.mask is not None, 10, "the mask")
    upload_file(page, REAL / "blue_mug_depth.npy", "Upload depth image")
    wait_for(lambda: depth.frame.depth is not None, 10, "the depth")
    old = session.observed
    upload_file(page, REAL / "blue_mug_camera.json", "Upload intrinsics")
    wait_for(lambda: session.observed is not old and c.kind == "depth", 20, "the frame")
    button(page, "Complete shape").click()
    wait_for(lambda: session.result is not None, 90, "the completion")
    out = session.result
    assert out["camera_pose"] is None and out["up_source"] == "support plane"
    # table down: the answer's up (camera frame) is the displayed +z
    np.testing.assert_allclose(depth.display[:3, :3] @ np.asarray(out["up"]), [0, 0, 1],
                               atol=1e-9)
    wait_for(lambda: np.linalg.norm(session.shape_points.mean(axis=0)
                                    - session.observed.mean(axis=0)) < 0.05, 10,
             "the completed shape on the observed points")
    # the mug stands on the grid: its lowest point near the plane, the grid under it
    assert abs(float(out["contact"])) < 0.02
    assert depth.picture_image() is None  # the picture is off by default
    _check_framing(session, [depth.frustum])  # (the framing also places the grid)
    wait_for(lambda: _grid_z(session) <= session.shape_points[:, 2].min() + 1e-6, 10,
             "the grid under the mug")
    # the picture on: the colour image on a small frustum, still out of the way
    set_checkbox(page, depth.picture, "Picture on the camera", True)
    wait_for(lambda: depth.picture_image() is not None, 5, "the picture")
    _check_framing(session, [depth.frustum])
    set_checkbox(page, depth.picture, "Picture on the camera", False)
    shot(page, "22_real_frame_framed")


def _grid_z(session) -> float:
    return float(np.asarray(session.layers.grid_node.position)[2])

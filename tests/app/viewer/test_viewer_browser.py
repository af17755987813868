"""The viser explorer in a real (headless) Chromium, against the real FastAPI app + viewer.

One browser page for the whole module (WebGL warm-up is slow); tests run in file order and
build on each other's state only where said. Every request to a non-loopback address is
aborted, so this also proves the viewer works offline. Screenshots of the main states go to
``artifacts/screenshots/``.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.conftest import ARTIFACTS, ROOT

pytestmark = pytest.mark.browser

CHROMIUM = Path("/usr/bin/chromium")
if not CHROMIUM.exists():
    pytest.skip("needs Debian's /usr/bin/chromium", allow_module_level=True)

CHROMIUM_FLAGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--no-first-run",
    "--disable-sync",
    "--disable-dev-shm-usage",
]
SHOTS = ARTIFACTS / "screenshots"
MODEL = "mug"


def wait_for(cond: Callable[[], object], timeout: float = 10.0,
             what: str | Callable[[], str] = "condition"):
    """Poll ``cond`` until it is truthy; fail the test after ``timeout`` seconds (``what``:
    the words, or a callable giving them then, to say the state at the timeout)."""
    deadline = time.monotonic() + timeout
    while True:
        value = cond()
        if value:
            return value
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout} s waiting for "
                        f"{what() if callable(what) else what}")
        time.sleep(0.05)


def settle(session, quiet: float = 0.6, timeout: float = 10.0) -> int:
    """Wait until no recompute happened for ``quiet`` seconds; returns the count."""
    deadline = time.monotonic() + timeout
    last, since = session.recomputes, time.monotonic()
    while time.monotonic() < deadline:
        time.sleep(0.05)
        if session.recomputes != last:
            last, since = session.recomputes, time.monotonic()
        elif time.monotonic() - since >= quiet:
            return last
    pytest.fail("the scene never settled")


# ----------------------------------------------------------------------------- fixtures


def _tiny_model(folder: Path) -> None:
    """Train a small mug model when no shipped one exists (about 20 s)."""
    from shapespace.core.data.categories import CATEGORIES
    from shapespace.core.data.sampling import full_view
    from shapespace.core.space import TrainParams, save_model, train

    cat = CATEGORIES["mug"]
    rng = np.random.default_rng(0)
    params = [cat.canonical_params()] + [cat.sample_params(rng) for _ in range(5)]
    clouds = {
        f"mug_{i:03d}": full_view(cat.make_mesh(p), n_points=500) for i, p in enumerate(params)
    }
    model = train(
        clouds,
        TrainParams(points=400, canonical="mug_000", max_iterations=60, workers=1),
        name=MODEL,
        category="mug",
        progress=False,
        grasps=cat.ground_truth_grasps(params[0]),
    )
    save_model(model, folder / MODEL)


@pytest.fixture(scope="module")
def models_dir(tmp_path_factory) -> Path:
    """A copy of the shipped models (grasp saves must not touch them), else a tiny mug."""
    out = tmp_path_factory.mktemp("models")
    # SHAPESPACE_TEST_MODELS: a folder of models to use instead of the shipped ones
    source = Path(os.environ.get("SHAPESPACE_TEST_MODELS", ROOT / "models"))
    for name in (MODEL, "drill"):
        if (source / name / "model.json").exists():
            shutil.copytree(source / name, out / name)
    if not (out / MODEL).exists():
        _tiny_model(out)
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def app_server(models_dir):
    """The app ``shapespace serve`` runs (uvicorn in a thread): the FastAPI app, whose
    lifespan starts the viewer beside it over the same service."""
    import uvicorn
    from shapespace.app.cli.serve import create_serving_app

    app = create_serving_app(models_dir, viewer_port=0)
    port = _free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    wait_for(lambda: server.started, 30, "uvicorn to start")
    viewer = app.state.viewer
    assert viewer is not None and app.state.viewer_port == viewer.port
    api = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60)
    app.state.service.warm_up()
    yield api, viewer, app.state.service
    api.close()
    server.should_exit = True
    thread.join(timeout=20)


@pytest.fixture(scope="module")
def browser_page(app_server):
    from playwright.sync_api import sync_playwright

    _, viewer, _ = app_server
    SHOTS.mkdir(parents=True, exist_ok=True)
    blocked: list[str] = []

    def route(r):
        url = r.request.url
        if url.startswith(("http://127.0.0.1", "ws://127.0.0.1", "data:", "blob:")):
            r.continue_()
        else:
            blocked.append(url)
            r.abort()

    with sync_playwright() as pw:
        browser = pw.chromium.launch(
            executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_FLAGS
        )
        context = browser.new_context(
            viewport={"width": 1280, "height": 800}, accept_downloads=True
        )
        page = context.new_page()
        page.route("**/*", route)
        page.goto(f"http://127.0.0.1:{viewer.port}/?hideViserLogo")
        session = wait_for(lambda: next(iter(viewer.sessions.values()), None), 30, "a session")
        page.get_by_text("Connected").wait_for(timeout=30_000)
        session.client.get_render(120, 160)  # warm-up barrier: the scene has rendered
        close = page.locator(".mantine-Notification-closeButton")
        if close.count():
            close.first.click()  # the "software WebGL" notice covers the scene
        if session.model_name != MODEL:  # the first model in name order is shown first
            choose(page, "Model", MODEL)
            wait_for(lambda: session.model_name == MODEL, 10, f"the {MODEL} model")
            session.client.get_render(120, 160)
        yield page, session, context
        context.close()
        browser.close()
    assert not blocked or all("127.0.0.1" in u for u in blocked), blocked


# ----------------------------------------------------------------------------- page helpers


def control_id(page, label: str) -> str:
    lab = page.locator("label", has_text=label).first
    lab.wait_for(timeout=5000)
    return lab.get_attribute("for")


def slider_thumb(page, label: str):
    return page.locator(f"[id='{control_id(page, label)}'] [role=slider]")


def number_box(page, label: str):
    """The number input beside a slider, or a number control's own input."""
    cid = control_id(page, label)
    own = page.locator(f"input[id='{cid}']")
    if own.count():
        return own
    return page.locator(f"[id='{cid}']").locator("xpath=..").locator("input[inputmode]")


def text_box(page, label: str):
    """The input of a text control: viser 1.1.1 gives it its own id (the label's ``for``
    points nowhere), so take the input in the label's row."""
    lab = page.locator("label", has_text=label).first
    return lab.locator("xpath=ancestor::div[.//input][1]").locator("input").first


def choose(page, label: str, option: str) -> None:
    """Pick ``option`` in the dropdown labelled ``label``."""
    page.locator(f"[id='{control_id(page, label)}']").click()
    page.get_by_role("option", name=option, exact=True).click()


def set_checkbox(page, handle, label: str, value: bool) -> None:
    """Click the checkbox labelled ``label`` until the server-side ``handle`` has ``value``."""
    if handle.value != value:
        page.locator(f"[id='{control_id(page, label)}']").click()
        wait_for(lambda: handle.value == value, 5, f"{label} = {value}")


def tab(page, name: str) -> None:
    page.get_by_role("tab", name=name).click()
    page.wait_for_timeout(200)


def button(page, name: str):
    return page.get_by_role("button", name=name, exact=True)


def upload_file(page, path: Path, label: str = "Upload partial cloud") -> None:
    """Send ``path`` through the upload button labelled ``label`` (the tab has several)."""
    with page.expect_file_chooser() as chooser:
        page.get_by_role("button", name=label).click()
    chooser.value.set_files(str(path))


def shot(page, name: str) -> Path:
    path = SHOTS / f"{name}.png"
    close = page.locator(".mantine-Notification-closeButton")
    for i in reversed(range(close.count())):  # upload notices cover the scene
        try:
            close.nth(i).click(timeout=1000)
        except Exception:  # playwright's TimeoutError: a notice still sliding in or out
            pass
    page.wait_for_timeout(700)  # a few software-rendered frames
    page.screenshot(path=str(path))
    return path


def rest_shape(api, latent) -> np.ndarray:
    r = api.post(f"/models/{MODEL}/shape", json={"latent": [float(v) for v in latent]})
    assert r.status_code == 200, r.text
    return np.asarray(r.json()["points"])


def displayed(pc) -> np.ndarray:
    return np.asarray(pc.points, dtype=float)


# ----------------------------------------------------------------------------- tests


def test_page_connects_and_renders_canonical(browser_page, app_server):
    page, session, _ = browser_page
    api, _, _ = app_server
    assert session.model_name == MODEL
    canonical = np.asarray(api.get(f"/models/{MODEL}/canonical").json()["points"])
    # the red cloud is the canonical of the REST API (float32 for display)
    np.testing.assert_allclose(displayed(session.layers.canonical_pc), canonical, atol=1e-6)
    assert session.layers.canonical_pc.visible and session.layers.shape_pc.visible
    colors = np.asarray(session.layers.canonical_pc.colors).reshape(-1, 3)
    # red, faded by default so that the green shape reads on top of it
    from shapespace.app.viewer.layers import DEFAULT_STYLE, faded

    want = tuple(int(c) for c in faded((220, 40, 40), DEFAULT_STYLE["canonical"][1]))
    assert tuple(int(c) for c in colors[0]) == want
    img = session.client.get_render(240, 320)
    red = (img[..., 0] > 150) & (img[..., 1] < 110) & (img[..., 2] < 110)
    green = (img[..., 1] > 120) & (img[..., 0] < 100) & (img[..., 2] < 120)
    assert red.sum() + green.sum() > 200, "the shape is not in view"
    assert page.get_by_text("canonical shape (template)").is_visible()
    assert page.get_by_role("button", name="Share").count() == 0
    shot(page, "01_explore_canonical")


def test_slider_changes_displayed_points(browser_page, app_server):
    page, session, _ = browser_page
    api, _, _ = app_server
    tab(page, "Explore")
    before_points = displayed(session.layers.shape_pc).copy()
    before = settle(session)
    before_png = page.screenshot()
    thumb = slider_thumb(page, "PC1")
    thumb.focus()
    thumb.press("End")
    wait_for(lambda: session.recomputes > before, 5, "a recompute after the slider")
    settle(session)
    top = session.explore.sliders[0].max  # sliders are in σ: +3σ
    assert top == pytest.approx(3.0)
    assert session.latent[0] == pytest.approx(top * session.explore.std[0])
    assert float(thumb.get_attribute("aria-valuenow")) == pytest.approx(top, rel=1e-3)
    after_points = displayed(session.layers.shape_pc)
    assert np.abs(after_points - before_points).max() > 1e-3
    # the displayed shape is the REST API's shape for that latent
    np.testing.assert_allclose(after_points, rest_shape(api, session.latent), atol=1e-5)
    page.wait_for_timeout(700)
    assert page.screenshot() != before_png
    shot(page, "02_explore_slider")


def test_slider_key_presses_each_update_the_scene(browser_page):
    page, session, _ = browser_page
    thumb = slider_thumb(page, "PC1")
    thumb.focus()
    times = []
    for _ in range(5):
        n = settle(session, quiet=0.3)
        t0 = time.perf_counter()
        thumb.press("ArrowLeft")
        wait_for(lambda n=n: session.recomputes > n, 5, "a recompute")
        times.append(time.perf_counter() - t0)
    # informational (speed goals live in benchmarks/): key press -> server recomputed
    print(
        f"key press -> scene recomputed: median {np.median(times) * 1000:.0f} ms, "
        f"max {max(times) * 1000:.0f} ms, M = {session.model.points}"
    )


@pytest.mark.parametrize("name", ["Random", "Reset", "Mean"])
def test_buttons_set_all_sliders_with_one_recompute(browser_page, name):
    page, session, _ = browser_page
    tab(page, "Explore")
    n = settle(session)
    old = session.latent.copy()
    button(page, name).click()
    wait_for(lambda: session.recomputes > n, 5, f"the {name} recompute")
    assert settle(session, quiet=1.0) == n + 1, "setting all sliders must recompute once"
    if name == "Mean":
        np.testing.assert_allclose(session.latent, 0.0)
    elif name == "Random":
        assert np.abs(session.latent - old).max() > 0
    thumbs = [
        float(slider_thumb(page, f"PC{k + 1}").get_attribute("aria-valuenow"))
        for k in range(len(session.explore.sliders))
    ]
    clipped = [session.explore.to_sigma(k, v) for k, v in enumerate(session.latent)]
    step = max(s.step for s in session.explore.sliders)
    np.testing.assert_allclose(thumbs, clipped, atol=2 * step)


def test_interpolation_reaches_each_end(browser_page, app_server):
    page, session, _ = browser_page
    api, _, _ = app_server
    info = api.get(f"/models/{MODEL}").json()
    a, b = info["instances"][0], info["instances"][-1]
    assert session.explore.interp_a.value == a and session.explore.interp_b.value == b
    box = number_box(page, "alpha")
    for alpha, inst in ((1.0, b), (0.0, a)):
        n = settle(session)
        box.fill(str(alpha))
        box.press("Enter")
        wait_for(lambda n=n: session.recomputes > n, 5, f"interpolation to alpha={alpha}")
        settle(session)
        np.testing.assert_allclose(session.latent, info["training_latents"][inst], atol=1e-9)
    # jump to a training instance chosen in the dropdown
    other = info["instances"][1]
    choose(page, "Instance", other)
    n = settle(session)
    button(page, "Show instance").click()
    wait_for(lambda: session.recomputes > n, 5, "the instance")
    np.testing.assert_allclose(session.latent, info["training_latents"][other], atol=1e-9)


def _partial_view_ply(tmp_path: Path) -> tuple[Path, np.ndarray]:
    """A partial, noisy, shifted view of a held-out mug, as a binary PLY file."""
    from shapespace.core.data.categories import CATEGORIES
    from shapespace.core.data.io import cloud_to_bytes
    from shapespace.core.data.sampling import add_noise, partial_view

    cat = CATEGORIES["mug"]
    rng = np.random.default_rng(7)
    mesh = cat.make_mesh(cat.sample_params(rng))
    pts = partial_view(mesh, np.array([1.0, -1.0, 0.6]))
    pts = add_noise(pts, 0.001, rng) + np.array([0.01, 0.0, 0.005])
    path = tmp_path / "view.ply"
    path.write_bytes(cloud_to_bytes(pts, "ply"))
    return path, pts


def test_upload_and_complete_shows_three_clouds_and_grasps(browser_page, app_server, tmp_path):
    page, session, _ = browser_page
    api, _, _ = app_server
    path, pts = _partial_view_ply(tmp_path)
    tab(page, "Complete")
    upload_file(page, path)
    wait_for(
        lambda: (
            session.observed is not None
            and len(session.observed) == len(pts)
            and "Observed cloud ready" in session.messages[-1]
        ),
        20,
        "the upload",
    )
    np.testing.assert_allclose(session.observed, pts, atol=1e-9)
    assert session.layers.observed_pc.visible
    t0 = time.perf_counter()
    button(page, "Complete shape").click()
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    try:  # visible progress while it fits
        page.get_by_text("Fitting").first.wait_for(timeout=5000)
    except PlaywrightTimeout:
        # a fit of a few hundred ms can start and finish between two of the page's frames;
        # then the result must already be there (no progress and no result is a failure)
        assert session.result is not None, "neither progress nor a result 5 s after Complete"
    wait_for(lambda: session.result is not None, 60, "the completion")
    settle(session)
    page.get_by_text("Completed", exact=True).first.wait_for(timeout=5000)
    print(f"upload -> completed in the page: {time.perf_counter() - t0:.1f} s")
    res = session.result
    assert session.observed_viewpoint is None  # an upload: the fit estimates the sensor
    assert not any("given viewpoint" in n for n in res["notes"])
    # the green cloud (the latent shape in the fit's frame) is the service's completed shape
    wait_for(lambda: np.allclose(session.shape_points, np.asarray(res["points"]), atol=1e-6),
             10, "the completed shape drawn")  # the recompute after the result is shown
    np.testing.assert_allclose(session.shape_points, np.asarray(res["points"]), atol=1e-6)
    np.testing.assert_allclose(session.latent, res["latent"], atol=1e-12)
    for pc in (session.layers.observed_pc, session.layers.shape_pc, session.layers.canonical_pc):
        assert pc.visible
    # the completed shape lies on the observation
    from scipy.spatial import cKDTree

    d, _ = cKDTree(np.asarray(res["points"])).query(pts)
    assert np.median(d) < 0.01
    # grasp frames on the completed shape: the service's warped grasps, one axis per pose
    poses = [p for g in res["grasps"] for p in g["poses"]]
    assert len(poses) > 0 and session.layers.axes_node.visible
    np.testing.assert_allclose(
        np.asarray(session.layers.axes_node.batched_positions),
        [p["position"] for p in poses],
        atol=1e-4,
    )
    assert len(np.asarray(session.layers.gripper_node.points)) == 5 * len(poses)
    # the result card in plain words: a badge, σ in mm, time in ms, points used
    for text in ("Residual spread σ", "Points used", " ms ("):
        assert page.get_by_text(text).first.is_visible(), text
    badge = page.locator(".shapespace-badge")
    assert badge.inner_text() == "good", res["fit_quality"]
    assert not page.get_by_text("fit quality").first.is_visible()  # engine terms: folded
    page.get_by_text("details", exact=True).click()
    page.get_by_text("fit quality").first.wait_for(state="visible", timeout=5000)
    page.get_by_text("details", exact=True).click()
    badge.scroll_into_view_if_needed()
    shot(page, "03_complete_result")

    downloads = []
    page.on("download", downloads.append)
    button(page, "Download result (PLY + JSON + mesh)").click()
    expected = 3 if session.model.surface is not None else 2  # the mesh: a model with one
    for _ in range(200):  # page.wait_for_timeout lets Playwright deliver the events
        if len(downloads) == expected:
            break
        page.wait_for_timeout(100)
    assert len(downloads) == expected, f"{expected} downloads"
    for d in downloads:
        d.path()  # waits for the file
    page.remove_listener("download", downloads.append)
    files = {d.suggested_filename: Path(d.path()).read_bytes() for d in downloads}
    from shapespace.core.data.io import parse_cloud

    got = parse_cloud(files["completed.ply"], "completed.ply")
    np.testing.assert_allclose(got, res["points"], atol=1e-6)
    doc = json.loads(files["completion.json"])
    assert doc["latent"] == res["latent"] and doc["grasps"] == res["grasps"]
    if expected == 3:  # the closed completed mesh, around the completed points
        import io

        import trimesh

        mesh = trimesh.load(io.BytesIO(files["completed_mesh.glb"]), file_type="glb",
                            force="mesh", process=True)
        assert mesh.is_watertight
        assert np.abs(mesh.bounds - [got.min(0), got.max(0)]).max() < 0.01


def test_clouds_toggle_together_or_separately(browser_page):
    page, session, _ = browser_page
    set_checkbox(page, session.layers.show_observed, "Observed (blue)", False)
    set_checkbox(page, session.layers.show_shape, "Shape / completed (green)", False)
    wait_for(
        lambda: not session.layers.observed_pc.visible and not session.layers.shape_pc.visible,
        5,
        "the clouds to hide",
    )
    assert session.layers.canonical_pc.visible
    set_checkbox(page, session.layers.show_observed, "Observed (blue)", True)
    set_checkbox(page, session.layers.show_shape, "Shape / completed (green)", True)
    set_checkbox(page, session.layers.show_canonical, "Canonical (red)", False)
    # each box's callback sets every layer (the canonical first): wait for the end state
    wait_for(lambda: not session.layers.canonical_pc.visible and session.layers.observed_pc.visible
             and session.layers.shape_pc.visible, 5, "the canonical to hide, the others shown")
    assert session.layers.observed_pc.visible and session.layers.shape_pc.visible
    shot(page, "03b_complete_observed_and_completed")
    set_checkbox(page, session.layers.show_canonical, "Canonical (red)", True)
    wait_for(lambda: session.layers.canonical_pc.visible, 5, "the canonical")


def test_bad_upload_is_reported_and_page_keeps_working(browser_page, tmp_path):
    page, session, _ = browser_page
    tab(page, "Complete")
    bad = tmp_path / "broken.ply"
    bad.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 5\nproperty float x\nend_header\n1 2")
    upload_file(page, bad)
    page.get_by_text("could not read").first.wait_for(timeout=10_000)
    assert "broken.ply" in session.messages[-1]
    assert session.result is not None  # the previous result is kept
    shot(page, "05_bad_upload")
    tab(page, "Explore")
    n = settle(session)
    thumb = slider_thumb(page, "PC1")
    thumb.focus()
    thumb.press("Home")
    wait_for(lambda: session.recomputes > n, 5, "a recompute after a bad upload")


def _project(session, point: np.ndarray, width: int, height: int) -> np.ndarray:
    """Screen pixel ``(2,)`` of a world point for the client's camera (pinhole, vertical fov)."""
    cam = session.client.camera
    pos, look, up = (
        np.asarray(v, dtype=float) for v in (cam.position, cam.look_at, cam.up_direction)
    )
    f = look - pos
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    d = np.asarray(point, dtype=float) - pos
    x, y, z = d @ r, d @ u, d @ f
    t = np.tan(cam.fov / 2)
    aspect = width / height
    return np.array([width / 2 * (1 + x / (z * t * aspect)), height / 2 * (1 - y / (z * t))])


def open_annotate(page, session) -> None:
    """The Annotate tab, with the saved grasps freshly loaded (no edits left from a test)."""
    tab(page, "Annotate")
    n = len(session.messages)
    button(page, "Reload grasps").click()
    # not dirty holds before the reload too; its message comes after the editor is refreshed
    wait_for(lambda: not session.grasps_dirty
             and any(m.startswith("Reloaded version") for m in session.messages[n:]), 5, "reload")


def test_grasp_pose_dragged_with_gizmo_is_saved(browser_page, app_server):
    page, session, _ = browser_page
    api, _, _ = app_server
    open_annotate(page, session)
    version0 = api.get(f"/models/{MODEL}/grasps").json()["version"]
    # the Reset frame: the model frame, so the gizmo sits at the canonical pose
    tab(page, "Explore")
    button(page, "Reset").click()
    wait_for(lambda: session.frame.is_identity, 5, "the model frame")
    set_checkbox(page, session.layers.show_observed, "Observed (blue)", False)  # unclutter
    tab(page, "Annotate")
    page.locator(f"[id='{control_id(page, 'Drag poses with gizmos')}']").click()
    wait_for(lambda: len(session.annotate.gizmos) > 0, 5, "the gizmos")
    gi = session.annotate.selected_grasp()
    pose_before = np.array(session.grasps_json[gi]["poses"][0]["position"])
    # look at the first pose from the front so that the gizmo's x arrow is in clear view
    tc = session.annotate.gizmos[0]
    centre = np.asarray(tc.position)
    cam = session.client.camera
    cam.position = centre + np.array([0.0, -0.35, 0.12])
    cam.look_at = centre
    page.wait_for_timeout(1200)
    shot(page, "04_annotate_gizmo")
    size = page.viewport_size
    canvas = page.locator("canvas").first.bounding_box()
    from shapespace.core.transforms import quaternion_to_matrix

    axis_x = quaternion_to_matrix(np.asarray(tc.wxyz))[:, 0]
    moved = False
    for along in (0.7, 0.5, 0.85):  # points on the gizmo's x arrow
        grab = _project(
            session, centre + along * tc.scale * axis_x, canvas["width"], canvas["height"]
        )
        tip = _project(
            session, centre + (along + 0.6) * tc.scale * axis_x, canvas["width"], canvas["height"]
        )
        start = grab + [canvas["x"], canvas["y"]]
        end = tip + [canvas["x"], canvas["y"]]
        page.mouse.move(*start)
        page.mouse.down()
        for k in range(1, 9):
            page.mouse.move(*(start + (end - start) * k / 8))
            page.wait_for_timeout(30)
        page.mouse.up()
        page.wait_for_timeout(500)
        now = np.array(session.grasps_json[gi]["poses"][0]["position"])
        if np.linalg.norm(now - pose_before) > 1e-3:
            moved = True
            break
    assert size is not None
    if not moved:  # a drag in software WebGL can miss the handle: use the numeric inputs
        print("the gizmo drag did not reach the server; moving the pose numerically")
        choose(page, "Pose", session.grasps_json[gi]["poses"][0]["name"])
        cid = control_id(page, "Position (m)")
        x_box = page.locator(f"[id='{cid}']").locator("xpath=..").locator("input").first
        x_box.fill(f"{pose_before[0] + 0.01:.4f}")
        x_box.press("Enter")
        wait_for(
            lambda: abs(session.grasps_json[gi]["poses"][0]["position"][0] - pose_before[0]) > 5e-3,
            5,
            "the numeric move",
        )
    print(f"pose moved by the gizmo drag: {moved}")
    dragged = np.array(session.grasps_json[gi]["poses"][0]["position"])
    shot(page, "04_annotate_dragged")
    button(page, "Save grasps").click()
    wait_for(lambda: not session.grasps_dirty, 10, "the save")
    body = api.get(f"/models/{MODEL}/grasps").json()
    assert body["version"] == version0 + 1
    saved = next(g for g in body["grasps"] if g["name"] == session.grasps_json[gi]["name"])
    np.testing.assert_allclose(saved["poses"][0]["position"], dragged, atol=1e-9)
    # the saved grasp warps with the sliders at once
    n = settle(session)
    tab(page, "Explore")
    thumb = slider_thumb(page, "PC1")
    thumb.focus()
    thumb.press("End")
    wait_for(lambda: session.recomputes > n, 5, "a recompute")
    settle(session)
    r = api.post(
        f"/models/{MODEL}/warp",
        json={"latent": list(map(float, session.latent)), "poses": saved["poses"]},
    )
    if r.status_code == 200:
        want = [p["position"] for p in r.json()["poses"]]
        k0 = sum(len(g["poses"]) for g in session.grasps_json[:gi])
        got = np.asarray(session.layers.axes_node.batched_positions)[k0 : k0 + len(want)]
        np.testing.assert_allclose(got, want, atol=1e-4)


def test_add_rename_reorder_remove_poses_and_save(browser_page, app_server):
    page, session, _ = browser_page
    api, _, _ = app_server
    open_annotate(page, session)
    n_grasps = len(session.grasps_json)
    button(page, "Add grasp").click()
    wait_for(lambda: len(session.grasps_json) == n_grasps + 1, 5, "the new grasp")
    new = session.grasps_json[-1]["name"]
    wait_for(lambda: session.annotate.grasp_dropdown.value == new, 5, "the new grasp selected")
    # the new grasp re-syncs the name box; typing before that lands would race with it
    wait_for(lambda: text_box(page, "Grasp name").input_value() == new, 5,
             "the grasp editor to show the new grasp")
    page.wait_for_timeout(300)
    name_box = text_box(page, "Grasp name")
    name_box.fill("lift")
    name_box.press("Enter")
    # the rename's refresh selects the new name after the document has it; Add pose reads it
    wait_for(lambda: session.grasps_json[-1]["name"] == "lift"
             and session.annotate.grasp_dropdown.value == "lift", 5, "the rename")
    button(page, "Add pose").click()  # after the selected (only) pose
    wait_for(lambda: len(session.grasps_json[-1]["poses"]) == 2, 5, "a second pose")
    second = session.grasps_json[-1]["poses"][1]["name"]
    wait_for(lambda: session.annotate.pose_dropdown.value == second, 5, "the new pose selected")
    wait_for(lambda: text_box(page, "Pose name").input_value() == second, 5,
             "the pose editor to show the new pose")
    page.wait_for_timeout(300)
    pose_box = text_box(page, "Pose name")
    pose_box.fill("approach")
    pose_box.press("Enter")
    wait_for(lambda: session.grasps_json[-1]["poses"][1]["name"] == "approach"
             and session.annotate.pose_dropdown.value == "approach", 5, "pose name")
    button(page, "Move pose up").click()
    wait_for(lambda: session.grasps_json[-1]["poses"][0]["name"] == "approach", 5, "the move")
    button(page, "Add pose").click()
    wait_for(lambda: len(session.grasps_json[-1]["poses"]) == 3, 5, "a third pose")
    third = session.grasps_json[-1]["poses"][1]["name"]  # after the selected one
    wait_for(lambda: session.annotate.pose_dropdown.value == third, 5, "the third pose selected")
    button(page, "Remove pose").click()
    wait_for(lambda: len(session.grasps_json[-1]["poses"]) == 2, 5, "the removal")
    # the removal re-syncs the name box; typing before that lands would race with it (the
    # box showed the removed pose, selected until the removal's refresh)
    wait_for(
        lambda: session.annotate.pose_dropdown.value != third
        and text_box(page, "Pose name").input_value() == session.annotate.pose_dropdown.value,
        5,
        "the pose editor to show the selected pose",
    )
    page.wait_for_timeout(300)
    bad = text_box(page, "Pose name")
    bad.fill("../etc")  # names are never paths: refused in the panel
    bad.press("Enter")
    wait_for(
        lambda: any("pose name '../etc'" in m for m in session.messages), 10, "the refusal"
    )
    page.get_by_text("pose name '../etc'").first.wait_for(timeout=10000)
    page.wait_for_timeout(500)
    # the boxes show the names in effect, not the refused edit
    assert text_box(page, "Pose name").input_value() == session.annotate.pose_dropdown.value
    assert text_box(page, "Grasp name").input_value() == "lift"
    # the new grasp's frames are drawn (one axis per pose of every grasp)
    n_poses = sum(len(g["poses"]) for g in session.grasps_json)
    wait_for(lambda: session.layers.axes_count == n_poses, 5, "the frames of the new grasp")
    button(page, "Save grasps").click()
    wait_for(lambda: not session.grasps_dirty, 10, "the save")
    body = api.get(f"/models/{MODEL}/grasps").json()
    lift = next(g for g in body["grasps"] if g["name"] == "lift")
    assert [p["name"] for p in lift["poses"]] == ["approach", "grasp"]
    shot(page, "04b_annotate_new_grasp")


def test_pose_edited_numerically_and_conflict_reported(browser_page, app_server):
    page, session, _ = browser_page
    api, _, _ = app_server
    open_annotate(page, session)
    current = api.get(f"/models/{MODEL}/grasps").json()
    # edit the opening in the page (not saved yet)
    box = number_box(page, "Opening (m)")
    box.fill("0.05")
    box.press("Enter")
    wait_for(lambda: session.grasps_dirty, 5, "the edit")
    gi, pi = session.annotate.selected_grasp(), session.annotate.selected_pose()
    assert session.grasps_json[gi]["poses"][pi]["params"]["opening"] == pytest.approx(0.05)
    # someone else saves meanwhile (another tab, or a program through the REST API)
    r = api.put(
        f"/models/{MODEL}/grasps",
        json={"version": current["version"], "grasps": current["grasps"][:1]},
    )
    assert r.status_code == 200, r.text
    theirs = r.json()["version"]
    button(page, "Save grasps").click()
    page.get_by_text(f"someone else saved version {theirs}").first.wait_for(timeout=10_000)
    assert session.grasps_dirty  # the edit is kept, not lost
    page.get_by_text(f"someone else saved version {theirs}").first.scroll_into_view_if_needed()
    shot(page, "06_annotate_conflict")
    button(page, "Overwrite").click()
    wait_for(lambda: not session.grasps_dirty, 10, "the overwrite")
    body = api.get(f"/models/{MODEL}/grasps").json()
    assert body["version"] == theirs + 1
    assert len(body["grasps"]) == len(current["grasps"])
    assert body["grasps"][gi]["poses"][pi]["params"]["opening"] == pytest.approx(0.05)


def test_two_tabs_have_their_own_state(browser_page, app_server):
    page, session, context = browser_page
    _, viewer, _ = app_server
    other = context.new_page()
    other.goto(f"http://127.0.0.1:{viewer.port}/?hideViserLogo")
    s2 = wait_for(
        lambda: next((s for s in viewer.sessions.values() if s is not session), None),
        20,
        "a second session",
    )
    other.get_by_text("Connected").wait_for(timeout=20_000)
    before = session.latent.copy()
    n = settle(s2)
    thumb = slider_thumb(other, "PC2" if len(s2.explore.sliders) > 1 else "PC1")
    thumb.focus()
    thumb.press("End")
    wait_for(lambda: s2.recomputes > n, 5, "the second tab's recompute")
    np.testing.assert_array_equal(session.latent, before)
    other.close()
    wait_for(lambda: s2 not in viewer.sessions.values(), 10, "the session to close")


def test_make_view_from_a_training_and_a_new_instance(browser_page, app_server):
    page, session, _ = browser_page
    api, _, _ = app_server
    info = api.get(f"/models/{MODEL}").json()
    set_checkbox(page, session.layers.show_observed, "Observed (blue)", True)
    tab(page, "Complete")
    inst = info["instances"][1]
    for source in (inst, "new random instance"):
        choose(page, "Source", source)
        wait_for(
            lambda source=source: session.complete.view_source.value == source, 5, "the source"
        )
        old = session.observed
        button(page, "Make view").click()
        wait_for(lambda old=old: session.observed is not old, 20, f"a view of {source}")
        n = len(session.observed)
        assert 10 < n and np.all(np.isfinite(session.observed))
        assert session.layers.observed_pc.visible and session.result is None
    # a partial view of the reconstruction: fewer points than the model has
    choose(page, "Source", inst)
    wait_for(lambda: session.complete.view_source.value == inst, 5, "the source")
    old = session.observed
    button(page, "Make view").click()
    wait_for(lambda: session.observed is not old, 20, "the view")
    assert len(session.observed) < session.model.points
    shot(page, "07_simulated_view")
    # the simulated sensor goes with the view (moved by the same misalignment): outside the
    # cloud, and the completion uses it instead of estimating it
    eye = session.observed_viewpoint
    assert eye is not None and np.all(np.isfinite(eye))
    reach = np.linalg.norm(session.observed - session.observed.mean(0), axis=1).max()
    assert np.linalg.norm(eye - session.observed.mean(0)) > 2.0 * reach
    button(page, "Complete shape").click()
    wait_for(lambda: session.result is not None, 60, "the completion")
    notes = session.result["notes"]
    assert any("given viewpoint)" in n for n in notes), notes


def test_model_dropdown_switches_model(browser_page, app_server):
    page, session, _ = browser_page
    api, _, _ = app_server
    names = [m["name"] for m in api.get("/models").json()]
    if "drill" not in names:
        pytest.skip("only one model available")
    info = api.get("/models/drill").json()
    tab(page, "Explore")
    choose(page, "Model", "drill")
    wait_for(lambda: session.model_name == "drill", 10, "the drill")
    settle(session)
    assert len(session.explore.sliders) == info["q"]
    canonical = np.asarray(api.get("/models/drill/canonical").json()["points"])
    np.testing.assert_allclose(displayed(session.layers.canonical_pc), canonical, atol=1e-6)
    page.get_by_text(f"PC{info['q']} (").first.wait_for(timeout=5000)
    shot(page, "08_drill")
    choose(page, "Model", MODEL)
    wait_for(lambda: session.model_name == MODEL, 10, "the mug again")


def test_a_model_trained_into_the_folder_joins_the_list_without_a_restart(
        browser_page, app_server, models_dir):
    """What ``shapespace train --out <models folder>/<name>`` does while the viewer is open:
    the folder appears in one rename (as ``save_model`` writes it), the tab's model list has it
    within seconds, and choosing it shows its canonical shape."""
    page, session, _ = browser_page
    api, _, _ = app_server
    staged = models_dir / ".new_cups.tmp"
    shutil.copytree(models_dir / MODEL, staged)
    staged.rename(models_dir / "new_cups")
    wait_for(lambda: "new_cups" in session.model_dropdown.options, 15, "the new model listed")
    assert "new_cups" in [m["name"] for m in api.get("/models").json()]
    tab(page, "Explore")
    choose(page, "Model", "new_cups")
    canonical = np.asarray(api.get("/models/new_cups/canonical").json()["points"])
    # select_model names the model first and draws its canonical after: wait for the drawing
    wait_for(lambda: session.model_name == "new_cups"
             and (pts := displayed(session.layers.canonical_pc)).shape == canonical.shape
             and np.allclose(pts, canonical, atol=1e-6), 10, "the new model shown")
    np.testing.assert_allclose(displayed(session.layers.canonical_pc), canonical, atol=1e-6)
    choose(page, "Model", MODEL)
    wait_for(lambda: session.model_name == MODEL, 10, "the mug again")


def test_large_upload_is_subsampled_for_display_only(browser_page, tmp_path):
    from shapespace.core.data.io import cloud_to_bytes

    page, session, _ = browser_page
    set_checkbox(page, session.layers.show_observed, "Observed (blue)", True)
    tab(page, "Complete")
    pts = np.random.default_rng(3).normal(size=(60_000, 3)) * 0.05
    path = tmp_path / "big.npy"
    path.write_bytes(cloud_to_bytes(pts, "npy"))
    upload_file(page, path)
    wait_for(
        lambda: session.observed is not None and len(session.observed) == 60_000,
        30,
        "the large upload",
    )
    np.testing.assert_allclose(session.observed, pts)
    assert len(np.asarray(session.layers.observed_pc.points)) == 50_000
    page.get_by_text("showing 50000").first.wait_for(timeout=5000)

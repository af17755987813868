# ruff: noqa: F811 - the fixtures imported from test_viewer_browser are test arguments
"""The explorer a person enjoys, in a real headless Chromium: framing and the
grid, the result badge, the latent map, the error overlay, and the slider-to-screen speed.

Shares the fixtures of ``test_viewer_browser`` (the served app, one page); its own server and
browser per module. Pixel checks use ``client.get_render`` (what the page's camera sees).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tests.app.viewer.test_viewer_browser import (  # noqa: F401 - fixtures
    MODEL,
    app_server,
    browser_page,
    button,
    models_dir,
    set_checkbox,
    settle,
    shot,
    slider_thumb,
    tab,
    upload_file,
    wait_for,
)
from tests.conftest import ARTIFACTS

pytestmark = pytest.mark.browser


def coloured(img: np.ndarray) -> np.ndarray:
    """Mask of saturated (layer-coloured) pixels of an ``(H, W, 3)`` render: the grid and
    the background are grey or white."""
    img = np.asarray(img, dtype=int)
    return (img.max(axis=2) - img.min(axis=2)) > 60


def grey(img: np.ndarray) -> np.ndarray:
    """Mask of grid-grey pixels (unsaturated, darker than the white background)."""
    img = np.asarray(img, dtype=int)
    return ((img.max(axis=2) - img.min(axis=2)) < 20) & (img.max(axis=2) < 235)


def view_ply(
    tmp_path: Path, direction, name: str, offset=(0.0, 0.0, 0.0)
) -> tuple[Path, np.ndarray]:
    """A noisy partial view of a held-out mug from ``direction``, moved by ``offset``."""
    from shapespace.core.data.categories import CATEGORIES
    from shapespace.core.data.io import cloud_to_bytes
    from shapespace.core.data.sampling import add_noise, partial_view

    cat = CATEGORIES["mug"]
    rng = np.random.default_rng(7)
    mesh = cat.make_mesh(cat.sample_params(rng))
    pts = add_noise(partial_view(mesh, np.asarray(direction, float)), 0.001, rng)
    pts = pts + np.asarray(offset)
    path = tmp_path / name
    path.write_bytes(cloud_to_bytes(pts, "ply"))
    return path, pts


def upload(page, session, path: Path, n: int) -> None:
    tab(page, "Complete")
    upload_file(page, path)
    wait_for(lambda: session.observed is not None and len(session.observed) == n
             and "Observed cloud ready" in session.messages[-1], 20, "the upload")
    settle(session)


def complete(page, session) -> dict:
    n = len(session.messages)
    button(page, "Complete shape").click()
    wait_for(lambda: session.result is not None and len(session.messages) > n, 60, "the fit")
    settle(session)
    return session.result


def render(session, page) -> np.ndarray:
    box = page.locator("canvas").first.bounding_box()
    w, h = int(box["width"]) // 2, int(box["height"]) // 2
    return np.asarray(session.client.get_render(h, w))


def test_upload_far_away_fills_the_view(browser_page, tmp_path):
    page, session, _ = browser_page
    # 0.6 m from the model's origin, as a real sensor frame puts it
    path, pts = view_ply(tmp_path, (1.0, -1.0, 0.6), "far.ply", offset=(0.6, 0.2, 0.0))
    upload(page, session, path, len(pts))
    page.wait_for_timeout(800)
    img = render(session, page)
    mask = coloured(img)
    frac = mask.mean()
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    tall = (rows[-1] - rows[0]) / mask.shape[0]
    wide = (cols[-1] - cols[0]) / mask.shape[1]
    print(f"object pixels {100 * frac:.1f}% of the view, box {100 * wide:.0f}% × {100 * tall:.0f}%")
    assert max(tall, wide) > 0.5 and frac > 0.08
    # the model is centred on the cloud, not left 0.6 m away
    c_obs = (pts.min(0) + pts.max(0)) / 2
    canon = np.asarray(session.layers.canonical_pc.points, float)
    assert np.linalg.norm((canon.min(0) + canon.max(0)) / 2 - c_obs) < 0.02
    # the old framing (cloud and model 0.6 m apart) fails the same measure
    session.layers.frame_camera(np.vstack([pts, session.layers.canonical]))
    page.wait_for_timeout(800)
    old = coloured(render(session, page)).mean()
    print(f"old framing: {100 * old:.1f}%")
    assert old < frac / 3
    # the zoom button frames it again
    button(page, "Zoom to fit").click()
    page.wait_for_timeout(1000)
    assert coloured(render(session, page)).mean() > 0.8 * frac
    shot(page, "10_upload_framed")


def test_grid_is_drawn(browser_page):
    page, session, _ = browser_page
    L = session.layers
    assert L.grid_node.visible and L.up_node.visible
    # the grid is under the content, 1 cm cells for a mug
    assert L.grid_cell == pytest.approx(0.01)
    on = grey(render(session, page)).mean()
    page.locator(f"[id='{_id(page, 'Grid (1 cm)')}']").click()
    wait_for(lambda: not L.grid_node.visible, 5, "the grid to hide")
    page.wait_for_timeout(800)
    off = grey(render(session, page)).mean()
    page.locator(f"[id='{_id(page, 'Grid (1 cm)')}']").click()
    wait_for(lambda: L.grid_node.visible, 5, "the grid to show")
    print(f"grey pixels with the grid {100 * on:.1f}%, without {100 * off:.1f}%")
    assert on > off + 0.01


def _id(page, label: str) -> str:
    lab = page.locator("label", has_text=label).first
    lab.wait_for(timeout=5000)
    return lab.get_attribute("for")


def test_good_fit_badge_then_error_overlay_changes_when_perturbed(browser_page):
    page, session, _ = browser_page
    res = complete(page, session)
    badge = page.locator(".shapespace-badge")
    badge.wait_for(timeout=5000)
    assert badge.inner_text() == "good", (res["fit_quality"], res["ambiguous"])
    L = session.layers
    page.locator(f"[id='{_id(page, 'Error colours')}']").click()
    wait_for(lambda: session.error_median_mm is not None, 5, "the overlay")
    settle(session)
    good_colors = np.asarray(L.shape_pc.colors).reshape(-1, 3).astype(int)
    good_median = session.error_median_mm
    page.get_by_text("Error colours: distance to the observed (mm)").first.wait_for(timeout=5000)
    page.mouse.move(10, 10)  # no tooltip over the panel
    set_checkbox(page, L.show_observed, "Observed (blue)", False)  # the overlay in clear view
    shot(page, "11_error_overlay_good")
    set_checkbox(page, L.show_observed, "Observed (blue)", True)
    # perturb the fit: PC1 to +3σ (the frame stays the fit's)
    tab(page, "Explore")
    n = settle(session)
    thumb = slider_thumb(page, "PC1")
    thumb.focus()
    thumb.press("End")
    wait_for(lambda: session.recomputes > n, 5, "the perturbed shape")
    settle(session)
    bad_colors = np.asarray(L.shape_pc.colors).reshape(-1, 3).astype(int)
    print(f"median distance to the observed: good {good_median:.1f} mm, "
          f"perturbed {session.error_median_mm:.1f} mm")
    assert session.error_median_mm > good_median + 1.0
    changed = np.abs(bad_colors - good_colors).sum(axis=1) > 30
    assert changed.mean() > 0.2
    # redder on average: the green channel falls along the bar
    assert bad_colors[:, 1].mean() < good_colors[:, 1].mean() - 10
    shot(page, "12_error_overlay_perturbed")
    page.locator(f"[id='{_id(page, 'Error colours')}']").click()
    wait_for(lambda: session.error_median_mm is None, 5, "the overlay off")


def test_doubtful_fit_shows_its_badge(browser_page, tmp_path):
    page, session, _ = browser_page
    # from -x the mug's handle (+x) is hidden: the engine flags the pose as ambiguous
    path, pts = view_ply(tmp_path, (-1.0, 0.0, 0.3), "hidden_handle.ply")
    upload(page, session, path, len(pts))
    res = complete(page, session)
    badge = page.locator(".shapespace-badge")
    badge.wait_for(timeout=5000)
    print(f"hidden-handle view: fit quality {res['fit_quality']:.3f}, "
          f"ambiguous {res['ambiguous']}")
    assert res["ambiguous"] or res["fit_quality"] < 0.9
    assert badge.inner_text() == "doubtful"
    page.get_by_text("another pose explains the view").first.wait_for(timeout=5000)
    badge.scroll_into_view_if_needed()
    shot(page, "13_doubtful_badge")


MARKER_JS = """(uuid) => {
  const u = window.__viserTestpoints.uplots[uuid].chart;
  const xs = u.data[0], ys = u.data[u.data.length - 1];
  for (let i = 0; i < xs.length; i++)
    if (ys[i] !== null && !Number.isNaN(ys[i])) return [xs[i], ys[i]];
  return null;
}"""
PIXEL_JS = """([uuid, x, y]) => {
  const u = window.__viserTestpoints.uplots[uuid].chart;
  const r = u.over.getBoundingClientRect();
  return [r.left + u.valToPos(x, 'x'), r.top + u.valToPos(y, 'y')];
}"""


def test_latent_map_marker_follows_slider_and_click_jumps(browser_page):
    page, session, _ = browser_page
    tab(page, "Explore")
    button(page, "Mean").click()
    settle(session)
    m = session.explore.map
    page.wait_for_function(
        "(u) => window.__viserTestpoints && window.__viserTestpoints.uplots "
        "&& window.__viserTestpoints.uplots[u]", arg=m.uuid, timeout=10_000)
    wait_for(lambda: page.evaluate(MARKER_JS, m.uuid) == [0, 0], 5, "the marker at the mean")
    n = settle(session)
    thumb = slider_thumb(page, "PC1")
    thumb.focus()
    thumb.press("End")
    wait_for(lambda: session.recomputes > n, 5, "a recompute")
    marker = wait_for(lambda: (p := page.evaluate(MARKER_JS, m.uuid)) and p[0] > 2.9 and p,
                      5, "the marker at +3σ")
    assert marker[1] == pytest.approx(0.0, abs=1e-6)
    page.locator(".u-over").first.scroll_into_view_if_needed()
    shot(page, "14_latent_map")
    # click the instance farthest from the marker
    inst = m.data.instances
    k = int(np.argmax(np.linalg.norm(inst - np.asarray(marker), axis=1)))
    name = m.names[k]
    page.locator(".u-over").first.scroll_into_view_if_needed()
    page.wait_for_timeout(300)
    x, y = page.evaluate(PIXEL_JS, [m.uuid, float(inst[k, 0]), float(inst[k, 1])])
    n = settle(session)
    page.mouse.click(x, y)
    want = np.asarray(session.info["training_latents"][name])
    wait_for(lambda: np.allclose(session.latent, want, atol=1e-9), 10, f"a jump to {name}")
    settle(session)
    # the marker's update reaches the browser after the server's state (a loaded machine: late)
    got = wait_for(lambda: (p := page.evaluate(MARKER_JS, m.uuid)) and
                   np.allclose(p, inst[k], atol=1e-6) and p, 10, "the marker at the instance")
    np.testing.assert_allclose(got, inst[k], atol=1e-6)


SPEED_INIT = """
window.__shapeFrames = [];
window.__inputs = [];
const W0 = window.Worker;
window.Worker = class extends W0 {
  constructor(...a) {
    super(...a);
    this.addEventListener('message', (e) => {
      const d = e.data;
      if (!d || d.type !== 'message_batch') return;
      if (!d.messages.some((m) => m.name === '/shape' && m.updates && 'points' in m.updates))
        return;
      const t = performance.now();
      // the batch is applied on this turn; the frame after the next one shows it
      requestAnimationFrame(() => requestAnimationFrame(
        () => window.__shapeFrames.push([t, performance.now()])));
    });
  }
};
window.addEventListener('keyup', () => window.__inputs.push(performance.now()), true);
"""


def test_slider_release_to_shape_on_screen(browser_page, app_server):
    """Key release on a slider -> the updated shape (and grasps) drawn, in the page's own
    clock; written to artifacts/viewer_speed.json (informational bounds only)."""
    _, _, context = browser_page
    _, viewer, _ = app_server
    before = set(viewer.sessions)
    page = context.new_page()
    page.add_init_script(SPEED_INIT)
    page.goto(f"http://127.0.0.1:{viewer.port}/?hideViserLogo")
    sid = wait_for(lambda: next((k for k in viewer.sessions if k not in before), None), 20,
                   "the speed tab's session")
    session = viewer.sessions[sid]
    page.get_by_text("Connected").wait_for(timeout=20_000)
    session.client.get_render(120, 160)
    page.wait_for_timeout(3000)  # the software renderer's warm-up
    thumb = slider_thumb(page, "PC2")
    thumb.focus()
    lat = []
    for i in range(30):
        n = settle(session, quiet=0.25)
        frames0 = page.evaluate("window.__shapeFrames.length")
        thumb.press("ArrowRight" if i % 2 == 0 else "ArrowLeft")
        wait_for(lambda n=n: session.recomputes > n, 5, "a recompute")
        page.wait_for_function(f"window.__shapeFrames.length > {frames0}", timeout=5000)
        up = page.evaluate("window.__inputs[window.__inputs.length - 1]")
        shown = page.evaluate(f"window.__shapeFrames[{frames0}][1]")
        lat.append(shown - up)
    server = np.asarray(session.recompute_seconds)[-30:] * 1000.0
    out = {
        "what": "key release on a slider -> updated shape and grasps on screen (Chromium, "
                "software WebGL), 30 steps",
        "points": int(session.model.points),
        "p50_ms": float(np.percentile(lat, 50)), "p95_ms": float(np.percentile(lat, 95)),
        "server_p50_ms": float(np.percentile(server, 50)),
        "server_p95_ms": float(np.percentile(server, 95)),
    }
    print(json.dumps(out))
    ARTIFACTS.mkdir(exist_ok=True)
    (ARTIFACTS / f"viewer_speed_M{out['points']}.json").write_text(json.dumps(out, indent=1))
    page.close()
    assert out["p50_ms"] < 2000 and out["server_p50_ms"] < 50  # sanity, not the goal


def test_a_live_tab_has_the_viser_internals_the_map_uses(browser_page):
    """The client handle and the latent map's chart of a real connected tab expose what
    ``viser_internals`` reaches for (the server-level parts: test_viser_internals.py)."""
    from shapespace.app.viewer.viser_internals import missing_internals, viser_version

    _, session, _ = browser_page
    missing = missing_internals(client=session.client, handle=session.explore.map.chart)
    assert not missing, f"viser {viser_version()} lacks: {', '.join(missing)}"

"""Several depth frames over REST: repeated ``depth``/``camera_pose`` parts on
``POST /models/{name}/complete-depth`` through HTTP, checked against the rendered mug's own
handle; the next view of a frame that hides it; the frame limit (413)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from fastapi.testclient import TestClient
from shapespace.app.api import create_app
from shapespace.app.service.depth import MAX_DEPTH_FRAMES
from shapespace.core.evaluation.grasp_cases import procedural_instances
from shapespace.core.perception import depth_sim
from shapespace.core.perception.camera import look_at
from shapespace.core.space.store import SHIPPED_MODELS_DIR

from tests.conftest import ROOT

pytestmark = pytest.mark.skipif(
    not (ROOT / "models" / "mug" / "model.json").is_file(), reason="models/mug not built"
)
INTR = depth_sim.KINECT
CAMERA_INFO = json.dumps(
    {"width": INTR.width, "height": INTR.height, "k": INTR.matrix.ravel().tolist()})


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    user = tmp_path_factory.mktemp("user-models")
    app = create_app(user, shipped_dir=SHIPPED_MODELS_DIR, fit_timeout_s=60,
                     queue_timeout_s=60)
    with TestClient(app) as c:
        yield c


@pytest.fixture(scope="module")
def scene():
    (inst,) = procedural_instances("mug", 1, start=2)  # held out: never trained on
    placed, obj_to_world = depth_sim.place_on_table(inst.mesh)
    center = placed.bounds.mean(axis=0)
    (truth,) = [g for g in inst.grasps if g.name == "handle"]
    handle = obj_to_world[:3, :3] @ np.asarray(truth.poses[-1].position) + obj_to_world[:3, 3]
    az0 = np.arctan2(handle[1] - center[1], handle[0] - center[0])
    out = {"handle": handle}
    for name, rel, seed in (("behind", np.pi, 0), ("side", np.pi / 2, 1)):
        a, e = az0 + rel, np.radians(30.0)
        eye = center + 0.7 * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
        pose = look_at(eye, center)
        f = depth_sim.render_frame(placed, pose, rng=np.random.default_rng(seed))
        out[name] = (depth_sim.depth_png(f.depth), json.dumps({"matrix": pose.tolist()}))
    return out


def _post(client, frames, **data):
    files = [("depth", (f"d{k}.png", png, "image/png")) for k, (png, _) in enumerate(frames)]
    fields = [("camera_pose", pose) for _, pose in frames] + [("intrinsics", CAMERA_INFO)]
    fields += list(data.items())
    return client.post("/models/mug/complete-depth", files=files + [
        (k, (None, v)) for k, v in fields])


def test_two_frames_give_one_fit_in_the_base_frame(client, scene):
    r = _post(client, [scene["behind"], scene["side"]])
    assert r.status_code == 200, r.text
    d = r.json()
    assert d["frame"] == "base" and d["frames"] == 2 and not d["ambiguous"]
    g = next(g for g in d["grasps"] if g["name"] == "handle")
    assert np.linalg.norm(np.asarray(g["poses"][-1]["position"]) - scene["handle"]) < 0.010


def test_one_frame_that_hides_the_handle_answers_a_next_view(client, scene):
    r = _post(client, [scene["behind"]])
    assert r.status_code == 200, r.text
    d = r.json()
    assert d["frame"] == "camera" and d["ambiguous"] and d["frames"] == 1
    T = np.asarray(d["next_view"]["camera_pose"])
    assert T.shape == (4, 4) and d["next_view"]["gain"] > 0
    np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-9)


def test_frames_come_in_pairs_and_within_the_limit(client, scene):
    png, pose = scene["side"]
    files = [("depth", ("a.png", png, "image/png")), ("depth", ("b.png", png, "image/png")),
             ("camera_pose", (None, pose)), ("intrinsics", (None, CAMERA_INFO))]
    r = client.post("/models/mug/complete-depth", files=files)
    assert r.status_code == 422 and "pairs" in r.text
    r = _post(client, [scene["side"]] * (MAX_DEPTH_FRAMES + 1))
    assert r.status_code == 413, r.text
    r = _post(client, [scene["behind"], scene["side"]], up="[0, 0, 1]")
    assert r.status_code == 422 and "one frame" in r.text

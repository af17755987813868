"""Depth frames over REST: ``POST /models/{name}/complete-depth`` through HTTP on
the shipped mug model, against the cloud endpoint, the truth of a rendered frame and plain
geometry; and ``suspect`` / ``reasons`` / ``alternatives`` / ``up`` on ``/complete``."""

from __future__ import annotations

import base64
import io
import json

import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image
from shapespace.app.api import create_app
from shapespace.core.data.categories import CATEGORIES, instance_params
from shapespace.core.perception import depth_sim
from shapespace.core.perception.camera import look_at, read_depth, to_frame
from shapespace.core.perception.depth import DEPTH_PARAMS, infer_upright, observe_depth
from shapespace.core.space.store import SHIPPED_MODELS_DIR
from shapespace.core.transforms import quaternion_to_matrix

from tests._touching import label_image, touching_frame
from tests.conftest import ROOT

pytestmark = pytest.mark.skipif(
    not (ROOT / "models" / "mug" / "model.json").is_file(), reason="models/mug not built"
)
INTR = depth_sim.KINECT
CAMERA_INFO = json.dumps(
    {"width": INTR.width, "height": INTR.height, "k": INTR.matrix.ravel().tolist()}
)


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    user = tmp_path_factory.mktemp("user-models")  # nothing is written: read-only use
    app = create_app(user, shipped_dir=SHIPPED_MODELS_DIR, fit_timeout_s=60,
                     queue_timeout_s=60)
    with TestClient(app) as c:
        yield c


@pytest.fixture(scope="module")
def frame():
    """A top-down view into a held-out mug's opening on a table (the hard case),
    with Kinect v2 noise; its PNG, the camera pose and the true handle grasp in the base."""
    mug = CATEGORIES["mug"]
    params = mug.sample_params(np.random.default_rng(1001))
    placed, obj_to_world = depth_sim.place_on_table(mug.make_mesh(params), xy=(0.02, 0.01))
    pose = look_at((0.02, 0.0, 0.65), (0.0, 0.0, 0.05))
    f = depth_sim.render_frame(placed, pose, rng=np.random.default_rng(3))
    truth = next(g for g in mug.ground_truth_grasps(params) if g.name == "handle")
    true_grasp = next(p for p in truth.poses if p.name == "grasp")
    handle = obj_to_world[:3, :3] @ true_grasp.position + obj_to_world[:3, 3]
    return {"png": depth_sim.depth_png(f.depth), "pose": pose, "handle": handle, "frame": f}


def post_depth(client: TestClient, png: bytes, query: str = "", files=None, **data):
    parts = {"depth": ("d.png", png, "image/png"), **(files or {})}
    return client.post(f"/models/mug/complete-depth{query}", files=parts, data=data)


@pytest.fixture(scope="module")
def with_pose(client, frame):
    r = post_depth(client, frame["png"], intrinsics=CAMERA_INFO,
                   camera_pose=json.dumps({"matrix": frame["pose"].tolist()}))
    assert r.status_code == 200, r.text
    return r.json()


def test_a_depth_frame_and_the_equivalent_cloud_give_the_same_fit(client, frame, with_pose):
    # the segmented points, computed independently by core from the same PNG, and fitted by
    # core as a cloud seen from the origin, with a depth frame's parameters (DEPTH_PARAMS)
    from shapespace.core.space import load_model

    depth = read_depth(frame["png"], "d.png")
    obs = observe_depth(depth, INTR, camera_pose=frame["pose"])
    model = load_model(SHIPPED_MODELS_DIR / "mug")
    cloud = infer_upright(model, obs.points, obs.up, DEPTH_PARAMS,
                          viewpoint=np.zeros(3)).to_dict(model)
    # the cloud endpoint fits with a cloud's parameters (more points): not the same fit
    r = client.post("/models/mug/complete", json={
        "points": obs.points.tolist(), "viewpoint": [0.0, 0.0, 0.0], "up": obs.up.tolist()})
    assert r.status_code == 200, r.text
    assert not np.allclose(r.json()["latent"], cloud["latent"], atol=1e-6)
    d = with_pose
    assert d["frame"] == "camera" and d["observed_points"] == len(obs.points)
    np.testing.assert_allclose(d["latent"], cloud["latent"], atol=1e-6)
    np.testing.assert_allclose(d["rotation"], cloud["rotation"], atol=1e-6)
    np.testing.assert_allclose(d["translation"], cloud["translation"], atol=1e-7)
    assert d["scale"] == pytest.approx(cloud["scale"], abs=1e-7)
    np.testing.assert_allclose(d["points"], cloud["points"], atol=1e-6)
    assert d["suspect"] == cloud["suspect"] and d["reasons"] == cloud["reasons"]
    # the mask returned is the one used: its count, box, PNG and run-length agree with core's
    m = d["mask"]
    assert (m["width"], m["height"]) == (INTR.width, INTR.height)
    assert m["pixels"] == int(obs.mask.sum()) == len(obs.points)
    png = np.asarray(Image.open(io.BytesIO(base64.b64decode(m["png"])))) != 0
    np.testing.assert_array_equal(png, obs.mask)
    runs = np.repeat(np.arange(len(m["rle"]["counts"])) % 2, m["rle"]["counts"])
    np.testing.assert_array_equal(runs.reshape(INTR.width, INTR.height).T.astype(bool), obs.mask)
    vs, us = np.nonzero(obs.mask)
    assert m["bbox"] == [us.min(), vs.min(), us.max(), vs.max()]
    assert d["up_source"] == "camera pose"
    np.testing.assert_allclose(d["up"], obs.up, atol=1e-12)


def test_with_a_camera_pose_the_handle_grasp_lands_on_the_truth_in_the_base_frame(
        frame, with_pose):
    d = with_pose
    base = d["base"]
    assert base["frame"] == "base"
    handle = next(g for g in base["grasps"] if g["name"] == "handle")
    grasp = next(p for p in handle["poses"] if p["name"] == "grasp")
    assert np.linalg.norm(np.asarray(grasp["position"]) - frame["handle"]) < 0.015
    # the base frame is the camera frame moved by the pose, for points, grasps and the pose
    T = np.asarray(d["camera_pose"])
    np.testing.assert_allclose(T, frame["pose"], atol=1e-12)
    np.testing.assert_allclose(base["points"], to_frame(np.asarray(d["points"]), T), atol=1e-9)
    cam = next(g for g in d["grasps"] if g["name"] == "handle")
    for pc, pb in zip(cam["poses"], handle["poses"], strict=True):
        np.testing.assert_allclose(pb["position"], to_frame(np.asarray([pc["position"]]), T)[0],
                                   atol=1e-9)
        np.testing.assert_allclose(
            quaternion_to_matrix(np.asarray(pb["quaternion"])),
            T[:3, :3] @ quaternion_to_matrix(np.asarray(pc["quaternion"])), atol=1e-9)
    R_b = quaternion_to_matrix(np.asarray(base["rotation"]))
    np.testing.assert_allclose(
        R_b, T[:3, :3] @ quaternion_to_matrix(np.asarray(d["rotation"])), atol=1e-9)
    # the top-down view into the opening comes back upright (it once came back 172° off)
    up_fit = R_b @ np.array([0.0, 0.0, 1.0])
    assert up_fit[2] > np.cos(np.radians(15.0))
    assert not d["suspect"], d["reasons"]
    # the frame's own checks: the shape is where the camera saw it and stands on the table
    assert d["free_space"] < 0.05 and abs(d["contact"]) < 0.015
    json.dumps(d, allow_nan=False)


def test_intrinsics_as_fields_or_k_or_a_file_give_the_same_fit(client, frame):
    a = post_depth(client, frame["png"], fx=str(INTR.fx), fy=str(INTR.fy), cx=str(INTR.cx),
                   cy=str(INTR.cy))
    b = post_depth(client, frame["png"], K=json.dumps(INTR.matrix.tolist()),
                   width=str(INTR.width), height=str(INTR.height))
    c = post_depth(client, frame["png"],
                   files={"intrinsics": ("cam.yaml", f"fx: {INTR.fx}\nfy: {INTR.fy}\n"
                                         f"cx: {INTR.cx}\ncy: {INTR.cy}\n".encode())})
    for r in (a, b, c):
        assert r.status_code == 200, r.text
        assert r.json()["base"] is None and r.json()["camera_pose"] is None
        assert r.json()["up_source"] == "support plane"
    np.testing.assert_allclose(a.json()["latent"], b.json()["latent"], atol=1e-9)
    np.testing.assert_allclose(a.json()["latent"], c.json()["latent"], atol=1e-9)


def test_a_mask_selects_the_pixels_and_float_npy_metres_work(client, frame):
    f = frame["frame"]
    depth = read_depth(frame["png"], "d.png")
    obs = observe_depth(depth, INTR, camera_pose=frame["pose"])
    buf = io.BytesIO()
    np.save(buf, depth.astype(np.float32))
    r = client.post(
        "/models/mug/complete-depth",
        files={"depth": ("d.npy", buf.getvalue()),
               "mask": ("m.png", depth_sim.mask_png(obs.mask))},
        data={"intrinsics": CAMERA_INFO, "camera_pose": json.dumps(
            {"position": f.camera_pose[:3, 3].tolist(),
             "quaternion": _quaternion(f.camera_pose[:3, :3])})},
    )
    assert r.status_code == 200, r.text
    out = r.json()
    # the pixels used are the mask's, less those core's segmentation drops (depth edges,
    # outliers): the same as core on the same inputs
    ref = observe_depth(depth.astype(np.float32).astype(float), INTR, mask=obs.mask,
                        camera_pose=f.camera_pose)
    used = np.asarray(Image.open(io.BytesIO(base64.b64decode(out["mask"]["png"])))) != 0
    np.testing.assert_array_equal(used, ref.mask)
    assert not (used & ~obs.mask).any()
    assert out["observed_points"] == out["mask"]["pixels"] == len(ref.points) > 1000
    assert out["base"]["frame"] == "base"


def _quaternion(R: np.ndarray) -> list[float]:
    from shapespace.core.transforms import matrix_to_quaternion

    return np.asarray(matrix_to_quaternion(R), dtype=float).tolist()


def test_bad_frames_get_a_clear_4xx(client, frame):
    png8 = io.BytesIO()
    Image.fromarray(np.full((INTR.height, INTR.width), 7, np.uint8)).save(png8, format="PNG")
    zeros = depth_sim.depth_png(np.zeros((INTR.height, INTR.width)))
    small = json.dumps({"fx": 365.0, "fy": 365.0, "cx": 160, "cy": 120, "width": 320,
                        "height": 240})
    skew = np.eye(4)
    skew[0, 1] = 0.5
    mask_small = depth_sim.mask_png(np.ones((10, 10), bool))
    cases = {
        "8-bit": post_depth(client, png8.getvalue(), intrinsics=CAMERA_INFO),
        "no valid pixel": post_depth(client, zeros, intrinsics=CAMERA_INFO),
        "size": post_depth(client, frame["png"], intrinsics=small),
        "no intrinsics": post_depth(client, frame["png"]),
        "two intrinsics": post_depth(client, frame["png"], intrinsics=CAMERA_INFO, fx="1"),
        "negative fx": post_depth(client, frame["png"], fx="-1", fy="1", cx="1", cy="1"),
        "missing cy": post_depth(client, frame["png"], fx="1", fy="1", cx="1"),
        "pose": post_depth(client, frame["png"], intrinsics=CAMERA_INFO,
                           camera_pose=json.dumps(skew.tolist())),
        "pose quaternion": post_depth(client, frame["png"], intrinsics=CAMERA_INFO,
                                      camera_pose='{"position": [0, 0, 1]}'),
        "depth scale": post_depth(client, frame["png"], intrinsics=CAMERA_INFO,
                                  depth_scale="-1"),
        "mask size": post_depth(client, frame["png"], intrinsics=CAMERA_INFO,
                                files={"mask": ("m.png", mask_small)}),
        "bbox": post_depth(client, frame["png"], intrinsics=CAMERA_INFO, bbox="[1, 2, 3]"),
        "up": post_depth(client, frame["png"], intrinsics=CAMERA_INFO, up="[0, 0, 0]"),
        "unknown part": post_depth(client, frame["png"], intrinsics=CAMERA_INFO, colour="1"),
        "unknown query": post_depth(client, frame["png"], "?strats=4", intrinsics=CAMERA_INFO),
        "viewpoint query": post_depth(client, frame["png"], "?viewpoint=0",
                                      intrinsics=CAMERA_INFO),
    }
    for what, r in cases.items():
        assert r.status_code == 422, (what, r.status_code, r.text)
        assert set(r.json()) == {"detail"}, what
    not_image = post_depth(client, b"hello", intrinsics=CAMERA_INFO)
    assert not_image.status_code == 415 and "PNG, NPY or TIFF" in not_image.json()["detail"]
    assert "8-bit" in cases["8-bit"].json()["detail"]
    assert f"{INTR.width}x{INTR.height}" in cases["size"].json()["detail"]
    assert "orthonormal" in cases["pose"].json()["detail"]
    assert "colour" in cases["unknown part"].json()["detail"]
    assert "strats" in cases["unknown query"].json()["detail"]
    no_depth = client.post("/models/mug/complete-depth", files={"mask": ("m.png", mask_small)},
                           data={"intrinsics": CAMERA_INFO})
    assert no_depth.status_code == 422 and "depth" in no_depth.json()["detail"]
    as_json = client.post("/models/mug/complete-depth", json={"depth": []})
    assert as_json.status_code == 422 and "multipart" in as_json.json()["detail"]
    missing = client.post("/models/kettle/complete-depth",
                          files={"depth": ("d.png", frame["png"])})
    assert missing.status_code == 404


def test_the_cloud_endpoint_says_when_a_fit_is_suspect_and_lists_alternatives(client):
    from shapespace.core.data.sampling import partial_view

    mesh = CATEGORIES["mug"].make_mesh(instance_params("mug", 3, 4242))
    hidden = partial_view(mesh, np.array([-1.0, 0.3, 0.1]))  # the handle behind the body
    seen = partial_view(mesh, np.array([0.0, 1.0, 0.2]))  # the handle in profile
    a = client.post("/models/mug/complete", json={"points": hidden.tolist()}).json()
    b = client.post("/models/mug/complete", json={"points": seen.tolist()}).json()
    assert a["suspect"] and a["ambiguous"] and a["reasons"]
    assert any("another pose" in reason for reason in a["reasons"])
    assert len(a["alternatives"]) >= 1
    alt = a["alternatives"][0]
    assert alt["rank"] == 1 and 0 <= alt["energy_gap"] < 0.15
    assert {g["name"] for g in alt["grasps"]} == {g["name"] for g in a["grasps"]}
    # an alternative is a distinct pose (> 30° from the result's)
    R0 = quaternion_to_matrix(np.asarray(a["rotation"]))
    R1 = quaternion_to_matrix(np.asarray(alt["rotation"]))
    angle = np.degrees(np.arccos(np.clip((np.trace(R0.T @ R1) - 1) / 2, -1, 1)))
    assert angle > 30
    assert not b["suspect"] and b["reasons"] == [] and b["alternatives"] == []
    assert 0 < b["coverage"] <= 1


def test_the_cloud_endpoint_takes_up_as_query_or_json(client):
    from shapespace.core.data.sampling import partial_view

    mesh = CATEGORIES["mug"].make_mesh(instance_params("mug", 3, 4242))
    view = partial_view(mesh, np.array([0.0, 1.0, 0.2]))
    # the same view in a frame whose up is -y (as a camera looking horizontally sees it)
    G = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # +z -> -y
    turned = view @ G.T
    a = client.post("/models/mug/complete", json={"points": turned.tolist(),
                                                  "up": [0.0, -1.0, 0.0]})
    xyz = "\n".join(" ".join(repr(float(v)) for v in p) for p in turned)
    b = client.post("/models/mug/complete?up=0&up=-1&up=0&retry=false",
                    files={"file": ("v.xyz", xyz)})
    plain = client.post("/models/mug/complete", json={"points": view.tolist()})
    for r in (a, b, plain):
        assert r.status_code == 200, r.text
    # fitted about the given up, the turned view gives the plain view's fit turned
    np.testing.assert_allclose(np.asarray(a.json()["points"]) @ G,
                               np.asarray(plain.json()["points"]), atol=2e-3)
    assert any("given up direction" in n for n in b.json()["notes"])
    bad = [client.post("/models/mug/complete", json={"points": view.tolist(), "up": [0, 0, 0]}),
           client.post("/models/mug/complete", json={"points": view.tolist(), "up": [0, 1]}),
           client.post("/models/mug/complete?up=0&up=0",
                       files={"file": ("v.xyz", "0 0 0\n")})]
    assert [r.status_code for r in bad] == [422, 422, 422]


def test_a_rotation_prior_puts_a_hidden_handle_on_its_true_side_in_the_base_frame(client):
    """A held-out mug whose body hides its handle from the camera (154° round from it),
    its handle along the base's +x. ``?rotation_prior=20`` with the camera pose: the base
    frame's handle grasp lands on the true handle (< 15 mm); without the prior it lies in
    the hidden arc's middle (> 20 mm off); without a camera pose the prior is 422."""
    import math

    from shapespace.core.data.categories import instance_params

    mug = CATEGORIES["mug"]
    params = instance_params("mug", 1, 1000)
    placed, obj_to_world = depth_sim.place_on_table(mug.make_mesh(params), xy=(0.01, -0.02))
    a, e = math.radians(-153.7), math.radians(25.0)
    eye = obj_to_world[:3, 3] + 0.6 * np.array([math.cos(e) * math.cos(a),
                                                math.cos(e) * math.sin(a), math.sin(e)])
    pose = look_at(eye, obj_to_world[:3, 3] + [0.0, 0.0, 0.05])
    png = depth_sim.depth_png(depth_sim.render_frame(placed, pose,
                                                     rng=np.random.default_rng(4)).depth)
    truth = next(g for g in mug.ground_truth_grasps(params) if g.name == "handle")
    p = next(p for p in truth.poses if p.name == "grasp").position
    handle = obj_to_world[:3, :3] @ p + obj_to_world[:3, 3]
    camera_pose = json.dumps({"matrix": pose.tolist()})

    def handle_error(r) -> float:
        assert r.status_code == 200, r.text
        g = next(g for g in r.json()["base"]["grasps"] if g["name"] == "handle")
        grasp = next(q for q in g["poses"] if q["name"] == "grasp")
        return float(np.linalg.norm(np.asarray(grasp["position"]) - handle))

    plain = post_depth(client, png, intrinsics=CAMERA_INFO, camera_pose=camera_pose)
    prior = post_depth(client, png, "?rotation_prior=20", intrinsics=CAMERA_INFO,
                       camera_pose=camera_pose)
    assert handle_error(plain) > 0.02
    assert handle_error(prior) < 0.015
    no_pose = post_depth(client, png, "?rotation_prior=20", intrinsics=CAMERA_INFO)
    assert no_pose.status_code == 422 and "camera_pose" in no_pose.text


def test_a_label_image_mask_and_a_colour_image_over_rest(client):
    """A mug with a box touching it (stereo frame): the ``mask`` part as a label image with
    ``mask_label`` fits that id's pixels; ``bbox`` with an ``rgb`` part splits the box off
    the mug, as core does on the same inputs; bad ``mask_label`` / ``rgb`` answer 422."""
    from shapespace.core.perception.segmentation import segment

    f = touching_frame()
    colours = np.array([[200, 40, 30], [40, 60, 190], [150, 140, 130]], np.uint8)
    rgb = colours[np.where(f.labels >= 0, f.labels, 2)]
    labels = label_image(f)

    def png(arr):
        buf = io.BytesIO()
        Image.fromarray(arr).save(buf, format="PNG")
        return buf.getvalue()

    depth = io.BytesIO()
    np.save(depth, f.depth.astype(np.float32))
    i = f.intrinsics
    cam = json.dumps({"fx": i.fx, "fy": i.fy, "cx": i.cx, "cy": i.cy, "width": i.width,
                      "height": i.height})
    parts = {"depth": ("d.npy", depth.getvalue())}

    def post(files, **data):
        return client.post("/models/mug/complete-depth", files={**parts, **files},
                           data={"intrinsics": cam, **data})

    def used(resp):
        assert resp.status_code == 200, resp.text
        return np.asarray(Image.open(io.BytesIO(base64.b64decode(
            resp.json()["mask"]["png"])))) != 0

    by_id = used(post({"mask": ("l.png", png(labels))}, mask_label="9"))
    assert (by_id & (f.labels == 1)).sum() > 0.95 * by_id.sum() > 500
    vv, uu = np.nonzero((f.labels == 0) & np.isfinite(f.depth))
    bbox = [int(uu.min() - 4), int(vv.min() - 4), int(uu.max() + 5), int(vv.max() + 5)]
    split = used(post({"rgb": ("c.png", png(rgb))}, bbox=json.dumps(bbox)))
    ref = segment(f.depth.astype(np.float32).astype(float), f.intrinsics, bbox=tuple(bbox),
                  rgb=rgb)
    np.testing.assert_array_equal(split, ref.mask)
    assert (split & (f.labels == 1)).sum() < 20
    by_depth = used(post({}, bbox=json.dumps(bbox)))  # split at its depth steps, as core does
    np.testing.assert_array_equal(by_depth, segment(
        f.depth.astype(np.float32).astype(float), f.intrinsics, bbox=tuple(bbox)).mask)
    assert (by_depth & (f.labels == 1)).sum() < 60
    for files, data, says in (
            ({"mask": ("l.png", png(labels))}, {"mask_label": "4"}, "mask label 4"),
            ({}, {"mask_label": "5"}, "needs a mask"),
            ({"mask": ("l.png", png(labels))}, {"mask_label": "0"}, "positive"),
            ({"rgb": ("c.png", png(rgb[:, :-2]))}, {"bbox": json.dumps(bbox)}, "rgb must be"),
            ({"rgb": ("c.png", b"GIF89a....")}, {"bbox": json.dumps(bbox)}, "rgb")):
        resp = post(files, **data)
        assert resp.status_code in (415, 422), resp.text
        assert says in resp.text, resp.text

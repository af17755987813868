"""Grasp trials over REST: ``POST /models/{name}/trial`` through HTTP with the
shipped mug model and a procedural mug mesh uploaded as PLY; outcomes checked against plain
physical truths (a handle grasp placed from a view of the handle lifts the mug; the same grasp
placed 5 cm off does not), bad meshes and requests against clear 4xx."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from fastapi.testclient import TestClient
from shapespace.app.api import create_app
from shapespace.core.data.io import cloud_to_bytes
from shapespace.core.data.sampling import partial_view, voxel_downsample
from shapespace.core.evaluation.grasp_trials import procedural_instances
from shapespace.core.space.store import SHIPPED_MODELS_DIR

from tests.conftest import ROOT

pytestmark = pytest.mark.skipif(
    not (ROOT / "models" / "mug" / "model.json").is_file(), reason="models/mug not built"
)


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    user = tmp_path_factory.mktemp("user-models")
    app = create_app(user, shipped_dir=SHIPPED_MODELS_DIR, fit_timeout_s=60, queue_timeout_s=120,
                     hulls_cache_dir=tmp_path_factory.mktemp("hulls"))
    with TestClient(app) as c:
        yield c


@pytest.fixture(scope="module")
def mug():
    """A held-out procedural mug (its mesh as PLY) and a view from its handle's side."""
    inst = procedural_instances("mug", 1)[0]
    view = voxel_downsample(partial_view(inst.mesh, np.array([0.8, 0.3, 0.5])), 1000)
    return {"mesh": inst.mesh, "ply": inst.mesh.export(file_type="ply"),
            "view": cloud_to_bytes(view, "ply"), "points": view}


def post_trial(client: TestClient, ply: bytes, name: str = "m.ply", query: str = "",
               files=None, **data):
    return client.post(f"/models/mug/trial{query}",
                       files={"mesh": (name, ply), **(files or {})}, data=data)


@pytest.fixture(scope="module")
def from_view(client, mug):
    r = post_trial(client, mug["ply"], files={"view": ("v.ply", mug["view"])}, grasp="handle")
    assert r.status_code == 200, r.text
    return r.json()


@pytest.mark.slow
def test_a_handle_grasp_placed_from_a_view_lifts_the_mug(from_view):
    r = from_view
    assert r["outcome"] == "success" and r["cause"] == "success", (r["cause"], r["detail"])
    assert r["method"] == "cls" and r["frame"] == "mesh" and r["grasp"] == "handle"
    assert 0.10 <= r["lifted"] <= 0.16 and r["contacts"] == [True, True]
    tr = r["trajectory"]
    n = len(tr["times"])
    assert n > 100 and np.all(np.diff(tr["times"]) > 0)
    for key, width in (("hand_pos", 3), ("hand_quat", 4), ("fingers", 2),
                       ("object_pos", 3), ("object_quat", 4)):
        assert np.asarray(tr[key]).shape == (n, width), key
    # the recorded object rose with the hand by the end
    obj = np.asarray(tr["object_pos"])
    assert obj[-1, 2] - obj[0, 2] == pytest.approx(r["lifted"], abs=0.02)
    assert [p["name"] for p in r["phases"]][:1] == ["settle"]
    assert "close" in [p["name"] for p in r["phases"]]
    json.dumps(r, allow_nan=False)


@pytest.mark.slow
def test_a_given_fit_places_the_grasp_and_a_wrong_frame_map_fails(client, mug, from_view):
    fit = client.post("/models/mug/complete", files={"file": ("v.ply", mug["view"])}).json()
    body = json.dumps({k: fit[k] for k in ("latent", "rotation", "translation", "scale")})
    same = post_trial(client, mug["ply"], grasp="handle", fit=body)
    assert same.status_code == 200, same.text
    # the same fit as the worker's own (same view, same defaults): the same trial, bit for bit
    assert same.json()["method"] == "fit"
    assert same.json()["trajectory"] == from_view["trajectory"]
    # the observation said the mug lay 5 cm off: the grasp misses the handle
    T = np.eye(4)
    T[:3, 3] = [0.05, 0.0, 0.0]
    off = post_trial(client, mug["ply"], grasp="handle", fit=body,
                     to_observation=json.dumps(T.tolist()))
    assert off.status_code == 200, off.text
    assert off.json()["outcome"] == "failure" and off.json()["cause"] != "success"
    assert off.json()["detail"]


def test_bad_meshes_get_a_clear_4xx_and_real_world_ones_are_repaired(client, mug):
    millimetres = mug["mesh"].copy()
    millimetres.apply_scale(1000.0)
    empty = b"ply\nformat ascii 1.0\nelement vertex 0\nelement face 0\nend_header\n"
    view = {"view": ("v.ply", mug["view"])}
    cases = {
        "millimetres": post_trial(client, millimetres.export(file_type="ply"), files=view,
                                  grasp="handle"),
        "empty": post_trial(client, empty, files=view, grasp="handle"),
        "garbage": post_trial(client, b"\x00not a mesh" * 10, files=view, grasp="handle"),
    }
    for what in ("empty", "garbage"):
        assert cases[what].status_code == 422, (what, cases[what].text)
    # real-world meshes are repaired, not refused: the trial runs and says what was done (an
    # open mesh's voxel remesh: tests/core/evaluation/test_surface_columns.py, quicker there)
    r = cases["millimetres"]
    assert r.status_code == 200, r.text
    assert "millimetres" in " ".join(r.json()["mesh_notes"]), r.json()["mesh_notes"]
    assert post_trial(client, mug["ply"], files=view, grasp="handle").json()["mesh_notes"] == []
    r = post_trial(client, mug["ply"], name="m.blend", files=view, grasp="handle")
    assert r.status_code == 415, r.text
    huge = trimesh.creation.icosphere(subdivisions=2, radius=0.05).export(file_type="ply")
    small = create_app(SHIPPED_MODELS_DIR, max_body_bytes=len(huge) // 2)
    with TestClient(small) as c:
        r = post_trial(c, huge, files=view, grasp="handle")
        assert r.status_code == 413, r.text


def test_bad_requests_get_a_clear_4xx(client, mug):
    view = {"view": ("v.ply", mug["view"])}
    fit = json.dumps({"latent": [0.0] * 3})
    cases = {
        "no grasp": post_trial(client, mug["ply"], files=view),
        "unknown grasp": post_trial(client, mug["ply"], files=view, grasp="spout"),
        "neither": post_trial(client, mug["ply"], grasp="handle"),
        "both": post_trial(client, mug["ply"], files=view, grasp="handle",
                           fit=json.dumps({"latent": [0.0] * 8})),
        "latent size": post_trial(client, mug["ply"], grasp="handle", fit=fit),
        "fit field": post_trial(client, mug["ply"], grasp="handle",
                                fit=json.dumps({"latent": [0.0] * 8, "scael": 1})),
        "method": post_trial(client, mug["ply"], files=view, grasp="handle", method="magic"),
        "frame map": post_trial(client, mug["ply"], files=view, grasp="handle",
                                to_observation="[[2,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]"),
        "shake": post_trial(client, mug["ply"], files=view, grasp="handle", shake="maybe"),
        "viewpoint": post_trial(client, mug["ply"], files=view, grasp="handle",
                                viewpoint="[0, 0]"),
        "viewpoint with a fit": post_trial(client, mug["ply"], grasp="handle",
                                           fit=json.dumps({"latent": [0.0] * 8}),
                                           viewpoint="[0, 0, 0]"),
        "negative prior": post_trial(client, mug["ply"], files=view, grasp="handle",
                                     rotation_prior="-1"),
        "prior not a number": post_trial(client, mug["ply"], files=view, grasp="handle",
                                         rotation_prior="high"),
        "prior with cpd": post_trial(client, mug["ply"], files=view, grasp="handle",
                                     method="cpd", rotation_prior="20"),
        "prior with a fit": post_trial(client, mug["ply"], grasp="handle",
                                       fit=json.dumps({"latent": [0.0] * 8}),
                                       rotation_prior="20"),
        "unknown part": post_trial(client, mug["ply"], files=view, grasp="handle", speed="9"),
        "unknown query": post_trial(client, mug["ply"], query="?timeout=1", files=view,
                                    grasp="handle"),
        "json body": client.post("/models/mug/trial", json={"grasp": "handle"}),
    }
    for what, r in cases.items():
        assert r.status_code == 422, (what, r.status_code, r.text)
        assert set(r.json()) == {"detail"}, what
    assert "spout" in cases["unknown grasp"].json()["detail"]
    assert "scael" in cases["fit field"].json()["detail"]
    assert "speed" in cases["unknown part"].json()["detail"]
    r = client.post("/models/kettle/trial", files={"mesh": ("m.ply", mug["ply"])},
                    data={"grasp": "handle"})
    assert r.status_code == 404


def test_a_view_hiding_the_handle_with_its_viewpoint_aims_behind_the_body(client, mug):
    """Seen from straight behind the handle (+x), with the camera's position: the hand closes
    on the handle's side of the body, where the handle is (the fit kept the shape off what
    the camera saw around the cloud)."""
    from shapespace.core.data.sampling import view_eye

    d = np.array([-1.0, 0.0, 0.1])
    view = voxel_downsample(partial_view(mug["mesh"], d), 1000)
    r = post_trial(client, mug["ply"], files={"view": ("v.ply", cloud_to_bytes(view, "ply"))},
                   grasp="handle", viewpoint=json.dumps(view_eye(mug["mesh"], d).tolist()))
    assert r.status_code == 200, r.text
    body = r.json()
    t_close = next(p["time"] for p in body["phases"] if p["name"] == "close")
    k = int(np.searchsorted(body["trajectory"]["times"], t_close))
    x, y, _ = body["trajectory"]["hand_pos"][k]
    assert x > 0.04 and abs(np.degrees(np.arctan2(y, x))) < 40.0, (x, y)


def test_an_orientation_prior_lifts_a_mug_whose_handle_the_view_hides(client, mug):
    """The grasp trials' ``partial_1`` of this held-out mug: the camera 154° round from the
    handle sees no handle. CLS alone aims at the middle of the arc the body hides and closes
    on nothing; told that the mug stands as the canonical one (``rotation_prior``), it aims
    at the true handle and the mug is lifted."""
    from shapespace.core.data.sampling import view_directions, view_eye

    d = view_directions(6)[1]
    view = voxel_downsample(partial_view(mug["mesh"], d), 1000)
    files = {"view": ("v.ply", cloud_to_bytes(view, "ply"))}
    eye = json.dumps(view_eye(mug["mesh"], d).tolist())
    plain = post_trial(client, mug["ply"], files=files, grasp="handle", viewpoint=eye)
    prior = post_trial(client, mug["ply"], files=files, grasp="handle", viewpoint=eye,
                       rotation_prior="20")
    assert plain.status_code == 200 and prior.status_code == 200, (plain.text, prior.text)
    assert plain.json()["outcome"] == "failure"
    assert prior.json()["outcome"] == "success", prior.json()["detail"]
    assert prior.json()["lifted"] >= 0.10


def test_the_trial_and_depth_endpoints_are_documented(client):
    spec = client.get("/openapi.json").json()
    trial = spec["paths"]["/models/{name}/trial"]["post"]
    props = trial["requestBody"]["content"]["multipart/form-data"]["schema"]["properties"]
    assert {"mesh", "grasp", "view", "fit", "to_observation", "viewpoint",
            "rotation_prior"} <= set(props)
    assert props["grasp"]["example"] == "handle"
    depth = spec["paths"]["/models/{name}/complete-depth"]["post"]
    props = depth["requestBody"]["content"]["multipart/form-data"]["schema"]["properties"]
    assert {"depth", "intrinsics", "mask", "bbox", "seed_pixel", "camera_pose", "up",
            "depth_scale"} <= set(props)
    assert all("example" in props[k] for k in ("intrinsics", "camera_pose", "bbox"))
    out = spec["components"]["schemas"]["CompletionOut"]["properties"]  # the one result schema
    assert {"frame", "mask", "base", "suspect", "reasons", "alternatives"} <= set(out)
    info = spec["components"]["schemas"]["ModelInfo"]["properties"]
    assert {"source", "folder"} <= set(info)

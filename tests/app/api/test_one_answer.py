"""One answer everywhere: the same cloud and the same depth frame through the three front doors
(the real FastAPI app over HTTP, the real ``shapespace complete --json`` in a subprocess, and
the Python API's ``to_dict()``) give the same fields, valid against the one result schema
(``app.api.schemas.CompletionOut``), with the same values (to rounding; the fit's timing aside).
The README's list of result fields is the schema's."""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from shapespace.app.api import create_app
from shapespace.app.api.schemas import CompletionOut
from shapespace.core.data.categories import CATEGORIES
from shapespace.core.data.io import read_cloud
from shapespace.core.fit import InferenceParams, infer
from shapespace.core.perception import depth_sim
from shapespace.core.perception.camera import look_at, parse_intrinsics, read_depth
from shapespace.core.perception.depth import complete_depth
from shapespace.core.perception.next_view import next_view_of_depth
from shapespace.core.space import load_model
from shapespace.core.space.store import SHIPPED_MODELS_DIR

from tests.conftest import ROOT

pytestmark = pytest.mark.skipif(
    not (ROOT / "models" / "mug" / "model.json").is_file(), reason="models/mug not built"
)
TIMING = {"seconds", "wait_seconds"}  # how long it took differs from door to door


def _env(user_models: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env["SHAPESPACE_MODELS"] = str(user_models)  # empty: the shipped copy answers
    env["OPENBLAS_NUM_THREADS"] = "1"
    return env


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> dict:
    """A held-out mug's partial view (PLY) and a depth frame of another (PNG, CameraInfo JSON,
    camera pose), written as a user would have them; an empty user models folder."""
    tmp = tmp_path_factory.mktemp("one-answer")
    user = tmp / "user-models"
    user.mkdir()
    subprocess.run(["shapespace", "generate", "mug", "--count", "1", "--seed", "1000",
                    "--start", "1", "--views", "1", "--out", str(tmp / "v"), "--quiet"],
                   check=True, env=_env(user), capture_output=True)
    mug = CATEGORIES["mug"]
    mesh = mug.make_mesh(mug.sample_params(np.random.default_rng(1001)))
    placed, _ = depth_sim.place_on_table(mesh)
    pose = look_at((0.05, 0.0, 0.65), (0.0, 0.0, 0.05))
    frame = depth_sim.render_frame(placed, pose, rng=np.random.default_rng(3))
    k = depth_sim.KINECT
    (tmp / "depth.png").write_bytes(depth_sim.depth_png(frame.depth))
    (tmp / "camera.json").write_text(json.dumps(
        {"width": k.width, "height": k.height, "k": k.matrix.ravel().tolist()}))
    (tmp / "pose.json").write_text(json.dumps({"matrix": pose.tolist()}))
    return {"tmp": tmp, "user": user, "view": tmp / "v" / "views" / "mug_001_view0.ply",
            "pose": pose}


@pytest.fixture(scope="module")
def client(work):
    app = create_app(work["user"], shipped_dir=SHIPPED_MODELS_DIR, fit_timeout_s=120,
                     queue_timeout_s=120)
    with TestClient(app) as c:
        yield c


def _cli(work, *args: str) -> dict:
    out = subprocess.run(["shapespace", "complete", "mug", *args, "--json"], env=_env(work["user"]),
                         capture_output=True, text=True, timeout=300, cwd=work["tmp"])
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def _same(a, b, where: str = "") -> None:
    """``a`` and ``b`` alike: the same keys at every level, numbers to rounding."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and sorted(a) == sorted(b), (
            f"{where or 'top'}: fields differ: {sorted(set(a) ^ set(b))}")
        for key in a:
            if key not in TIMING:
                _same(a[key], b[key], f"{where}.{key}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), f"{where}: lengths differ"
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _same(x, y, f"{where}[{i}]")
    elif isinstance(a, float) or isinstance(b, float):
        assert not isinstance(a, bool) and not isinstance(b, bool), where
        assert math.isclose(a, b, rel_tol=1e-6, abs_tol=1e-9), f"{where}: {a} != {b}"
    else:
        assert a == b, f"{where}: {a!r} != {b!r}"


def _three_alike(rest: dict, cli: dict, py: dict) -> None:
    for d in (rest, cli, py):
        CompletionOut.model_validate(d)  # the one schema (extra fields are refused)
    assert Path(rest["folder"]).resolve() == Path(cli["folder"]).resolve() == \
        Path(py["folder"]).resolve() == (SHIPPED_MODELS_DIR / "mug").resolve()
    for d in (rest, cli, py):
        d.pop("folder")
    _same(rest, cli)
    _same(rest, py)


def test_a_cloud_gives_one_answer_from_rest_cli_and_python(work, client):
    with open(work["view"], "rb") as f:
        r = client.post("/models/mug/complete", files={"file": ("view.ply", f.read())})
    assert r.status_code == 200, r.text
    rest = r.json()
    cli = _cli(work, str(work["view"]))
    model = load_model("mug")
    fit = infer(model, read_cloud(work["view"]), InferenceParams())
    py = fit.to_dict(model, folder=SHIPPED_MODELS_DIR / "mug")
    assert rest["frame"] == "cloud" and rest["source"] == "shipped" and rest["grasps"]
    assert "mask" not in rest and "base" not in rest  # a cloud has no depth-frame fields
    # the Python result carries the verdict itself, the same as the dict's
    assert (fit.suspect, list(fit.reasons), fit.coverage) == (
        py["suspect"], py["reasons"], py["coverage"])
    assert len(py["notes"]) == len(set(py["notes"]))  # each note once
    _three_alike(rest, cli, py)


def test_a_depth_frame_gives_one_answer_from_rest_cli_and_python(work, client):
    tmp = work["tmp"]
    r = client.post("/models/mug/complete-depth", files={
        "depth": ("depth.png", (tmp / "depth.png").read_bytes(), "image/png")},
        data={"intrinsics": (tmp / "camera.json").read_text(),
              "camera_pose": (tmp / "pose.json").read_text()})
    assert r.status_code == 200, r.text
    rest = r.json()
    cli = _cli(work, "--depth", str(tmp / "depth.png"), "--intrinsics", str(tmp / "camera.json"),
               "--camera-pose", str(tmp / "pose.json"))
    model = load_model("mug")
    depth = read_depth((tmp / "depth.png").read_bytes(), "depth.png")
    intr = parse_intrinsics((tmp / "camera.json").read_bytes(), "camera.json")
    done = complete_depth(model, depth, intr, camera_pose=work["pose"])
    py = done.to_dict(model, folder=SHIPPED_MODELS_DIR / "mug",
                      next_view=next_view_of_depth(done, depth, intr))
    assert rest["frame"] == "camera" and rest["base"]["frame"] == "base"
    for key in ("mask", "free_space", "contact", "observed_points", "plane"):
        assert rest[key] is not None, key
    # the depth path keeps its richer verdict, and the Python result carries it too
    assert done.result.suspect == done.assessment.suspect == py["suspect"]
    assert py["free_space"] == done.assessment.free_space
    _three_alike(rest, cli, py)


def test_the_readme_lists_the_schema_fields():
    """The README's table of result fields is the schema's, generated from it (make figures)."""
    text = (ROOT / "README.md").read_text()
    region = re.search(r"<!-- figures:completion-fields -->\n(.*?)<!-- /figures:", text, re.S)
    assert region, "README lacks the completion-fields region"
    listed = re.findall(r"^\| `(\w+)` \|", region[1], re.M)
    assert listed == list(CompletionOut.model_fields)
    # and every field the README names in backticks as a result field exists
    for name in re.findall(r"`(\w+)`", region[1]):
        assert name in CompletionOut.model_fields or name in {
            "frame", "base", "alternatives", "reasons", "suspect"}, name


def test_a_new_optional_field_is_one_line(work):
    """Others add fields (``next_view``, ``mesh``): an optional one is one line of the schema
    and needs no change to the answers that lack it; a misspelt field is refused."""
    from pydantic import Field, ValidationError, create_model

    extended = create_model("Extended", __base__=CompletionOut,
                            next_view=(list[float] | None, Field(None)))
    model = load_model("mug")
    d = infer(model, read_cloud(work["view"]), InferenceParams(starts=2)).to_dict(model)
    assert extended.model_validate(d).next_view is None
    with pytest.raises(ValidationError):
        CompletionOut.model_validate({**d, "nxt_view": [0.0]})


def test_refined_grasps_give_one_answer_from_rest_cli_and_python(work, client):
    """``refine`` (REST ``?refine=true``, ``--refine``, ``to_dict(refine=True)``): the same
    refined grasps and the same report of each, from every door."""
    with open(work["view"], "rb") as f:
        r = client.post("/models/mug/complete?refine=true",
                        files={"file": ("view.ply", f.read())})
    assert r.status_code == 200, r.text
    rest = r.json()
    cli = _cli(work, str(work["view"]), "--refine")
    model = load_model("mug")
    fit = infer(model, read_cloud(work["view"]), InferenceParams())
    py = fit.to_dict(model, folder=SHIPPED_MODELS_DIR / "mug", refine=True)
    assert [g["name"] for g in rest["refinement"]] == [g.name for g in model.grasps]
    for rep, g in zip(rest["refinement"], rest["grasps"], strict=True):
        assert rep["feasible"], rep
        grasp_pose = [p for p in g["poses"] if p["name"] == "grasp"][-1]
        assert grasp_pose["params"]["opening"] == pytest.approx(rep["opening_after"])
        assert rep["opening_after"] == pytest.approx(rep["width"] + 0.002)
    _three_alike(rest, cli, py)

"""``shapespace complete`` on a depth frame: files a camera gives, grasps in the base frame."""

from __future__ import annotations

import json

import numpy as np
import pytest
from shapespace.app.cli import main
from shapespace.core.data.categories import CATEGORIES
from shapespace.core.perception import depth_sim
from shapespace.core.perception.camera import look_at

from tests._touching import label_image, touching_frame


@pytest.fixture(scope="module")
def frame_files(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("depth")
    mug = CATEGORIES["mug"]
    params = mug.sample_params(np.random.default_rng(1001))
    placed, obj_to_world = depth_sim.place_on_table(mug.make_mesh(params), xy=(0.02, 0.01))
    pose = look_at((0.02, 0.0, 0.65), (0.0, 0.0, 0.05))  # top-down, into the opening
    frame = depth_sim.render_frame(placed, pose, rng=np.random.default_rng(3))
    (tmp / "d.png").write_bytes(depth_sim.depth_png(frame.depth))
    intr = depth_sim.KINECT
    (tmp / "cam.json").write_text(json.dumps(
        {"width": intr.width, "height": intr.height, "k": intr.matrix.ravel().tolist()}))
    (tmp / "pose.json").write_text(json.dumps({"matrix": pose.tolist()}))
    truth = {g.name: g for g in mug.ground_truth_grasps(params)}
    return tmp, truth, obj_to_world


def _run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(["complete", "mug", *argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_depth_frame_to_base_frame_grasps(frame_files, capsys):
    tmp, truth, obj_to_world = frame_files
    code, out, _ = _run(capsys, "--depth", str(tmp / "d.png"), "--intrinsics",
                        str(tmp / "cam.json"), "--camera-pose", str(tmp / "pose.json"),
                        "--json")
    assert code == 0
    res = json.loads(out)
    assert res["frame"] == "camera" and res["base"]["frame"] == "base"
    handle = next(g for g in res["base"]["grasps"] if g["name"] == "handle")
    grasp = next(p for p in handle["poses"] if p["name"] == "grasp")
    true = next(p for p in truth["handle"].poses if p.name == "grasp")
    expected = obj_to_world[:3, :3] @ true.position + obj_to_world[:3, 3]
    assert np.linalg.norm(np.asarray(grasp["position"]) - expected) < 0.015
    assert any("camera pose" in n for n in res["notes"])


def test_depth_needs_intrinsics_and_not_a_cloud(frame_files, capsys):
    tmp, _, _ = frame_files
    code, _, err = _run(capsys, "--depth", str(tmp / "d.png"))
    assert code == 2 and "--intrinsics" in err
    code, _, err = _run(capsys, str(tmp / "x.ply"), "--depth", str(tmp / "d.png"),
                        "--intrinsics", str(tmp / "cam.json"))
    assert code == 2 and "not both" in err
    code, _, err = _run(capsys)
    assert code == 2 and "CLOUD" in err
    (tmp / "bad.json").write_text('{"fx": 1}')
    code, _, err = _run(capsys, "--depth", str(tmp / "d.png"), "--intrinsics",
                        str(tmp / "bad.json"))
    assert code == 2 and "intrinsics" in err


def test_rotation_prior_puts_a_hidden_handle_on_its_true_side(tmp_path, capsys):
    """``complete CLOUD --viewpoint X Y Z --rotation-prior 20`` on the grasp trials' hardest
    view of a held-out mug (26° off straight behind its handle): the handle grasp lands on
    the true handle side (+x of the body's axis), with ``--up`` too; without the prior in
    the arc's middle; a negative weight is refused (exit 2)."""
    import math

    from shapespace.core.data.categories import instance_params
    from shapespace.core.data.io import write_cloud
    from shapespace.core.data.sampling import partial_view, view_eye

    mesh = CATEGORIES["mug"].make_mesh(instance_params("mug", 1, 1000))  # handle at +x
    a = math.radians(-153.7)
    d = np.array([math.cos(a), math.sin(a), 0.05])
    cloud = tmp_path / "view.ply"
    write_cloud(cloud, partial_view(mesh, d))
    eye = [repr(float(v)) for v in view_eye(mesh, d)]

    def handle_side(*extra: str) -> float:
        code, out, err = _run(capsys, str(cloud), "--viewpoint", *eye, "--json", *extra)
        assert code == 0, err
        (g,) = [g for g in json.loads(out)["grasps"] if g["name"] == "handle"]
        x, y = np.asarray(g["poses"][-1]["position"])[:2] - [mesh.bounds[0][0] + 0.046, 0.0]
        return abs(math.degrees(math.atan2(y, x)))

    assert handle_side() > 20.0
    assert handle_side("--rotation-prior", "20") < 10.0
    assert handle_side("--rotation-prior", "20", "--up", "0", "0", "1") < 10.0
    code, _, err = _run(capsys, str(cloud), "--rotation-prior", "-1")
    assert code == 2 and "rotation_prior" in err


def test_rotation_prior_on_a_depth_frame_needs_its_camera_pose(frame_files, capsys):
    tmp, _, _ = frame_files
    args = ("--depth", str(tmp / "d.png"), "--intrinsics", str(tmp / "cam.json"),
            "--rotation-prior", "20")
    code, _, err = _run(capsys, *args)
    assert code == 2 and "camera_pose" in err
    code, out, err = _run(capsys, *args, "--camera-pose", str(tmp / "pose.json"), "--json")
    assert code == 0, err
    assert json.loads(out)["base"]["frame"] == "base"  # where the prior was read


def test_out_obj_writes_the_closed_completed_mesh(tmp_path, capsys):
    import trimesh
    from shapespace.core.data.io import write_cloud
    from shapespace.core.data.sampling import partial_view

    mug = CATEGORIES["mug"]
    mesh = mug.make_mesh(mug.sample_params(np.random.default_rng(1002)))
    write_cloud(tmp_path / "v.ply", partial_view(mesh, np.array([1.0, 0.4, 0.6])))
    code, out, _ = _run(capsys, str(tmp_path / "v.ply"), "--out", str(tmp_path / "c.obj"),
                        "--starts", "4", "--no-retry", "--json")
    assert code == 0
    res = json.loads(out)
    got = trimesh.load(tmp_path / "c.obj", force="mesh", process=True)
    assert got.is_watertight and res["mesh"]["faces"] == len(got.faces)
    from shapespace.core.metrics import surface_distances

    assert surface_distances(mesh, got, samples=1000).rms < 0.006  # a mug, not a blob
    # .ply is points unless --mesh asks for the surface
    code, _, _ = _run(capsys, str(tmp_path / "v.ply"), "--out", str(tmp_path / "c.ply"),
                      "--starts", "2", "--no-retry", "--mesh")
    assert code == 0
    assert len(trimesh.load(tmp_path / "c.ply", process=False).faces) == len(got.faces)


@pytest.fixture(scope="module")
def touching_files(tmp_path_factory):
    """A stereo frame of a mug with a box touching it, as files: float .npy depth, a colour
    PNG (red mug, blue box, grey table), a 16-bit label image (mug 5, box 9), the mug's box."""
    from PIL import Image

    tmp = tmp_path_factory.mktemp("touching")
    f = touching_frame()
    rng = np.random.default_rng(0)
    colours = np.array([[200, 40, 30], [40, 60, 190], [150, 140, 130]], float)
    rgb = colours[np.where(f.labels >= 0, f.labels, 2)]
    rgb *= (0.75 + 0.25 * rng.random(f.labels.shape))[..., None]
    Image.fromarray(np.clip(rgb, 0, 255).astype(np.uint8)).save(tmp / "rgb.png")
    Image.fromarray(label_image(f)).save(tmp / "labels.png")
    np.save(tmp / "d.npy", f.depth.astype(np.float32))
    i = f.intrinsics
    (tmp / "cam.json").write_text(json.dumps({"fx": i.fx, "fy": i.fy, "cx": i.cx, "cy": i.cy,
                                              "width": i.width, "height": i.height}))
    vv, uu = np.nonzero((f.labels == 0) & np.isfinite(f.depth))
    bbox = (uu.min() - 4, vv.min() - 4, uu.max() + 5, vv.max() + 5)
    return tmp, f, bbox


def _mask_used(out: dict) -> np.ndarray:
    import base64
    import io

    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(base64.b64decode(out["mask"]["png"])))) != 0


def test_depth_with_a_label_image_and_a_colour_image(touching_files, capsys):
    """``--mask L --mask-label 9`` fits the pixels of id 9 (those core keeps of them);
    ``--bbox`` splits the touching box off the mug at its depth steps, ``--bbox --rgb`` by
    colour; a label
    not in the image, or ``--mask-label`` without ``--mask``, exit 2."""
    tmp, f, bbox = touching_files
    frame = ("--depth", str(tmp / "d.npy"), "--intrinsics", str(tmp / "cam.json"), "--json")
    code, out, _ = _run(capsys, *frame, "--mask", str(tmp / "labels.png"), "--mask-label", "5")
    assert code == 0
    used = _mask_used(json.loads(out))
    assert (used & (f.labels == 0)).sum() > 0.95 * used.sum() > 5000
    box_args = ("--bbox", *(str(int(v)) for v in bbox))
    code, out, _ = _run(capsys, *frame, *box_args)
    assert code == 0
    by_depth = json.loads(out)  # of ~300 box pixels joined by the touching footprints
    assert (_mask_used(by_depth) & (f.labels == 1)).sum() < 60
    assert any("split the cluster at its depth steps" in n for n in by_depth["notes"])
    code, out, _ = _run(capsys, *frame, *box_args, "--rgb", str(tmp / "rgb.png"))
    assert code == 0
    split = json.loads(out)
    assert (_mask_used(split) & (f.labels == 1)).sum() < 20
    assert any("split the cluster by colour" in n for n in split["notes"])
    code, _, err = _run(capsys, *frame, "--mask", str(tmp / "labels.png"), "--mask-label", "7")
    assert code == 2 and "mask label 7" in err and "5, 9" in err
    code, _, err = _run(capsys, *frame, "--mask-label", "5")
    assert code == 2 and "--mask" in err

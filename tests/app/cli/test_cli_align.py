"""``shapespace align`` and ``train --align`` on a small scrambled folder: files written, the
report and contact sheet, the overrides file applied on the next run, the warning without
``--align``."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from shapespace.app.cli import main
from shapespace.core.data.categories import CATEGORIES
from shapespace.core.transforms import matrix_to_quaternion, quaternion_to_matrix, random_rotation

from tests._service_models import assert_surface_on_points


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    root = tmp_path_factory.mktemp("scrambled")
    mug = CATEGORIES["mug"]
    rng = np.random.default_rng(5)
    for i in range(3):
        mesh = mug.make_mesh(mug.sample_params(rng))
        t = np.eye(4)
        t[:3, :3] = random_rotation(rng)
        t[:3, 3] = rng.uniform(-0.2, 0.2, 3)
        # a grasp annotated on the rim (the mesh's top vertex), approaching straight down
        top = mesh.vertices[int(np.argmax(mesh.vertices[:, 2]))]
        down = matrix_to_quaternion(t[:3, :3] @ np.diag([1.0, -1.0, -1.0]))
        pos = t[:3, :3] @ top + t[:3, 3]
        mesh.apply_transform(t)
        unit = 1000.0 if i == 1 else 1.0
        if i == 1:
            mesh.apply_scale(1000.0)  # exported in millimetres
        mesh.export(root / f"mug_{i}.ply")
        (root / f"mug_{i}.grasps.json").write_text(json.dumps({"grasps": [{
            "name": "rim", "poses": [{"name": "grasp", "position": (unit * pos).tolist(),
                                      "quaternion": down.tolist(),
                                      "params": {"opening": unit * 0.04}}]}]}))
    return root


def test_align_writes_meshes_report_sheet_and_applies_overrides(folder, tmp_path, capsys):
    out = tmp_path / "aligned"
    assert main(["align", str(folder), "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "mixed units" in printed and "| mug_1 | mm |" in printed
    assert sorted(p.name for p in out.glob("*.ply")) == ["mug_0.ply", "mug_1.ply", "mug_2.ply"]
    assert (out / "contact_sheet.png").read_bytes()[:4] == b"\x89PNG"
    assert "| mug_2 |" in (out / "alignment.md").read_text()
    record = json.loads((out / "alignment.json").read_text())
    assert record["meshes"]["mug_1"]["scale"] == pytest.approx(0.001)
    import trimesh

    aligned = trimesh.load(out / "mug_1.ply")
    assert aligned.extents.max() < 0.3  # metres now
    # a person's correction, applied on the next run
    (folder / "align_overrides.json").write_text(json.dumps({"mug_2": {"skip": True}}))
    try:
        assert main(["align", str(folder), "--out", str(tmp_path / "again"), "--quiet"]) == 0
    finally:
        (folder / "align_overrides.json").unlink()
    assert not (tmp_path / "again" / "mug_2.ply").exists()
    assert "skipped by the override file" in (tmp_path / "again" / "alignment.md").read_text()


def test_train_warns_without_align_and_aligns_with_it(folder, tmp_path, capsys):
    common = ["--points", "150", "--components", "1", "--workers", "1", "--quiet",
              "--max-iterations", "30"]
    assert main(["train", str(folder), "--out", str(tmp_path / "raw"), *common]) == 0
    printed = capsys.readouterr().out
    assert "warning: sizes disagree" in printed and "mug_1" in printed
    assert "body axes disagree" in printed
    assert "--align" in printed
    assert main(["train", str(folder), "--out", str(tmp_path / "m"), "--align", *common]) == 0
    printed = capsys.readouterr().out
    assert "warning: sizes" not in printed
    assert (tmp_path / "m" / "alignment" / "contact_sheet.png").is_file()
    assert (tmp_path / "m" / "alignment" / "alignment.md").is_file()
    from shapespace.core.space import canonical_shape, load_model

    shape = canonical_shape(load_model(tmp_path / "m"))
    assert shape[:, 2].min() == pytest.approx(0.0, abs=5e-3)  # on the floor
    assert 0.05 < float(np.ptp(shape[:, 2])) < 0.2  # a mug's height in metres, upright
    assert_surface_on_points(load_model(tmp_path / "m"))  # the mesh was aligned with its points
    # the canonical's grasp came along, moved like its mesh: on the rim, pointing down, in m
    printed_canonical = load_model(tmp_path / "m").card["canonical_instance"]
    (grasp,) = load_model(tmp_path / "m").grasps
    pose = grasp.poses[0]
    assert "grasps of " + printed_canonical + " moved into the aligned frame" in printed
    assert pose.position[2] == pytest.approx(float(shape[:, 2].max()), abs=6e-3)
    approach = quaternion_to_matrix(pose.quaternion) @ [0.0, 0.0, 1.0]
    assert approach[2] < math.cos(math.radians(175.0))  # straight down, within 5°
    assert pose.params["opening"] == pytest.approx(0.04)


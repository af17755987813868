"""Real mug meshes: the canonical frame found and the grasps annotated from the geometry,
checked against the procedural mugs' closed-form frame and grasps."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from shapespace.core.data.categories import CATEGORIES, instance_params
from shapespace.core.data.grasps import grasps_to_json
from shapespace.core.errors import InvalidInputError
from shapespace.core.evaluation.grasp_trials import mesh_instance
from shapespace.core.evaluation.real_mugs import (
    annotate_mug_grasps,
    canonical_mug_transform,
    to_canonical_mug,
)
from shapespace.core.transforms import quaternion_to_matrix

MUG = CATEGORIES["mug"]


def _mug(i: int):
    p = instance_params("mug", i, 1000)
    return MUG.make_mesh(p), MUG.ground_truth_grasps(p)


def _rigid(angle: float, t, flip: bool = False) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    T = np.eye(4)
    T[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    if flip:
        T[:3, :3] = T[:3, :3] @ np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = t
    return T


@pytest.mark.parametrize("i, angle, flip", [(1, 1.2, False), (3, -2.5, False), (5, 0.4, True)])
def test_canonical_frame_undoes_a_known_rigid_map(i, angle, flip):
    mesh, _ = _mug(i)
    T = _rigid(angle, (0.1, -0.05, 0.2), flip)
    moved = mesh.copy()
    moved.apply_transform(T)
    frame = canonical_mug_transform(moved)
    E = frame.transform @ T  # identity when the frame is found
    assert frame.flipped == flip
    assert np.abs(E[:3, :3] - np.eye(3)).max() < 0.005  # < 0.3°
    assert np.abs(E[:3, 3]).max() < 0.0005
    back, _ = to_canonical_mug(moved)
    assert np.abs(back.vertices - mesh.vertices).max() < 0.0008


@pytest.mark.parametrize("i", [1, 2, 4])
def test_annotated_grasps_match_the_closed_form(i):
    mesh, truth = _mug(i)
    got = annotate_mug_grasps(mesh)
    assert [g.name for g in got] == [g.name for g in truth] == ["handle", "rim"]
    for a, b in zip(got, truth, strict=True):
        pa, pb = a.poses[-1], b.poses[-1]
        assert np.linalg.norm(pa.position - pb.position) < 0.0005
        assert abs(pa.params["opening"] - pb.params["opening"]) < 0.0003
        assert np.allclose(quaternion_to_matrix(pa.quaternion),
                           quaternion_to_matrix(pb.quaternion), atol=1e-9)


def test_refusals():
    mesh, _ = _mug(1)
    turned = mesh.copy()
    turned.apply_transform(_rigid(math.pi / 2, (0, 0, 0)))
    with pytest.raises(InvalidInputError, match="canonical frame"):
        annotate_mug_grasps(turned)  # handle at +y
    import trimesh

    with pytest.raises(InvalidInputError, match="flat"):
        canonical_mug_transform(trimesh.creation.box((0.2, 0.2, 0.02)))
    with pytest.raises(InvalidInputError, match="handle"):
        canonical_mug_transform(trimesh.creation.cylinder(0.04, 0.1))


def test_mesh_instance_reads_its_grasp_file(tmp_path):
    mesh, truth = _mug(2)
    path = tmp_path / "scan.ply"
    with pytest.raises(InvalidInputError, match="scan.ply.*no such file"):
        mesh_instance(path)  # not "no grasp file" for a path that is not there
    mesh.export(path)
    with pytest.raises(InvalidInputError, match="grasps.json"):
        mesh_instance(path)
    (tmp_path / "scan.grasps.json").write_text(json.dumps({"grasps": grasps_to_json(truth)}))
    inst = mesh_instance(path)
    assert inst.name == "scan" and [g.name for g in inst.grasps] == ["handle", "rim"]
    assert np.allclose(inst.grasps[0].poses[-1].position, truth[0].poses[-1].position)


def test_on_the_ycb_scan_the_rule_finds_the_hand_annotated_handle():
    from shapespace.core.data.io import load_mesh
    from shapespace.core.evaluation.grasp_trials import YCB_MUG_HANDLE

    from tests.conftest import shared_path

    mesh = load_mesh(shared_path("data", "ycb", "mug_025.ply"))  # in the canonical frame
    frame = canonical_mug_transform(mesh)
    assert abs(frame.handle_azimuth) < math.radians(5) and not frame.flipped
    assert np.abs(frame.transform[:3, 3]).max() < 0.002
    handle, _ = annotate_mug_grasps(mesh)
    p = handle.poses[-1]
    assert np.linalg.norm(p.position - np.array(YCB_MUG_HANDLE["position"])) < 0.006
    assert abs(p.params["opening"] - YCB_MUG_HANDLE["width"]) < 0.002

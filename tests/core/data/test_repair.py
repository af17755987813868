"""``core.data.repair``: open, double-walled, multi-part, duplicate-face and millimetre meshes
made one closed solid; volumes checked against closed forms."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from shapespace.core.data.repair import repair_mesh
from shapespace.core.errors import InvalidInputError


def test_clean_solid_is_left_as_it_is():
    box = trimesh.creation.box((0.1, 0.08, 0.06))
    r = repair_mesh(box)
    assert r.method == "none" and r.notes == () and r.unit_scale == 1.0
    assert r.mesh.volume == pytest.approx(0.1 * 0.08 * 0.06, rel=1e-6)


def test_overlapping_parts_are_unioned_to_the_closed_form_volume():
    a = trimesh.creation.box((0.1, 0.1, 0.1))
    b = trimesh.creation.box((0.1, 0.1, 0.1))
    b.apply_translation((0.05, 0.0, 0.0))  # half overlapping: union 1.5 x one box
    r = repair_mesh(trimesh.util.concatenate([a, b]))
    assert r.method == "union" and "2 closed parts unioned" in r.notes[0]
    assert r.mesh.is_watertight
    assert r.mesh.volume == pytest.approx(1.5e-3, rel=1e-5)


def test_double_walled_hollow_box_keeps_its_cavity():
    outer = trimesh.creation.box((0.1, 0.1, 0.1))
    inner = trimesh.creation.box((0.09, 0.09, 0.09))
    inner.invert()  # an inner wall facing inwards: a hollow body
    r = repair_mesh(trimesh.util.concatenate([outer, inner]))
    assert r.mesh.volume == pytest.approx(0.1**3 - 0.09**3, rel=1e-4)


def test_inside_out_part_is_turned_outwards():
    box = trimesh.creation.box((0.1, 0.1, 0.1))
    box.invert()
    r = repair_mesh(box)
    assert r.mesh.volume == pytest.approx(1e-3, rel=1e-6)


def test_duplicate_faces_and_millimetres_are_noted():
    s = trimesh.creation.icosphere(3, radius=50.0)  # millimetres
    doubled = trimesh.Trimesh(s.vertices, np.vstack([s.faces, s.faces[:10]]), process=False)
    r = repair_mesh(doubled)
    assert r.unit_scale == 0.001
    assert any("millimetres" in n for n in r.notes)
    assert any("10 duplicate faces" in n for n in r.notes)
    assert r.mesh.is_watertight
    # an icosphere's volume is below the sphere's; the ratio is the same in mm and m
    assert r.mesh.volume == pytest.approx(s.volume * 1e-9, rel=1e-5)


def test_open_sheet_becomes_a_closed_solid_around_it():
    s = trimesh.creation.icosphere(3, radius=0.05)
    open_top = trimesh.Trimesh(s.vertices, s.faces[s.triangles_center[:, 2] < 0.04])
    h = 0.004
    r = repair_mesh(open_top, pitch=h)
    assert r.method == "voxel" and "voxel remeshed" in r.notes[0]
    assert r.mesh.is_watertight and r.mesh.volume > 0
    # a shell about 2h thick around the sheet: its surface lies within ~1.5 h of radius 0.05
    radius = np.linalg.norm(r.mesh.vertices, axis=1)
    assert radius.min() > 0.05 - 1.6 * h and radius.max() < 0.05 + 1.6 * h
    # open stays open: the cavity is not filled (volume ≈ area x thickness, far below the ball)
    assert r.mesh.volume < 0.5 * (4 / 3) * np.pi * 0.05**3


@pytest.mark.parametrize("bad", [
    trimesh.Trimesh(np.zeros((3, 3)), np.array([[0, 1, 2]])),
    trimesh.creation.box((5000.0, 5000.0, 5000.0)),  # neither metres nor millimetres
    "not a mesh",
])
def test_bad_input_is_a_clear_error(bad):
    with pytest.raises(InvalidInputError):
        repair_mesh(bad)


def test_real_ycb_mug_scan_is_made_solid():
    from tests.conftest import shared_path

    mesh = trimesh.load(shared_path("data", "ycb", "mug_025.ply"), process=False)
    r = repair_mesh(mesh)
    assert r.mesh.is_watertight and r.mesh.volume > 0
    assert r.notes  # the scan's duplicate/degenerate faces and slivers are reported

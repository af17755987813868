"""Alignment of a folder of instances: units, up, yaw against known transforms; symmetry,
outliers, overrides; the report and the contact sheet."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import trimesh
from shapespace.core.data.categories import CATEGORIES
from shapespace.core.data.sampling import full_view
from shapespace.core.errors import InvalidInputError
from shapespace.core.space import (
    AlignParams,
    align_instances,
    contact_sheet,
    folder_warnings,
    report_text,
)
from shapespace.core.transforms import random_rotation, rotation_angle

from tests.conftest import SHARED

FAST = AlignParams(points=150, yaw_starts=6, max_iterations=60)


@pytest.fixture(scope="module")
def mugs() -> dict[str, np.ndarray]:
    """Four procedural mugs (handles: no symmetry about up), upright, metres."""
    mug = CATEGORIES["mug"]
    rng = np.random.default_rng(3)
    return {f"mug_{i}": full_view(mug.make_mesh(mug.sample_params(rng)), n_points=1500)
            for i in range(4)}


def _scramble(clouds, seed=0, mm=(1, 3)):
    rng = np.random.default_rng(seed)
    out, truth = {}, {}
    for i, (n, p) in enumerate(sorted(clouds.items())):
        r = random_rotation(rng)
        s = 1000.0 if i in mm else 1.0
        out[n] = s * (p @ r.T + rng.uniform(-0.3, 0.3, 3))
        truth[n] = r
    return out, truth


def test_known_turns_units_and_moves_are_undone(mugs):
    scrambled, truth = _scramble(mugs)
    al = align_instances(scrambled, FAST)
    by = al.by_name()
    assert al.mixed_units
    for i, n in enumerate(sorted(mugs)):
        assert by[n].unit == ("mm" if i in (1, 3) else "m")
        assert by[n].scale == pytest.approx(0.001 if i in (1, 3) else 1.0)
        assert not by[n].symmetric and not by[n].outlier
    # original → aligned is one rotation for all (the canonical's), within 5°
    ref = by[al.canonical].rotation @ truth[al.canonical]
    for n in mugs:
        comp = by[n].rotation @ truth[n]
        assert math.degrees(rotation_angle(comp @ ref.T)) < 5.0, n
        # and upright: the original +z is the aligned +z
        assert math.degrees(math.acos(min(1.0, (comp @ [0, 0, 1])[2]))) < 5.0, n
        aligned = by[n].apply(scrambled[n])
        assert aligned[:, 2].min() == pytest.approx(0.0, abs=2e-3)  # on the floor
        assert np.ptp(aligned[:, 2]) < 0.2  # metres


def test_a_cup_without_handle_keeps_yaw_zero_and_a_stranger_is_an_outlier(mugs):
    cup = trimesh.creation.cylinder(radius=0.04, height=0.09, sections=48)
    box = trimesh.creation.box((0.05, 0.2, 0.02))
    clouds = dict(mugs)
    clouds["cup"] = full_view(cup, n_points=1500) + [0, 0, 0.045]
    clouds["zz_box"] = full_view(box, n_points=1500)
    al = align_instances(clouds, FAST)
    by = al.by_name()
    assert by["cup"].symmetric and by["cup"].yaw_deg == 0.0
    assert any("symmetric" in s for s in by["cup"].notes)
    assert al.outliers() == ["zz_box"]
    assert "zz_box" not in al.kept(drop_outliers=True) and "zz_box" in al.kept()


def test_overrides_skip_scale_and_rotation(mugs):
    scrambled, truth = _scramble(mugs, seed=1, mm=())
    n0, n1, n2 = sorted(mugs)[:3]
    al = align_instances(scrambled, FAST, overrides={
        n0: {"skip": True}, n1: {"scale": 0.5}, n2: {"rotation": truth[n2].T.tolist()}})
    by = al.by_name()
    assert by[n0].skipped and n0 not in al.kept()
    assert by[n1].scale == 0.5 and by[n1].unit == "override"
    assert np.allclose(by[n2].rotation, truth[n2].T)
    with pytest.raises(InvalidInputError, match="no such instance"):
        align_instances(scrambled, FAST, overrides={"nope": {"skip": True}})
    with pytest.raises(InvalidInputError, match="skip, scale, up"):
        align_instances(scrambled, FAST, overrides={n0: {"yaw": 3}})


def test_given_units_and_up(mugs):
    rng = np.random.default_rng(4)
    turn = random_rotation(rng)  # every file exported with the same turn, in centimetres
    clouds = {n: 100.0 * p @ turn.T for n, p in mugs.items()}
    al = align_instances(clouds, AlignParams(points=150, yaw_starts=4, units="cm",
                                             up=tuple(turn @ [0, 0, 1])))
    for m in al.meshes:
        assert m.unit == "cm" and m.up_source == "given"
        assert np.degrees(np.arccos(np.clip(m.up @ (turn @ [0, 0, 1]), -1, 1))) < 5.0


def test_folder_warnings_name_the_odd_ones(mugs):
    assert folder_warnings(mugs) == []
    clouds = dict(mugs)
    clouds["mug_1"] = 1000.0 * clouds["mug_1"]
    clouds["mug_2"] = clouds["mug_2"] @ np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]).T
    warnings = folder_warnings(clouds)
    assert any("mug_1" in w and "sizes" in w for w in warnings)
    assert any("mug_2" in w and "axes" in w for w in warnings)


def test_report_and_contact_sheet(mugs, tmp_path):
    scrambled, _ = _scramble(mugs)
    al = align_instances(scrambled, FAST)
    text = report_text(al, overrides_path="cups/align_overrides.json")
    rows = [line for line in text.splitlines() if line.startswith("| mug_")]
    assert len(rows) == len(mugs)
    assert "mixed units" in text and "cups/align_overrides.json" in text
    by = al.by_name()
    aligned = {n: by[n].apply(p) for n, p in scrambled.items()}
    png = contact_sheet(al, aligned, tmp_path / "sheet.png")
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    import matplotlib.image

    img = matplotlib.image.imread(png)
    assert img.shape[1] > img.shape[0] > 100  # a grid: 2 panels per instance
    assert img[..., :3].std() > 0.02  # something drawn


def test_pose_free_canonical_ignores_the_folders_pose_and_units(mugs):
    from shapespace.core.space import TrainParams, pose_free_canonical

    params = TrainParams(points=150, workers=1, selection_iterations=20)
    win, energy = pose_free_canonical(mugs, params)
    r = random_rotation(np.random.default_rng(11))  # the whole folder turned, moved, in mm
    moved = {n: 1000.0 * (p @ r.T + [0.4, -0.2, 0.1]) for n, p in mugs.items()}
    win2, energy2 = pose_free_canonical(moved, params)
    assert win2 == win
    assert set(energy2) == set(energy)
    for n in energy:
        assert energy2[n] == pytest.approx(energy[n], rel=1e-6)


def test_grasps_follow_the_similarity():
    from shapespace.core.data.grasps import Grasp, Pose
    from shapespace.core.space import MeshAlignment
    from shapespace.core.transforms import quaternion_to_matrix

    rot = random_rotation(np.random.default_rng(2))
    m = MeshAlignment(name="a", scale=0.001, unit="mm", rotation=rot,
                      translation=np.array([0.1, 0.2, 0.3]), up=np.array([0.0, 0.0, 1.0]),
                      up_source="given", yaw_deg=0.0, energy=0.1, symmetric=False,
                      flipped=False)
    q = np.array([math.cos(0.3), 0.0, math.sin(0.3), 0.0])  # 0.6 rad about y
    g = Grasp("top", (Pose("pre", np.array([10.0, 20.0, 30.0]), q,
                           {"opening": 80.0, "depth_index": 2.0}),))
    (moved,) = m.apply_grasps([g])
    p = moved.poses[0]
    np.testing.assert_allclose(p.position, 0.001 * rot @ [10.0, 20.0, 30.0] + [0.1, 0.2, 0.3],
                               atol=1e-12)
    c, s = math.cos(0.6), math.sin(0.6)
    ry = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    np.testing.assert_allclose(quaternion_to_matrix(p.quaternion), rot @ ry, atol=1e-9)
    assert p.params == {"opening": pytest.approx(0.08), "depth_index": 2.0}


def _stacking_cup(rb: float, rt: float, h: float, foot: float = 0.006, t: float = 0.002):
    """A thin-walled tapered cup revolved from its wall's section: a small foot ring under a
    recessed floor, a flared rim wider than the foot (it rests more stably on the rim)."""
    prof = np.array([[0, foot], [rb - 0.002, foot], [rb - 0.002, 0], [rb, 0], [rb, foot],
                     [rt, h], [rt + 0.003, h], [rt + 0.003, h + t], [rt - t, h + t],
                     [rb - t, foot + t], [0, foot + t]])
    return trimesh.creation.revolve(prof, sections=64)


def test_closed_end_says_which_end_is_open():
    from shapespace.core.space import closed_end

    z = np.array([0.0, 0.0, 1.0])
    cup = full_view(_stacking_cup(0.022, 0.036, 0.07), n_points=1500)
    assert closed_end(cup, z) > 0.9 and closed_end(cup, -z) < -0.9
    box = full_view(trimesh.creation.box((0.06, 0.06, 0.08)), n_points=1500)
    assert abs(closed_end(box, z)) < 0.2  # closed at both ends: no say
    tube = full_view(trimesh.creation.annulus(0.03, 0.035, 0.08), n_points=1500)
    assert closed_end(tube, z) == 0.0  # nothing on its axis


def test_stacking_cups_come_out_opening_up_though_their_rim_is_steadier():
    from shapespace.core.space.alignment import resting_ups

    sizes = [(0.020, 0.032, 0.062), (0.022, 0.036, 0.07), (0.025, 0.040, 0.074),
             (0.027, 0.044, 0.078)]
    clouds = {f"cup_{i}": full_view(_stacking_cup(*s), n_points=1500)
              for i, s in enumerate(sizes)}
    ups, _ = resting_ups(clouds["cup_1"])
    assert ups[0] @ [0, 0, 1] < -0.99  # the steadiest pose: upside down, on the rim
    scrambled, truth = _scramble(clouds, seed=5)
    al = align_instances(scrambled, FAST)
    by = al.by_name()
    for n in clouds:
        assert by[n].symmetric
        comp = by[n].rotation @ truth[n]  # the file's +z must become the aligned +z
        assert math.degrees(math.acos(min(1.0, (comp @ [0, 0, 1])[2]))) < 3.0, n


YCB_CUPS = SHARED / "data" / "ycb" / "cups"


@pytest.mark.skipif(not YCB_CUPS.is_dir(), reason="needs ../shared/data/ycb/cups")
def test_ycb_cups_scrambled_come_out_upright():
    from shapespace.core.data.io import load_mesh

    clouds = {f.stem: full_view(load_mesh(f), n_points=1500)
              for f in sorted(YCB_CUPS.glob("*.ply"))[:5]}
    scrambled, truth = _scramble(clouds, seed=7)
    al = align_instances(scrambled, FAST)
    by = al.by_name()
    for n in clouds:  # the scans are z up, opening at +z
        comp = by[n].rotation @ truth[n]
        assert math.degrees(math.acos(min(1.0, (comp @ [0, 0, 1])[2]))) < 2.0, n


def test_align_for_training_keeps_names_and_chooses_the_canonical(mugs):
    from shapespace.core.space import TrainParams, align_for_training, pose_free_canonical

    scrambled, _ = _scramble(mugs, seed=2)
    clouds = dict(scrambled)
    clouds["zz_box"] = full_view(trimesh.creation.box((0.05, 0.2, 0.02)), n_points=1500)
    tp = TrainParams(points=150, workers=1, selection_iterations=20)
    al, kept, chosen = align_for_training(clouds, FAST, tp, drop_outliers=True)
    assert al.outliers() == ["zz_box"] and sorted(kept) == sorted(mugs)
    by = al.by_name()
    for n in kept:
        np.testing.assert_allclose(kept[n], by[n].apply(clouds[n]))
    assert chosen.canonical == pose_free_canonical(kept, tp)[0]
    assert replace(chosen, canonical="auto") == tp  # nothing else changed
    named = replace(tp, canonical="mug_2")
    al2, _, same = align_for_training(clouds, FAST, named)
    assert al2.canonical == "mug_2" and same == named
    with pytest.raises(InvalidInputError, match="canonical 'mug_2'"):  # skipped: not learnt
        align_for_training(clouds, FAST, named, overrides={"mug_2": {"skip": True}})

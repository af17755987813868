"""Tests of core/evaluation/experiments.py: the perturbations (exact angles, norms, noise, crops),
the cases (observation and ground truth misaligned alike, deterministic per seed), parameters and
test folders."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import trimesh
from shapespace.core.errors import InvalidInputError
from shapespace.core.evaluation.experiments import (
    EvalParams,
    Perturbation,
    apply_perturbation,
    conditions,
    crop_fraction,
    held_out,
    make_cases,
    make_perturbation,
    mesh_files_in,
    transform_grasps,
    validate_params,
)
from shapespace.core.transforms import (
    matrix_to_quaternion,
    quaternion_angle,
    random_rotation,
    rotation_angle,
)

from tests._eval_helpers import PI, TINY, make_grasp


def _kabsch(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R, t with b ≈ a R^T + t for corresponding rows (independent of the code under test)."""
    ca, cb = a.mean(0), b.mean(0)
    U, _, Vt = np.linalg.svd((b - cb).T @ (a - ca))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    return R, cb - ca @ R.T


# ------------------------------------------------------------------------------ perturbations


def test_rotation_angles_are_exact(rng):
    for angle in (PI / 16, PI / 8, 3 * PI / 16, PI / 4, 3 * PI / 8):
        p = make_perturbation("rotation", angle, rng)
        assert rotation_angle(p.rotation) == pytest.approx(angle, abs=1e-12)
        np.testing.assert_allclose(p.rotation @ p.rotation.T, np.eye(3), atol=1e-12)
        assert np.all(p.translation == 0) and p.sigma == 0


def test_translation_norms_are_exact(rng):
    dirs = []
    for d in (0.01, 0.02, 0.03, 0.04, 0.05):
        p = make_perturbation("translation", d, rng)
        assert np.linalg.norm(p.translation) == pytest.approx(d, rel=1e-12)
        np.testing.assert_array_equal(p.rotation, np.eye(3))
        dirs.append(p.translation / d)
    assert len({tuple(np.round(v, 6)) for v in dirs}) == 5  # a fresh rng gives new directions


def test_noise_std_matches(rng):
    pts = rng.uniform(-0.05, 0.05, size=(20000, 3))
    for sigma in (0.002, 0.008):
        out, _ = apply_perturbation(pts, make_perturbation("noise", sigma, rng), rng)
        d = out - pts
        assert np.std(d) == pytest.approx(sigma, rel=0.03)
        assert abs(np.mean(d)) < 0.1 * sigma


def test_yaw_rotates_about_up_axis_through_centroid(rng):
    pts = rng.normal(size=(300, 3))
    p = make_perturbation("yaw", PI / 2, rng)
    out, c = apply_perturbation(pts, p, rng)
    np.testing.assert_allclose(out[:, 2], pts[:, 2], atol=1e-12)  # heights unchanged
    np.testing.assert_allclose(out.mean(0), pts.mean(0), atol=1e-12)  # about the centroid
    assert rotation_angle(p.rotation) == pytest.approx(PI / 2, abs=1e-12)


def test_occlusion_keeps_the_fraction_on_one_side(rng):
    pts = rng.normal(size=(1000, 3))
    p = make_perturbation("occlusion", 0.6, rng)
    out, _ = apply_perturbation(pts, p, rng)
    assert len(out) == 600
    proj_in, proj_all = out @ p.cut_direction, pts @ p.cut_direction
    assert proj_in.max() <= np.sort(proj_all)[599] + 1e-12
    assert len(crop_fraction(pts, 1.0, p.cut_direction)) == 1000
    with pytest.raises(InvalidInputError):
        make_perturbation("occlusion", 0.0, rng)
    with pytest.raises(InvalidInputError):
        make_perturbation("twist", 1.0, rng)


def test_transform_grasps_follows_the_rigid_map(rng):
    R0 = [random_rotation(rng) for _ in range(3)]
    P0 = rng.normal(size=(3, 3))
    g = (make_grasp("handle", P0, R0),)
    p = Perturbation("x", 1.0, rotation=random_rotation(rng), translation=np.array([1.0, 2, 3]))
    c = np.array([0.5, -0.5, 0.1])
    (out,) = transform_grasps(g, p, c)
    for pose, P, R in zip(out.poses, P0, R0, strict=True):
        np.testing.assert_allclose(pose.position, p.rotation @ (P - c) + c + p.translation)
        assert quaternion_angle(pose.quaternion, matrix_to_quaternion(p.rotation @ R)) < 1e-9


# ---------------------------------------------------------------------------------- the cases


def _box_mesh(tmp_path: Path) -> Path:
    path = tmp_path / "box_000.ply"
    trimesh.creation.box(extents=(0.08, 0.05, 0.1)).export(path)
    return path


def test_cases_misalign_observation_and_ground_truth_the_same_way(tmp_path):
    params = EvalParams(**TINY)
    cases = make_cases([_box_mesh(tmp_path)], params)
    assert len(cases) == 2 * len(conditions(params))  # full + 1 partial, every condition
    clean = {c.view: c for c in cases if c.perturbation == "none"}
    for c in cases:
        base = clean[c.view]
        if c.perturbation in ("rotation", "yaw"):
            R, _ = _kabsch(base.gt, c.gt)
            assert rotation_angle(R) == pytest.approx(c.level, abs=1e-6)  # arccos near π
            R2, _ = _kabsch(base.observed, c.observed)  # the observation: the same rotation
            np.testing.assert_allclose(R2, R, atol=1e-9)
        elif c.perturbation == "translation":
            d = c.gt - base.gt
            np.testing.assert_allclose(d, np.broadcast_to(d[0], d.shape), atol=1e-12)
            assert np.linalg.norm(d[0]) == pytest.approx(c.level, rel=1e-9)
            shift = c.observed - base.observed
            np.testing.assert_allclose(shift, np.broadcast_to(d[0], shift.shape), atol=1e-12)
        elif c.perturbation == "noise":
            np.testing.assert_array_equal(c.gt, base.gt)  # the ground truth stays noiseless
            assert np.std(c.observed - base.observed) == pytest.approx(c.level, rel=0.15)
        elif c.perturbation == "occlusion":
            assert len(c.observed) == math.ceil(c.level * len(base.observed))
    # deterministic for a seed, different for another
    again = make_cases([_box_mesh(tmp_path)], params)
    assert all(np.array_equal(a.observed, b.observed) for a, b in zip(cases, again, strict=True))
    other = make_cases([_box_mesh(tmp_path)], EvalParams(**{**TINY, "seed": 1}))
    rot = [i for i, c in enumerate(cases) if c.perturbation == "rotation"]
    assert not np.allclose(cases[rot[0]].observed, other[rot[0]].observed)



def test_bad_parameters_and_folders(tmp_path):
    validate_params(EvalParams())
    for bad in (dict(methods=("nope",)), dict(methods=()), dict(methods=("cls", "cls")),
                dict(occlusion=(1.5,)), dict(noise=(-0.001,)), dict(workers=0),
                dict(full_view=False, partial_views=0), dict(rotation=(math.inf,))):
        with pytest.raises(InvalidInputError):
            validate_params(EvalParams(**bad))
    with pytest.raises(InvalidInputError):
        mesh_files_in(tmp_path)  # empty folder
    with pytest.raises(InvalidInputError):
        mesh_files_in(tmp_path / "missing")


def test_held_out_skips_only_the_canonical_instance(tmp_path):
    paths = []
    for i, meta in enumerate(['{"index": 0}', '{"index": 3}', "not json", None]):
        p = tmp_path / f"m_{i}.ply"
        p.write_bytes(b"")
        if meta is not None:
            p.with_name(p.stem + ".params.json").write_text(meta)
        paths.append(p)
    kept, skipped = held_out(paths)
    assert skipped == paths[:1] and kept == paths[1:]
    assert json.loads(paths[1].with_name("m_1.params.json").read_text())["index"] == 3

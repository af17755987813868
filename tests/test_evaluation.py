"""core.evaluation and ``shapespace evaluate``: metrics on closed forms, the generated sweeps,
and a tiny end-to-end run on a small model trained here on generated mugs."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest
import trimesh
from shapespace.core.errors import InvalidInputError
from shapespace.core.evaluation import (
    CSV_COLUMNS,
    SWEEPS,
    EvalParams,
    Perturbation,
    _warp_grasps,
    apply_perturbation,
    chamfer,
    completion_error,
    conditions,
    crop_fraction,
    evaluate,
    grasp_errors,
    make_cases,
    make_perturbation,
    mesh_files_in,
    rewrite_report,
    transform_grasps,
)
from shapespace.core.grasps import Grasp, Pose
from shapespace.core.transforms import (
    axis_angle_to_matrix,
    matrix_to_quaternion,
    nearest_rotation,
    quaternion_angle,
    quaternion_to_matrix,
    random_rotation,
    rotation_angle,
)

PI = math.pi


def _grid(n: int = 5, spacing: float = 1.0) -> np.ndarray:
    g = np.arange(n) * spacing
    return np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)


def _kabsch(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R, t with b ≈ a R^T + t for corresponding rows (independent of the code under test)."""
    ca, cb = a.mean(0), b.mean(0)
    U, _, Vt = np.linalg.svd((b - cb).T @ (a - ca))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    return R, cb - ca @ R.T


# ------------------------------------------------------------------------------------ metrics


def test_completion_error_identical_is_zero():
    p = _grid()
    assert completion_error(p, p) == 0.0
    assert chamfer(p, p) == 0.0


def test_completion_error_constant_offset_is_its_square():
    p = _grid(spacing=1.0)
    offset = np.array([0.1, -0.2, 0.05])  # far below half the spacing: NN = own point
    assert completion_error(p, p + offset) == pytest.approx(float(offset @ offset), rel=1e-12)


def test_completion_error_is_directed_gt_to_prediction():
    gt = np.zeros((1, 3))
    pred = np.array([[1.0, 0, 0], [10.0, 0, 0]])  # a far extra predicted point costs nothing
    assert completion_error(gt, pred) == pytest.approx(1.0)
    # the other direction averages over both predicted points: (1 + 100) / 2
    assert completion_error(pred, gt) == pytest.approx(50.5)


def test_chamfer_closed_form_and_symmetry():
    a = np.zeros((1, 3))
    b = np.array([[1.0, 0, 0], [3.0, 0, 0]])
    # a->b: 1; b->a: (1 + 9) / 2 = 5
    assert chamfer(a, b) == pytest.approx(6.0)
    assert chamfer(b, a) == pytest.approx(6.0)


def test_metrics_reject_bad_clouds():
    with pytest.raises(InvalidInputError):
        completion_error(np.zeros((0, 3)), np.zeros((2, 3)))
    with pytest.raises(InvalidInputError):
        chamfer(np.full((2, 3), np.nan), np.zeros((2, 3)))
    with pytest.raises(InvalidInputError):
        completion_error(np.zeros((3, 2)), np.zeros((2, 3)))


def _grasp(name: str, positions, rotations) -> Grasp:
    poses = tuple(
        Pose(f"p{i}", np.asarray(p, float), matrix_to_quaternion(R), {})
        for i, (p, R) in enumerate(zip(positions, rotations, strict=True))
    )
    return Grasp(name, poses)


def test_grasp_errors_known_offset_and_angle(rng):
    R0 = [random_rotation(rng) for _ in range(2)]
    P0 = rng.normal(size=(2, 3)) * 0.05
    truth = (_grasp("handle", P0, R0),)
    dR = axis_angle_to_matrix(np.array([0.3, -1.0, 0.2]), math.radians(10.0))
    dp = np.array([0.003, 0.0, 0.0])  # 3 mm
    pred = (_grasp("handle", P0 + dp, [R @ dR for R in R0]), _grasp("other", P0, R0))
    mm, deg = grasp_errors(pred, truth)
    assert mm == pytest.approx(3.0, rel=1e-9)
    assert deg == pytest.approx(10.0, rel=1e-6)
    mm2, deg2 = grasp_errors(pred, truth, orientation=False)
    assert mm2 == pytest.approx(3.0) and math.isnan(deg2)
    with pytest.raises(InvalidInputError):
        grasp_errors((_grasp("rim", P0, R0),), truth)
    # only the last pose off by 8 mm: 4 mm over both poses, 8 mm for the final pose alone
    shifted = (_grasp("handle", P0 + np.array([[0, 0, 0], [0, 0.008, 0]]), R0),)
    assert grasp_errors(shifted, truth)[0] == pytest.approx(4.0)
    assert grasp_errors(shifted, truth, last_only=True) == pytest.approx((8.0, 0.0), abs=1e-9)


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
    g = (_grasp("handle", P0, R0),)
    p = Perturbation("x", 1.0, rotation=random_rotation(rng), translation=np.array([1.0, 2, 3]))
    c = np.array([0.5, -0.5, 0.1])
    (out,) = transform_grasps(g, p, c)
    for pose, P, R in zip(out.poses, P0, R0, strict=True):
        np.testing.assert_allclose(pose.position, p.rotation @ (P - c) + c + p.translation)
        assert quaternion_angle(pose.quaternion, matrix_to_quaternion(p.rotation @ R)) < 1e-9


def test_cpd_grasp_warp_uses_the_field_jacobian(rng):
    """An affine field x -> A x + b: frames become nearest_rotation(A R_pre Q)."""
    A = np.eye(3) + 0.2 * rng.normal(size=(3, 3))
    b = np.array([0.01, 0.02, -0.03])
    R_pre, s, t = random_rotation(rng), 1.3, np.array([0.1, 0.0, -0.2])
    R0 = [random_rotation(rng) for _ in range(2)]
    P0 = rng.normal(size=(2, 3)) * 0.1
    (out,) = _warp_grasps((_grasp("g", P0, R0),), lambda x: x @ A.T + b, R_pre, s, t, 1e-4)
    for pose, P, R in zip(out.poses, P0, R0, strict=True):
        np.testing.assert_allclose(pose.position, A @ (s * R_pre @ P + t) + b, atol=1e-12)
        want = nearest_rotation(A @ R_pre @ R)
        np.testing.assert_allclose(quaternion_to_matrix(pose.quaternion), want, atol=1e-7)


def test_kept_rate_compares_with_the_same_clean_fit():
    from shapespace.core.evaluation import _kept_rate

    def row(view, kind, err):
        return {"instance": "a", "view": view, "method": "cls", "perturbation": kind,
                "error": err}

    rows = [row("full", "none", 1.0), row("p", "none", 10.0),
            row("full", "rotation", 1.9), row("full", "rotation", 2.1), row("p", "rotation", 15.0)]
    assert _kept_rate(rows, rows[2:]) == pytest.approx(2 / 3)


# ---------------------------------------------------------------------------------- the cases


def _box_mesh(tmp_path: Path) -> Path:
    path = tmp_path / "box_000.ply"
    trimesh.creation.box(extents=(0.08, 0.05, 0.1)).export(path)
    return path


TINY = dict(
    partial_views=1,
    noise=(0.004,),
    translation=(0.01, 0.05),
    rotation=(PI / 16, 3 * PI / 8),
    occlusion=(0.5,),
    yaw=(PI,),
    max_points=200,
    gt_points=300,
    progress=False,
)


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
    with pytest.raises(InvalidInputError):
        evaluate(None, [tmp_path / "x.ply"], EvalParams(methods=("nope",)), tmp_path)
    with pytest.raises(InvalidInputError):
        evaluate(None, [tmp_path / "x.ply"], EvalParams(occlusion=(1.5,)), tmp_path)
    with pytest.raises(InvalidInputError):
        mesh_files_in(tmp_path)  # empty folder
    with pytest.raises(InvalidInputError):
        mesh_files_in(tmp_path / "missing")


# ------------------------------------------------------------------------- end to end (tiny)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A small mug model (M = 120) trained on 4 generated mugs, and 2 held-out test mugs."""
    from shapespace.core.categories import generate
    from shapespace.core.grasps import read_grasp_file
    from shapespace.core.io import load_mesh
    from shapespace.core.sampling import full_view
    from shapespace.core.shape_space import TrainParams, save_model, train

    root = tmp_path_factory.mktemp("tiny")
    train_paths = generate("mug", 4, 0, root / "train")
    clouds = {p.stem: full_view(load_mesh(p), n_points=300) for p in train_paths}
    _, grasps = read_grasp_file(train_paths[0].with_name(train_paths[0].stem + ".grasps.json"))
    model = train(
        clouds,
        TrainParams(points=120, canonical=train_paths[0].stem, workers=1, max_iterations=60,
                    selection_points=60, selection_iterations=10),
        name="tiny-mug", category="mug", progress=False, grasps=grasps,
    )
    save_model(model, root / "model")
    test_paths = generate("mug", 2, 1000, root / "test", start=1)
    return model, root / "model", test_paths


def _read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        r = csv.DictReader(f)
        assert tuple(r.fieldnames) == CSV_COLUMNS
        return list(r)


def _small_params(**kw) -> EvalParams:
    base = dict(
        TINY,
        methods=("cls", "cls-paper", "cls-so3", "cpd", "cpd+rigid"),
        translation=(0.03,),
        rotation=(PI / 8,),
        cpd_max_iterations=30,
        workers=1,
    )
    base.update(kw)
    return EvalParams(**base)


def test_tiny_run_writes_csv_summary_and_figures(tiny, tmp_path):
    from shapespace.core.inference import InferenceParams

    model, _, test_paths = tiny
    params = _small_params(
        inference=InferenceParams(starts=2, max_iterations=20, model_points=80, fit_points=100,
                                  coarse_points=50, start_iterations=5)
    )
    rep = evaluate(model, test_paths, params, tmp_path / "rep")
    rows = _read_csv(rep.csv_path)
    n_cond = 1 + sum(len(params.levels(s)) for s in SWEEPS)
    assert len(rows) == len(test_paths) * 2 * n_cond * len(params.methods)
    assert {r["method"] for r in rows} == set(params.methods)
    assert {r["view"] for r in rows} == {"full", "partial_0"}
    assert {r["perturbation"] for r in rows} == {"none", *SWEEPS}
    assert not [r["failed"] for r in rows if r["failed"]]
    for r in rows:
        err, ch = float(r["error"]), float(r["chamfer"])
        assert 0 <= err < 1e-2 and ch >= err  # Chamfer contains the directed error
        assert float(r["rms_mm"]) == pytest.approx(1000 * math.sqrt(err))
        assert float(r["seconds"]) > 0
        # generated mugs carry ground-truth grasps, and so does the model: both methods
        assert 0 <= float(r["grasp_position_mm"]) < 200
        assert 0 <= float(r["grasp_orientation_deg"]) <= 180
        assert 0 <= float(r["grasp_final_mm"]) < 200
    text = rep.summary_path.read_text()
    assert "## Headline" in text and "| partial | clean |" in text and "CLS/CPD" in text
    assert "Reference without shape adaptation" in text
    assert "Sampling floor" in text and "keep their quality" in text
    assert [p.name for p in rep.figures] == ["fig7_sweeps.png", "beyond_occlusion_yaw.png"]
    for p in rep.figures:
        data = p.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    # the report can be redone from fits.csv + run.json alone, to the same text
    (tmp_path / "rep" / "summary.md").unlink()
    again = rewrite_report(tmp_path / "rep")
    assert again.summary_path.read_text() == text
    assert len(again.rows) == len(rows)
    with pytest.raises(InvalidInputError):
        rewrite_report(tmp_path)


def test_parallel_run_repeats_the_serial_one(tiny, tmp_path):
    """Same seed: the same numbers (except seconds), whether 1 or 2 worker processes."""
    model, _, test_paths = tiny
    kw = dict(methods=("cls", "cpd"), partial_views=1, full_view=False, noise=(), occlusion=(),
              yaw=(), instances=1)
    a = evaluate(model, test_paths, _small_params(**kw), tmp_path / "a")
    b = evaluate(model, test_paths, _small_params(workers=2, **kw), tmp_path / "b")
    ra, rb = _read_csv(a.csv_path), _read_csv(b.csv_path)
    assert len(ra) == len(rb) == 1 * 1 * 3 * 2
    for x, y in zip(ra, rb, strict=True):
        for c in CSV_COLUMNS:
            if c != "seconds":
                assert x[c] == y[c], c


def test_cli_quick_on_a_model_folder(tiny, tmp_path, capsys):
    from shapespace.app.cli import main

    _, folder, test_paths = tiny
    out = tmp_path / "cli"
    rc = main(["evaluate", str(folder), str(test_paths[0].parent), "--out", str(out), "--quick",
               "--workers", "1", "--no-progress", "--methods", "cls", "cpd"])
    assert rc == 0
    rows = _read_csv(out / "fits.csv")
    assert len(rows) == 1 * 3 * 7 * 2  # 1 instance, full + 2 partial, 7 conditions, 2 methods
    assert (out / "summary.md").stat().st_size > 0
    assert "fits" in capsys.readouterr().out
    # unknown model names and bad methods are clear errors (exit 2), not crashes
    assert main(["evaluate", "no-such-model", str(tmp_path), "--out", str(out)]) == 2
    assert main(["evaluate", str(folder), str(test_paths[0].parent), "--out", str(out),
                 "--quick", "--methods", "bogus"]) == 2

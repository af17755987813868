"""Tests of core/space/training.py: PCA-EM, fitting, reduction, registrations and training, and the
``train`` command that drives it."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from shapespace.core.errors import InvalidInputError, NotFoundError
from shapespace.core.space import model as space
from shapespace.core.space import store as model_store
from shapespace.core.space import training

from tests.core.space.test_model import kernel_reference, sphere_points, synthetic_model


def svd_projector(Y: np.ndarray, q: int) -> np.ndarray:
    _, _, vt = np.linalg.svd(Y, full_matrices=False)
    v = vt[:q].T
    return v @ v.T



# ---------------------------------------------------------------------------------------------
# PCA by EM


def test_pca_em_matches_svd_subspace(rng):
    n, p, q = 40, 90, 4
    u, _ = np.linalg.qr(rng.standard_normal((n, n)))
    v, _ = np.linalg.qr(rng.standard_normal((p, n)))
    spectrum = np.array([10.0, 7.0, 5.0, 3.5] + [0.5 * 0.8**k for k in range(n - 4)])
    Y = (u * spectrum) @ v.T
    Y -= Y.mean(axis=0)
    L, X = training.pca_em(Y, q, max_iterations=5000, tolerance=1e-14, rng=rng)
    assert L.shape == (p, q) and X.shape == (n, q)
    np.testing.assert_allclose(L.T @ L, np.eye(q), atol=1e-12)
    assert np.linalg.norm(L @ L.T - svd_projector(Y, q)) < 1e-8
    # Principal axes individually (up to sign), ordered by variance.
    _, s, vt = np.linalg.svd(Y, full_matrices=False)
    for k in range(q):
        assert abs(abs(L[:, k] @ vt[k]) - 1.0) < 1e-8
    np.testing.assert_allclose(np.linalg.norm(X, axis=0), s[:q], rtol=1e-9)
    np.testing.assert_allclose(X, Y @ L, atol=1e-12)
    # Deterministic signs: the largest-magnitude entry of each direction is positive.
    idx = np.argmax(np.abs(L), axis=0)
    assert np.all(L[idx, np.arange(q)] > 0)


def test_pca_em_result_independent_of_initial_guess(rng):
    Y = rng.standard_normal((12, 30)) * np.linspace(3.0, 0.1, 30)
    Y -= Y.mean(axis=0)
    L1, _ = training.pca_em(Y, 3, rng=np.random.default_rng(1))
    L2, _ = training.pca_em(Y, 3, rng=np.random.default_rng(2))
    np.testing.assert_allclose(L1, L2, atol=1e-7)


def test_pca_em_rejects_bad_q(rng):
    Y = rng.standard_normal((5, 10))
    with pytest.raises(InvalidInputError):
        training.pca_em(Y, 0)
    with pytest.raises(InvalidInputError):
        training.pca_em(Y, 6)
    with pytest.raises(InvalidInputError):
        training.pca_em(np.full((5, 10), np.nan), 2)


# ---------------------------------------------------------------------------------------------
# Fitting and reconstruction


@pytest.mark.parametrize("features", ["displacement", "weights"])
def test_full_rank_model_reconstructs_training_weights_exactly(rng, features):
    model, weights = synthetic_model(rng, components=7, features=features)  # n - 1 = 7
    assert model.q == 7 and model.features == features
    for i, name in enumerate(model.instances):
        x = space.instance_latent(model, name)
        np.testing.assert_allclose(space.latent_to_weights(model, x), weights[i], atol=1e-9)
        np.testing.assert_allclose(space.project(model, weights[i]), x, atol=1e-9)


def _feature_map(model: space.ShapeModel, w: np.ndarray) -> np.ndarray:
    """The centred feature the PCA saw, computed independently of the model's own code."""
    if model.features == "displacement":
        d2 = np.sum((model.canonical[:, None] - model.canonical[None]) ** 2, axis=-1)
        return np.exp(-d2 / (2 * model.beta**2)) @ (w - model.weights_mean)
    return (w - model.weights_mean) / model.weights_std


@pytest.mark.parametrize("features", ["displacement", "weights"])
def test_truncated_model_error_is_the_unexplained_variance(rng, features):
    model, weights = synthetic_model(rng, features=features)  # the default variance rule
    ratio = model.explained_variance
    v = training.TrainParams().variance
    assert 1 <= model.q < 7
    assert ratio.sum() >= v and (model.q == 1 or ratio[:-1].sum() < v)
    assert np.all(np.diff(ratio) <= 1e-15)  # ordered by variance
    err = 0.0
    total = 0.0
    for i, name in enumerate(model.instances):
        x = space.project(model, weights[i])
        np.testing.assert_allclose(x, space.instance_latent(model, name), atol=1e-10)
        rec = space.latent_to_weights(model, x)
        err += np.sum((_feature_map(model, rec) - _feature_map(model, weights[i])) ** 2)
        total += np.sum(_feature_map(model, weights[i]) ** 2)
    assert err / total == pytest.approx(1.0 - ratio.sum(), abs=1e-10)
    np.testing.assert_allclose(model.latent_std, model.training_latents.std(axis=0))
    if features == "weights":
        # The constant feature is standardised with s = 1, not divided by zero.
        assert model.weights_std[0, 0] == 1.0
    else:  # the displacement basis is orthonormal over the 3M features
        B = model.basis.reshape(model.q, -1)
        np.testing.assert_allclose(B @ B.T, np.eye(model.q), atol=1e-10)
    assert np.all(np.isfinite(model.components))


def test_fit_rejects_identical_instances(rng):
    canonical = sphere_points(20, rng)
    weights = np.zeros((4, 20, 3))
    with pytest.raises(InvalidInputError):
        training.fit_shape_space(
            weights, canonical, np.zeros(3), 1.0, training.TrainParams(points=20)
        )


# ---------------------------------------------------------------------------------------------
# Training with real CPD on small synthetic clouds


def ellipsoid_cloud(axes, n: int, rng: np.random.Generator) -> np.ndarray:
    return sphere_points(n, rng) * np.asarray(axes)


AXES = {
    "e0": (0.05, 0.04, 0.03),
    "e1": (0.065, 0.04, 0.03),
    "e2": (0.05, 0.05, 0.03),
    "e3": (0.05, 0.04, 0.04),
    "e4": (0.045, 0.035, 0.03),
}
OFFSET = np.array([0.0, 0.0, 0.03])


def ellipsoid_residual(points: np.ndarray, axes) -> float:
    """Mean |distance-like residual| of points from the ellipsoid surface (relative units)."""
    return float(np.mean(np.abs(np.linalg.norm((points - OFFSET) / axes, axis=1) - 1.0)))


@pytest.fixture(scope="module")
def ellipsoids() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(3)
    return {k: ellipsoid_cloud(a, 260, rng) + OFFSET for k, a in AXES.items()}


def test_train_reconstructs_its_cpd_weights(ellipsoids):
    cpd = pytest.importorskip("shapespace.core.registration.cpd")
    # β = 1: the residual bound below was set for CPD's usual kernel width
    params = training.TrainParams(points=80, canonical="e0", components=4, workers=1,
                            max_iterations=60, beta=1.0)
    model = training.train(ellipsoids, params, name="ell", category="ellipsoid", progress=False)
    assert model.points == 80 and model.q == 4
    assert model.card["canonical_instance"] == "e0"
    center = ellipsoids["e0"].mean(axis=0)
    scale = math.sqrt(np.mean(np.sum((ellipsoids["e0"] - center) ** 2, axis=1)))
    np.testing.assert_allclose(model.center, center)
    assert model.scale == pytest.approx(scale)
    n_instance = round(params.instance_points * model.points)
    for name in model.instances:
        target = training.reduce_cloud((ellipsoids[name] - center) / scale, n_instance)
        res = cpd.nonrigid_cpd(model.canonical, target, beta=params.beta, lam=params.lam,
                               w=params.w, max_iterations=params.max_iterations,
                               tolerance=params.tolerance, normalize=False, method=params.method)
        rec = space.latent_to_weights(model, space.instance_latent(model, name))
        np.testing.assert_allclose(rec, res.weights, atol=1e-9)
        # The latent shape lies on the instance's surface (registration worked), much closer
        # than the undeformed canonical does.
        shape = space.deform(model, space.instance_latent(model, name))
        assert ellipsoid_residual(shape, AXES[name]) < 0.03
        if name != "e0":
            assert ellipsoid_residual(space.canonical_shape(model), AXES[name]) > 0.05


def test_train_parallel_equals_serial_and_auto_canonical(ellipsoids):
    pytest.importorskip("shapespace.core.registration.cpd")
    base = training.TrainParams(points=60, canonical="auto", selection_points=40,
                          selection_iterations=20, max_iterations=40)
    messages: list[str] = []
    serial = training.train(ellipsoids, replace(base, workers=1), name="a", category="c",
                      progress=False, log=messages.append)
    parallel = training.train(ellipsoids, replace(base, workers=2), name="a", category="c",
                        progress=False)
    np.testing.assert_array_equal(serial.components, parallel.components)
    np.testing.assert_array_equal(serial.training_latents, parallel.training_latents)
    sel = serial.card["canonical_selection"]
    energies = sel["energies"]
    winner = serial.card["canonical_instance"]
    assert winner == min(energies, key=energies.get)
    assert sel["margin"] == pytest.approx(energies[sel["runner_up"]] - energies[winner])
    assert sel["margin"] >= 0 and winner in messages[0] and "runner-up" in messages[0]
    # e1 is the most eccentric instance here, a poor template for the others.
    assert winner != "e1"


def test_train_rejects_bad_input(ellipsoids):
    with pytest.raises(InvalidInputError):
        training.train({"a": ellipsoids["e0"]}, name="x", category="c", progress=False)
    with pytest.raises(NotFoundError):
        training.train(ellipsoids, training.TrainParams(canonical="zz"), name="x", category="c",
                 progress=False)
    with pytest.raises(InvalidInputError):
        training.train(ellipsoids, training.TrainParams(components=9), name="x", category="c",
                 progress=False)
    bad = dict(ellipsoids)
    bad["e0"] = np.full((50, 3), np.nan)
    with pytest.raises(InvalidInputError):
        training.train(bad, name="x", category="c", progress=False)




# ---------------------------------------------------------------------------------------------
# CLI


def _write_ellipsoid_meshes(folder: Path) -> None:
    import trimesh

    folder.mkdir()
    for name, axes in AXES.items():
        mesh = trimesh.creation.icosphere(subdivisions=3)
        mesh.vertices = mesh.vertices * np.asarray(axes) + OFFSET
        mesh.export(folder / f"ell_{name[1:]}.ply")
    grasps = {"version": 1, "grasps": [{"name": "side", "poses": [
        {"name": "grasp", "position": [0.05, 0.0, 0.03], "quaternion": [1, 0, 0, 0]}]}]}
    (folder / "ell_0.grasps.json").write_text(json.dumps(grasps))
    (folder / "notes.md").write_text("ignored")


def test_cli_train_and_info(tmp_path, capsys):
    pytest.importorskip("shapespace.core.registration.cpd")
    from shapespace.app.cli import main

    meshes = tmp_path / "meshes"
    _write_ellipsoid_meshes(meshes)
    out = tmp_path / "ell-model"
    rc = main(["train", str(meshes), "--out", str(out), "--points", "60", "--canonical",
               "ell_0", "--workers", "1", "--quiet", "--max-iterations", "40"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "ell_0" in text and "q = " in text
    rc = main(["info", str(out), "--json"])
    assert rc == 0
    card = json.loads(capsys.readouterr().out)
    assert card["name"] == "ell-model" and card["category"] == "ell"
    assert card["canonical_instance"] == "ell_0" and card["points"] == 60
    assert card["instances"] == [f"ell_{i}" for i in range(5)]
    assert card["q"] >= 1 and card["variance_explained"]["total"] >= training.TrainParams().variance
    assert len(card["variance_explained"]["per_component"]) == card["q"]
    assert card["units"] == "m" and card["parameters"]["beta"] == training.TrainParams().beta
    model = model_store.load_model(out)
    assert model.grasps[0].name == "side"
    # The human-readable form has the essentials too.
    assert main(["info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "q = " in text and "ell_0" in text and "60 points" in text


def test_cli_train_clouds_auto_canonical_and_errors(tmp_path, capsys, ellipsoids):
    pytest.importorskip("shapespace.core.registration.cpd")
    from shapespace.app.cli import main
    from shapespace.core.data.io import write_cloud

    clouds = tmp_path / "clouds"
    clouds.mkdir()
    for name, pts in list(ellipsoids.items())[:4]:
        write_cloud(clouds / f"{name}.xyz", pts)
    out = tmp_path / "auto"
    rc = main(["train", str(clouds), "--out", str(out), "--points", "50", "--workers", "1",
               "--quiet", "--components", "2", "--max-iterations", "30"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "runner-up" in text and "margin" in text
    card = model_store.load_model(out).card
    assert card["q"] == 2 and card["canonical_selection"]["method"] == "auto"
    # Errors are reported, not raised: bad model name, too few files, unknown canonical.
    assert main(["train", str(clouds), "--out", str(tmp_path / "Bad Name"), "--quiet"]) == 2
    (tmp_path / "one").mkdir()
    write_cloud(tmp_path / "one" / "a.xyz", ellipsoids["e0"])
    assert main(["train", str(tmp_path / "one"), "--out", str(tmp_path / "x"), "--quiet"]) == 2
    assert main(["train", str(clouds), "--out", str(tmp_path / "y"), "--canonical", "zz",
                 "--quiet", "--workers", "1"]) == 2
    assert main(["info", str(tmp_path / "nothing")]) == 2
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def test_cli_train_on_a_tiny_generated_category(tmp_path, capsys):
    pytest.importorskip("shapespace.core.registration.cpd")
    categories = pytest.importorskip("shapespace.core.data.categories")
    from shapespace.app.cli import main

    data = tmp_path / "drills"
    categories.generate("drill", 4, 7, data)
    out = tmp_path / "drill"
    rc = main(["train", str(data), "--out", str(out), "--points", "80", "--canonical",
               "drill_000", "--workers", "2", "--quiet", "--max-iterations", "40"])
    assert rc == 0
    capsys.readouterr()
    assert main(["info", str(out), "--json"]) == 0
    card = json.loads(capsys.readouterr().out)
    assert card["category"] == "drill" and card["instances"] == [f"drill_{i:03d}" for i in range(4)]
    model = model_store.load_model(out)
    truth = json.loads((data / "drill_000.grasps.json").read_text())
    assert [g.name for g in model.grasps] == [g["name"] for g in truth["grasps"]]
    # Every training instance's latent shape stays the size of a drill (no blow-up).
    canon = np.ptp(space.canonical_shape(model), axis=0)
    for name in model.instances:
        shape = space.deform(model, space.instance_latent(model, name))
        assert np.all(np.abs(np.ptp(shape, axis=0) / canon - 1.0) < 0.5)


def naive_farthest_points(points: np.ndarray, k: int) -> np.ndarray:
    """Farthest-point sampling written out: start nearest the centroid, then always the point
    farthest from those chosen; indices in the order chosen."""
    start = int(np.argmin(np.linalg.norm(points - points.mean(axis=0), axis=1)))
    chosen = [start]
    d = np.linalg.norm(points - points[start], axis=1)
    for _ in range(k - 1):
        i = int(np.argmax(d))
        chosen.append(i)
        d = np.minimum(d, np.linalg.norm(points - points[i], axis=1))
    return np.asarray(chosen)


def test_reduce_cloud_is_voxel_then_farthest_points(rng):
    from shapespace.core.data.sampling import voxel_downsample

    cloud = rng.uniform(-1.0, 1.0, (3000, 3))
    small = cloud[:50]
    np.testing.assert_array_equal(training.reduce_cloud(small, 80), small)  # nothing to do
    out = training.reduce_cloud(cloud, 200)
    assert out.shape == (200, 3)
    voxels = voxel_downsample(cloud, 200)
    if voxels.shape[0] > 200:  # the farthest-point step ran: compare it with the reference
        expected = voxels[np.sort(naive_farthest_points(voxels, 200))]
        np.testing.assert_array_equal(out, expected)
    else:
        np.testing.assert_array_equal(out, voxels)
    # The chosen points spread over the cube: no corner octant is left empty.
    octants = {tuple(v) for v in (out > 0).astype(int)}
    assert len(octants) == 8


def test_displacement_features_use_the_field_kernel(rng):
    # fit_shape_space's displacement features are G (W - mu) with the field kernel, so a
    # full-rank model gives back every training displacement G W_i.
    model, weights = synthetic_model(rng, components=7)
    g = kernel_reference(model.canonical, model.canonical, model.beta)
    for i, name in enumerate(model.instances):
        np.testing.assert_allclose(
            space.deformation(model, space.instance_latent(model, name)) / model.scale,
            g @ weights[i], atol=1e-9,
        )

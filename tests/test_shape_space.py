"""Tests of core/shape_space.py: PCA-EM, the latent API, model folders, training, CLI."""

from __future__ import annotations

import hashlib
import json
import math
import zipfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import multivariate_normal
from shapespace.core import shape_space as ss
from shapespace.core.errors import InvalidInputError, ModelFormatError, NotFoundError
from shapespace.core.grasps import Grasp, Pose

# ---------------------------------------------------------------------------------------------
# Independent references


def kernel_reference(a: np.ndarray, b: np.ndarray, beta: float) -> np.ndarray:
    """Gaussian kernel written out element by element (no shared code with the module)."""
    diff = a[:, None, :] - b[None, :, :]
    return np.exp(-np.sum(diff**2, axis=2) / (2.0 * beta**2))


def svd_projector(Y: np.ndarray, q: int) -> np.ndarray:
    _, _, vt = np.linalg.svd(Y, full_matrices=False)
    v = vt[:q].T
    return v @ v.T


def sphere_points(m: int, rng: np.random.Generator) -> np.ndarray:
    v = rng.standard_normal((m, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def synthetic_model(
    rng: np.random.Generator,
    m: int = 60,
    n: int = 8,
    components: int | None = None,
    features: str = "displacement",
) -> tuple[ss.ShapeModel, np.ndarray]:
    """A model from random smooth weights (no CPD): returns it and the weights ``(n, M, 3)``."""
    canonical = sphere_points(m, rng)
    # Weights from a few random smooth modes plus small noise: a realistic decaying spectrum.
    modes = rng.standard_normal((4, m, 3)) * np.array([1.0, 0.5, 0.25, 0.1])[:, None, None]
    coeffs = rng.standard_normal((n, 4))
    weights = 0.05 * (np.tensordot(coeffs, modes, axes=1) + 0.01 * rng.standard_normal((n, m, 3)))
    weights[:, 0, 0] = 0.02  # one constant feature: its std is guarded
    params = ss.TrainParams(
        points=m, beta=0.8, lam=3.0, components=components, features=features
    )
    model = ss.fit_shape_space(
        weights,
        canonical,
        center=np.array([0.1, -0.2, 0.05]),
        scale=0.04,
        params=params,
        name="synth",
        category="test",
        instances=[f"inst_{i:02d}" for i in range(n)],
        grasps=(
            Grasp(
                "handle",
                (Pose("grasp", np.array([0.1, -0.2, 0.09]), np.array([1.0, 0.0, 0.0, 0.0]),
                      {"opening": 0.05}),),
            ),
        ),
    )
    return model, weights


# ---------------------------------------------------------------------------------------------
# PCA by EM


def test_pca_em_matches_svd_subspace(rng):
    n, p, q = 40, 90, 4
    u, _ = np.linalg.qr(rng.standard_normal((n, n)))
    v, _ = np.linalg.qr(rng.standard_normal((p, n)))
    spectrum = np.array([10.0, 7.0, 5.0, 3.5] + [0.5 * 0.8**k for k in range(n - 4)])
    Y = (u * spectrum) @ v.T
    Y -= Y.mean(axis=0)
    L, X = ss.pca_em(Y, q, max_iterations=5000, tolerance=1e-14, rng=rng)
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
    L1, _ = ss.pca_em(Y, 3, rng=np.random.default_rng(1))
    L2, _ = ss.pca_em(Y, 3, rng=np.random.default_rng(2))
    np.testing.assert_allclose(L1, L2, atol=1e-7)


def test_pca_em_rejects_bad_q(rng):
    Y = rng.standard_normal((5, 10))
    with pytest.raises(InvalidInputError):
        ss.pca_em(Y, 0)
    with pytest.raises(InvalidInputError):
        ss.pca_em(Y, 6)
    with pytest.raises(InvalidInputError):
        ss.pca_em(np.full((5, 10), np.nan), 2)


# ---------------------------------------------------------------------------------------------
# Fitting and reconstruction


@pytest.mark.parametrize("features", ["displacement", "weights"])
def test_full_rank_model_reconstructs_training_weights_exactly(rng, features):
    model, weights = synthetic_model(rng, components=7, features=features)  # n - 1 = 7
    assert model.q == 7 and model.features == features
    for i, name in enumerate(model.instances):
        x = ss.instance_latent(model, name)
        np.testing.assert_allclose(ss.latent_to_weights(model, x), weights[i], atol=1e-9)
        np.testing.assert_allclose(ss.project(model, weights[i]), x, atol=1e-9)


def _feature_map(model: ss.ShapeModel, w: np.ndarray) -> np.ndarray:
    """The centred feature the PCA saw, computed independently of the model's own code."""
    if model.features == "displacement":
        d2 = np.sum((model.canonical[:, None] - model.canonical[None]) ** 2, axis=-1)
        return np.exp(-d2 / (2 * model.beta**2)) @ (w - model.weights_mean)
    return (w - model.weights_mean) / model.weights_std


@pytest.mark.parametrize("features", ["displacement", "weights"])
def test_truncated_model_error_is_the_unexplained_variance(rng, features):
    model, weights = synthetic_model(rng, features=features)  # the default variance rule
    ratio = model.explained_variance
    v = ss.TrainParams().variance
    assert 1 <= model.q < 7
    assert ratio.sum() >= v and (model.q == 1 or ratio[:-1].sum() < v)
    assert np.all(np.diff(ratio) <= 1e-15)  # ordered by variance
    err = 0.0
    total = 0.0
    for i, name in enumerate(model.instances):
        x = ss.project(model, weights[i])
        np.testing.assert_allclose(x, ss.instance_latent(model, name), atol=1e-10)
        rec = ss.latent_to_weights(model, x)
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
        ss.fit_shape_space(weights, canonical, np.zeros(3), 1.0, ss.TrainParams(points=20))


# ---------------------------------------------------------------------------------------------
# Latent API


def test_deform_equals_canonical_plus_kernel_times_weights(rng):
    model, _ = synthetic_model(rng)
    x = rng.standard_normal(model.q) * model.latent_std
    w = ss.latent_to_weights(model, x)
    c = model.canonical
    expected_n = c + kernel_reference(c, c, model.beta) @ w
    expected = model.center + model.scale * expected_n
    np.testing.assert_allclose(ss.deform(model, x), expected, atol=1e-12)
    np.testing.assert_allclose(
        ss.canonical_shape(model), model.center + model.scale * c, atol=1e-15
    )
    np.testing.assert_allclose(
        ss.deformation(model, x), ss.deform(model, x) - ss.canonical_shape(model), atol=1e-12
    )
    # The same with the CPD module's kernel, the one the registration used.
    cpd = pytest.importorskip("shapespace.core.cpd")
    g = cpd.gaussian_kernel(c, c, model.beta)
    np.testing.assert_allclose(ss.deform(model, x), model.center + model.scale * (c + g @ w),
                               atol=1e-12)


def test_displacement_at_any_point(rng):
    model, _ = synthetic_model(rng)
    x = rng.standard_normal(model.q) * model.latent_std
    canon = ss.canonical_shape(model)
    np.testing.assert_allclose(
        ss.displacement(model, x, canon), ss.deformation(model, x), atol=1e-12
    )
    query = model.center + model.scale * rng.uniform(-1.5, 1.5, (25, 3))
    w = ss.latent_to_weights(model, x)
    qn = (query - model.center) / model.scale
    expected = model.scale * kernel_reference(qn, model.canonical, model.beta) @ w
    np.testing.assert_allclose(ss.displacement(model, x, query), expected, atol=1e-13)
    # Far away, the field vanishes.
    far = model.center + np.array([[100.0, 0.0, 0.0]])
    assert np.abs(ss.displacement(model, x, far)).max() < 1e-12


def test_field_jacobian_matches_finite_differences(rng):
    model, _ = synthetic_model(rng)
    x = 2.0 * rng.standard_normal(model.q) * model.latent_std
    query = model.center + model.scale * rng.uniform(-1.2, 1.2, (10, 3))
    jac = ss.field_jacobian(model, x, query)
    assert jac.shape == (10, 3, 3)
    h = 1e-6 * model.scale
    fd = np.empty_like(jac)
    for j in range(3):
        step = np.zeros(3)
        step[j] = h
        plus = query + step + ss.displacement(model, x, query + step)
        minus = query - step + ss.displacement(model, x, query - step)
        fd[:, :, j] = (plus - minus) / (2 * h)
    np.testing.assert_allclose(jac, fd, atol=1e-6)
    # The field is not trivial here, so the test can fail.
    assert np.abs(jac - np.eye(3)).max() > 1e-3


def test_interpolation_and_extrapolation(rng):
    model, _ = synthetic_model(rng)
    a, b = model.instances[1], model.instances[4]
    xa, xb = ss.instance_latent(model, a), ss.instance_latent(model, b)
    np.testing.assert_allclose(ss.interpolate(model, a, b, 0.0), xa, atol=1e-15)
    np.testing.assert_allclose(ss.interpolate(model, a, b, 1.0), xb, atol=1e-15)
    np.testing.assert_allclose(ss.interpolate(model, a, b, 0.25), 0.75 * xa + 0.25 * xb)
    np.testing.assert_allclose(ss.interpolate(model, a, xb, 1.5), xb + 0.5 * (xb - xa))
    np.testing.assert_allclose(ss.interpolate(model, xa, b, -0.5), xa - 0.5 * (xb - xa))
    # Shapes are linear in the latent: the midpoint shape is the mean of the end shapes.
    mid = ss.deform(model, ss.interpolate(model, a, b, 0.5))
    np.testing.assert_allclose(mid, 0.5 * (ss.deform(model, xa) + ss.deform(model, xb)),
                               atol=1e-12)
    with pytest.raises(NotFoundError):
        ss.interpolate(model, "nope", b, 0.5)
    with pytest.raises(InvalidInputError):
        ss.interpolate(model, a, b, float("nan"))


def test_latent_validation(rng):
    model, _ = synthetic_model(rng)
    for bad in (np.zeros(model.q + 1), [float("inf")] * model.q, "abc", [[0.0] * model.q]):
        with pytest.raises(InvalidInputError):
            ss.deform(model, bad)
    with pytest.raises(InvalidInputError):
        ss.displacement(model, np.zeros(model.q), np.zeros((3, 2)))
    with pytest.raises(InvalidInputError):
        ss.project(model, np.zeros((model.points + 1, 3)))


def test_samples_follow_the_training_spread_and_stay_plausible(rng):
    model, _ = synthetic_model(rng)
    samples = ss.sample_latents(model, np.random.default_rng(5), 20000)
    assert samples.shape == (20000, model.q)
    np.testing.assert_allclose(samples.std(axis=0), model.latent_std, rtol=0.05)
    canon = ss.canonical_shape(model)
    extent = np.ptp(canon, axis=0).max()
    for k in range(model.q):
        for sign in (-3.0, 3.0):
            x = np.zeros(model.q)
            x[k] = sign * model.latent_std[k]
            shape = ss.deform(model, x)
            assert np.all(np.isfinite(shape))
            assert np.ptp(shape, axis=0).max() < 3.0 * extent
            assert np.linalg.norm(shape.mean(axis=0) - canon.mean(axis=0)) < extent


def test_log_likelihood_is_the_gaussian_density(rng):
    model, _ = synthetic_model(rng)
    x = rng.standard_normal(model.q) * model.latent_std
    ref = multivariate_normal(mean=np.zeros(model.q), cov=np.diag(model.latent_std**2))
    assert ss.log_likelihood(model, x) == pytest.approx(ref.logpdf(x), rel=1e-12)
    assert ss.log_likelihood(model, np.zeros(model.q)) > ss.log_likelihood(model, 3 * x)


# ---------------------------------------------------------------------------------------------
# Model folders


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_model_round_trip(rng, tmp_path):
    model, _ = synthetic_model(rng)
    folder = ss.save_model(model, tmp_path / "synth")
    assert sorted(p.name for p in folder.iterdir()) == ["arrays.npz", "grasps.json", "model.json"]
    loaded = ss.load_model(folder)
    for key in ("canonical", "center", "weights_mean", "weights_std", "components",
                "explained_variance", "latent_std", "training_latents"):
        np.testing.assert_array_equal(getattr(loaded, key), getattr(model, key))
    np.testing.assert_allclose(loaded.basis0, model.basis0, atol=1e-14)
    np.testing.assert_allclose(loaded.basis, model.basis, atol=1e-14)
    assert (loaded.scale, loaded.beta, loaded.lam) == (model.scale, model.beta, model.lam)
    assert loaded.instances == model.instances and loaded.q == model.q
    assert loaded.name == "synth" and loaded.category == "test"
    assert loaded.card["units"] == "m" and loaded.card["q"] == model.q
    assert loaded.grasps[0].name == "handle"
    np.testing.assert_allclose(loaded.grasps[0].poses[0].position, [0.1, -0.2, 0.09])
    assert json.loads((folder / "grasps.json").read_text())["version"] == 1
    x = ss.sample_latents(model, rng, 1)[0]
    np.testing.assert_allclose(ss.deform(loaded, x), ss.deform(model, x), atol=1e-14)
    # Byte-identical on a rewrite (no timestamps inside the npz), and overwriting works.
    first = _sha(folder / "arrays.npz")
    ss.save_model(loaded, folder)
    assert _sha(folder / "arrays.npz") == first
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp leftovers
    with np.load(folder / "arrays.npz", allow_pickle=False) as npz:
        assert all(npz[k].dtype == np.float64 for k in npz.files)
    # Same grasps keep their version; changed grasps get the next one.
    assert json.loads((folder / "grasps.json").read_text())["version"] == 1
    ss.save_model(loaded, folder, grasps=())
    assert json.loads((folder / "grasps.json").read_text()) == {"version": 2, "grasps": []}
    assert ss.load_model(folder).grasps == ()


def _broken(tmp_path: Path, model: ss.ShapeModel, how: str) -> Path:
    folder = ss.save_model(model, tmp_path / how)
    arrays = folder / "arrays.npz"
    card_path = folder / "model.json"
    card = json.loads(card_path.read_text())
    if how == "no_card":
        card_path.unlink()
    elif how == "garbage_card":
        card_path.write_text("{not json")
    elif how == "card_list":
        card_path.write_text("[1, 2]")
    elif how == "foreign_card":
        card_path.write_text(json.dumps({"hello": "world"}))
    elif how == "wrong_version":
        card["format_version"] = 99
        card_path.write_text(json.dumps(card))
    elif how == "bad_beta":
        card["parameters"]["beta"] = "wide"
        card_path.write_text(json.dumps(card))
    elif how == "duplicate_instances":
        card["instances"][1] = card["instances"][0]
        card_path.write_text(json.dumps(card))
    elif how == "instances_mismatch":
        card["instances"] = card["instances"][:-1]
        card_path.write_text(json.dumps(card))
    elif how == "no_arrays":
        arrays.unlink()
    elif how == "truncated_arrays":
        data = arrays.read_bytes()
        arrays.write_bytes(data[: len(data) // 2])
    elif how == "garbage_arrays":
        arrays.write_bytes(b"this is not a zip file at all")
    else:
        with np.load(arrays, allow_pickle=False) as npz:
            content = {k: npz[k] for k in npz.files}
        if how == "missing_array":
            del content["components"]
        elif how == "shape_mismatch":
            content["weights_mean"] = content["weights_mean"][:-1]
        elif how == "wrong_dtype":
            content["components"] = content["components"].astype(np.float32)
        elif how == "nan":
            content["latent_std"] = content["latent_std"].copy()
            content["latent_std"][0] = np.nan
        elif how == "object_array":
            content["canonical"] = np.array([object()], dtype=object)
        with zipfile.ZipFile(arrays, "w") as zf:
            for k, v in content.items():
                with zf.open(f"{k}.npy", "w") as f:
                    np.lib.format.write_array(f, v, allow_pickle=True)
    if how == "bad_grasps":
        (folder / "grasps.json").write_text('{"version": 1, "grasps": [{"name": 5}]}')
    return folder


@pytest.mark.parametrize(
    "how",
    ["no_card", "garbage_card", "card_list", "foreign_card", "wrong_version", "bad_beta",
     "instances_mismatch", "duplicate_instances", "no_arrays", "truncated_arrays",
     "garbage_arrays", "missing_array", "shape_mismatch", "wrong_dtype", "nan", "object_array",
     "bad_grasps"],
)
def test_broken_model_folders_are_refused(rng, tmp_path, how):
    model, _ = synthetic_model(rng)
    folder = _broken(tmp_path, model, how)
    with pytest.raises(ModelFormatError):
        ss.load_model(folder)


def test_missing_folder_is_refused(tmp_path):
    with pytest.raises(ModelFormatError):
        ss.load_model(tmp_path / "absent")
    (tmp_path / "file").write_text("x")
    with pytest.raises(ModelFormatError):
        ss.load_model(tmp_path / "file")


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
    cpd = pytest.importorskip("shapespace.core.cpd")
    # β = 1: the residual bound below was set for CPD's usual kernel width
    params = ss.TrainParams(points=80, canonical="e0", components=4, workers=1,
                            max_iterations=60, beta=1.0)
    model = ss.train(ellipsoids, params, name="ell", category="ellipsoid", progress=False)
    assert model.points == 80 and model.q == 4
    assert model.card["canonical_instance"] == "e0"
    center = ellipsoids["e0"].mean(axis=0)
    scale = math.sqrt(np.mean(np.sum((ellipsoids["e0"] - center) ** 2, axis=1)))
    np.testing.assert_allclose(model.center, center)
    assert model.scale == pytest.approx(scale)
    n_instance = round(params.instance_points * model.points)
    for name in model.instances:
        target = ss.reduce_cloud((ellipsoids[name] - center) / scale, n_instance)
        res = cpd.nonrigid_cpd(model.canonical, target, beta=params.beta, lam=params.lam,
                               w=params.w, max_iterations=params.max_iterations,
                               tolerance=params.tolerance, normalize=False, method=params.method)
        rec = ss.latent_to_weights(model, ss.instance_latent(model, name))
        np.testing.assert_allclose(rec, res.weights, atol=1e-9)
        # The latent shape lies on the instance's surface (registration worked), much closer
        # than the undeformed canonical does.
        shape = ss.deform(model, ss.instance_latent(model, name))
        assert ellipsoid_residual(shape, AXES[name]) < 0.03
        if name != "e0":
            assert ellipsoid_residual(ss.canonical_shape(model), AXES[name]) > 0.05


def test_train_parallel_equals_serial_and_auto_canonical(ellipsoids):
    pytest.importorskip("shapespace.core.cpd")
    base = ss.TrainParams(points=60, canonical="auto", selection_points=40,
                          selection_iterations=20, max_iterations=40)
    messages: list[str] = []
    serial = ss.train(ellipsoids, replace(base, workers=1), name="a", category="c",
                      progress=False, log=messages.append)
    parallel = ss.train(ellipsoids, replace(base, workers=2), name="a", category="c",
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
        ss.train({"a": ellipsoids["e0"]}, name="x", category="c", progress=False)
    with pytest.raises(NotFoundError):
        ss.train(ellipsoids, ss.TrainParams(canonical="zz"), name="x", category="c",
                 progress=False)
    with pytest.raises(InvalidInputError):
        ss.train(ellipsoids, ss.TrainParams(components=9), name="x", category="c",
                 progress=False)
    bad = dict(ellipsoids)
    bad["e0"] = np.full((50, 3), np.nan)
    with pytest.raises(InvalidInputError):
        ss.train(bad, name="x", category="c", progress=False)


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
    pytest.importorskip("shapespace.core.cpd")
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
    assert card["q"] >= 1 and card["variance_explained"]["total"] >= ss.TrainParams().variance
    assert len(card["variance_explained"]["per_component"]) == card["q"]
    assert card["units"] == "m" and card["parameters"]["beta"] == ss.TrainParams().beta
    model = ss.load_model(out)
    assert model.grasps[0].name == "side"
    # The human-readable form has the essentials too.
    assert main(["info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "q = " in text and "ell_0" in text and "60 points" in text


def test_cli_train_clouds_auto_canonical_and_errors(tmp_path, capsys, ellipsoids):
    pytest.importorskip("shapespace.core.cpd")
    from shapespace.app.cli import main
    from shapespace.core.io import write_cloud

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
    card = ss.load_model(out).card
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
    pytest.importorskip("shapespace.core.cpd")
    categories = pytest.importorskip("shapespace.core.categories")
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
    model = ss.load_model(out)
    truth = json.loads((data / "drill_000.grasps.json").read_text())
    assert [g.name for g in model.grasps] == [g["name"] for g in truth["grasps"]]
    # Every training instance's latent shape stays the size of a drill (no blow-up).
    canon = np.ptp(ss.canonical_shape(model), axis=0)
    for name in model.instances:
        shape = ss.deform(model, ss.instance_latent(model, name))
        assert np.all(np.abs(np.ptp(shape, axis=0) / canon - 1.0) < 0.5)

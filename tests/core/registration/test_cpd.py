"""Coherent Point Drift: against pycpd, closed-form rigid truths, real pairs, fast vs dense."""

from __future__ import annotations

import json

import numpy as np
import pytest
from shapespace.core.errors import InvalidInputError
from shapespace.core.registration import cpd
from shapespace.core.registration import estep as cpd_estep
from shapespace.core.transforms import axis_angle_to_matrix

from tests.conftest import shared_path

pycpd = pytest.importorskip("pycpd")


def _smooth_pair(rng: np.random.Generator, n: int, dim: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """A source on a wavy surface patch and a smoothly deformed, resampled target."""
    uv = rng.uniform(-1.0, 1.0, size=(n, 2))
    src = np.column_stack([uv, 0.3 * np.sin(2 * uv[:, 0]) * np.cos(uv[:, 1])])[:, :dim]
    uv2 = rng.uniform(-1.0, 1.0, size=(n, 2))
    tgt = np.column_stack([uv2, 0.3 * np.sin(2 * uv2[:, 0]) * np.cos(uv2[:, 1])])[:, :dim]
    bend = 0.15 * np.column_stack([np.sin(tgt[:, 1]), np.cos(tgt[:, 0]), tgt[:, 0] * tgt[:, 1]])
    return src, tgt + bend[:, :dim]


# ----------------------------------------------------------------------------- vs pycpd


@pytest.mark.parametrize(
    ("beta", "lam", "w", "tol"), [(2.0, 2.0, 0.0, 1e-3), (1.0, 3.0, 0.1, 1e-5)]
)
def test_nonrigid_matches_pycpd_on_fish(beta, lam, w, tol):
    X = np.loadtxt(shared_path("data", "cpd", "fish_target.txt"))
    Y = np.loadtxt(shared_path("data", "cpd", "fish_source.txt"))
    reg = pycpd.DeformableRegistration(X=X, Y=Y, alpha=lam, beta=beta, w=w, tolerance=tol,
                                       max_iterations=150)
    ty, (_, W) = reg.register()
    r = cpd.nonrigid_cpd(Y, X, beta=beta, lam=lam, w=w, tolerance=tol, max_iterations=150,
                         normalize=False, method="dense")
    assert r.iterations == reg.iteration
    np.testing.assert_allclose(r.deformed, ty, atol=1e-6, rtol=0)
    np.testing.assert_allclose(r.weights, W, atol=1e-6 * np.abs(W).max(), rtol=0)
    assert r.sigma2 == pytest.approx(reg.sigma2, rel=1e-6)


def test_nonrigid_matches_pycpd_3d_with_outliers(rng):
    Y, X = _smooth_pair(rng, 120)
    X = np.vstack([X[:100], rng.uniform(-1.5, 1.5, size=(30, 3))])  # N != M, with outliers
    reg = pycpd.DeformableRegistration(X=X, Y=Y, alpha=3.0, beta=1.0, w=0.2, tolerance=1e-6,
                                       max_iterations=40)
    ty, _ = reg.register()
    r = cpd.nonrigid_cpd(Y, X, beta=1.0, lam=3.0, w=0.2, tolerance=1e-6, max_iterations=40,
                         normalize=False, method="dense")
    assert r.iterations == reg.iteration
    np.testing.assert_allclose(r.deformed, ty, atol=1e-6, rtol=0)


def test_rigid_matches_pycpd_with_scale(rng):
    Y = rng.normal(size=(150, 3)) * [1.0, 0.6, 0.3]
    R = axis_angle_to_matrix(np.array([0.2, 1.0, -0.4]), 0.5)
    X = 0.8 * Y @ R.T + [0.3, -0.2, 0.1] + 0.01 * rng.normal(size=Y.shape)
    reg = pycpd.RigidRegistration(X=X, Y=Y, tolerance=1e-8, max_iterations=200)
    ty, (s, _, t) = reg.register()
    r = cpd.rigid_cpd(Y, X, scale=True, tolerance=1e-8, max_iterations=200, normalize=False,
                      method="dense")
    assert r.iterations == reg.iteration
    np.testing.assert_allclose(r.transformed, ty, atol=1e-8)
    assert r.scale == pytest.approx(s, rel=1e-8)
    np.testing.assert_allclose(r.translation, np.ravel(t), atol=1e-8)


# ----------------------------------------------------------------------------- rigid truths


@pytest.mark.parametrize("with_scale", [True, False])
def test_rigid_recovers_known_transform_3d(rng, with_scale):
    Y = rng.normal(size=(300, 3)) * [1.0, 2.0, 3.0]
    R = axis_angle_to_matrix(rng.normal(size=3), 0.9)  # CPD's basin: well under 90 degrees
    s = 1.7 if with_scale else 1.0
    t = np.array([0.3, -2.0, 5.0])
    X = s * Y @ R.T + t
    r = cpd.rigid_cpd(Y, X, scale=with_scale, tolerance=1e-10, max_iterations=300)
    np.testing.assert_allclose(r.rotation, R, atol=1e-6)
    np.testing.assert_allclose(r.translation, t, atol=1e-6)
    assert r.scale == pytest.approx(s, rel=1e-6)
    np.testing.assert_allclose(r.apply(Y), X, atol=1e-6)
    assert np.linalg.det(r.rotation) == pytest.approx(1.0)


def test_rigid_recovers_known_transform_2d(rng):
    Y = rng.normal(size=(200, 2)) * [2.0, 0.7]
    a = 0.6
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    X = 0.5 * Y @ R.T + [4.0, -1.0]
    r = cpd.rigid_cpd(Y, X, scale=True, tolerance=1e-10, max_iterations=300)
    np.testing.assert_allclose(r.rotation, R, atol=1e-6)
    np.testing.assert_allclose(r.translation, [4.0, -1.0], atol=1e-6)
    assert r.scale == pytest.approx(0.5, rel=1e-6)


@pytest.mark.parametrize("method", ["dense", "fast"])
def test_bunny_rigid_pair(method):
    Y = np.loadtxt(shared_path("data", "cpd", "bunny_source.txt"))
    X = np.loadtxt(shared_path("data", "cpd", "bunny_target.txt"))
    r = cpd.rigid_cpd(Y, X, scale=False, method=method)
    np.testing.assert_allclose(r.translation, [-1.0, -1.0, -1.0], atol=1e-6)
    np.testing.assert_allclose(r.rotation, np.eye(3), atol=1e-6)
    np.testing.assert_allclose(r.transformed, Y - 1.0, atol=1e-6)


# ----------------------------------------------------------------------------- non-rigid


def test_fish_registers():
    X = np.loadtxt(shared_path("data", "cpd", "fish_target.txt"))
    Y = np.loadtxt(shared_path("data", "cpd", "fish_source.txt"))
    before = cpd.mean_nn_error(Y, X)
    r = cpd.nonrigid_cpd(Y, X, beta=2.0, lam=2.0, max_iterations=150)
    after = cpd.mean_nn_error(r.deformed, X)
    assert after < 0.1 * before
    # the fish pair is point-for-point: most points land on their partner
    assert np.median(np.linalg.norm(r.deformed - X, axis=1)) < 0.05 * np.ptp(X, axis=0).max()


def test_normalised_frame_reports_input_units(rng):
    Y, X = _smooth_pair(rng, 150)
    r1 = cpd.nonrigid_cpd(Y, X, method="dense")
    k, c = 40.0, np.array([100.0, -50.0, 7.0])
    r2 = cpd.nonrigid_cpd(k * Y + c, k * X + c, method="dense")
    # β, λ act in the normalised frame: a change of units changes nothing but the units
    np.testing.assert_allclose(r2.deformed, k * r1.deformed + c, atol=1e-6 * k)
    assert r2.sigma2 == pytest.approx(k * k * r1.sigma2, rel=1e-6)
    assert r2.iterations == r1.iterations


def test_warp_equals_direct_formula(rng):
    Y, X = _smooth_pair(rng, 120)
    Y = 3.0 * Y + 10.0  # non-trivial normalisation
    X = 3.0 * X + 10.0
    r = cpd.nonrigid_cpd(Y, X, beta=0.8, lam=2.0, method="dense")
    query = rng.uniform(5.0, 15.0, size=(37, 3))
    qn = (query - r.center) / r.scale
    g = np.exp(-((qn[:, None, :] - r.control[None, :, :]) ** 2).sum(-1) / (2 * 0.8**2))
    expected = query + r.scale * np.einsum("km,md->kd", g, r.weights)
    np.testing.assert_allclose(r.warp(query), expected, atol=1e-12)
    np.testing.assert_allclose(r.warp(Y), r.deformed, atol=1e-9)
    np.testing.assert_allclose(r.control, (Y - r.center) / r.scale)


def test_gaussian_kernel_formula(rng):
    a, b = rng.normal(size=(5, 3)), rng.normal(size=(7, 3))
    expected = np.exp(-np.array([[np.sum((p - q) ** 2) for q in b] for p in a]) / (2 * 1.5**2))
    np.testing.assert_allclose(cpd.gaussian_kernel(a, b, 1.5), expected, rtol=1e-13)


def test_lowrank_kernel_nystrom_matches_exact(rng):
    pts = rng.uniform(-1, 1, size=(400, 3))
    G = cpd.gaussian_kernel(pts, pts, 1.0)
    Q, ev = cpd.lowrank_kernel(pts, 1.0, landmarks=200)  # Nyström path
    assert 20 < ev.size <= 200
    np.testing.assert_allclose(Q.T @ Q, np.eye(ev.size), atol=1e-8)
    exact = np.linalg.eigvalsh(G)[::-1][: ev.size]
    np.testing.assert_allclose(ev[:20], exact[:20], rtol=1e-6)
    np.testing.assert_allclose((Q * ev) @ Q.T, G, atol=1e-6 * ev[0])


def test_truncated_estep_matches_dense(rng):
    Y, X = _smooth_pair(rng, 400)
    TY = Y + 0.02 * rng.normal(size=Y.shape)
    sigma2, w = 0.004, 0.1
    c = cpd_estep._outlier_constant(sigma2, w, 3, len(TY), len(X))
    dense = cpd_estep._estep_dense(TY, X, sigma2, c)
    trunc = cpd_estep._estep_truncated(TY, cpd_estep._Truncator(X), sigma2, c)
    for name in ("P1", "Pt1", "PX"):
        np.testing.assert_allclose(getattr(trunc, name), getattr(dense, name), atol=1e-5)
    assert trunc.Np == pytest.approx(dense.Np, rel=1e-6)


def test_fast_matches_dense(rng):
    Y, X = _smooth_pair(rng, 500)
    X = X[:460]
    kw = dict(beta=1.0, lam=3.0, w=0.05, tolerance=1e-5, max_iterations=100)
    dense = cpd.nonrigid_cpd(Y, X, method="dense", **kw)
    # Nyström low-rank G (landmarks < M) and the truncated E-step, as at scale
    fast = cpd.nonrigid_cpd(Y, X, method="fast", landmarks=250, **kw)
    assert fast.method == "fast" and fast.rank < 250
    spread = np.ptp(X, axis=0).max()
    assert np.abs(fast.deformed - dense.deformed).max() < 1e-3 * spread
    e_dense = cpd.mean_nn_error(dense.deformed, X)
    e_fast = cpd.mean_nn_error(fast.deformed, X)
    assert abs(e_fast - e_dense) <= 0.05 * e_dense
    np.testing.assert_allclose(fast.warp(Y), fast.deformed, atol=1e-6 * spread)


def test_fast_with_coarse_start_stays_close(rng):
    Y, X = _smooth_pair(rng, 600)
    kw = dict(beta=1.0, lam=3.0, tolerance=1e-5, max_iterations=100)
    dense = cpd.nonrigid_cpd(Y, X, method="dense", **kw)
    fast = cpd.nonrigid_cpd(Y, X, method="fast", coarse_above=1e5, coarse_points=200, **kw)
    assert fast.coarse_iterations > 0
    e_dense = cpd.mean_nn_error(dense.deformed, X)
    e_fast = cpd.mean_nn_error(fast.deformed, X)
    # the coarse start reaches a nearby optimum (points may slide differently along the
    # surface), so only the fit quality is compared
    assert abs(e_fast - e_dense) <= 0.05 * e_dense


# ----------------------------------------------------------------------------- accelerated


def test_morton_order_is_a_local_permutation(rng):
    P = rng.uniform(-1, 1, size=(2000, 3))
    order = cpd_estep.morton_order(P)
    assert np.array_equal(np.sort(order), np.arange(2000))
    step = np.linalg.norm(np.diff(P[order], axis=0), axis=1)
    random_step = np.linalg.norm(np.diff(P, axis=0), axis=1)
    assert np.median(step) < 0.25 * np.median(random_step)  # neighbours along the curve


@pytest.mark.parametrize(("sigma2", "w"), [(0.5, 0.0), (0.004, 0.1), (0.004, 0.0)])
def test_tiled_estep_matches_dense(rng, sigma2, w):
    Y, X = _smooth_pair(rng, 700)
    TY = Y + 0.02 * rng.normal(size=Y.shape)
    # a target ~1.1 from every source: e^(-d²/2σ²) ≈ e^-150 underflows float32, not float64
    X = np.vstack([X, [[0.0, 0.0, TY[:, 2].max() + 1.1]]])
    c = cpd_estep._outlier_constant(sigma2, w, 3, len(TY), len(X))
    dense = cpd_estep._estep_dense(TY, X, sigma2, c)
    py, px = cpd_estep.morton_order(TY), cpd_estep.morton_order(X)
    tiled = cpd_estep.TiledEStep(X[px], len(TY))(TY[py], sigma2, c)
    np.testing.assert_allclose(tiled.P1, dense.P1[py], atol=2e-5 * dense.P1.max())
    np.testing.assert_allclose(tiled.PX, dense.PX[py], atol=2e-5 * np.abs(dense.PX).max())
    np.testing.assert_allclose(tiled.Pt1[:-1], dense.Pt1[px][:-1], atol=2e-5)
    assert tiled.log_den == pytest.approx(dense.log_den, rel=1e-5, abs=1e-3)
    if w == 0.0:  # as dense (its largest exponent taken out), the far target keeps its mass
        assert tiled.Np == pytest.approx(len(X), rel=1e-5)


def test_accel_matches_dense_and_threads_do_not_change_it(rng):
    Y, X = _smooth_pair(rng, 900)
    X = X[:850]
    kw = dict(beta=1.0, lam=3.0, w=0.05, tolerance=1e-5, max_iterations=100)
    dense = cpd.nonrigid_cpd(Y, X, method="dense", **kw)
    one = cpd.nonrigid_cpd(Y, X, method="accel", threads=1, **kw)
    two = cpd.nonrigid_cpd(Y, X, method="accel", threads=2, **kw)
    assert one.method == "accel" and one.rank <= 100
    assert np.array_equal(one.deformed, two.deformed)  # fixed work split: bit-identical
    assert one.iterations == two.iterations
    spread = np.ptp(X, axis=0).max()
    assert np.abs(one.deformed - dense.deformed).max() < 2e-3 * spread
    e_dense = cpd.mean_nn_error(dense.deformed, X)
    assert cpd.mean_nn_error(one.deformed, X) <= 1.01 * e_dense
    np.testing.assert_allclose(one.warp(Y), one.deformed, atol=1e-5 * spread)
    assert one.sigma2 == pytest.approx(dense.sigma2, rel=0.02)


def test_accel_with_coarse_start_stays_close(rng):
    Y, X = _smooth_pair(rng, 1500)
    kw = dict(beta=1.0, lam=3.0, tolerance=1e-5, max_iterations=100)
    dense = cpd.nonrigid_cpd(Y, X, method="fast", coarse_above=1e12, **kw)
    accel = cpd.nonrigid_cpd(Y, X, method="accel", coarse_above=1e5, coarse_points=300, **kw)
    assert accel.coarse_iterations > 0
    e_dense = cpd.mean_nn_error(dense.deformed, X)
    assert cpd.mean_nn_error(accel.deformed, X) <= 1.05 * e_dense


def test_mean_nn_error_brute_force_matches_tree(rng):
    from scipy.spatial import cKDTree

    a, b = rng.normal(size=(3000, 3)), rng.normal(size=(2500, 3))
    expected = float(np.mean(cKDTree(b).query(a)[0]))
    assert cpd.mean_nn_error(a, b) == pytest.approx(expected, rel=1e-12)
    big_a = rng.normal(size=(6000, 3))
    big_b = rng.normal(size=(6000, 3))  # above the brute-force size: the k-d tree
    assert cpd.mean_nn_error(big_a, big_b) == pytest.approx(
        float(np.mean(cKDTree(big_b).query(big_a)[0])), rel=1e-12)


def test_threads_must_be_positive(rng):
    Y, X = _smooth_pair(rng, 50)
    for bad in (0, -1, 1.5, True):
        with pytest.raises(InvalidInputError):
            cpd.nonrigid_cpd(Y, X, method="accel", threads=bad)


def test_auto_picks_dense_small(rng):
    Y, X = _smooth_pair(rng, 100)
    assert cpd.nonrigid_cpd(Y, X).method == "dense"


def test_likelihood_criterion_converges(rng):
    Y, X = _smooth_pair(rng, 150)
    r = cpd.nonrigid_cpd(Y, X, criterion="likelihood", tolerance=1e-6, max_iterations=300)
    assert r.converged and r.iterations < 300
    by_sigma2 = cpd.nonrigid_cpd(Y, X, tolerance=1e-5, max_iterations=300)
    assert cpd.mean_nn_error(r.deformed, X) < 1.05 * cpd.mean_nn_error(by_sigma2.deformed, X)
    assert cpd.mean_nn_error(r.deformed, X) < 0.75 * cpd.mean_nn_error(Y, X)


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    ("source", "target"),
    [
        (np.array([[0.0, 0.0, np.nan], [1.0, 0.0, 0.0]]), np.ones((5, 3))),
        (np.ones((5, 3)), np.array([[np.inf, 0.0, 0.0], [1.0, 1.0, 1.0]])),
        (np.zeros((0, 3)), np.ones((5, 3))),
        (np.ones((5, 3)), np.zeros((0, 3))),
        (np.ones((5, 3)), np.ones((5, 2))),
        (np.ones((1, 3)), np.ones((5, 3))),
        (np.ones((5, 4)), np.ones((5, 4))),
        (np.ones(5), np.ones((5, 3))),
        ([["a", "b", "c"], ["d", "e", "f"]], np.ones((5, 3))),
    ],
)
def test_bad_inputs_raise(source, target):
    with pytest.raises(InvalidInputError):
        cpd.nonrigid_cpd(source, target)
    with pytest.raises(InvalidInputError):
        cpd.rigid_cpd(source, target)


@pytest.mark.parametrize(
    "kwargs",
    [{"beta": 0.0}, {"lam": -1.0}, {"w": 1.0}, {"w": -0.1}, {"max_iterations": -1},
     {"tolerance": float("nan")}, {"method": "gpu"}, {"criterion": "objective"}],
)
def test_bad_parameters_raise(rng, kwargs):
    Y, X = _smooth_pair(rng, 20)
    with pytest.raises(InvalidInputError):
        cpd.nonrigid_cpd(Y, X, **kwargs)


def test_identical_source_points_raise():
    with pytest.raises(InvalidInputError):
        cpd.nonrigid_cpd(np.ones((5, 3)), np.random.default_rng(0).normal(size=(5, 3)))


def test_warp_rejects_bad_query(rng):
    Y, X = _smooth_pair(rng, 30)
    r = cpd.nonrigid_cpd(Y, X, max_iterations=5)
    with pytest.raises(InvalidInputError):
        r.warp(np.ones((3, 2)))
    with pytest.raises(InvalidInputError):
        r.warp(np.array([[np.nan, 0.0, 0.0]]))


# ----------------------------------------------------------------------------- CLI


def test_cli_round_trip_json(tmp_path, rng, capsys):
    from shapespace.app.cli import main
    from shapespace.core.data.io import read_cloud, write_cloud

    Y, X = _smooth_pair(rng, 150)
    write_cloud(tmp_path / "src.ply", Y)
    np.savetxt(tmp_path / "tgt.txt", X)
    out = tmp_path / "warped.ply"
    code = main(["cpd", str(tmp_path / "src.ply"), str(tmp_path / "tgt.txt"), "--out", str(out),
                 "--beta", "1.0", "--lam", "3", "--method", "dense", "--json"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    direct = cpd.nonrigid_cpd(Y, X, beta=1.0, lam=3.0, method="dense")
    warped = read_cloud(out)
    np.testing.assert_allclose(warped, direct.deformed, atol=1e-9)
    assert summary["iterations"] == direct.iterations
    assert summary["sigma2"] == pytest.approx(direct.sigma2)
    assert summary["mean_nn_error"] == pytest.approx(cpd.mean_nn_error(warped, X))
    assert summary["seconds"] > 0


def test_cli_rigid_2d_text(tmp_path, capsys):
    from shapespace.app.cli import main

    src = shared_path("data", "cpd", "fish_source.txt")
    Y = np.loadtxt(src)
    X = Y + [0.5, -0.25]
    np.savetxt(tmp_path / "tgt.txt", X)
    out = tmp_path / "moved.txt"
    assert main(["cpd", str(src), str(tmp_path / "tgt.txt"), "--rigid", "--out", str(out),
                 "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    np.testing.assert_allclose(summary["translation"], [0.5, -0.25], atol=1e-6)
    np.testing.assert_allclose(np.loadtxt(out), X, atol=1e-6)


def test_cli_bad_file_is_clear_error(tmp_path, capsys):
    from shapespace.app.cli import main

    (tmp_path / "a.txt").write_text("1 2 nan\n3 4 5\n")
    (tmp_path / "b.txt").write_text("1 2 3\n3 4 5\n")
    assert main(["cpd", str(tmp_path / "a.txt"), str(tmp_path / "b.txt")]) == 2
    assert "error" in capsys.readouterr().err


def test_blas_thread_limit_is_restored(rng):
    from threadpoolctl import threadpool_info

    def blas_threads():
        return [p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"]

    before = blas_threads()
    Y, X = _smooth_pair(rng, 40)
    with cpd.blas_thread_limit(1):
        assert all(n == 1 for n in blas_threads())
        cpd.nonrigid_cpd(Y, X, max_iterations=3)
    assert blas_threads() == before
    cpd.nonrigid_cpd(Y, X, max_iterations=3)
    assert blas_threads() == before
    with pytest.raises(InvalidInputError):
        cpd.nonrigid_cpd(Y, X, blas_threads=0)
    assert blas_threads() == before

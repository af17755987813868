"""Tests of the warping of grasps through a deformation field (``core.grasping.warp``) against
independent references: the rigid transform exactly, finite differences of the field, a
weighted Kabsch written out, and the direct (unprepared) evaluation of the field."""

from __future__ import annotations

import numpy as np
import pytest
from shapespace.core.errors import InvalidInputError
from shapespace.core.grasping.warp import prepare_warp, warp_poses
from shapespace.core.space import model as space
from shapespace.core.space.training import TrainParams, fit_shape_space
from shapespace.core.transforms import (
    axis_angle_to_matrix,
    matrix_to_quaternion,
    quaternion_angle,
    quaternion_to_matrix,
    random_rotation,
)

from tests._grasp_helpers import sample_grasps

# ---------------------------------------------------------------------------------------------
# helpers and independent references


def hamilton(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Quaternion product ``a ⊗ b`` (wxyz), written out (independent of core.transforms)."""
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def sphere(m: int, rng: np.random.Generator) -> np.ndarray:
    v = rng.standard_normal((m, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def make_model(rng, *, beta=1.0, symmetric=False, m=80, n=6) -> space.ShapeModel:
    """A real ShapeModel from smooth random CPD weights (no CPD run needed).

    ``symmetric``: the instances come in ± pairs, so the mean weights are exactly 0 and the
    field at latent 0 vanishes (the field-free case).
    """
    canonical = sphere(m, rng)
    modes = rng.standard_normal((3, m, 3)) * np.array([1.0, 0.5, 0.25])[:, None, None]
    coeffs = rng.standard_normal((n // 2 if symmetric else n, 3))
    weights = 0.02 * np.tensordot(coeffs, modes, axes=1)
    if symmetric:
        weights = np.concatenate([weights, -weights])
    params = TrainParams(points=m, beta=beta, components=2)
    return fit_shape_space(
        weights, canonical, center=np.array([0.01, -0.02, 0.05]), scale=0.05, params=params
    )


# ---------------------------------------------------------------------------------------------
# warping


def test_field_free_warp_is_the_rigid_transform_exactly(rng):
    model = make_model(rng, symmetric=True)
    assert np.abs(model.weights_mean).max() < 1e-12  # the field at latent 0 is zero
    grasps = sample_grasps(rng)
    R = random_rotation(rng)
    q_rigid = matrix_to_quaternion(R)
    t = np.array([0.3, -0.1, 0.2])
    s = 1.3
    warped = warp_poses(model, np.zeros(model.q), grasps, q_rigid, t, s)
    for g0, g1 in zip(grasps, warped, strict=True):
        assert g1.name == g0.name
        for p0, p1 in zip(g0.poses, g1.poses, strict=True):
            np.testing.assert_allclose(p1.position, s * R @ p0.position + t, atol=1e-12)
            expected_q = hamilton(q_rigid, p0.quaternion)
            assert quaternion_angle(p1.quaternion, expected_q) < 1e-6
            assert p1.params["opening"] == pytest.approx(0.06 * s, rel=1e-12)
            assert p1.params["speed"] == 0.5


def test_constant_field_translates_only(rng):
    """With a huge beta the kernel is ~1 everywhere: v(p) = scale * Σ_m W_m, J = I."""
    model = make_model(rng, beta=1e4)
    latent = np.array([1.5, -0.7]) * model.latent_std
    W = space.latent_to_weights(model, latent)
    shift = model.scale * W.sum(0)
    grasps = sample_grasps(rng)
    warped = warp_poses(model, latent, grasps)
    for g0, g1 in zip(grasps, warped, strict=True):
        for p0, p1 in zip(g0.poses, g1.poses, strict=True):
            np.testing.assert_allclose(p1.position, p0.position + shift, atol=1e-8)
            assert quaternion_angle(p1.quaternion, p0.quaternion) < 1e-5
            assert p1.params["opening"] == pytest.approx(0.06, rel=1e-6)


def test_warp_matches_finite_difference_frames_and_stays_orthonormal(rng):
    """Reference: the images of short axis segments (the paper's alternative to J). One
    prepared warp serves every latent (its latent-linear maps against the field itself)."""
    model = make_model(rng)
    grasps = sample_grasps(rng, k=6)
    eps = 1e-6
    prepared = prepare_warp(model, grasps, orientation="jacobian", carry="field")
    for _ in range(5):
        latent = rng.standard_normal(model.q) * model.latent_std * 2.0
        warped = prepared.warp(latent)
        for g0, g1 in zip(grasps, warped, strict=True):
            for p0, p1 in zip(g0.poses, g1.poses, strict=True):
                F = quaternion_to_matrix(p0.quaternion)
                warp = lambda x, lat=latent: x + space.displacement(model, lat, x[None])[0]  # noqa: E731
                base = warp(p0.position)
                np.testing.assert_allclose(p1.position, base, atol=1e-12)
                images = np.stack(
                    [(warp(p0.position + eps * F[:, j]) - base) / eps for j in range(3)], axis=1
                )
                U, _, Vt = np.linalg.svd(images)
                ref = U @ np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))]) @ Vt
                F1 = quaternion_to_matrix(p1.quaternion)
                np.testing.assert_allclose(F1.T @ F1, np.eye(3), atol=1e-9)
                assert np.linalg.det(F1) == pytest.approx(1.0, abs=1e-9)
                np.testing.assert_allclose(F1, ref, atol=1e-5)
                stretch = np.linalg.norm(images[:, 0])
                assert p1.params["opening"] == pytest.approx(0.06 * stretch, rel=1e-5)


def test_local_orientation_is_the_weighted_kabsch_of_the_patch(rng):
    """Reference: scipy's weighted Wahba solver on the canonical/deformed point pairs, for one
    prepared warp at several latents."""
    model = make_model(rng)
    grasps = sample_grasps(rng, k=6)
    prepared = prepare_warp(model, grasps, orientation="local", carry="field")
    for latent, warped in [
        (lat, prepared.warp(lat))
        for lat in rng.standard_normal((3, model.q)) * model.latent_std * 2.0
    ]:
        _check_patch_kabsch(model, latent, grasps, warped)


def _check_patch_kabsch(model, latent, grasps, warped) -> None:
    from scipy.spatial.transform import Rotation

    C = space.canonical_shape(model)
    D = space.deform(model, latent)
    for g0, g1 in zip(grasps, warped, strict=True):
        for p0, p1 in zip(g0.poses, g1.poses, strict=True):
            w = np.exp(-np.sum((C - p0.position) ** 2, 1) / (2 * (0.5 * model.scale) ** 2))
            w /= w.sum()
            a = D - w @ D
            b = C - w @ C
            R_ref, _ = Rotation.align_vectors(a, b, weights=w)
            F_ref = R_ref.as_matrix() @ quaternion_to_matrix(p0.quaternion)
            np.testing.assert_allclose(quaternion_to_matrix(p1.quaternion), F_ref, atol=1e-8)
            np.testing.assert_allclose(
                p1.position, p0.position + space.displacement(model, latent, p0.position[None])[0],
                atol=1e-12,
            )


def test_anchor_carry_keeps_offsets_and_relative_frames(rng):
    model = make_model(rng)
    grasps = sample_grasps(rng, k=6)
    latent = rng.standard_normal(model.q) * model.latent_std * 2.0
    s, q, t = 1.3, matrix_to_quaternion(random_rotation(rng)), np.array([0.2, -0.1, 0.4])
    warped = warp_poses(model, latent, grasps, q, t, s, carry="anchor")
    field = warp_poses(model, latent, grasps, q, t, s, carry="field")
    C = space.canonical_shape(model)
    for g0, g1, gf in zip(grasps, warped, field, strict=True):
        d = [np.min(np.linalg.norm(C - p.position, axis=1)) for p in g0.poses]
        a = int(np.argmin(d))
        # the anchor itself goes through the field exactly as with carry="field"
        np.testing.assert_allclose(g1.poses[a].position, gf.poses[a].position, atol=1e-12)
        Fa0 = quaternion_to_matrix(g0.poses[a].quaternion)
        Fa1 = quaternion_to_matrix(g1.poses[a].quaternion)
        for p0, p1 in zip(g0.poses, g1.poses, strict=True):
            F0, F1 = quaternion_to_matrix(p0.quaternion), quaternion_to_matrix(p1.quaternion)
            np.testing.assert_allclose(Fa1.T @ F1, Fa0.T @ F0, atol=1e-9)  # relative frame
            off0 = Fa0.T @ (p0.position - g0.poses[a].position)  # offset in the anchor frame
            off1 = Fa1.T @ (p1.position - g1.poses[a].position) / s
            np.testing.assert_allclose(off1, off0, atol=1e-9)
            # the whole grasp opens by the anchor's stretch (the field's, with carry="field")
            ratio = p1.params["opening"] / p0.params["opening"]
            anchor_ratio = gf.poses[a].params["opening"] / g0.poses[a].params["opening"]
            assert ratio == pytest.approx(anchor_ratio, rel=1e-12)


def test_warp_rejects_unknown_modes(rng):
    model = make_model(rng)
    with pytest.raises(InvalidInputError):
        warp_poses(model, np.zeros(model.q), sample_grasps(rng), orientation="euler")
    with pytest.raises(InvalidInputError):
        warp_poses(model, np.zeros(model.q), sample_grasps(rng), carry="rigid")


def test_warp_composes_with_rigid_transform(rng):
    model = make_model(rng)
    grasps = sample_grasps(rng)
    latent = rng.standard_normal(model.q) * model.latent_std
    R = axis_angle_to_matrix([0.2, 0.5, 1.0], 2.5)
    t, s = np.array([0.5, 0.0, -0.3]), 0.8
    local = warp_poses(model, latent, grasps)
    world = warp_poses(model, latent, grasps, matrix_to_quaternion(R), t, s)
    for g0, g1 in zip(local, world, strict=True):
        for p0, p1 in zip(g0.poses, g1.poses, strict=True):
            np.testing.assert_allclose(p1.position, s * R @ p0.position + t, atol=1e-12)
            np.testing.assert_allclose(
                quaternion_to_matrix(p1.quaternion), R @ quaternion_to_matrix(p0.quaternion),
                atol=1e-9,
            )
            assert p1.params["opening"] == pytest.approx(s * p0.params["opening"])


def test_warp_rejects_bad_arguments(rng):
    model = make_model(rng)
    grasps = sample_grasps(rng)
    with pytest.raises(InvalidInputError):
        warp_poses(model, np.zeros(model.q), grasps, scale=0.0)
    with pytest.raises(InvalidInputError):
        warp_poses(model, np.zeros(model.q), grasps, translation=(0.0, np.nan, 0.0))
    with pytest.raises(InvalidInputError):
        warp_poses(model, np.zeros(model.q + 1), grasps)
    assert warp_poses(model, np.zeros(model.q), ()) == ()


def test_a_models_own_grasps_are_prepared_once_and_warp_as_prepared_afresh(rng):
    """``warp_poses`` keeps the preparation in the model object's memo for the grasps tuple
    it was given: the same warps, bit for bit, as a fresh ``prepare_warp``; other grasps (or
    other options) are prepared for themselves, never served another's."""
    model = make_model(rng)
    grasps, other = tuple(sample_grasps(rng)), tuple(sample_grasps(rng))
    latent = rng.standard_normal(model.q) * model.latent_std
    pose = (matrix_to_quaternion(random_rotation(rng)), np.array([0.1, -0.2, 0.3]), 0.9)

    def flat(gs):
        return np.concatenate([np.r_[p.position, p.quaternion, list(p.params.values())]
                               for g in gs for p in g.poses])

    fresh = flat(prepare_warp(model, grasps).warp(latent, *pose))
    first = flat(warp_poses(model, latent, grasps, *pose))
    key = ("grasp_warp", "local", 0.5, "anchor")
    warp = model.memo[key][0]
    again = flat(warp_poses(model, latent, grasps, *pose))
    assert model.memo[key][0] is warp  # prepared once
    np.testing.assert_array_equal(first, fresh)
    np.testing.assert_array_equal(again, fresh)
    np.testing.assert_array_equal(flat(warp_poses(model, latent, other, *pose)),
                                  flat(prepare_warp(model, other).warp(latent, *pose)))
    # a request's own grasps (a new tuple each time) do not evict the model's preparation at
    # once: it stays among the WARP_MEMO most recent (here: it, `other` and two more)
    for _ in range(2):
        warp_poses(model, latent, tuple(sample_grasps(rng)), *pose)
    assert any(w is warp for w in model.memo[key])
    warp_poses(model, latent, grasps, *pose)
    assert model.memo[key][0] is warp
    np.testing.assert_array_equal(
        flat(warp_poses(model, latent, grasps, *pose, orientation="jacobian")),
        flat(prepare_warp(model, grasps, orientation="jacobian").warp(latent, *pose)))

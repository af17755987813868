"""core.data.sampling: ray-cast views against closed forms, voxel filter against brute force,
perturbations against exact angles and distances."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from shapespace.core.data import io
from shapespace.core.data import sampling as S
from shapespace.core.errors import InvalidInputError
from shapespace.core.transforms import rotation_angle

from tests.conftest import shared_path

R = 0.05


@pytest.fixture(scope="module")
def sphere():
    m = trimesh.creation.icosphere(subdivisions=4, radius=R)
    m.apply_translation([0.3, -0.2, 0.1])
    return m


def _cup(r_out=0.04, h=0.09, wall=0.004, bottom=0.006):
    """An open cylindrical cup (closed revolved profile with inner wall and floor)."""
    profile = [[0, 0], [r_out, 0], [r_out, h], [r_out - wall, h], [r_out - wall, bottom],
               [0, bottom]]
    return trimesh.creation.revolve(np.array(profile, float), sections=64)


# ------------------------------------------------------------------ voxel filter


def _voxel_reference(points, v):
    cells: dict[tuple, list] = {}
    for p in points:
        cells.setdefault(tuple(np.floor(p / v).astype(int)), []).append(p)
    return np.array(sorted(tuple(np.mean(c, axis=0)) for c in cells.values()))


def test_voxel_filter_matches_brute_force(rng):
    pts = rng.uniform(-0.1, 0.1, size=(3000, 3)) + [1.0, -2.0, 0.5]
    for v in [0.005, 0.013, 0.05]:
        got = S.voxel_filter(pts, v)
        ref = _voxel_reference(pts, v)
        assert got.shape == ref.shape
        np.testing.assert_allclose(np.array(sorted(map(tuple, got))), ref, atol=1e-12)


def test_voxel_downsample_hits_target(rng):
    pts = rng.normal(size=(20000, 3))
    for n in [50, 500, 3000]:
        out = S.voxel_downsample(pts, n)
        assert abs(len(out) - n) <= 0.02 * n
    np.testing.assert_array_equal(S.voxel_downsample(pts[:10], 100), pts[:10])
    assert len(S.voxel_downsample(np.ones((5, 3)), 2)) == 1
    with pytest.raises(InvalidInputError):
        S.voxel_filter(pts, 0.0)
    with pytest.raises(InvalidInputError):
        S.voxel_downsample(np.zeros((0, 3)), 10)
    with pytest.raises(InvalidInputError):
        S.voxel_filter(np.array([[np.nan, 0, 0]]), 0.1)


# ------------------------------------------------------------------ full views


def test_full_view_of_sphere_lies_on_surface_and_covers_it(sphere):
    pts = S.full_view(sphere, n_points=1500)
    assert abs(len(pts) - 1500) <= 30
    r = np.linalg.norm(pts - sphere.centroid, axis=1)
    # voxel centroids sit slightly inside a curved surface: sagitta << 1 mm here
    assert np.all(np.abs(r - R) < 5e-4)
    # every direction of the sphere is covered (no hole larger than ~2 voxels)
    d = trimesh.creation.icosphere(subdivisions=3).vertices
    u = (pts - sphere.centroid) / r[:, None]
    assert np.min(np.max(d @ u.T, axis=1)) > np.cos(np.radians(12))


def test_full_view_of_box_has_every_face():
    ext = np.array([0.2, 0.1, 0.05])
    box = trimesh.creation.box(extents=ext)
    pts = S.full_view(box, n_points=2000)
    assert abs(len(pts) - 2000) <= 40
    # distance to the box surface (closed form), voxels on edges average two faces
    dist = np.min(np.abs(np.abs(pts) - ext / 2), axis=1)
    assert np.median(dist) < 1e-9 and dist.max() < 0.005
    on_face = np.abs(np.abs(pts) - ext / 2) < 1e-9
    for axis in range(3):
        for sign in (-1, 1):
            assert np.sum(on_face[:, axis] & (np.sign(pts[:, axis]) == sign)) > 20


def test_full_view_sees_inside_of_open_cup():
    cup = _cup()
    pts = S.full_view(cup, n_points=2000)
    rad = np.linalg.norm(pts[:, :2], axis=1)
    inner_wall = (np.abs(rad - 0.036) < 1e-3) & (pts[:, 2] > 0.02) & (pts[:, 2] < 0.08)
    floor = (np.abs(pts[:, 2] - 0.006) < 1e-3) & (rad < 0.03)
    assert inner_wall.sum() > 100 and floor.sum() > 30
    # points lie on the cup's surface (trimesh's exact closest point); voxels that straddle
    # the thin wall (4 mm, about one voxel) average inner and outer wall into the material
    _, dist, _ = cup.nearest.on_surface(pts)
    assert np.median(dist) < 1e-4 and dist.max() < 0.003


def test_full_view_bad_input():
    with pytest.raises(InvalidInputError):
        S.full_view(trimesh.Trimesh(), 100)
    with pytest.raises(InvalidInputError):
        S.full_view(trimesh.creation.box(), 0)


# ------------------------------------------------------------------ partial views


def test_partial_view_of_sphere_sees_only_facing_cap(sphere):
    c = sphere.centroid
    d = np.array([1.0, 2.0, 0.5])
    d /= np.linalg.norm(d)
    D = 0.4
    pts = S.partial_view(sphere, d, distance=D, resolution=(120, 90), fov_deg=30.0)
    assert len(pts) > 1000
    v = pts - c
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), R, atol=2e-4)
    # a camera at distance D sees exactly the cap (p - c).d >= R^2 / D (the tangent cone)
    cos = v @ d / R
    assert cos.min() > R / D - 0.02
    assert cos.max() > 0.999  # the nearest point is seen
    assert cos.min() < R / D + 0.1  # and the view reaches close to the silhouette


def test_partial_view_default_distance_fits_object(sphere):
    pts = S.partial_view(sphere, [0, 0, 1])
    # the whole visible hemisphere is in frame: the silhouette is reached
    cos = (pts - sphere.centroid) @ [0, 0, 1] / R
    assert cos.min() < 0.35 and cos.min() > 0
    with pytest.raises(InvalidInputError):
        S.partial_view(sphere, [0, 0, 0])
    with pytest.raises(InvalidInputError):
        S.partial_view(sphere, [1, 0, 0], fov_deg=0.0)


def test_view_directions():
    for k in [1, 6, 20]:
        d = S.view_directions(k)
        assert d.shape == (k, 3)
        np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
        assert np.all(d[:, 2] > -0.25)  # never from (straight) below
    d6 = S.view_directions(6)
    np.testing.assert_array_equal(d6, S.view_directions(6))
    assert np.sum(d6[:, 2] > 0.4) >= 2 and np.sum(np.abs(d6[:, 2]) < 0.25) >= 2
    cosines = d6 @ d6.T - 2 * np.eye(6)
    assert cosines.max() < np.cos(np.radians(30))  # well spread


# ------------------------------------------------------------------ perturbations


def test_random_axis_rotation_exact_angle(rng):
    axes = []
    for angle in np.pi * np.array([1 / 16, 1 / 8, 3 / 16, 1 / 4, 3 / 8, 0.99]):
        Rm = S.random_axis_rotation(angle, rng)
        np.testing.assert_allclose(Rm @ Rm.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(Rm) == pytest.approx(1.0)
        assert rotation_angle(Rm) == pytest.approx(angle, abs=1e-9)
        w, V = np.linalg.eig(Rm)
        axes.append(np.real(V[:, np.argmin(np.abs(w - 1))]))
    assert np.std(np.abs(np.array(axes)), axis=0).min() > 0.05  # the axis varies


def test_random_translation_exact_length(rng):
    ts = np.array([S.random_translation(0.03, rng) for _ in range(2000)])
    np.testing.assert_allclose(np.linalg.norm(ts, axis=1), 0.03)
    np.testing.assert_allclose(ts.mean(axis=0), 0.0, atol=0.003)  # uniform direction


def test_misalign_rotates_about_centroid(rng):
    pts = rng.normal(size=(100, 3)) + [5, 0, 0]
    Rm = S.random_axis_rotation(np.pi / 4, rng)
    t = np.array([0.01, -0.02, 0.03])
    out = S.misalign(pts, Rm, t)
    c = pts.mean(0)
    np.testing.assert_allclose(out.mean(0), c + t, atol=1e-12)
    np.testing.assert_allclose(out - c - t, (pts - c) @ Rm.T, atol=1e-12)


def test_add_noise_sigma(rng):
    pts = np.zeros((50000, 3))
    noisy = S.add_noise(pts, 0.002, rng)
    assert np.std(noisy) == pytest.approx(0.002, rel=0.02)
    assert abs(np.mean(noisy)) < 5e-5
    np.testing.assert_array_equal(S.add_noise(pts, 0.0, rng), pts)
    with pytest.raises(InvalidInputError):
        S.add_noise(pts, -1.0, rng)


# ------------------------------------------------------------------ a real scan


def test_views_of_real_mug_scan():
    mesh = io.load_mesh(shared_path("data", "ycb", "mug_025.ply"))
    full = S.full_view(mesh, n_points=1000)
    assert abs(len(full) - 1000) <= 20
    _, dist, _ = mesh.nearest.on_surface(full)
    assert np.percentile(dist, 95) < 1e-3
    top = S.partial_view(mesh, [0.3, 0.0, 1.0])
    side = S.partial_view(mesh, [-1.0, 0.0, 0.0])
    assert len(top) > 500 and len(side) > 500
    # the view from above sees the floor inside the mug, the side view does not
    centre_xy = np.linalg.norm(top[:, :2], axis=1) < 0.02
    assert np.sum(centre_xy & (top[:, 2] < 0.03)) > 20
    assert np.sum((np.linalg.norm(side[:, :2], axis=1) < 0.02) & (side[:, 2] < 0.03)) == 0
    # the handle (+x) is hidden from a camera at -x
    assert side[:, 0].max() < 0.05 < full[:, 0].max()


@pytest.mark.parametrize("dim", [2, 3])
def test_farthest_point_sample_is_spread(dim):
    pts = np.random.default_rng(3).normal(size=(300, dim))
    idx = S.farthest_point_indices(pts, 30)
    assert len(set(idx.tolist())) == 30
    # every point is closer to the subset than the subset's own minimum spacing (FPS property)
    sub = pts[idx]
    d_all = np.sqrt(((pts[:, None] - sub[None]) ** 2).sum(2)).min(1).max()
    d_sub = np.sqrt(((sub[:, None] - sub[None]) ** 2).sum(2) + np.eye(30) * 1e9).min()
    assert d_all <= d_sub + 1e-12
    # the default start is the point farthest from the centroid; an explicit one is honoured
    assert idx[0] == np.argmax(((pts - pts.mean(0)) ** 2).sum(1))
    assert S.farthest_point_indices(pts, 5, start=7)[0] == 7
    # prefixes are samples themselves, and k >= M orders every point once
    np.testing.assert_array_equal(S.farthest_point_indices(pts, 10), idx[:10])
    assert sorted(S.farthest_point_indices(pts, 500).tolist()) == list(range(300))


def test_unoccluded_indices_drops_what_lies_behind_the_observed_surface():
    """Seen from +z, a plate observed at z = 0 hides a plate 10 mm behind it; the part of the
    back plate outside the observed silhouette, and the front plate itself, stay."""
    g = np.linspace(-0.05, 0.05, 21)
    xx, yy = np.meshgrid(g, g)
    front = np.column_stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)])
    observed = front + [0.0025, 0.0025, 0.0]  # other samples of the same surface
    behind = front + [0.0, 0.0, -0.010]
    beside = behind + [0.2, 0.0, 0.0]  # behind in depth, but off the observed silhouette
    points = np.vstack([front, behind, beside])
    keep = S.unoccluded_indices(points, observed, eye=np.array([0.0, 0.0, 1.0]), margin=0.004)
    n = len(front)
    kept = np.zeros(len(points), bool)
    kept[keep] = True
    assert kept[:n].all()  # the observed surface itself
    assert not kept[n:2 * n].any()  # 10 mm behind it (> the 4 mm margin)
    assert kept[2 * n:].all()
    # within the margin nothing is hidden
    shallow = front + [0.0, 0.0, -0.003]
    assert len(S.unoccluded_indices(shallow, observed, np.array([0.0, 0.0, 1.0]), 0.004)) == n
    # seen from behind, the roles swap: the front plate is hidden behind the back one
    keep_back = S.unoccluded_indices(front, behind, np.array([0.0, 0.0, -1.0]), 0.004)
    assert len(keep_back) == 0
    with pytest.raises(InvalidInputError):
        S.unoccluded_indices(front, observed, eye=front[0], margin=0.004)


def test_silhouette_violation_closed_form():
    """A sphere (r 5 cm) seen by a ray-cast camera: the cloud is its visible cap. The whole
    sphere does not violate (its back is hidden behind the cap); points beside the
    silhouette or 2 cm in front of the cap do; 5 mm in front lie within the margin."""
    import trimesh
    from shapespace.core.data.sampling import partial_view, silhouette_violation, view_eye

    sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.05)
    d = np.array([0.0, 0.0, -1.0])
    cap, eye = partial_view(sphere, d), view_eye(sphere, d)
    assert eye[2] < -0.1 and len(cap) > 1000
    assert silhouette_violation(sphere.sample(5000, seed=0), cap, eye) < 0.002
    probes = np.array([
        [0.0, 0.0, -0.07],  # 2 cm in front of the surface: seen through
        [0.0, 0.0, -0.055],  # within the 10 mm margin
        [0.08, 0.0, 0.0],  # beside the silhouette: seen through
        [0.0, 0.0, 0.1],  # straight behind the sphere: hidden
    ])
    assert silhouette_violation(probes, cap, eye) == 2 / 4
    assert silhouette_violation(probes, cap, eye, margin=0.03) == 1 / 4

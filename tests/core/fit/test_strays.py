"""core.fit.strays against plain geometry: points scattered around a sampled surface are found
and nothing of the surface is; a sparse but even sampling, a part cut off from the rest and
a cloud with too few strays to matter are left alone."""

from __future__ import annotations

import numpy as np
import pytest
from shapespace.core.fit.strays import drop_strays, stray_mask


def _sphere(n: int, rng: np.random.Generator, radius: float = 0.05) -> np.ndarray:
    v = rng.normal(size=(n, 3))
    return radius * v / np.linalg.norm(v, axis=1, keepdims=True)


def test_scattered_points_are_strays_and_the_surface_is_not():
    rng = np.random.default_rng(0)
    surface = _sphere(2000, rng)
    scattered = rng.uniform(-0.3, 0.3, (60, 3))
    scattered = scattered[np.linalg.norm(scattered, axis=1) > 0.1]  # away from the sphere
    mask = stray_mask(np.vstack([surface, scattered]))
    assert not mask[: len(surface)].any()
    assert mask[len(surface):].all()


def test_an_even_sparse_sampling_and_a_cut_off_part_are_kept():
    rng = np.random.default_rng(1)
    g = np.linspace(0.0, 0.1, 12)
    grid = np.stack(np.meshgrid(g, g, [0.0]), -1).reshape(-1, 3)  # 144 points, 9 mm apart
    assert not stray_mask(grid).any()
    body = _sphere(1000, rng)
    handle = _sphere(30, rng, radius=0.01) + [0.09, 0.0, 0.0]  # 30 points, 2 cm off the body
    assert not stray_mask(np.vstack([body, handle])).any()


@pytest.mark.parametrize("k", [5, 40])
def test_drop_strays_leaves_them_below_its_share(k):
    rng = np.random.default_rng(2)
    surface = _sphere(2000, rng)
    far = rng.uniform(0.2, 0.4, (k, 3)) * rng.choice([-1.0, 1.0], (k, 3))
    cloud = np.vstack([surface, far])
    kept, note = drop_strays(cloud)
    if k < 0.01 * len(cloud):  # 5 of 2005: too few to move a fit, the cloud stays as it was
        assert kept is cloud and note is None
    else:
        assert len(kept) == len(surface) and note.startswith(f"left out {k} stray points")
        np.testing.assert_array_equal(kept, surface)


def test_a_cloud_sparse_throughout_is_not_emptied():
    rng = np.random.default_rng(3)
    cloud = rng.uniform(-1.0, 1.0, (40, 3))  # every point its own group
    kept, note = drop_strays(cloud)
    assert kept is cloud and note is None


def _groups_by_brute_force(points: np.ndarray, radius: float = 3.0,
                           group: float = 0.005) -> np.ndarray:
    """The definition, directly: every pair closer than the link, all connected components."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial.distance import pdist, squareform

    dist = squareform(pdist(points))
    link = radius * np.median(np.sort(dist, axis=1)[:, 4])  # column 0 is the point itself
    i, j = np.nonzero(np.triu(dist < link, 1))
    n = len(points)
    _, label = connected_components(coo_matrix((np.ones(len(i)), (i, j)), shape=(n, n)),
                                    directed=False)
    return (np.bincount(label) < max(3.0, group * n))[label]


@pytest.mark.parametrize("seed", range(6))
def test_stray_mask_matches_the_definition(seed):
    """The fast search (only points with few links are searched) against every pair."""
    rng = np.random.default_rng(seed)
    surface = _sphere(int(rng.integers(300, 1500)), rng) * rng.uniform(0.5, 2.0, 3)
    clumps = [rng.uniform(-0.3, 0.3, 3) + rng.normal(0, 0.002, (int(rng.integers(1, 9)), 3))
              for _ in range(int(rng.integers(0, 12)))]
    cloud = np.vstack([surface, *clumps, rng.uniform(-0.4, 0.4, (int(rng.integers(0, 80)), 3))])
    np.testing.assert_array_equal(stray_mask(cloud), _groups_by_brute_force(cloud))

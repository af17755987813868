"""Views of meshes (ray-cast full shapes and partial depth-camera views), the voxel-grid filter,
and the perturbations of the paper's experiments (noise, rotation, translation).

A *full shape* follows the paper: perspective cameras on the vertices of an icosphere around
the object, each looking at its centre, cast one ray per pixel; the first hits of all cameras
are merged and voxel-grid filtered (one point per voxel, the centroid), with the voxel size
found by bisection so that about ``n_points`` remain. Surfaces that no camera sees (the inside
of a closed box, the underside of a handle's attachment) are absent, surfaces seen through an
opening (the inside of a mug from above) are present.
"""

from __future__ import annotations

import math

import numpy as np
from shapespace.core.errors import InvalidInputError
from shapespace.core.transforms import axis_angle_to_matrix, random_unit_vector

# --------------------------------------------------------------------------------------------
# cameras and ray casting


def _camera_rays(
    eye: np.ndarray, target: np.ndarray, width: int, height: int, tan_half_h: float
) -> np.ndarray:
    """Unit ray directions ``(H*W, 3)`` of a pinhole camera at ``eye`` looking at ``target``.

    ``tan_half_h`` is tan of half the horizontal field of view; pixels are square.
    """
    f = target - eye
    f = f / np.linalg.norm(f)
    up = np.array([0.0, 0.0, 1.0]) if abs(f[2]) < 0.99 else np.array([0.0, 1.0, 0.0])
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    tan_half_v = tan_half_h * height / width
    xs = ((np.arange(width) + 0.5) / width * 2.0 - 1.0) * tan_half_h
    ys = (1.0 - (np.arange(height) + 0.5) / height * 2.0) * tan_half_v
    gx, gy = np.meshgrid(xs, ys)
    d = f + gx.reshape(-1, 1) * r + gy.reshape(-1, 1) * u
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _first_hits(mesh, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """First intersection points ``(K, 3)`` of rays with ``mesh`` (missed rays are dropped)."""
    if len(origins) == 0:
        return np.zeros((0, 3))
    locations, _, _ = mesh.ray.intersects_location(origins, directions, multiple_hits=False)
    return np.asarray(locations, dtype=np.float64).reshape(-1, 3)


def _check_mesh(mesh) -> None:
    if not hasattr(mesh, "ray") or len(getattr(mesh, "faces", [])) == 0:
        raise InvalidInputError("expected a non-empty triangle mesh")


def _bounding_sphere(mesh) -> tuple[np.ndarray, float]:
    """Centre (the bounding-box centre) and radius enclosing every vertex."""
    v = np.asarray(mesh.vertices, dtype=float)
    c = 0.5 * (v.min(0) + v.max(0))
    r = float(np.linalg.norm(v - c, axis=1).max())
    if not np.isfinite(r) or r <= 0:
        raise InvalidInputError("the mesh is degenerate (zero size)")
    return c, r


def icosphere_directions(subdivisions: int = 2) -> np.ndarray:
    """Unit directions ``(V, 3)``: the vertices of an icosphere (12, 42, 162, 642, ...)."""
    import trimesh

    return np.asarray(trimesh.creation.icosphere(subdivisions=subdivisions).vertices, dtype=float)


def raycast_views(
    mesh, directions: np.ndarray, resolution: int = 48, distance_factor: float = 3.0
) -> np.ndarray:
    """First hits ``(K, 3)`` of square perspective cameras, one per unit direction ``(V, 3)``.

    Each camera sits at ``centre + distance_factor * radius * direction`` (bounding sphere) and
    its field of view just covers the bounding sphere, ``resolution`` x ``resolution`` pixels.
    """
    _check_mesh(mesh)
    if distance_factor <= 1.0:
        raise InvalidInputError("distance_factor must be > 1 (cameras outside the object)")
    c, r = _bounding_sphere(mesh)
    d = distance_factor * r
    tan_half = math.tan(math.asin(r / d))
    dirs = np.asarray(directions, dtype=float).reshape(-1, 3)
    dirs = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    origins, rays = [], []
    for v in dirs:
        eye = c + d * v
        ray = _camera_rays(eye, c, resolution, resolution, tan_half)
        rays.append(ray)
        origins.append(np.broadcast_to(eye, ray.shape))
    return _first_hits(mesh, np.concatenate(origins), np.concatenate(rays))


def full_view(
    mesh, n_points: int = 2000, subdivisions: int = 2, resolution: int | None = None
) -> np.ndarray:
    """The paper's full shape ``(≈n_points, 3)``: icosphere ray casting + voxel-grid filter.

    Cameras on the ``subdivisions``-times subdivided icosphere (162 views for 2) each cast
    ``resolution``² rays (default: enough for ~10 raw hits per output point, at least 32²);
    the merged first hits are voxel filtered to about ``n_points`` points (exactly when
    bisection on the voxel size reaches it, otherwise the closest count found).
    """
    if n_points < 1:
        raise InvalidInputError("n_points must be >= 1")
    dirs = icosphere_directions(subdivisions)
    if resolution is None:
        # An object fills roughly a third of its bounding-sphere image.
        resolution = int(np.clip(math.ceil(math.sqrt(30.0 * n_points / len(dirs))), 32, 256))
    hits = raycast_views(mesh, dirs, resolution=resolution)
    if len(hits) == 0:
        raise InvalidInputError("no camera ray hit the mesh")
    return voxel_downsample(hits, n_points)


def partial_view(
    mesh,
    direction: np.ndarray,
    distance: float | None = None,
    resolution: tuple[int, int] = (160, 120),
    fov_deg: float = 45.0,
) -> np.ndarray:
    """What a depth camera sees ``(N, 3)``: first hits of one perspective camera.

    The camera sits at ``centroid + distance * direction`` (mesh centroid, ``direction`` is
    normalised) and looks at the centroid; ``resolution`` is ``(width, height)`` pixels and
    ``fov_deg`` the horizontal field of view. The default distance fits the object's bounding
    sphere into the vertical field of view. Points are in the mesh frame.
    """
    eye = view_eye(mesh, direction, distance, resolution, fov_deg)
    width, height = (int(v) for v in resolution)
    tan_half_h = math.tan(math.radians(fov_deg) / 2.0)
    rays = _camera_rays(eye, np.asarray(mesh.centroid, dtype=float), width, height, tan_half_h)
    return _first_hits(mesh, np.broadcast_to(eye, rays.shape), rays)


def view_eye(
    mesh,
    direction: np.ndarray,
    distance: float | None = None,
    resolution: tuple[int, int] = (160, 120),
    fov_deg: float = 45.0,
) -> np.ndarray:
    """Where :func:`partial_view`'s camera sits ``(3,)`` for the same arguments (mesh frame):
    the viewpoint of that view, for a fit that uses the sensor's position."""
    _check_mesh(mesh)
    direction = np.asarray(direction, dtype=float).reshape(3)
    n = np.linalg.norm(direction)
    if not np.isfinite(n) or n < 1e-12:
        raise InvalidInputError("direction must be a finite non-zero vector")
    width, height = (int(v) for v in resolution)
    if width < 1 or height < 1 or width * height > 4_000_000:
        raise InvalidInputError("resolution must be 1..4e6 pixels")
    if not 1.0 <= fov_deg <= 170.0:
        raise InvalidInputError("fov_deg must be in [1, 170]")
    target = np.asarray(mesh.centroid, dtype=float)
    tan_half_h = math.tan(math.radians(fov_deg) / 2.0)
    if distance is None:
        c, r = _bounding_sphere(mesh)
        r += float(np.linalg.norm(c - target))  # sphere about the centroid
        half_v = math.atan(tan_half_h * height / width)
        distance = 1.05 * r / math.sin(min(half_v, math.atan(tan_half_h)))
    if not np.isfinite(distance) or distance <= 0:
        raise InvalidInputError("distance must be positive")
    return target + distance * direction / n


def view_directions(k: int) -> np.ndarray:
    """``k`` unit directions ``(k, 3)`` spread around the object (deterministic).

    A golden-angle spiral over elevations from slightly below the horizon (z = -0.2, about
    -12°) to well above (z = 0.8, about 53°): side views and views from above, never from
    straight below (where a real object stands on its support).
    """
    if k < 1:
        raise InvalidInputError("k must be >= 1")
    i = np.arange(k) + 0.5
    z = -0.2 + 1.0 * i / k
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    rho = np.sqrt(1.0 - z * z)
    return np.stack([rho * np.cos(phi), rho * np.sin(phi), z], axis=1)


# --------------------------------------------------------------------------------------------
# voxel grid


def _voxel_keys(
    points: np.ndarray, voxel_size: float, bounds: tuple[np.ndarray, np.ndarray] | None = None,
    columns: np.ndarray | None = None,
) -> tuple[np.ndarray, int | None]:
    """One int64 key per point identifying its voxel of the grid ``floor(p / voxel_size)``,
    and the number of cells of the grid the keys index (``None``: the keys of a huge grid,
    distinct but not cell indices).

    ``bounds`` (the points' min and max, ``(3,)`` each) may be passed to save two passes,
    ``columns`` ``(3, N)`` the points' coordinates as contiguous rows (the same values: a
    caller that keys one cloud at many sizes transposes it once).
    """
    cols = np.ascontiguousarray(np.asarray(points).T) if columns is None else columns
    # (min / max along contiguous rows: the same values as along axis 0, many times faster)
    lo, hi = bounds if bounds is not None else (cols.min(axis=1), cols.max(axis=1))
    # floor is monotonic, so the smallest and largest index per axis come from the bounds
    first = np.floor(lo / voxel_size)
    dims = (np.floor(hi / voxel_size) - first).astype(np.int64) + 1
    cells = float(dims[0]) * float(dims[1]) * float(dims[2])
    if cells >= 2.0**62:  # a huge grid (tiny voxels): fall back to unique rows
        idx = (np.floor(points / voxel_size) - first).astype(np.int64)
        return np.unique(idx, axis=0, return_inverse=True)[1].reshape(-1), None
    # in place on contiguous coordinate rows: the same values as floor(p / size) - first
    # elementwise, a few passes fewer
    buf = np.divide(cols, voxel_size)
    np.floor(buf, out=buf)
    np.subtract(buf, first[:, None], out=buf)
    idx = buf.astype(np.int64)
    keys = idx[0] * dims[1]
    keys += idx[1]
    keys *= dims[2]
    keys += idx[2]
    return keys, int(cells)


# below this many cells per point the voxel grid is counted on an occupancy array (one
# pass) instead of by sorting the keys; the counts are the same
_DENSE_CELLS_PER_POINT = 16


def _distinct_keys(keys: np.ndarray, cells: int | None) -> int:
    """How many distinct values ``keys (N,)`` hold (cell indices below ``cells``)."""
    if cells is not None and cells <= _DENSE_CELLS_PER_POINT * max(len(keys), 1024):
        occupied = np.zeros(cells, dtype=bool)
        occupied[keys] = True
        return int(np.count_nonzero(occupied))
    keys = np.sort(keys)
    return int(np.count_nonzero(keys[1:] != keys[:-1])) + 1


def _voxel_ranks(keys: np.ndarray, cells: int | None) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(keys, return_inverse=True, return_counts=True)[1:]``: each key's rank
    among the distinct keys ``(N,)`` and each distinct key's count ``(K,)``."""
    if cells is not None and cells <= _DENSE_CELLS_PER_POINT * max(len(keys), 1024):
        occupied = np.zeros(cells, dtype=bool)
        occupied[keys] = True
        rank = np.cumsum(occupied, dtype=np.int64) - 1
        inv = rank[keys]
        return inv, np.bincount(inv)
    _, inv, counts = np.unique(keys, return_inverse=True, return_counts=True)
    return inv.reshape(-1), counts


def farthest_point_indices(points: np.ndarray, k: int, start: int | None = None) -> np.ndarray:
    """Indices ``(min(k, M),)`` of a farthest-point sample of ``points`` ``(M, D)``, in the
    order chosen (so every prefix is itself a farthest-point sample; ``k >= M`` orders all
    points). Deterministic: starts at index ``start``, by default the point farthest from the
    centroid. Keeps thin parts such as handles, which a random or voxel subset thins out.
    """
    P = np.asarray(points, dtype=float)
    M = len(P)
    k = min(k, M)
    # one contiguous array per coordinate and in-place ufuncs: ~6x faster than row arithmetic
    cols = [np.ascontiguousarray(P[:, j]) for j in range(P.shape[1])]
    tmp, tmp2 = np.empty(M), np.empty(M)

    def sq_dist_to(values: list[float]) -> np.ndarray:
        np.subtract(cols[0], values[0], out=tmp)
        np.multiply(tmp, tmp, out=tmp)
        for col, v in zip(cols[1:], values[1:], strict=True):
            np.subtract(col, v, out=tmp2)
            np.multiply(tmp2, tmp2, out=tmp2)
            np.add(tmp, tmp2, out=tmp)
        return tmp

    if start is None:
        start = int(sq_dist_to(list(P.mean(axis=0))).argmax())
    idx = np.empty(k, dtype=np.intp)
    d_min = np.full(M, np.inf)
    for j in range(k):
        i = start if j == 0 else int(d_min.argmax())
        idx[j] = i
        np.minimum(d_min, sq_dist_to([c[i] for c in cols]), out=d_min)
    return idx


def _check_points(points: np.ndarray) -> np.ndarray:
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise InvalidInputError(f"expected (N, 3) points with N >= 1, got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise InvalidInputError("points must be finite")
    return p


def voxel_filter(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Voxel-grid filter ``(N, 3) -> (K, 3)``: the centroid of the points in each occupied voxel.

    The grid is ``floor(p / voxel_size)`` (anchored at the origin, as PCL's VoxelGrid); output
    rows are ordered by voxel index.
    """
    p = _check_points(points)
    if not np.isfinite(voxel_size) or voxel_size <= 0:
        raise InvalidInputError("voxel_size must be positive")
    return _centroids(p, _voxel_keys(p, voxel_size))


def _centroids(p: np.ndarray, keyed: tuple[np.ndarray, int | None]) -> np.ndarray:
    """The centroid ``(K, 3)`` of the points ``p`` in each voxel of ``keyed``
    (:func:`_voxel_keys`), ordered by voxel index."""
    inv, counts = _voxel_ranks(*keyed)
    sums = np.stack([np.bincount(inv, weights=p[:, k]) for k in range(3)], axis=1)
    return sums / counts[:, None]


def voxel_downsample(
    points: np.ndarray, n_target: int, tolerance: float = 0.005, max_iterations: int = 40
) -> np.ndarray:
    """Voxel filter ``(N, 3) -> (K, 3)`` with the voxel size bisected so that ``K ≈ n_target``.

    Bisection (on the log of the voxel size) stops once ``|K - n_target| <= tolerance *
    n_target``. Returns ``points`` unchanged (a copy) when ``N <= n_target``. The count is not
    strictly monotonic in the voxel size, so the closest count seen is kept.
    """
    p = _check_points(points)
    if n_target < 1:
        raise InvalidInputError("n_target must be >= 1")
    if len(p) <= n_target:
        return p.copy()
    # keyed at every size: transposed once (and min / max along contiguous rows: the same
    # values as along axis 0 of (N, 3), many times faster)
    columns = np.ascontiguousarray(p.T)
    bounds = (columns.min(axis=1), columns.max(axis=1))
    extent = float(np.max(bounds[1] - bounds[0]))
    if extent <= 0:  # all points identical
        return p[:1].copy()

    def count(log_size: float) -> tuple[int, tuple[np.ndarray, int | None]]:
        # distinct keys on an occupancy array or by a sort: the same count as np.unique
        keyed = _voxel_keys(p, math.exp(log_size), bounds, columns)
        return _distinct_keys(*keyed), keyed

    hi = math.log(extent * 2.0)  # one voxel
    # A set spanning ``extent`` occupies at least ~extent/size voxels (more for surfaces), so
    # extent / (4 n) usually gives too many voxels already; else fall back to tiny voxels.
    lo = math.log(extent / (4.0 * n_target))
    if count(lo)[0] < n_target:
        lo = math.log(extent * 1e-7)
    one_voxel = math.exp(hi)
    best_keys, best_err = None, n_target - 1  # None: one voxel
    for _ in range(max_iterations):
        mid = 0.5 * (lo + hi)
        c, keyed = count(mid)
        err = abs(c - n_target)
        if err < best_err:
            best_keys, best_err = keyed, err
        if err <= tolerance * n_target:
            break
        if c > n_target:
            lo = mid
        else:
            hi = mid
    if best_keys is None:
        return voxel_filter(p, one_voxel)
    return _centroids(p, best_keys)  # the closest count's grid, keyed once already


# --------------------------------------------------------------------------------------------
# perturbations


def add_noise(points: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """``points`` ``(N, 3)`` plus i.i.d. Gaussian noise of standard deviation ``sigma`` (metres)."""
    p = np.asarray(points, dtype=float)
    if not np.isfinite(sigma) or sigma < 0:
        raise InvalidInputError("sigma must be >= 0")
    return p + rng.normal(0.0, sigma, size=p.shape) if sigma > 0 else p.copy()


def random_translation(distance: float, rng: np.random.Generator) -> np.ndarray:
    """A translation ``(3,)`` of length ``distance`` in a uniformly random direction."""
    return float(distance) * random_unit_vector(rng)


def random_axis_rotation(angle: float, rng: np.random.Generator) -> np.ndarray:
    """A rotation ``(3, 3)`` by exactly ``angle`` radians about a uniformly random unit axis."""
    return axis_angle_to_matrix(random_unit_vector(rng), float(angle))


def misalign(points: np.ndarray, rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """Rotate ``points`` ``(N, 3)`` by ``rotation`` ``(3, 3)`` about their centroid, then translate.

    ``x' = R (x - c) + c + t`` with ``c`` the centroid, so the rotation does not move the cloud
    and the centroid shifts by exactly ``translation``.
    """
    p = np.asarray(points, dtype=float)
    c = p.mean(axis=0)
    return (p - c) @ np.asarray(rotation, dtype=float).T + c + np.asarray(translation, float)


def unoccluded_indices(
    points: np.ndarray, observed: np.ndarray, eye: np.ndarray, margin: float, k: int = 4
) -> np.ndarray:
    """Indices of the ``points`` ``(M, 3)`` not hidden behind the ``observed`` surface
    ``(N, 3)`` as seen from ``eye`` ``(3,)``.

    A point is hidden when its line of sight from ``eye`` passes through the observation
    (within 3 × the observation's median angular spacing of an observed point) and it lies
    more than ``margin`` further from ``eye`` than the median range of the ``k`` observed points
    nearest to that line of sight. Points off the observed silhouette are kept. The depth
    image is the observation itself, so no mesh is needed: what it removes is the back of
    a shape whose front was seen (a mug's inner wall behind its outer wall, the far side at
    the silhouette).
    """
    from scipy.spatial import cKDTree

    rel_p = np.asarray(points, dtype=float) - np.asarray(eye, dtype=float)
    rel_o = np.asarray(observed, dtype=float) - np.asarray(eye, dtype=float)
    range_p = np.linalg.norm(rel_p, axis=1)
    range_o = np.linalg.norm(rel_o, axis=1)
    if len(rel_o) < 2 or range_p.min() < 1e-12 or range_o.min() < 1e-12:
        raise InvalidInputError("the eye must lie off the points, with >= 2 observed points")
    tree = cKDTree(rel_o / range_o[:, None])  # observed lines of sight (unit vectors)
    spacing = float(np.median(tree.query(tree.data, k=2)[0][:, 1]))
    k = min(k, len(rel_o))
    dist, idx = tree.query(rel_p / range_p[:, None], k=k)
    dist, idx = dist.reshape(len(rel_p), k), idx.reshape(len(rel_p), k)
    covered = dist[:, 0] < 3.0 * spacing
    hidden = covered & (range_p > np.median(range_o[idx], axis=1) + margin)
    return np.flatnonzero(~hidden)


# a cloud's silhouette: lines of sight within 3 x its angular spacing (as the occlusion step)
SILHOUETTE_SPREAD = 3.0
# metres in front of the cloud: a cloud's points are where it saw the surface, no sensor
# model in between (a mug's handle put on the seen side stands 10-25 mm in front of its body)
SILHOUETTE_MARGIN = 0.01


def silhouette_violation(completed: np.ndarray, observed: np.ndarray, viewpoint: object,
                         margin: float = SILHOUETTE_MARGIN,
                         spread: float = SILHOUETTE_SPREAD) -> float:
    """Fraction of ``completed (M, 3)`` that a sensor at ``viewpoint (3,)`` would have seen
    although the cloud ``observed (N, 3)`` (same frame, metres) does not show it: off the
    cloud's silhouette (no observed line of sight within ``spread`` × the cloud's median
    angular spacing of its own) or more than ``margin`` nearer than every observed point
    near its line of sight. The cloud's analogue of a depth frame's
    :func:`shapespace.core.perception.free_space.free_space_violation`, for a cloud that is all the
    sensor saw of the object (segmented, not hidden behind something else): what lies off
    its silhouette would have been seen in front of the background. The line-of-sight test
    is :func:`unoccluded_indices`' (its complement: what the cloud should have hidden).
    """
    p = np.asarray(completed, dtype=float).reshape(-1, 3)
    eye = np.asarray(viewpoint, dtype=float).reshape(3)
    rel_o = np.asarray(observed, dtype=float).reshape(-1, 3) - eye
    range_o = np.linalg.norm(rel_o, axis=1)
    rel_p = p - eye
    range_p = np.linalg.norm(rel_p, axis=1)
    if len(rel_o) < 2 or range_o.min() < 1e-12 or len(p) == 0:
        return 0.0
    from scipy.spatial import cKDTree

    tree = cKDTree(rel_o / range_o[:, None])  # observed lines of sight (unit vectors)
    radius = spread * float(np.median(tree.query(tree.data, k=2)[0][:, 1]))
    k = min(8, len(rel_o))
    dist, idx = tree.query(rel_p / np.maximum(range_p, 1e-12)[:, None], k=k,
                           distance_upper_bound=radius)
    dist, idx = dist.reshape(len(p), k), idx.reshape(len(p), k)
    found = np.isfinite(dist)
    nearest = np.where(found, range_o[np.minimum(idx, len(rel_o) - 1)], np.inf).min(axis=1)
    off_silhouette = ~found[:, 0]
    in_front = found[:, 0] & (range_p < nearest - margin)
    return float((off_silhouette | in_front).sum() / len(p))

"""Finding the object in a depth frame: support-plane removal and clustering.

With a mask (or an instance segmenter's label image and the id wanted), the object is the
largest depth-connected part of the masked pixels and the parts within 3 cm of it (a mask
that bleeds onto the far background, or flying pixels along its edge, do not survive); the
support plane is still fitted on the pixels around the mask, for the up direction and the
frame's noise. Without one, the dominant plane (the table) is found by RANSAC and refitted
by least squares, the pixels standing above it are grouped into depth-connected clusters on
the image grid (two neighbouring pixels join when their 3-D distance is small for their
depth), and the cluster nearest the image centre (or holding a given seed pixel) is the
object; with a bounding box, the object lies inside it: the largest cluster in the box that
stands on the table. Depth-connected parts whose footprints on the table touch are one
cluster (a handle seen apart from its body); with a box, a touching neighbour so joined is
split off again at its depth steps (:func:`split_by_depth`: the parts that run out through
the box's edge go), or by colour when the colour image is given (:func:`split_by_colour`).
A segment that still continues through the box's edge is noted (``Segmentation.clipped``).
The object's lowest few millimetres lie within the table's noise band; they are taken back
when they sit on the object's own footprint. The plane's normal, pointing to the camera's
side, is the up direction when no camera pose is known.

Why this module is long: the mask, box and plane paths share the point grid, the
components and the footprints; apart, they would hand those around.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from shapespace.core.errors import InvalidInputError
from shapespace.core.perception.camera import Intrinsics, label_pixels

MIN_OBJECT_PIXELS = 50


@dataclass(frozen=True)
class SegmentParams:
    """Segmentation settings (metres, pixels)."""

    plane_threshold: float = 0.008  # RANSAC inlier band
    plane_iterations: int = 100  # misses a plane of half the pixels with p ≈ 1e-6
    plane_sample: int = 5_000  # points the RANSAC scores hypotheses on
    min_height: float = 0.0025  # above the refitted plane (and 3 × its RMS): object
    max_height: float = 0.6  # objects taller than this are not tabletop objects
    footprint_radius: float = 0.002  # raster of the object's footprint on the plane
    footprint_cell: float = 0.005  # parts whose footprints on the plane touch at this
    # resolution are one object (a mug seen from above: its rim and its inner bottom)
    min_part_pixels: int = 10  # depth-connected parts smaller than this are flying pixels
    join_factor: float = 4.0  # neighbours join within factor × pixel footprint + join_floor
    join_floor: float = 0.004
    min_pixels: int = MIN_OBJECT_PIXELS
    seed: int = 0


@dataclass(frozen=True)
class Plane:
    """``normal · p + offset = 0``; ``normal (3,)`` unit, towards the camera (origin);
    ``inlier_rms`` its inliers' residual RMS (the frame's noise, at ``inlier_depth``)."""

    normal: np.ndarray
    offset: float
    inlier_rms: float
    inlier_depth: float = 0.0  # median depth (z, metres) of the inliers: where rms was seen

    def height(self, points: np.ndarray) -> np.ndarray:
        """Signed distance ``(N,)`` of points ``(N, 3)`` above the plane (camera side > 0)."""
        return np.asarray(points) @ self.normal + self.offset


@dataclass(frozen=True)
class Segmentation:
    """The object's pixels ``mask (H, W)`` bool and camera-frame ``points (N, 3)``; the
    support ``plane`` when one was fitted; ``notes`` in plain words."""

    mask: np.ndarray
    points: np.ndarray
    plane: Plane | None
    notes: tuple[str, ...]
    clipped: tuple[str, ...] = ()  # the box edges the object runs into ("left", ...)


def _point_grid(depth: np.ndarray, valid: np.ndarray, intrinsics: Intrinsics,
                window: tuple[slice, slice] = (slice(None), slice(None))) -> np.ndarray:
    """Camera-frame points of the pixels ``(H, W, 3)`` (as ``camera.back_project``, on the
    grid: zeros where not ``valid``), computed on the ``window`` of rows and columns only:
    elsewhere the array is left unset (its memory never touched), and only the window may
    be read. The window's points are a view of the full grid, as before, so every product
    on them runs as on the full grid's."""
    h, w = depth.shape
    grid = np.empty((h, w, 3))
    rows, cols = window
    z = np.where(valid[window], depth[window], 0.0)
    # the same expression, and so the same bits, as camera.back_project: (u - cx) z / fx
    grid[rows, cols, 0] = (np.arange(w)[cols] - intrinsics.cx)[None, :] * z / intrinsics.fx
    grid[rows, cols, 1] = (np.arange(h)[rows] - intrinsics.cy)[:, None] * z / intrinsics.fy
    grid[rows, cols, 2] = z
    return grid


def _points_at(depth: np.ndarray, intrinsics: Intrinsics, flat: np.ndarray) -> np.ndarray:
    """The camera-frame points ``(K, 3)`` of the valid pixels at the flat indices ``flat
    (K,)`` of ``depth (H, W)``: the bits :func:`_point_grid` gives them."""
    v, u = np.divmod(flat, depth.shape[1])
    z = depth.reshape(-1)[flat]
    return np.stack([(u - intrinsics.cx) * z / intrinsics.fx,
                     (v - intrinsics.cy) * z / intrinsics.fy, z], axis=1)


def fit_plane(points: np.ndarray, threshold: float = 0.008, iterations: int = 200,
              rng: np.random.Generator | None = None, sample: int = 20_000) -> Plane:
    """The dominant plane of ``points (N, 3)``: RANSAC, then least squares on its inliers."""
    p = np.asarray(points, dtype=float)
    if len(p) < 3:
        raise InvalidInputError("a plane needs at least 3 points")
    rng = np.random.default_rng(0) if rng is None else rng
    score_set = p if len(p) <= sample else p[rng.integers(0, len(p), sample)]
    tri = score_set[rng.integers(0, len(score_set), size=(iterations, 3))]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-12
    if not ok.any():
        raise InvalidInputError("the points are collinear: no plane")
    n = n[ok] / norm[ok, None]
    d = -np.einsum("ij,ij->i", n, tri[ok, 0])
    dist = score_set @ n.T  # (sample, iterations); in place: the same values, fewer passes
    dist += d
    np.abs(dist, out=dist)
    # counted along axis 0 by count_nonzero: a bool sum over axis 0 is ~7x slower
    counts = np.count_nonzero(dist < threshold, axis=0)
    best = int(np.argmax(counts))
    # the refit on the scored sample: as good a plane, at a fraction of the cost
    q = score_set[np.abs(score_set @ n[best] + d[best]) < threshold]
    centre = q.mean(axis=0)
    normal = np.linalg.svd(q - centre, full_matrices=False)[2][2]
    offset = -float(normal @ centre)
    if offset < 0:  # orient towards the camera at the origin: height(0) = offset > 0
        normal, offset = -normal, -offset
    resid = q @ normal + offset
    return Plane(normal, offset, float(np.sqrt(np.mean(resid**2))), float(np.median(q[:, 2])))


def _components(points_grid: np.ndarray, keep: np.ndarray, intrinsics: Intrinsics,
                params: SegmentParams) -> np.ndarray:
    """Labels ``(H, W)`` of depth-connected clusters of the ``keep`` pixels (−1 elsewhere)."""
    from scipy import ndimage

    labels = np.full(keep.shape, -1)
    # speckle first (cheap: grid connectivity alone), so the crop below stays small
    blobs, _ = ndimage.label(keep, structure=np.ones((3, 3)))
    sizes = np.bincount(blobs.ravel())
    sizes[0] = 0
    keep = keep & (sizes[blobs] >= params.min_part_pixels)
    if not keep.any():
        return labels
    rows_any, cols_any = np.nonzero(keep.any(axis=1))[0], np.nonzero(keep.any(axis=0))[0]
    crop = (slice(rows_any[0], rows_any[-1] + 1), slice(cols_any[0], cols_any[-1] + 1))
    labels[crop] = _crop_components(points_grid[crop], keep[crop], intrinsics, params)
    return labels


def _crop_components(points_grid: np.ndarray, keep: np.ndarray, intrinsics: Intrinsics,
                     params: SegmentParams) -> np.ndarray:
    h, w = keep.shape
    idx = np.full(keep.shape, -1)
    idx[keep] = np.arange(int(keep.sum()))
    z = points_grid[..., 2]
    xyz = [points_grid[..., k] for k in range(3)]
    rows, cols = [], []
    for dv, du in ((0, 1), (1, 0), (1, 1), (1, -1)):
        a = (slice(0, h - dv), slice(max(0, -du), w - max(0, du)))
        b = (slice(dv, h), slice(max(0, du), w - max(0, -du) if du < 0 else w))
        both = keep[a] & keep[b]
        # |p_a - p_b| coordinate plane by coordinate plane: the bits of np.linalg.norm over
        # the last axis ((dx² + dy²) + dz², then the root), without its slow length-3 reduce
        dist = np.zeros(both.shape)
        for c in xyz:
            d = c[a] - c[b]
            d *= d
            dist += d
        np.sqrt(dist, out=dist)
        pixel = z[a] / intrinsics.fx * np.hypot(dv, du)  # the pixels' spacing on the surface
        near = both & (dist < params.join_factor * pixel + params.join_floor)
        rows.append(idx[a][near])
        cols.append(idx[b][near])
    n = int(keep.sum())
    r, c = np.concatenate(rows), np.concatenate(cols)
    graph = coo_matrix((np.ones(len(r)), (r, c)), shape=(n, n))
    _, lab = connected_components(graph, directed=False)
    labels = np.full(keep.shape, -1)
    labels[keep] = lab
    return labels


def _pick(labels: np.ndarray, params: SegmentParams, seed_pixel: tuple[int, int] | None,
          image: tuple[int, int] | None = None, origin: np.ndarray | None = None
          ) -> np.ndarray:
    """The chosen cluster's mask: the one holding (or nearest to) ``seed_pixel``, else the
    one nearest the image centre; clusters under ``min_pixels`` never count. ``labels`` may
    be a window of an ``image (H, W)`` starting at pixel ``origin (u, v)`` (the seed pixel
    then in the window's coordinates)."""
    h, w = labels.shape if image is None else image
    origin = np.zeros(2) if origin is None else origin
    flat = labels.ravel()
    sizes = np.bincount(flat[flat >= 0]) if (flat >= 0).any() else np.zeros(0, int)
    big = np.nonzero(sizes >= params.min_pixels)[0]
    if len(big) == 0:
        raise InvalidInputError(
            f"no object found: no cluster of at least {params.min_pixels} pixels stands "
            "above the support plane"
        )
    v, u = np.nonzero(labels >= 0)
    lab = labels[v, u]
    target = np.array([(w - 1) / 2.0, (h - 1) / 2.0]) - origin if seed_pixel is None else \
        np.asarray(seed_pixel, dtype=float)
    dist = np.hypot(u - target[0], v - target[1])
    best, best_d = -1, np.inf
    for k in big:  # the nearest pixel of each cluster to the target
        d = float(dist[lab == k].min())
        if d < best_d:
            best, best_d = int(k), d
    return labels == best


def segment(depth: np.ndarray, intrinsics: Intrinsics, mask: np.ndarray | None = None,
            bbox: tuple[int, int, int, int] | None = None,
            seed_pixel: tuple[int, int] | None = None,
            params: SegmentParams = SegmentParams(),
            mask_label: int | None = None, rgb: np.ndarray | None = None) -> Segmentation:
    """The object in a depth frame ``depth (H, W)`` metres; see the module docstring.

    ``mask (H, W)`` bool (non-zero = object) or an instance segmenter's label image (integer
    ids, 0 = background: the object is ``mask_label``, else the id under ``seed_pixel``,
    else the id filling most of ``bbox``, else the only id), ``bbox`` ``(u0, v0, u1, v1)``
    pixels (inclusive-exclusive: the object lies inside it) and ``seed_pixel`` ``(u, v)``
    narrow the search. ``rgb (H, W, 3)`` uint8, the colour image registered to the depth:
    with a box, a cluster that runs through the box's edge is split by colour when one
    colour part of it stays inside the box (:func:`split_by_colour`: a touching neighbour
    of another colour).
    """
    depth = np.asarray(depth, dtype=float)
    if depth.ndim != 2:
        raise InvalidInputError(f"depth must be (H, W), got {depth.shape}")
    h, w = depth.shape
    if rgb is not None:
        rgb = np.asarray(rgb)
        if rgb.shape != (h, w, 3):
            raise InvalidInputError(f"rgb must be ({h}, {w}, 3) like the depth image, got "
                                    f"{rgb.shape}")
    intrinsics = intrinsics.with_size(w, h)
    valid = np.isfinite(depth) & (depth > 0)
    if int(valid.sum()) < params.min_pixels:
        raise InvalidInputError(f"only {int(valid.sum())} valid depth pixels")
    notes: list[str] = []
    region = np.ones((h, w), bool)
    if bbox is not None:
        u0, v0, u1, v1 = (int(x) for x in bbox)
        if not (0 <= u0 < u1 <= w and 0 <= v0 < v1 <= h):
            raise InvalidInputError(f"bbox {bbox} is not inside the {w}x{h} image")
        region[:] = False
        region[v0:v1, u0:u1] = True
    if seed_pixel is not None:
        su, sv = (int(x) for x in seed_pixel)
        if not (0 <= su < w and 0 <= sv < h):
            raise InvalidInputError(f"seed pixel {seed_pixel} is outside the {w}x{h} image")
    plane: Plane | None = None
    rng = np.random.default_rng(params.seed)
    if mask is not None:
        mask = _label_mask(mask, (h, w), mask_label, bbox, seed_pixel)
        keep = valid & mask & region
        if not keep.any():
            raise InvalidInputError("the mask covers too few valid depth pixels")
        # the points of the masked pixels' rows and columns (all of them with a box too: its
        # border check reads heights of the whole grid), the plane's sample on its own
        rows_any, cols_any = np.nonzero(keep.any(axis=1))[0], np.nonzero(keep.any(axis=0))[0]
        win = (slice(None), slice(None)) if bbox is not None else (
            slice(rows_any[0], rows_any[-1] + 1), slice(cols_any[0], cols_any[-1] + 1))
        grid = _point_grid(depth, valid, intrinsics, win)
        g, keep_w = grid[win], keep[win]  # the masked pixels are all inside: the same order
        labels = _components(g, keep_w, intrinsics, params)
        sizes = np.bincount(labels[labels >= 0])
        if len(sizes) == 0 or sizes.max() < params.min_pixels:
            raise InvalidInputError("the mask covers too few valid depth pixels")
        picked = _mask_parts(g, labels, sizes, params)
        chosen = np.zeros((h, w), bool)
        chosen[win] = picked
        dropped = int(keep_w.sum() - picked.sum())
        if dropped:
            notes.append(f"left out {dropped} masked pixels not connected to the object")
        # the table around the object still says which way is up and how noisy the frame is
        plane = _support_under(g, depth, intrinsics, valid & ~mask, picked, params, rng,
                               keep_w)
        if plane is not None:
            notes.append(f"support plane from the pixels outside the mask "
                         f"({plane.inlier_rms * 1000:.1f} mm RMS)")
    else:
        plane = _plane_of(depth, intrinsics, valid, params, rng)
        lift = max(params.min_height, 3.0 * plane.inlier_rms)
        # with a box, all that follows reads the box and 4 pixels around it (the edge check
        # looks 3 outside): work on that window only, the same pixels in the same order
        win = (slice(None), slice(None)) if bbox is None else (
            slice(max(0, v0 - 4), min(h, v1 + 4)), slice(max(0, u0 - 4), min(w, u1 + 4)))
        grid = _point_grid(depth, valid, intrinsics, win)
        g, ok, inside = grid[win], valid[win], region[win]
        height = np.zeros((h, w))
        height[win] = np.where(ok, g @ plane.normal + plane.offset, 0.0)
        hw = height[win]
        above = ok & inside & (hw > lift) & (hw < params.max_height)
        parts = _components(g, above, intrinsics, params)
        labels = _footprint_groups(g, parts, plane, params)
        origin = np.array([win[1].start or 0, win[0].start or 0])
        if bbox is not None and seed_pixel is None:
            picked = _pick_in_box(labels, hw, params)
        else:
            picked = _pick(labels, params, None if seed_pixel is None else
                           tuple(np.asarray(seed_pixel) - origin), (h, w), origin)
        chosen = np.zeros((h, w), bool)
        chosen[win] = picked
        if rgb is None and bbox is not None:
            whole = np.full((h, w), -1)
            whole[win] = parts
            split = split_by_depth(chosen, whole, bbox, grid, height, lift)
            if split is not None:
                notes.append(f"split the cluster at its depth steps: kept {int(split.sum())} of "
                             f"{int(chosen.sum())} pixels, the parts that stay inside the box "
                             "(a touching neighbour's footprint had joined them)")
                chosen = split
        if rgb is not None and bbox is not None:
            split = split_by_colour(chosen, rgb, bbox, grid, height, lift)
            if split is not None:
                notes.append(f"split the cluster by colour: kept {int(split.sum())} of "
                             f"{int(chosen.sum())} pixels, the part that stays inside the box")
                chosen = split
        chosen[win] = _take_back_base(g, ok & inside & ~chosen[win], chosen[win], hw, lift,
                                      plane, params)
        where = "at the seed pixel" if seed_pixel is not None else \
            "filling the box" if bbox is not None else "nearest the image centre"
        notes.append(f"removed the support plane (RANSAC, {plane.inlier_rms * 1000:.1f} mm "
                     f"RMS) and kept the cluster {where}")
    clipped: tuple[str, ...] = ()
    if bbox is not None:  # the heights above the plane, once (the box path has them)
        if mask is not None:
            height, lift = (None, 0.0) if plane is None else (
                np.where(valid, grid @ plane.normal + plane.offset, 0.0),
                max(params.min_height, 3.0 * plane.inlier_rms))
        clipped = _runs_into_border(chosen, bbox, grid, height, lift)
    if clipped:
        notes.append("the object runs into the box's " + " and ".join(clipped) +
                     " edge: it may reach beyond the box, or the box holds part of another")
    points = grid[win][chosen[win]]  # the object lies in the window: the same rows, in order
    if len(points) < params.min_pixels:
        raise InvalidInputError(f"the object has only {len(points)} valid depth pixels")
    return Segmentation(chosen, points, plane, tuple(notes), tuple(clipped))


def _plane_coords(points: np.ndarray, plane: Plane) -> np.ndarray:
    """2-D coordinates ``(N, 2)`` of points ``(N, 3)`` projected onto the plane."""
    n = plane.normal
    a = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    return np.stack([points @ a, points @ b], axis=1)


def _lowest(a: np.ndarray) -> np.ndarray:
    """``a.min(axis=0)`` of ``a (N, D)``, column by column: the same values, and numpy's
    reduction over the long axis of an ``(N, 2)`` array is many times slower."""
    return np.array([a[:, j].min() for j in range(a.shape[1])], dtype=a.dtype)


def _highest(a: np.ndarray) -> np.ndarray:
    """``a.max(axis=0)`` of ``a (N, D)``, column by column (see :func:`_lowest`)."""
    return np.array([a[:, j].max() for j in range(a.shape[1])], dtype=a.dtype)


def _footprint_groups(grid: np.ndarray, parts: np.ndarray, plane: Plane,
                      params: SegmentParams) -> np.ndarray:
    """Labels ``(H, W)``: depth-connected ``parts`` grouped by touching footprints (−1 none).

    Parts under ``min_part_pixels`` (flying pixels, speckle) are dropped.
    """
    from scipy import ndimage

    keep = parts >= 0
    sizes = np.bincount(parts[keep]) if keep.any() else np.zeros(0, int)
    keep &= sizes[np.where(keep, parts, 0)] >= params.min_part_pixels if len(sizes) else keep
    labels = np.full(parts.shape, -1)
    if not keep.any():
        return labels
    xy = _plane_coords(grid[keep], plane)
    cells = np.floor((xy - _lowest(xy)) / params.footprint_cell).astype(int)
    shape = tuple(_highest(cells) + 1)
    if shape[0] * shape[1] > 16_000_000:
        raise InvalidInputError("the points above the support plane spread over > 20 m")
    occupied = np.zeros(shape, bool)
    occupied[cells[:, 0], cells[:, 1]] = True
    groups, _ = ndimage.label(ndimage.binary_dilation(occupied), structure=np.ones((3, 3)))
    labels[keep] = groups[cells[:, 0], cells[:, 1]] - 1
    return labels


def _fill_holes(mask: np.ndarray) -> np.ndarray:
    """``scipy.ndimage.binary_fill_holes(mask)`` of ``mask (A, B)`` bool, by one labelling:
    the background parts (4-connected, as there) that touch no edge of the array are holes.
    The same pixels, without the iterated dilation."""
    from scipy import ndimage

    lab, n = ndimage.label(~mask)
    if n == 0:
        return mask.copy()
    outside = np.zeros(n + 1, bool)
    outside[0] = True  # the mask itself
    for edge in (lab[0], lab[-1], lab[:, 0], lab[:, -1]):
        outside[edge] = True
    return ~outside[lab] | mask


def _footprint(points2d: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """The filled, rim-eroded raster ``(A, B)`` bool of 2-D points and its origin ``(2,)``."""
    from scipy import ndimage

    lo = _lowest(points2d) - 3 * cell
    cells = np.floor((points2d - lo) / cell).astype(int)
    raster = np.zeros(tuple(_highest(cells) + 4), bool)
    raster[cells[:, 0], cells[:, 1]] = True
    # close the gaps between samples, fill what the outline encloses, keep off its rim:
    # there a wall's lowest millimetres and the table beside it project alike
    raster = _fill_holes(ndimage.binary_closing(raster, iterations=2))
    return ndimage.binary_erosion(raster, iterations=2), lo


def _inside(raster: np.ndarray, lo: np.ndarray, points2d: np.ndarray, cell: float
            ) -> np.ndarray:
    cells = np.floor((points2d - lo) / cell).astype(int)
    ok = np.all((cells >= 0) & (cells < raster.shape), axis=1)
    ok[ok] = raster[cells[ok, 0], cells[ok, 1]]
    return ok


def _take_back_base(grid: np.ndarray, candidates: np.ndarray, chosen: np.ndarray,
                    height: np.ndarray, lift: float, plane: Plane,
                    params: SegmentParams) -> np.ndarray:
    """Add the near-plane pixels that are the object's lowest millimetres.

    Two cases: pixels on the footprint of the object's lowest 2 cm (the base of a mug seen
    from the side: a flared rim would overhang the table, so not the whole object's
    footprint), and pixels the object's image encloses that lie on its whole footprint (the
    inner bottom of a mug seen from above).
    """

    v, u = np.nonzero(chosen)
    box = np.zeros_like(chosen)
    box[max(0, v.min() - 3):v.max() + 4, max(0, u.min() - 3):u.max() + 4] = True
    near = candidates & box & (height <= lift) & (height > -lift)
    if not near.any():
        return chosen
    cell = params.footprint_radius
    near_xy = _plane_coords(grid[near], plane)
    take = np.zeros(len(near_xy), bool)
    low = chosen & (height < lift + 0.02)
    if low.sum() >= params.min_part_pixels:
        raster, lo = _footprint(_plane_coords(grid[low], plane), cell)
        take |= _inside(raster, lo, near_xy, cell)
    crop = (slice(max(0, v.min() - 3), v.max() + 4), slice(max(0, u.min() - 3), u.max() + 4))
    filled = np.zeros_like(chosen)
    filled[crop] = _fill_holes(chosen[crop])
    enclosed = filled[near]
    if enclosed.any():
        raster, lo = _footprint(_plane_coords(grid[chosen], plane), cell)
        take |= enclosed & _inside(raster, lo, near_xy, cell)
    out = chosen.copy()
    vv, uu = np.nonzero(near)
    out[vv[take], uu[take]] = True
    return out


def _label_mask(mask: np.ndarray, shape: tuple[int, int], mask_label: int | None,
                bbox, seed_pixel) -> np.ndarray:
    """The object's pixels ``(H, W)`` bool of a bool mask or a label image (see ``segment``
    and :func:`~shapespace.core.perception.camera.label_pixels`), of the depth's ``shape``."""
    arr = np.asarray(mask)
    if arr.shape != shape:
        raise InvalidInputError(f"mask is {arr.shape[1] if arr.ndim > 1 else '?'}x"
                                f"{arr.shape[0]}, depth {shape[1]}x{shape[0]}")
    return label_pixels(arr, mask_label, bbox=bbox, seed_pixel=seed_pixel)


def _plane_of(depth: np.ndarray, intrinsics: Intrinsics, pixels: np.ndarray,
              params: SegmentParams, rng: np.random.Generator) -> Plane:
    """The dominant plane of the points of the valid ``pixels (H, W)`` of ``depth``
    (RANSAC on a sample, refitted)."""
    flat = np.flatnonzero(pixels)
    # the plane is scored on a sample anyway: draw it here and back-project only the sample
    sample = flat if len(flat) <= 4 * params.plane_sample else \
        flat[rng.integers(0, len(flat), 4 * params.plane_sample)]
    return fit_plane(_points_at(depth, intrinsics, sample), params.plane_threshold,
                     params.plane_iterations, rng, params.plane_sample)


def _support_under(grid: np.ndarray, depth: np.ndarray, intrinsics: Intrinsics,
                   around: np.ndarray, chosen: np.ndarray, params: SegmentParams,
                   rng: np.random.Generator, masked: np.ndarray | None = None
                   ) -> Plane | None:
    """The support plane from the pixels ``around`` a masked object, if the object stands on
    it (the lowest of the ``masked`` pixels, default ``chosen``, within 10 cm of it, the
    ``chosen`` part above it); else ``None``. The whole mask's lowest pixels count: the part
    kept may be the top of an object whose base a depth step cut off (a drill's body above
    its battery), and the mask says the base is the object's too. ``around`` is of the whole
    frame ``depth (H, W)``; ``chosen`` and ``masked`` index ``grid`` (a window of it)."""
    if int(around.sum()) < 20 * params.min_pixels:
        return None
    try:
        plane = _plane_of(depth, intrinsics, around, params, rng)
    except InvalidInputError:
        return None
    height = grid[chosen] @ plane.normal + plane.offset
    low = height if masked is None else grid[masked] @ plane.normal + plane.offset
    # its lowest part may be hidden behind a neighbour: only a plane far below (a floor) or
    # one the object does not stand in front of (a wall behind it) is not its support
    if np.percentile(low, 2) > 0.10 or np.median(height) < 0.0:
        return None
    return plane


def _mask_parts(grid: np.ndarray, labels: np.ndarray, sizes: np.ndarray,
                params: SegmentParams) -> np.ndarray:
    """The masked object ``(H, W)`` bool: the largest depth-connected part of the mask and
    every part of at least ``min_part_pixels`` within 3 cm of it, or of a part kept (a
    drill's battery cut off by a highlight's hole), not the mask's bleeding onto the far
    background or flying pixels along its edge."""
    from scipy.spatial import cKDTree

    main = int(np.argmax(sizes))
    chosen = labels == main
    others = [int(k) for k in np.nonzero(sizes >= params.min_part_pixels)[0] if k != main]
    trees = [cKDTree(grid[chosen][:: max(1, int(chosen.sum()) // 3000)])]
    grew = True
    while others and grew:
        grew = False
        for k in list(others):
            pts = grid[labels == k]
            pts = pts[:: max(1, len(pts) // 500)]
            if any(np.isfinite(t.query(pts, distance_upper_bound=0.03)[0]).any() for t in trees):
                chosen |= labels == k
                trees.append(cKDTree(pts))
                others.remove(k)
                grew = True
    return chosen


def _pick_in_box(labels: np.ndarray, height: np.ndarray, params: SegmentParams) -> np.ndarray:
    """The object a box was drawn around: of the clusters inside it, the largest that stands
    on the support (its lowest pixels within 3 cm of the plane); a cluster floating above the
    table (a shelf, an arm) only when nothing stands."""
    flat = labels.ravel()
    sizes = np.bincount(flat[flat >= 0]) if (flat >= 0).any() else np.zeros(0, int)
    big = np.nonzero(sizes >= params.min_pixels)[0]
    if len(big) == 0:
        raise InvalidInputError(
            f"no object found in the box: no cluster of at least {params.min_pixels} pixels "
            "stands above the support plane there")
    low = np.array([np.percentile(height[labels == k], 2) for k in big])
    standing = big[low < 0.03]
    pool = standing if len(standing) else big
    return labels == int(pool[np.argmax(sizes[pool])])


def _runs_into_border(chosen: np.ndarray, bbox, grid: np.ndarray,
                      height: np.ndarray | None, lift: float) -> tuple[str, ...]:
    """The edges of ``bbox`` the object ``chosen (H, W)`` continues through: of its pixels on
    the edge (at least 5), more than a third have, 3 pixels outside the box, a pixel that is
    depth-continuous with them (within 2 cm) and stands clearly above the support
    (``height (H, W)`` > ``lift`` + 1 cm; any, without a plane). A tight box around a whole
    object touches it too (or cuts a pixel of its base), but outside it the table follows,
    or the background."""
    u0, v0, u1, v1 = (int(x) for x in bbox)
    h, w = chosen.shape
    z = grid[..., 2]
    sides = []
    for name, (iv, iu), (ov, ou) in (
            ("left", (slice(v0, v1), u0), (slice(v0, v1), u0 - 3)),
            ("right", (slice(v0, v1), u1 - 1), (slice(v0, v1), u1 + 2)),
            ("top", (v0, slice(u0, u1)), (v0 - 3, slice(u0, u1))),
            ("bottom", (v1 - 1, slice(u0, u1)), (v1 + 2, slice(u0, u1)))):
        o = ou if isinstance(ou, int) else ov
        if not 0 <= o < (w if isinstance(ou, int) else h):
            continue  # the box's edge is the image's: nothing to see beyond
        on = chosen[iv, iu]
        if on.sum() < 5:
            continue
        beyond = (z[ov, ou] > 0) & (np.abs(z[ov, ou] - z[iv, iu]) < 0.02)
        if height is not None:
            beyond &= height[ov, ou] > lift + 0.01
        if (on & beyond).sum() > on.sum() / 3:
            sides.append(name)
    return tuple(sides)


def split_by_depth(chosen: np.ndarray, parts: np.ndarray, bbox, grid: np.ndarray,
                   height: np.ndarray | None, lift: float) -> np.ndarray | None:
    """The depth parts of a box's cluster ``chosen (H, W)`` that are the object, or ``None``.

    A touching neighbour seen behind or beside the object is depth-separate from it (a
    depth step along their image border) but its footprint on the table touches the
    object's, so :func:`_footprint_groups` joins the two, and the cluster runs through the
    box's edge (see ``_runs_into_border``). ``parts (H, W)``: the depth-connected parts
    (−1 none). The parts that run into an edge the cluster ran into are dropped when the
    largest part does not, and what is left stays off every edge: that is the object. A
    handle or a battery pack that is a depth part of its own is kept, as the box holds it
    whole; an object one depth part (a neighbour depth-continuous with it) is not split."""
    if bbox is None or not chosen.any():
        return None
    clipped = set(_runs_into_border(chosen, bbox, grid, height, lift))
    if not clipped:
        return None
    ids, sizes = np.unique(parts[chosen & (parts >= 0)], return_counts=True)
    if len(ids) < 2:
        return None
    runs = [bool(set(_runs_into_border(chosen & (parts == k), bbox, grid, height, lift))
                 & clipped) for k in ids]
    if runs[int(np.argmax(sizes))] or not any(runs):
        return None
    out = chosen & np.isin(parts, ids[~np.asarray(runs)])
    if _runs_into_border(out, bbox, grid, height, lift):
        return None
    return out


COLOUR_SEPARATION = 4.0  # Fisher ratio of two colour clusters that are two objects
COLOUR_MIN_SHARE = 0.02  # of the cluster's pixels, each colour part (a neighbour's corner)


def split_by_colour(chosen: np.ndarray, rgb: np.ndarray, bbox, grid: np.ndarray,
                    height: np.ndarray | None, lift: float) -> np.ndarray | None:
    """The part of a box's cluster ``chosen (H, W)`` that is the object, split by colour
    ``rgb (H, W, 3)``, or ``None`` (no split).

    A cluster that runs through the box's edge (see ``_runs_into_border``) may be the object
    and a touching neighbour, depth-continuous where they touch. Its pixels' colours
    (opponent colour axes, brightness at half weight: shading does not split an object) are
    split in two by 2-means; the split is kept only when the two colours are clearly apart
    (Fisher ratio > ``COLOUR_SEPARATION``), each holds at least ``COLOUR_MIN_SHARE`` of the
    pixels, and the largest connected part of one colour stays off the edges the cluster ran
    into while the other does not: that part (its holes filled) is the object. A two-tone
    object the box holds whole never runs into the box's edge, so it is never split."""
    from scipy import ndimage

    if bbox is None or not chosen.any():
        return None
    clipped = set(_runs_into_border(chosen, bbox, grid, height, lift))
    if not clipped:
        return None
    c = np.asarray(rgb, dtype=float)[chosen] / 255.0  # (N, 3)
    feat = np.stack([(c[:, 0] - c[:, 1]) / np.sqrt(2.0),
                     (c[:, 0] + c[:, 1] - 2.0 * c[:, 2]) / np.sqrt(6.0),
                     0.5 * c.sum(axis=1) / np.sqrt(3.0)], axis=1)
    centre = feat.mean(axis=0)
    axis = np.linalg.svd(feat - centre, full_matrices=False)[2][0]
    side = (feat - centre) @ axis > 0
    for _ in range(10):  # 2-means from the principal axis' split
        if side.all() or not side.any():
            return None
        m1, m0 = feat[side].mean(axis=0), feat[~side].mean(axis=0)
        new = ((feat - m1) ** 2).sum(axis=1) < ((feat - m0) ** 2).sum(axis=1)
        if np.array_equal(new, side):
            break
        side = new
    share = float(side.mean())
    if not COLOUR_MIN_SHARE <= share <= 1.0 - COLOUR_MIN_SHARE or \
            min(int(side.sum()), int((~side).sum())) < 20:
        return None
    d = m1 - m0
    d /= max(float(np.linalg.norm(d)), 1e-12)
    p1, p0 = feat[side] @ d, feat[~side] @ d
    fisher = (p1.mean() - p0.mean()) ** 2 / max(p1.var() + p0.var(), 1e-12)
    if fisher < COLOUR_SEPARATION:
        return None
    parts = []
    for which in (True, False):
        part = np.zeros_like(chosen)
        vv, uu = np.nonzero(chosen)
        part[vv[side == which], uu[side == which]] = True
        part = ndimage.binary_opening(part, structure=np.ones((3, 3)))  # colour speckle
        lab, n = ndimage.label(part, structure=np.ones((3, 3)))
        if n == 0:
            return None
        largest = lab == int(np.argmax(np.bincount(lab.ravel())[1:]) + 1)
        runs = set(_runs_into_border(largest, bbox, grid, height, lift)) & clipped
        parts.append((largest, runs))
    inside = [p for p, runs in parts if not runs]
    if len(inside) != 1:
        return None
    return _fill_holes(inside[0]) & chosen

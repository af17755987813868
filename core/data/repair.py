"""Real-world meshes made into one closed solid: ``repair_mesh(mesh) -> RepairedMesh``.

Meshes from scans and model collections (ShapeNet, Objaverse, YCB) are often open (holes,
a missing bottom), double-walled (an outer and an inner sheet), in several overlapping parts,
with duplicate faces, or in millimetres. Physics, collision and a model's canonical surface
need one closed solid in metres. :func:`repair_mesh` makes it, in three steps, and says in
``notes`` what it did:

1. **Units**: a bounding-box diagonal over :data:`MM_THRESHOLD` (2 m) that is between
   :data:`MIN_SIZE` and :data:`MAX_SIZE` once divided by 1000 is read as millimetres and
   scaled by 0.001 (noted). Anything else outside ``[MIN_SIZE, MAX_SIZE]`` is refused.
2. **Clean-up**: coincident vertices merged, duplicate and zero-area faces dropped (noted
   with counts).
3. **Solid**: if every component (after dropping flat slivers of < 4 faces, as scans carry)
   is closed, the components are oriented outwards and unioned with ``manifold3d``
   (``method="union"``, exact: the surface does not move). Otherwise the mesh is **voxel
   remeshed** (``method="voxel"``): the surface is sampled densely, the grid nodes within
   ``pitch`` of it form a shell, what the shell encloses is filled (``scipy.ndimage``), and
   the boundary of the result is extracted by ``manifold3d``'s marching tetrahedra. The
   solid's surface then lies about one ``pitch`` outside the input's outer surface (an open
   single sheet becomes a wall ``2 pitch`` thick; holes narrower than ``2 pitch`` close, a
   mug's cavity and handle hole stay open). ``pitch`` defaults to 1/150 of the
   bounding-box diagonal (0.9 mm for a 13 cm mug).

The result has at most ``max_faces`` triangles (``manifold3d`` simplification within a
tolerance, manifold in, manifold out). Deterministic: the same input gives the same solid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from shapespace.core.data.io import mesh_components, triangle_mesh_arrays
from shapespace.core.errors import InvalidInputError

MIN_SIZE = 0.005  # metres, bounding-box diagonal
MAX_SIZE = 1.5
MM_THRESHOLD = 2.0  # a diagonal above this (metres) that fits once / 1000 is millimetres
MAX_INPUT_FACES = 2_000_000
VOXEL_DIVISIONS = 150  # default pitch = diagonal / this
MAX_GRID_NODES = 8_000_000


@dataclass(frozen=True, eq=False)
class RepairedMesh:
    """What :func:`repair_mesh` made: ``mesh`` one closed, outward-oriented manifold solid
    (``trimesh.Trimesh``, metres), ``notes`` what was changed (plain sentences), ``method``
    ``"none"`` (already one clean solid), ``"union"`` (closed parts unioned) or ``"voxel"``
    (remeshed), ``unit_scale`` the factor applied to the input coordinates (0.001 for a mesh
    read as millimetres, else 1)."""

    mesh: object  # trimesh.Trimesh
    notes: tuple[str, ...]
    method: str
    unit_scale: float


def _manifold(vertices: np.ndarray, faces: np.ndarray):
    import manifold3d

    return manifold3d.Manifold(
        manifold3d.Mesh(np.asarray(vertices, np.float32), np.asarray(faces, np.uint32))
    )


def _trimesh(man):
    import trimesh

    out = man.to_mesh()
    return trimesh.Trimesh(
        np.asarray(out.vert_properties[:, :3], float), np.asarray(out.tri_verts, np.int64),
        process=False,
    )


def simplify_solid(mesh, max_faces: int, tolerance: float = 2e-4):
    """``mesh`` (a closed solid) simplified by ``manifold3d`` to at most ``max_faces``
    triangles, the tolerance (metres) doubling from ``tolerance`` until it fits (each step
    simplifies the previous one's result: the error bound is the sum, under twice the last
    tolerance)."""
    if len(mesh.faces) <= max_faces:
        return mesh
    tol = float(tolerance)
    simple = _manifold(mesh.vertices, mesh.faces).simplify(tol)
    for _ in range(16):
        if simple.num_tri() <= max_faces:
            break
        tol *= 2.0
        simple = simple.simplify(tol)
    return _trimesh(simple)


def _units(V: np.ndarray, where: str) -> tuple[float, list[str]]:
    diag = float(np.linalg.norm(V.max(0) - V.min(0)))
    if MIN_SIZE <= diag <= MAX_SIZE:
        return 1.0, []
    if diag > MM_THRESHOLD and MIN_SIZE <= diag / 1000.0 <= MAX_SIZE:
        return 0.001, [f"read as millimetres (bounding-box diagonal {diag:.4g}): "
                       "scaled by 0.001 to metres"]
    raise InvalidInputError(
        f"{where}: size {diag:.4g} (bounding-box diagonal) is neither metres in "
        f"[{MIN_SIZE}, {MAX_SIZE}] nor millimetres"
    )


def _union(parts: list):
    """The closed ``parts`` as one solid: outward parts unioned, inward-facing parts that lie
    inside an outward one subtracted (cavities of a hollow body), other inward-facing parts
    turned outwards first; ``None`` if a part is not a manifold."""
    import manifold3d

    outward = [p for p in parts if p.volume > 0]
    inward = [p for p in parts if p.volume <= 0]
    cavities = []
    for part in inward:
        probe = np.asarray(part.vertices[:1], dtype=float)
        if any(bool(o.contains(probe)[0]) for o in outward):
            cavities.append(part.copy())
            cavities[-1].invert()
        else:
            part.invert()
            outward.append(part)
    try:
        solids = [_manifold(p.vertices, p.faces) for p in outward]
        holes = [_manifold(p.vertices, p.faces) for p in cavities]
    except Exception:  # manifold3d's own error type: not a manifold after all
        return None
    if any(m.status() != manifold3d.Error.NoError for m in solids + holes):
        return None
    union = manifold3d.Manifold.batch_boolean(solids, manifold3d.OpType.Add)
    if holes:
        union = union - manifold3d.Manifold.batch_boolean(holes, manifold3d.OpType.Add)
    if union.is_empty() or not union.volume() > 0:
        return None
    return _trimesh(union)


def voxel_solid(surface_points: np.ndarray, pitch: float):
    """A closed solid around dense ``surface_points (N, 3)`` (metres; spacing well below
    ``pitch``): the grid nodes within ``pitch`` of them, what they enclose filled, the boundary
    by marching tetrahedra. Its surface lies about ``pitch`` outside the points' outer
    surface (module docstring)."""
    import manifold3d
    from scipy import ndimage
    from scipy.spatial import cKDTree

    P = np.asarray(surface_points, dtype=float)
    h = float(pitch)
    lo = P.min(0) - 3 * h
    hi = P.max(0) + 3 * h
    shape = np.ceil((hi - lo) / h).astype(int) + 1
    if int(np.prod(shape)) > MAX_GRID_NODES:
        raise InvalidInputError(f"voxel remesh: a grid of {shape.tolist()} nodes is too fine")
    axes = [lo[i] + h * np.arange(shape[i]) for i in range(3)]
    nodes = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    # bounded query: far nodes (equidistant to a whole sheet, inside a sphere) cost O(1)
    d, _ = cKDTree(P).query(nodes, workers=1, distance_upper_bound=2 * h)
    d = np.minimum(d, 2 * h).reshape(shape)
    shell = d < h
    solid = ndimage.binary_fill_holes(shell)
    # positive inside (manifold3d's convention): h - d in the shell and outside it, and a
    # strictly positive value in the filled interior (no surface between shell and interior)
    sdf = np.where(solid & ~shell, h, h - d).astype(float)
    flat = sdf.ravel().tolist()
    nx, ny, nz = (int(v) for v in shape)
    sy, sx = nz, ny * nz
    x0, y0, z0 = (float(v) for v in lo)
    inv = 1.0 / h

    def field(x: float, y: float, z: float) -> float:  # trilinear lookup, pure Python: fast
        fx, fy, fz = (x - x0) * inv, (y - y0) * inv, (z - z0) * inv
        i, j, k = int(fx), int(fy), int(fz)
        if i < 0 or j < 0 or k < 0 or i >= nx - 1 or j >= ny - 1 or k >= nz - 1:
            return -h
        ax, ay, az = fx - i, fy - j, fz - k
        b = i * sx + j * sy + k
        c00 = flat[b] * (1 - az) + flat[b + 1] * az
        c01 = flat[b + sy] * (1 - az) + flat[b + sy + 1] * az
        c10 = flat[b + sx] * (1 - az) + flat[b + sx + 1] * az
        c11 = flat[b + sx + sy] * (1 - az) + flat[b + sx + sy + 1] * az
        return (c00 * (1 - ay) + c01 * ay) * (1 - ax) + (c10 * (1 - ay) + c11 * ay) * ax

    bounds = [*(lo + h).tolist(), *(hi - h).tolist()]
    # triangles of about 1.5 h: the field's own resolution is h, finer triangles only cost
    man = manifold3d.Manifold.level_set(field, bounds, 1.5 * h)
    parts = man.decompose()
    if not parts:
        raise InvalidInputError("voxel remesh: the mesh encloses nothing at this resolution")
    biggest = max(parts, key=lambda p: p.volume())  # crumbs of scan noise dropped
    return _trimesh(biggest)


def _closed(mesh):
    """``mesh`` with coincident vertices merged (as every consumer's ``process=True`` does),
    or ``None`` if that leaves it open (a simplification pinched two sheets together)."""
    import trimesh

    for candidate in (mesh, _unpinched(mesh)):
        merged = trimesh.Trimesh(candidate.vertices, candidate.faces, process=True)
        if merged.is_watertight and merged.is_winding_consistent and merged.volume > 0:
            return merged
    return None


def _unpinched(mesh):
    """``mesh`` with each vertex that coincides with another (a pinch ``manifold3d`` keeps
    apart by topology, which merging would glue) moved 1 µm into its own one-ring."""
    import trimesh

    V = np.array(mesh.vertices, dtype=float)
    _, first, inverse = np.unique(np.round(V / 1e-7), axis=0, return_index=True,
                                  return_inverse=True)
    dup = np.flatnonzero(first[inverse.ravel()] != np.arange(len(V)))
    if len(dup):
        neighbours = mesh.vertex_neighbors
        for i in dup:
            step = V[list(neighbours[i])].mean(axis=0) - V[i]
            norm = float(np.linalg.norm(step))
            if norm > 0:
                V[i] += 1e-6 * step / norm
    return trimesh.Trimesh(V, mesh.faces, process=False)


def repair_mesh(
    mesh,
    *,
    pitch: float | None = None,
    max_faces: int = 20_000,
    where: str = "mesh",
) -> RepairedMesh:
    """``mesh`` (a ``trimesh.Trimesh``) as one closed solid in metres, with notes (module
    docstring). ``pitch`` (metres) of a voxel remesh: default diagonal / 150.
    ``InvalidInputError`` for what cannot be a solid (empty, non-finite, absurd size)."""
    import trimesh

    V, F = triangle_mesh_arrays(mesh, where, MAX_INPUT_FACES)
    unit, notes = _units(V, where)
    m = trimesh.Trimesh(V * unit, F, process=True)  # merges coincident vertices
    n0 = len(m.faces)
    m.update_faces(m.unique_faces())
    dup = n0 - len(m.faces)
    n1 = len(m.faces)
    m.update_faces(m.nondegenerate_faces())
    degenerate = n1 - len(m.faces)
    m.remove_unreferenced_vertices()
    if dup:
        notes.append(f"{dup} duplicate faces removed")
    if degenerate:
        notes.append(f"{degenerate} zero-area faces removed")
    if len(m.faces) < 4:
        raise InvalidInputError(f"{where}: the mesh encloses no volume (too few faces)")

    components = mesh_components(m, ordered=True)
    parts = [p for p in components if len(p.faces) >= 4]
    slivers = len(components) - len(parts)
    closed = [p for p in parts if p.is_watertight and p.is_winding_consistent
              and abs(p.volume) > 1e-12]
    solid, method, h = None, "voxel", 0.0
    if len(closed) == len(parts):
        solid = _union(closed)
        method = "union"
    if solid is not None:
        if len(closed) > 1:
            notes.append(f"{len(closed)} closed parts unioned into one solid")
        if slivers:
            notes.append(f"{slivers} flat slivers dropped")
        if len(closed) == 1 and not dup and not degenerate and not slivers:
            method = "none"
    else:
        diag = float(np.linalg.norm(m.bounds[1] - m.bounds[0]))
        h = float(pitch) if pitch is not None else diag / VOXEL_DIVISIONS
        if not (math.isfinite(h) and h > 0):
            raise InvalidInputError("pitch must be a positive number of metres")
        open_parts = len(parts) - len(closed)
        count = max(20_000, int(12 * m.area / (h * h)))  # spacing ~h/3: no gaps in the shell
        pts, _ = trimesh.sample.sample_surface(m, count, seed=0)
        solid = voxel_solid(np.asarray(pts, dtype=float), h)
        method = "voxel"
        notes.append(
            f"not a closed solid ({open_parts} of {len(parts)} parts open or not manifold): "
            f"voxel remeshed at {1000 * h:.2g} mm (surface about that much outside the input)"
        )
    n_before = len(solid.faces)
    # a voxel solid is only good to about its pitch: simplify from a third of it
    tol0 = h / 3 if method == "voxel" else 2e-4
    simple = None
    for limit in (max_faces, 4 * max_faces, None):  # a simplification that pinches is undone
        candidate = solid if limit is None else simplify_solid(solid, limit, tol0)
        merged = _closed(candidate)
        if merged is not None:
            simple = merged
            break
    if simple is None:
        raise InvalidInputError(f"{where}: could not be made a closed solid")
    if len(simple.faces) < n_before:
        notes.append(f"simplified from {n_before} to {len(simple.faces)} faces")
    solid = simple
    return RepairedMesh(solid, tuple(notes), method, unit)

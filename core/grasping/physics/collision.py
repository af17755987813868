"""Collision geometry of an object: validated mesh -> convex hulls (CoACD), cached on disk.

MuJoCo collides convex shapes only, so an object enters the simulation as a set of convex
hulls. :func:`collision_hulls` makes them with CoACD (collision-aware approximate convex
decomposition), which keeps a mug's handle open and its cavity empty (V-HACD fills the YCB
mug's handle hole at a comparable cost). CoACD at its default settings spends ~220 s on the
16k-face YCB mug, almost all of it on its own voxel remeshing (41k triangles whatever the
input). So the mesh is first made one clean manifold here (components unioned with
``manifold3d``, degenerate slivers dropped) and simplified by ``manifold3d`` within a
tolerance (manifold in, manifold out) to at most ``max_faces`` triangles; CoACD then runs with
its preprocessing off and a lighter tree search.

Accepted meshes (:func:`prepare_mesh`): a ``trimesh.Trimesh`` in metres with finite vertices,
at most :data:`MAX_FACES` faces, a bounding-box diagonal between :data:`MIN_SIZE` and
:data:`MAX_SIZE`, whose components (after dropping zero-volume slivers of < 4 faces, as scans
carry) are each closed (watertight) with a positive volume. Anything else is an
:class:`~shapespace.core.errors.InvalidInputError` with the reason.

The hulls are cached as ``.npz`` (``allow_pickle=False``) under ``cache_dir`` keyed by the
SHA-256 of the mesh's vertices and faces and the decomposition settings.
"""

from __future__ import annotations

import hashlib
import io
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import trimesh
from shapespace.core.data.io import mesh_components, triangle_mesh_arrays
from shapespace.core.errors import InvalidInputError

MAX_FACES = 500_000
MIN_SIZE = 0.005  # metres, bounding-box diagonal
MAX_SIZE = 1.5
CACHE_VERSION = 1  # bump when the pipeline changes what a key means


@dataclass(frozen=True)
class DecompositionParams:
    """Settings of the convex decomposition (all part of the cache key).

    Measured on this machine (2 shared cores, under load): the YCB mug (16k faces) in 11-18 s,
    a procedural mug in ~6 s, a drill in ~2 s, keeping the mug's handle hole and cavity open.
    """

    max_faces: int = 1500  # simplify to at most this many triangles first
    simplify_tolerance: float = 5e-4  # metres; doubled until max_faces is met
    threshold: float = 0.07  # CoACD concavity threshold (smaller: more, tighter hulls)
    resolution: int = 1000  # CoACD surface samples for its concavity metric
    mcts_iterations: int = 40
    mcts_nodes: int = 10
    mcts_max_depth: int = 2
    max_hulls: int = 64  # CoACD merges down to this many (-1: no limit)
    max_hull_vertices: int = 64
    seed: int = 0


def default_cache_dir() -> Path:
    """``platformdirs.user_cache_dir("shapespace")/hulls`` (``~/.cache/shapespace/hulls``
    without platformdirs)."""
    try:
        import platformdirs

        base = Path(platformdirs.user_cache_dir("shapespace"))
    except ImportError:  # pragma: no cover - optional
        base = Path.home() / ".cache" / "shapespace"
    return base / "hulls"


def prepare_mesh(mesh: trimesh.Trimesh, where: str = "mesh") -> trimesh.Trimesh:
    """``mesh`` validated and made one manifold solid (overlapping parts unioned).

    Raises :class:`InvalidInputError` for anything :mod:`this module <.collision>` does not
    accept (see the module docstring).
    """
    import manifold3d

    V, F = triangle_mesh_arrays(mesh, where, MAX_FACES)
    diag = float(np.linalg.norm(V.max(0) - V.min(0)))
    if not MIN_SIZE <= diag <= MAX_SIZE:
        raise InvalidInputError(
            f"{where}: size {diag:.4g} m (bounding-box diagonal) outside "
            f"[{MIN_SIZE}, {MAX_SIZE}] m; meshes are in metres"
        )
    solids = None
    m = trimesh.Trimesh(V, F, process=True)
    for part in mesh_components(m):
        if len(part.faces) < 4 or abs(part.volume) < 1e-12:
            continue  # zero-volume slivers (double-sided flaps of scans)
        if not part.is_watertight:
            raise InvalidInputError(
                f"{where}: not watertight (a component of {len(part.faces)} faces has open "
                "edges); close the holes first"
            )
        if part.volume < 0:
            part.invert()
        try:
            solid = manifold3d.Manifold(
                manifold3d.Mesh(
                    np.asarray(part.vertices, np.float32), np.asarray(part.faces, np.uint32)
                )
            )
        except Exception as exc:  # manifold3d raises its own error type
            raise InvalidInputError(f"{where}: not a manifold solid ({exc})") from None
        solids = solid if solids is None else solids + solid
    if solids is None:
        raise InvalidInputError(f"{where}: the mesh encloses no volume")
    out = solids.to_mesh()
    result = trimesh.Trimesh(np.asarray(out.vert_properties[:, :3], float), out.tri_verts)
    if result.volume <= 0:
        raise InvalidInputError(f"{where}: the mesh encloses no volume")
    return result


def _simplified(solid: trimesh.Trimesh, params: DecompositionParams) -> trimesh.Trimesh:
    """``solid`` simplified by ``manifold3d`` to at most ``params.max_faces`` triangles."""
    import manifold3d

    if len(solid.faces) <= params.max_faces:
        return solid
    man = manifold3d.Manifold(
        manifold3d.Mesh(np.asarray(solid.vertices, np.float32), np.asarray(solid.faces, np.uint32))
    )
    tol = float(params.simplify_tolerance)
    simple = man.simplify(tol)
    for _ in range(12):  # tolerance doubles: at most 2^12 x the first
        if simple.num_tri() <= params.max_faces:
            break
        tol *= 2.0
        simple = man.simplify(tol)
    out = simple.to_mesh()
    return trimesh.Trimesh(np.asarray(out.vert_properties[:, :3], float), out.tri_verts)


def mesh_key(mesh: trimesh.Trimesh, params: DecompositionParams = DecompositionParams()) -> str:
    """SHA-256 hex of the mesh's vertices ``(N, 3)`` float64, faces ``(F, 3)`` int64 and the
    decomposition settings: the cache key."""
    h = hashlib.sha256()
    h.update(f"hulls-v{CACHE_VERSION};{sorted(asdict(params).items())}".encode())
    h.update(np.ascontiguousarray(mesh.vertices, dtype="<f8").tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype="<i8").tobytes())
    return h.hexdigest()


def decompose(
    mesh: trimesh.Trimesh, params: DecompositionParams = DecompositionParams()
) -> list[trimesh.Trimesh]:
    """Convex hulls covering ``mesh`` (validated by :func:`prepare_mesh`), no cache."""
    import coacd

    solid = _simplified(prepare_mesh(mesh), params)
    coacd.set_log_level("error")
    parts = coacd.run_coacd(
        coacd.Mesh(np.asarray(solid.vertices, float), np.asarray(solid.faces, np.int64)),
        threshold=params.threshold,
        max_convex_hull=params.max_hulls,
        preprocess_mode="off",  # the input is already one clean manifold
        resolution=params.resolution,
        mcts_nodes=params.mcts_nodes,
        mcts_iterations=params.mcts_iterations,
        mcts_max_depth=params.mcts_max_depth,
        max_ch_vertex=params.max_hull_vertices,
        seed=params.seed,
    )
    hulls = []
    for v, _ in parts:
        if len(v) < 4:
            continue
        hull = trimesh.convex.convex_hull(np.asarray(v, float))
        if hull.volume > 1e-12:  # flat pieces carry no collision volume
            hulls.append(hull)
    if not hulls:
        raise InvalidInputError("mesh: the convex decomposition produced no solid hull")
    return hulls


def _to_npz(hulls: list[trimesh.Trimesh]) -> bytes:
    buf = io.BytesIO()
    np.savez(
        buf,
        vertices=np.concatenate([h.vertices for h in hulls]).astype(float),
        vertex_counts=np.array([len(h.vertices) for h in hulls], dtype=np.int64),
        faces=np.concatenate([h.faces for h in hulls]).astype(np.int64),
        face_counts=np.array([len(h.faces) for h in hulls], dtype=np.int64),
    )
    return buf.getvalue()


def _from_npz(path: Path) -> list[trimesh.Trimesh] | None:
    try:
        with np.load(path, allow_pickle=False) as z:
            V, vc, F, fc = z["vertices"], z["vertex_counts"], z["faces"], z["face_counts"]
    except (OSError, ValueError, KeyError):
        return None  # unreadable entry: recompute and overwrite
    if vc.sum() != len(V) or fc.sum() != len(F) or len(vc) != len(fc) or len(vc) == 0:
        return None
    vs, fs = np.split(V, np.cumsum(vc)[:-1]), np.split(F, np.cumsum(fc)[:-1])
    return [trimesh.Trimesh(v, f, process=False) for v, f in zip(vs, fs, strict=True)]


def collision_hulls(
    mesh: trimesh.Trimesh,
    cache_dir: str | os.PathLike | None = None,
    params: DecompositionParams = DecompositionParams(),
) -> list[trimesh.Trimesh]:
    """Convex hulls of ``mesh`` (its frame, metres), from the cache when there.

    ``cache_dir`` defaults to :func:`default_cache_dir`; a cache entry is
    ``hulls-<key>.npz`` with ``key`` = :func:`mesh_key`, written atomically.
    """
    from shapespace.core.data.io import atomic_write_bytes

    if not isinstance(mesh, trimesh.Trimesh):
        raise InvalidInputError(f"mesh: expected a triangle mesh, got {type(mesh).__name__}")
    folder = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    path = folder / f"hulls-{mesh_key(mesh, params)[:40]}.npz"
    if path.is_file():
        cached = _from_npz(path)
        if cached is not None:
            return cached
    hulls = decompose(mesh, params)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(path, _to_npz(hulls))
    except OSError:
        pass  # a read-only cache only costs time
    return hulls

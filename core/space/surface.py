"""The model's canonical surface and the completed mesh: a closed mesh through the field.

A model keeps, beside its M canonical points, a closed and simplified **canonical surface**
(:class:`CanonicalSurface`: vertices in the model's normalised frame, triangles): the
canonical instance's own mesh at training, made one closed solid (``core.data.repair``) and
simplified to at most :data:`MAX_VERTICES` vertices (:func:`build_surface`). A model trained
from clouds, or saved before the surface existed (format version 1), has none: it is
*points-only*, and asking it for a mesh is an :class:`~core.errors.InvalidInputError` that
says so (retrain it from meshes to get one).

The **completed mesh** is that surface carried through the same deformation field as the
points and the grasps (``core/grasping/warp.py``), then the fit's pose and scale:
``v' = s R (v + d(v)) + t`` with ``d(v) = scale · g(v) W(x)``. As in the grasp warp,
everything that does not depend on the latent is done once per model
(:func:`prepare_surface`, cached on the model object): the kernel rows of the V vertices
fold into ``q + 1`` displacement maps ``(q + 1, V, 3)`` and Jacobian maps
``(q + 1, V, 3, 3)``, so warping costs O(V q), whatever M (about 0.2 ms for 5,000 vertices
and q = 8; ``benchmarks/bench_surface.py``).

**Folds**: a field can fold the surface over itself. Two checks per warp, both O(V + F):
faces whose normal turned by more than 90° against the canonical face (*inverted faces*),
and vertices where the field's Jacobian determinant is ≤ 0 (the field turns space inside out
there: the surface through it self-intersects locally). Either is reported in
:attr:`CompletedMesh.notes` and makes :attr:`CompletedMesh.folded` true. Intersections of
distant parts of the surface (walls pushed through each other without a local fold) are not
searched for. Closed in, closed out: the warp moves vertices only, so the topology (closed,
one solid) is the canonical surface's.
"""

from __future__ import annotations

import io
import threading
import weakref
from dataclasses import dataclass

import numpy as np
from shapespace.core.errors import InvalidInputError
from shapespace.core.space.model import ShapeModel, check_latent, field_kernel
from shapespace.core.transforms import check_similarity

MAX_VERTICES = 5000
MESH_FORMATS = ("obj", "stl", "glb", "ply")
POINTS_ONLY = (
    "model {name!r} has points only (no canonical surface: it was trained from clouds, or "
    "saved in model format version 1); retrain it from meshes to get completed meshes"
)


@dataclass(frozen=True, eq=False)
class CanonicalSurface:
    """A closed canonical mesh: ``vertices (V, 3)`` in the model's normalised frame,
    ``faces (F, 3)`` int64, ``source`` (where it came from, e.g. the canonical instance's
    mesh), ``notes`` (what the repair and simplification did)."""

    vertices: np.ndarray
    faces: np.ndarray
    source: str = "canonical instance mesh"
    notes: tuple[str, ...] = ()


@dataclass(frozen=True, eq=False)
class SurfaceField:
    """The canonical surface prepared for warping (:func:`prepare_surface`):
    ``A[0] + sum_k x_k A[k + 1]`` gives the latent's displacement / Jacobian."""

    vertices: np.ndarray  # (V, 3) canonical vertices, metres
    faces: np.ndarray  # (F, 3)
    displacement: np.ndarray  # (q + 1, 3 V): (V, 3) rows flattened, metres
    jacobian: np.ndarray  # (q + 1, 9 V) float32: ∂d/∂p (V, 3, 3) flattened, dimensionless
    normals: np.ndarray  # (F, 3) canonical face normals (not normalised)


@dataclass(frozen=True, eq=False)
class CompletedMesh:
    """A completed surface in the observation frame: ``vertices (V, 3)`` metres, ``faces
    (F, 3)``; ``inverted_faces`` (count of faces turned over), ``folded_vertices`` (count
    where the field's Jacobian determinant ≤ 0), ``notes`` (plain sentences)."""

    vertices: np.ndarray
    faces: np.ndarray
    inverted_faces: int
    folded_vertices: int
    notes: tuple[str, ...]

    @property
    def folded(self) -> bool:
        """The field folds the surface (the mesh is suspect as a solid)."""
        return self.inverted_faces > 0 or self.folded_vertices > 0

    @property
    def suspect_reason(self) -> str | None:
        """One sentence for a fit's "probably wrong" reasons, or ``None``."""
        if not self.folded:
            return None
        return (f"the completed surface folds over itself ({self.inverted_faces} inverted "
                f"faces, {self.folded_vertices} vertices where the field turns inside out)")

    def to_trimesh(self):
        """The mesh as a ``trimesh.Trimesh`` (no processing: vertices and faces as they are)."""
        import trimesh

        return trimesh.Trimesh(self.vertices, self.faces, process=False)


def build_surface(
    mesh, center: np.ndarray, scale: float, max_vertices: int = MAX_VERTICES,
    source: str = "canonical instance mesh",
) -> CanonicalSurface:
    """The canonical surface of a model from a mesh (metres, canonical frame): made one
    closed solid by ``core.data.repair.repair_mesh``, simplified to at most ``max_vertices``
    vertices, stored in the normalised frame ``(v - center) / scale``."""
    from shapespace.core.data.repair import repair_mesh, simplify_solid

    repaired = repair_mesh(mesh, max_faces=2 * max_vertices, where=source)
    solid = repaired.mesh
    notes = list(repaired.notes)
    if len(solid.vertices) > max_vertices:
        n0 = len(solid.vertices)
        solid = simplify_solid(solid, 2 * max_vertices - 4)
        notes.append(f"simplified from {n0} to {len(solid.vertices)} vertices")
    V = (np.asarray(solid.vertices, dtype=np.float64) - np.asarray(center, float)) / float(scale)
    return CanonicalSurface(np.ascontiguousarray(V),
                            np.ascontiguousarray(solid.faces, dtype=np.int64), source,
                            tuple(notes))


def _face_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    u, w = b - a, c - a
    return np.stack([u[:, 1] * w[:, 2] - u[:, 2] * w[:, 1],
                     u[:, 2] * w[:, 0] - u[:, 0] * w[:, 2],
                     u[:, 0] * w[:, 1] - u[:, 1] * w[:, 0]], axis=1)


def _det3(J: np.ndarray) -> np.ndarray:
    """Determinants ``(V,)`` of ``J (V, 9)`` (row-major 3 x 3 each), written out: no LAPACK
    call per matrix."""
    a, b, c, d, e, f, g, h, i = J.T
    return a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)


def require_surface(model: ShapeModel) -> CanonicalSurface:
    """The model's canonical surface; ``InvalidInputError`` (with :data:`POINTS_ONLY`'s words)
    for a points-only model — callers check before a fit, so nothing is fitted in vain."""
    if getattr(model, "surface", None) is None:
        raise InvalidInputError(POINTS_ONLY.format(name=getattr(model, "name", None)))
    return model.surface


def prepare_surface(model: ShapeModel) -> SurfaceField:
    """The latent-linear maps of the model's surface (module docstring); O((q + 1) V M).
    ``InvalidInputError`` for a points-only model. :func:`surface_field` caches it."""
    surface = require_surface(model)
    pts = surface.vertices  # normalised frame, where the field is defined
    stacked = np.concatenate([model.weights_mean[None], model.weights_std * model.components])
    g = field_kernel(pts, model.canonical, model.beta)  # (V, M)
    gw = g @ stacked  # (q + 1, V, 3)
    wc = (stacked[..., :, None] * model.canonical[None, :, None, :]).reshape(len(stacked), -1, 9)
    gwc = (g @ wc).reshape(len(stacked), -1, 3, 3)
    jacobian = -(gw[..., :, None] * pts[None, :, None, :] - gwc) / model.beta**2
    V = model.center + model.scale * pts
    n = len(stacked)
    # flat, contiguous rows: one (q + 1) x 3V and one (q + 1) x 9V product per warp
    return SurfaceField(V, surface.faces,
                        np.ascontiguousarray((model.scale * gw).reshape(n, -1)),
                        # float32: only the determinant's sign is used; half the bytes to read
                        np.ascontiguousarray(jacobian.reshape(n, -1), dtype=np.float32),
                        _face_normals(V, surface.faces))


_FIELDS: dict[int, SurfaceField] = {}
_LOCK = threading.Lock()


def surface_field(model: ShapeModel) -> SurfaceField:
    """:func:`prepare_surface` of ``model``, computed once per model object (kept while the
    object lives)."""
    key = id(model)
    with _LOCK:
        found = _FIELDS.get(key)
    if found is not None:
        return found
    prepared = prepare_surface(model)
    with _LOCK:
        if key not in _FIELDS:
            _FIELDS[key] = prepared
            weakref.finalize(model, _FIELDS.pop, key, None)
        return _FIELDS[key]


def warp_surface(
    model: ShapeModel,
    latent: np.ndarray,
    rotation: np.ndarray = (1.0, 0.0, 0.0, 0.0),
    translation: np.ndarray = (0.0, 0.0, 0.0),
    scale: float = 1.0,
) -> CompletedMesh:
    """The canonical surface carried to the instance ``latent (q,)`` and then ``x' = s R x +
    t`` (``rotation (4,)`` wxyz, ``translation (3,)`` metres), with the fold checks."""
    x = check_latent(model, latent)
    R, t, s = check_similarity(rotation, translation, scale)
    f = surface_field(model)
    coef = np.concatenate([[1.0], x])
    moved = f.vertices + (coef @ f.displacement).reshape(-1, 3)  # (V, 3) canonical frame
    J = (coef.astype(np.float32) @ f.jacobian).reshape(-1, 9)
    J[:, [0, 4, 8]] += 1.0  # I + ∂d/∂p
    folded = int(np.count_nonzero(_det3(J) <= 0.0))
    inverted = int(np.count_nonzero(
        np.einsum("ij,ij->i", _face_normals(moved, f.faces), f.normals) < 0.0))
    notes = []
    if inverted or folded:
        notes.append(f"the deformation folds the completed surface: {inverted} of "
                     f"{len(f.faces)} faces inverted, {folded} of {len(moved)} vertices where "
                     "the field turns inside out (the mesh may self-intersect there)")
    vertices = s * moved @ R.T + t
    if not np.all(np.isfinite(vertices)):
        raise InvalidInputError("the completed mesh is not finite (the input is too extreme)")
    return CompletedMesh(vertices, f.faces, inverted, folded, tuple(notes))


def completed_mesh(model: ShapeModel, result) -> CompletedMesh:
    """The completed mesh of a fit ``result`` (an ``InferenceResult``, or anything with its
    ``latent``, ``rotation``, ``translation`` and ``scale``) in the observation frame."""
    return warp_surface(model, result.latent, result.rotation, result.translation,
                        result.scale)


def mesh_bytes(mesh: CompletedMesh, fmt: str) -> bytes:
    """``mesh`` as a file: ``fmt`` one of :data:`MESH_FORMATS` (binary PLY/STL, OBJ, GLB)."""
    fmt = str(fmt).lower().lstrip(".")
    if fmt not in MESH_FORMATS:
        raise InvalidInputError(
            f"mesh format {fmt!r}: use one of {', '.join(MESH_FORMATS)}")
    tm = mesh.to_trimesh()
    if fmt == "ply":
        data = tm.export(file_type="ply", encoding="binary")
    elif fmt == "stl":
        data = tm.export(file_type="stl")
    elif fmt == "obj":
        data = tm.export(file_type="obj", include_normals=False, include_texture=False)
    else:
        data = tm.export(file_type="glb")
    if isinstance(data, str):
        data = data.encode()
    return bytes(io.BytesIO(data).getvalue())

"""Files: meshes (through trimesh), point clouds (PLY, PCD, XYZ/TXT, NPY) and atomic writes.

The public cloud API (format choice, sniffing, validation of what a reader returns) is here;
each format's reader and writer is in :mod:`shapespace.core.data.formats`. Every malformed file
gives a clear :class:`InvalidInputError` / :class:`UnsupportedFormatError`, never an odd crash.

Policy for non-finite values:

- PCD: PCL writes organised clouds with NaN for pixels without a measurement. Those rows are
  dropped (the count is reported in the notes of :func:`parse_cloud_with_notes`) as long as at
  least one finite point remains; a cloud without any finite point is rejected.
- every other format: a NaN or inf coordinate means a broken file, so it is rejected with
  :class:`InvalidInputError` (silently dropping rows could hide a real problem).
"""

from __future__ import annotations

import io
import os
import re
import secrets
from pathlib import Path

import numpy as np
from shapespace.core.data.formats import (
    LZF_MAX_RATIO,
    MAX_POINTS,
    lzf_compress,
    lzf_decompress,
    parse_npy,
    parse_pcd,
    parse_ply,
    parse_text,
    pcd_bytes,
    ply_bytes,
    text_rows,
)
from shapespace.core.errors import InvalidInputError, UnsupportedFormatError

__all__ = [
    "CLOUD_FORMATS", "LZF_MAX_RATIO", "MAX_POINTS", "MESH_FORMATS", "atomic_write_bytes",
    "atomic_write_text", "cloud_to_bytes", "load_mesh", "lzf_compress", "lzf_decompress",
    "parse_cloud", "parse_cloud_with_notes", "parse_mesh", "read_cloud", "sniff_format",
    "write_cloud",
]

MESH_FORMATS = ("obj", "ply", "stl", "off", "glb", "gltf")
CLOUD_FORMATS = ("ply", "pcd", "xyz", "txt", "npy")


# --------------------------------------------------------------------------------------------
# atomic writes


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically: a temp file in the same folder, then ``os.replace``.

    A reader never sees a half-written file, and a failed write leaves the old file intact.
    Missing parent folders are created. The file gets the mode the umask gives (``0o666 &
    ~umask``), as any tool's new file.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # os.open with 0o666 lets the kernel apply the umask, as for any tool's new file
    # (mkstemp's 0600 made every written file owner-only); O_EXCL and a random name keep the
    # temp file private to this call without touching the process-wide umask.
    tmp = path.parent / f".{path.name}.{secrets.token_hex(8)}.tmp"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """:func:`atomic_write_bytes` of ``text`` encoded as UTF-8."""
    return atomic_write_bytes(path, text.encode("utf-8"))


# --------------------------------------------------------------------------------------------
# meshes


def _extension(name: str | os.PathLike | None) -> str | None:
    if name is None:
        return None
    suffix = Path(str(name)).suffix.lower().lstrip(".")
    return suffix or None


def _check_mesh(mesh, where: str):
    import trimesh

    if isinstance(mesh, trimesh.Scene):
        geoms = [g for g in mesh.dump() if isinstance(g, trimesh.Trimesh)]
        mesh = trimesh.util.concatenate(geoms) if geoms else trimesh.Trimesh()
    if not isinstance(mesh, trimesh.Trimesh):
        raise InvalidInputError(f"{where}: not a triangle mesh (got {type(mesh).__name__})")
    if len(mesh.faces) == 0 or len(mesh.vertices) == 0:
        raise InvalidInputError(f"{where}: the mesh has no faces")
    if not np.all(np.isfinite(mesh.vertices)):
        raise InvalidInputError(f"{where}: the mesh has NaN or infinite vertices")
    return mesh


def parse_mesh(data: bytes, file_type: str, where: str = "mesh"):
    """A :class:`trimesh.Trimesh` from the bytes of a mesh file of ``file_type`` (extension).

    Scenes (GLB, multi-object OBJ) are concatenated into one mesh.
    """
    import trimesh

    ft = file_type.lower().lstrip(".")
    if ft not in MESH_FORMATS:
        raise UnsupportedFormatError(
            f"{where}: unsupported mesh format {file_type!r} (supported: {', '.join(MESH_FORMATS)})"
        )
    if not data:
        raise InvalidInputError(f"{where}: the file is empty")
    try:
        loaded = trimesh.load(io.BytesIO(data), file_type=ft, process=False)
    except Exception as exc:  # trimesh raises many different types on bad files
        raise InvalidInputError(f"{where}: cannot read {ft.upper()} mesh: {exc}") from exc
    return _check_mesh(loaded, where)


def load_mesh(path: str | os.PathLike):
    """Load a mesh file (OBJ, PLY, STL, OFF, GLB/GLTF) as one :class:`trimesh.Trimesh`.

    Raises :class:`UnsupportedFormatError` for an unknown extension and
    :class:`InvalidInputError` for unreadable, empty or face-less files.
    """
    path = Path(path)
    ext = _extension(path)
    if ext not in MESH_FORMATS:
        raise UnsupportedFormatError(
            f"{path.name}: unsupported mesh format {ext!r} (supported: {', '.join(MESH_FORMATS)})"
        )
    if not path.is_file():
        raise InvalidInputError(f"{path}: no such file")
    if ext == "gltf":  # external buffers are resolved relative to the file
        import trimesh

        try:
            loaded = trimesh.load(str(path), process=False)
        except Exception as exc:
            raise InvalidInputError(f"{path.name}: cannot read GLTF mesh: {exc}") from exc
        return _check_mesh(loaded, path.name)
    return parse_mesh(path.read_bytes(), ext, where=path.name)


# --------------------------------------------------------------------------------------------
# cloud validation


def _finish(points: np.ndarray, where: str, notes: list[str], drop_nonfinite: bool) -> np.ndarray:
    """Validate an ``(N, 3)`` array: float64, finite, non-empty."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InvalidInputError(f"{where}: expected (N, 3) points, got shape {points.shape}")
    if len(points) == 0:
        raise InvalidInputError(f"{where}: the cloud has no points")
    finite = np.all(np.isfinite(points), axis=1)
    if not finite.all():
        bad = int((~finite).sum())
        if drop_nonfinite and finite.any():
            points = points[finite]
            notes.append(f"dropped {bad} non-finite (invalid) points of {len(finite)}")
        elif drop_nonfinite:
            raise InvalidInputError(f"{where}: all {bad} points are NaN or infinite")
        else:
            raise InvalidInputError(f"{where}: {bad} points have NaN or infinite coordinates")
    return np.ascontiguousarray(points)


# --------------------------------------------------------------------------------------------
# public cloud API


def sniff_format(data: bytes) -> str:
    """The cloud format of file content: ``ply``, ``npy``, ``pcd`` or ``xyz`` (text)."""
    if re.match(rb"ply\r?\n", data):
        return "ply"
    if data.startswith(b"\x93NUMPY"):
        return "npy"
    head = data[:4096]
    if head.startswith(b"# .PCD"):
        return "pcd"
    for line in head.splitlines():
        s = line.strip()
        if not s or s.startswith(b"#"):
            continue
        if s.startswith((b"VERSION", b"FIELDS")):
            return "pcd"
        break
    return "xyz"


def _normalise_fmt(fmt: str) -> str:
    f = fmt.lower().lstrip(".")
    if f == "txt" or f == "csv":
        f = "xyz"
    if f not in ("ply", "pcd", "xyz", "npy"):
        raise UnsupportedFormatError(
            f"unsupported cloud format {fmt!r} (supported: {', '.join(CLOUD_FORMATS)})"
        )
    return f


def parse_cloud_with_notes(
    data: bytes, filename: str | None = None, fmt: str | None = None
) -> tuple[np.ndarray, tuple[str, ...]]:
    """:func:`parse_cloud`, plus notes about what was done (e.g. dropped invalid PCD points)."""
    where = Path(filename).name if filename else "cloud"
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise InvalidInputError(f"{where}: expected bytes")
    data = bytes(data)
    if fmt is not None:
        f = _normalise_fmt(fmt)
    elif filename is not None and _extension(filename) is not None:
        f = _normalise_fmt(_extension(filename))
    else:
        f = sniff_format(data)
    if not data.strip():
        raise InvalidInputError(f"{where}: the file is empty")
    parser = {"ply": parse_ply, "pcd": parse_pcd, "xyz": parse_text, "npy": parse_npy}[f]
    notes: list[str] = []
    points = _finish(parser(data, where), where, notes, drop_nonfinite=(f == "pcd"))
    return points, tuple(notes)


def parse_cloud(data: bytes, filename: str | None = None, fmt: str | None = None) -> np.ndarray:
    """Points ``(N, 3)`` float64 from the bytes of a cloud file.

    The format comes from ``fmt`` if given, else from ``filename``'s extension, else from the
    content (PLY / NPY magic, a PCD header, otherwise whitespace- or comma-separated text).
    Supported: PLY (ascii, binary little/big endian; a mesh gives its vertices), PCD (ascii,
    binary, binary_compressed; NaN points of organised clouds are dropped), XYZ/TXT (3 or more
    numeric columns, the first three are used; ``#`` comments and one header line allowed) and
    NPY (an ``(N, 3)`` numeric array, never unpickled).

    Raises :class:`UnsupportedFormatError` for an unknown format and
    :class:`InvalidInputError` for empty, truncated, NaN/inf (outside PCD) or misshapen data.
    """
    return parse_cloud_with_notes(data, filename, fmt)[0]


def read_cloud(path: str | os.PathLike, fmt: str | None = None) -> np.ndarray:
    """Points ``(N, 3)`` from a cloud file; see :func:`parse_cloud`."""
    path = Path(path)
    if not path.is_file():
        raise InvalidInputError(f"{path}: no such file")
    return parse_cloud(path.read_bytes(), filename=path.name, fmt=fmt)


def cloud_to_bytes(points: np.ndarray, fmt: str = "ply", encoding: str | None = None) -> bytes:
    """Serialise points ``(N, 3)`` as ``fmt`` (``ply``, ``pcd``, ``xyz``/``txt``, ``npy``).

    ``encoding``: for PLY ``"binary"`` (default, little endian float64) or ``"ascii"``; for PCD
    ``"binary"`` (default), ``"ascii"`` or ``"binary_compressed"`` (LZF, as PCL writes it).
    Values are written losslessly (float64, 17 significant digits in text).
    """
    f = _normalise_fmt(fmt)
    pts = _finish(points, "points", [], drop_nonfinite=False)
    if f == "ply":
        enc = encoding or "binary"
        if enc not in ("binary", "ascii"):
            raise UnsupportedFormatError(f"unknown PLY encoding {enc!r}")
        return ply_bytes(pts, binary=enc == "binary")
    if f == "pcd":
        return pcd_bytes(pts, encoding or "binary")
    if f == "xyz":
        return text_rows(pts).encode("ascii")
    buf = io.BytesIO()
    np.save(buf, pts, allow_pickle=False)
    return buf.getvalue()


def write_cloud(
    path: str | os.PathLike, points: np.ndarray, fmt: str | None = None,
    encoding: str | None = None,
) -> Path:
    """Write points ``(N, 3)`` atomically; the format is ``fmt`` or the file's extension."""
    path = Path(path)
    f = fmt or _extension(path)
    if f is None:
        raise UnsupportedFormatError(f"{path.name}: no format given and no file extension")
    return atomic_write_bytes(path, cloud_to_bytes(points, f, encoding))


def triangle_mesh_arrays(mesh, where: str, max_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """``(V (N, 3) float, F (K, 3) int64)`` of a ``trimesh.Trimesh`` checked at the boundary:
    a triangle mesh, not empty, at most ``max_faces`` faces, finite vertices, faces that index
    existing vertices; ``InvalidInputError`` naming ``where`` otherwise."""
    import trimesh

    if not isinstance(mesh, trimesh.Trimesh):
        raise InvalidInputError(f"{where}: expected a triangle mesh, got {type(mesh).__name__}")
    V = np.asarray(mesh.vertices, dtype=float)
    F = np.asarray(mesh.faces, dtype=np.int64)
    if len(F) == 0 or len(V) < 4:
        raise InvalidInputError(f"{where}: the mesh is empty")
    if len(F) > max_faces:
        raise InvalidInputError(f"{where}: {len(F)} faces, at most {max_faces} accepted")
    if not np.all(np.isfinite(V)):
        raise InvalidInputError(f"{where}: vertices must be finite")
    if F.min() < 0 or F.max() >= len(V):
        raise InvalidInputError(f"{where}: faces index missing vertices")
    return V, F


def mesh_components(mesh, *, ordered: bool = False) -> list:
    """The face-connected parts of a ``trimesh.Trimesh`` (scipy, no networkx); ``ordered``:
    by their lowest face index (a stable order for notes and repairs)."""
    import trimesh

    groups = trimesh.graph.connected_components(
        mesh.face_adjacency, nodes=np.arange(len(mesh.faces)), min_len=1, engine="scipy"
    )
    if ordered:
        groups = sorted(groups, key=min)
    return [mesh.submesh([g], append=True, repair=False) for g in groups]

"""Files: meshes (through trimesh), point clouds (PLY, PCD, XYZ/TXT, NPY) and atomic writes.

Cloud readers are written here (not delegated to trimesh) so that every malformed file gives a
clear :class:`InvalidInputError` / :class:`UnsupportedFormatError` instead of an odd crash, and
so that PCD, including PCL's ``binary_compressed`` (LZF) encoding, is supported without extra
dependencies.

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
import struct
import tempfile
import zipfile
from pathlib import Path

import numpy as np
from shapespace.core.errors import InvalidInputError, UnsupportedFormatError

MESH_FORMATS = ("obj", "ply", "stl", "off", "glb", "gltf")
CLOUD_FORMATS = ("ply", "pcd", "xyz", "txt", "npy")
# The largest cloud any reader accepts; guards against headers that claim absurd sizes.
MAX_POINTS = 50_000_000

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip


# --------------------------------------------------------------------------------------------
# atomic writes


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically: a temp file in the same folder, then ``os.replace``.

    A reader never sees a half-written file, and a failed write leaves the old file intact.
    Missing parent folders are created.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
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
# PLY


def _read_header(data: bytes, end_line: bytes, where: str, what: str, limit: int = 1 << 16):
    """Split ``data`` after the header's last line, the regex ``end_line`` (PLY's
    ``end_header``, PCD's ``DATA <mode>``); returns (header lines, that line's match, body)."""
    m = re.search(rb"^" + end_line + rb"[ \t]*\r?\n", data[:limit], re.MULTILINE)
    if m is None:
        raise InvalidInputError(f"{where}: header has no {what} line")
    try:
        text = data[: m.start()].decode("ascii")
    except UnicodeDecodeError as exc:
        raise InvalidInputError(f"{where}: the header is not ASCII text") from exc
    return text.splitlines(), m, data[m.end():]


def _parse_ply(data: bytes, where: str) -> np.ndarray:
    if not re.match(rb"ply\r?\n", data):
        raise InvalidInputError(f"{where}: not a PLY file (no 'ply' magic)")
    lines, _, body = _read_header(data, rb"end_header", where, "'end_header'")
    encoding = None
    elements: list[list] = []  # [name, count, [(prop name, dtype or None if list)]]
    for raw in lines[1:]:
        tok = raw.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        if tok[0] == "format" and len(tok) >= 2:
            encoding = tok[1]
        elif tok[0] == "element" and len(tok) == 3:
            try:
                count = int(tok[2])
            except ValueError as exc:
                raise InvalidInputError(f"{where}: bad element count {tok[2]!r}") from exc
            if count < 0:
                raise InvalidInputError(f"{where}: negative element count")
            elements.append([tok[1], count, []])
        elif tok[0] == "property" and elements:
            if len(tok) == 3 and tok[1] in _PLY_TYPES:
                elements[-1][2].append((tok[2], _PLY_TYPES[tok[1]]))
            elif len(tok) == 5 and tok[1] == "list":
                elements[-1][2].append((tok[4], None))
            else:
                raise InvalidInputError(f"{where}: bad property line {raw!r}")
        else:
            raise InvalidInputError(f"{where}: bad header line {raw!r}")
    if encoding not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise InvalidInputError(f"{where}: unknown PLY format {encoding!r}")
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise InvalidInputError(f"{where}: no 'vertex' element")
    vi = names.index("vertex")
    _, n, props = elements[vi]
    pnames = [p[0] for p in props]
    if not {"x", "y", "z"} <= set(pnames) or any(p[1] is None for p in props):
        raise InvalidInputError(f"{where}: vertices need scalar x, y, z properties")
    if n > MAX_POINTS:
        raise InvalidInputError(f"{where}: {n} vertices is more than the limit {MAX_POINTS}")
    if n == 0:
        raise InvalidInputError(f"{where}: the cloud has no points")

    if encoding == "ascii":
        try:
            text = body.decode("ascii")
        except UnicodeDecodeError as exc:
            raise InvalidInputError(f"{where}: ASCII PLY body is not text") from exc
        rows = text.splitlines()
        # Each element instance is one line in ASCII PLY.
        start = sum(e[1] for e in elements[:vi])
        rows = rows[start : start + n]
        if len(rows) < n:
            raise InvalidInputError(f"{where}: header says {n} vertices, file has {len(rows)}")
        try:
            table = np.array([r.split() for r in rows], dtype=np.float64)
        except ValueError as exc:
            raise InvalidInputError(f"{where}: vertex rows are not {len(props)} numbers") from exc
        if table.ndim != 2 or table.shape[1] != len(props):
            raise InvalidInputError(f"{where}: vertex rows are not {len(props)} numbers")
        idx = [pnames.index(c) for c in "xyz"]
        return table[:, idx]

    order = "<" if encoding == "binary_little_endian" else ">"
    offset = 0
    for name, count, eprops in elements[:vi]:
        if any(p[1] is None for p in eprops):
            raise UnsupportedFormatError(
                f"{where}: binary PLY with list element {name!r} before the vertices"
            )
        offset += count * np.dtype([(p[0], order + p[1]) for p in eprops]).itemsize
    dtype = np.dtype([(p[0], order + p[1]) for p in props])
    need = offset + n * dtype.itemsize
    if len(body) < need:
        raise InvalidInputError(
            f"{where}: truncated: header says {n} vertices ({need} bytes), body has {len(body)}"
        )
    rec = np.frombuffer(body, dtype=dtype, count=n, offset=offset)
    return np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float64)


def _ply_bytes(points: np.ndarray, binary: bool) -> bytes:
    n = len(points)
    fmt = "binary_little_endian" if binary else "ascii"
    header = (
        f"ply\nformat {fmt} 1.0\ncomment shapespace\nelement vertex {n}\n"
        "property double x\nproperty double y\nproperty double z\nend_header\n"
    ).encode("ascii")
    if binary:
        return header + np.ascontiguousarray(points, dtype="<f8").tobytes()
    return header + _text_rows(points).encode("ascii")


# --------------------------------------------------------------------------------------------
# LZF (PCL's binary_compressed)


def lzf_decompress(data: bytes, expected_size: int) -> bytes:
    """Decompress an LZF block (liblzf format) whose decompressed size is ``expected_size``.

    Format: a control byte ``c``; ``c < 32`` is a literal run of ``c + 1`` bytes; otherwise a
    back reference of length ``(c >> 5) + 2`` (``+ next byte`` when ``c >> 5 == 7``) at offset
    ``((c & 31) << 8) + next byte + 1`` behind the output end. Raises InvalidInputError on a
    corrupt block.
    """
    src = memoryview(data)
    out = bytearray()
    i, n = 0, len(src)
    while i < n:
        c = src[i]
        i += 1
        if c < 32:
            run = c + 1
            if i + run > n:
                raise InvalidInputError("LZF: literal run past the end of the block")
            out += src[i : i + run]
            i += run
            continue
        length = c >> 5
        if length == 7:
            if i >= n:
                raise InvalidInputError("LZF: truncated back reference")
            length += src[i]
            i += 1
        if i >= n:
            raise InvalidInputError("LZF: truncated back reference")
        ref = len(out) - ((c & 0x1F) << 8) - src[i] - 1
        i += 1
        length += 2
        if ref < 0:
            raise InvalidInputError("LZF: back reference before the start of the output")
        if ref + length <= len(out):
            out += out[ref : ref + length]
        else:  # overlapping copy: the run repeats its own output
            for k in range(length):
                out.append(out[ref + k])
        if len(out) > expected_size:
            break
    if len(out) != expected_size:
        raise InvalidInputError(
            f"LZF: decompressed {len(out)} bytes, header says {expected_size}"
        )
    return bytes(out)


def lzf_compress(data: bytes) -> bytes:
    """Compress ``data`` into an LZF block that :func:`lzf_decompress` (and liblzf) reads.

    A simple greedy compressor: a hash of the next 3 bytes finds a candidate match up to 8 KiB
    back. Returns a valid block for any input (incompressible data becomes literal runs).
    """
    n = len(data)
    out = bytearray()
    table: dict[bytes, int] = {}
    lit_start = 0
    i = 0

    def flush_literals(end: int) -> None:
        s = lit_start
        while s < end:
            run = min(32, end - s)
            out.append(run - 1)
            out.extend(data[s : s + run])
            s += run

    while i + 2 < n:
        key = data[i : i + 3]
        ref = table.get(key)
        table[key] = i
        if ref is not None and 0 < i - ref <= 8192:
            max_len = min(264, n - i)
            length = 3
            while length < max_len and data[ref + length] == data[i + length]:
                length += 1
            flush_literals(i)
            off = i - ref - 1
            ln = length - 2
            if ln < 7:
                out.append((ln << 5) | (off >> 8))
            else:
                out.append((7 << 5) | (off >> 8))
                out.append(ln - 7)
            out.append(off & 0xFF)
            i += length
            lit_start = i
        else:
            i += 1
    flush_literals(n)
    return bytes(out)


# --------------------------------------------------------------------------------------------
# PCD


_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4",
              ("I", 8): "i8", ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}


def _parse_pcd(data: bytes, where: str) -> np.ndarray:
    lines, m, body = _read_header(data, rb"DATA[ \t]+(\S+)", where, "DATA")
    mode = m.group(1).decode("ascii", "replace").lower()
    h: dict[str, list[str]] = {}
    for raw in lines:
        tok = raw.split()
        if not tok or tok[0].startswith("#"):
            continue
        h[tok[0].upper()] = tok[1:]
    fields = h.get("FIELDS")
    if not fields:
        raise InvalidInputError(f"{where}: PCD header has no FIELDS")
    k = len(fields)
    try:
        sizes = [int(s) for s in h.get("SIZE", ["4"] * k)]
        types = [t.upper() for t in h.get("TYPE", ["F"] * k)]
        counts = [int(c) for c in h.get("COUNT", ["1"] * k)]
        width = int(h.get("WIDTH", ["0"])[0])
        height = int(h.get("HEIGHT", ["1"])[0])
        n = int(h["POINTS"][0]) if "POINTS" in h else width * height
    except (ValueError, IndexError) as exc:
        raise InvalidInputError(f"{where}: bad number in the PCD header") from exc
    if not (len(sizes) == len(types) == len(counts) == k):
        raise InvalidInputError(f"{where}: FIELDS, SIZE, TYPE and COUNT differ in length")
    if not {"x", "y", "z"} <= set(fields):
        raise InvalidInputError(f"{where}: PCD has no x, y, z fields")
    if min(counts) < 1 or n < 0:
        raise InvalidInputError(f"{where}: bad COUNT or POINTS in the PCD header")
    if n == 0:
        raise InvalidInputError(f"{where}: the cloud has no points")
    if n > MAX_POINTS:
        raise InvalidInputError(f"{where}: {n} points is more than the limit {MAX_POINTS}")
    dtypes = []
    for f, s, t in zip(fields, sizes, types, strict=True):
        if (t, s) not in _PCD_TYPES:
            raise InvalidInputError(f"{where}: field {f!r} has unknown TYPE {t} SIZE {s}")
        dtypes.append(_PCD_TYPES[(t, s)])
    # Column index of the first element of each field in a flattened row.
    starts = np.cumsum([0] + counts[:-1])
    col = {f: int(starts[i]) for i, f in enumerate(fields)}

    if mode == "ascii":
        try:
            text = body.decode("ascii")
        except UnicodeDecodeError as exc:
            raise InvalidInputError(f"{where}: ASCII PCD body is not text") from exc
        rows = [r for r in text.splitlines() if r.strip()]
        if len(rows) < n:
            raise InvalidInputError(f"{where}: header says {n} points, file has {len(rows)}")
        try:
            # PCL writes "nan" for invalid points; numpy parses it.
            table = np.array([r.split() for r in rows[:n]], dtype=np.float64)
        except ValueError as exc:
            raise InvalidInputError(f"{where}: point rows are not {sum(counts)} numbers") from exc
        if table.ndim != 2 or table.shape[1] != sum(counts):
            raise InvalidInputError(f"{where}: point rows are not {sum(counts)} numbers")
        return table[:, [col["x"], col["y"], col["z"]]]

    if mode == "binary":
        dtype = np.dtype(
            [(f"f{i}", "<" + d, (c,)) for i, (d, c) in enumerate(zip(dtypes, counts, strict=True))]
        )
        if len(body) < n * dtype.itemsize:
            raise InvalidInputError(
                f"{where}: truncated: {n} points need {n * dtype.itemsize} bytes, "
                f"body has {len(body)}"
            )
        rec = np.frombuffer(body, dtype=dtype, count=n)
        return np.stack(
            [rec[f"f{fields.index(c)}"][:, 0] for c in "xyz"], axis=1
        ).astype(np.float64)

    if mode == "binary_compressed":
        if len(body) < 8:
            raise InvalidInputError(f"{where}: truncated binary_compressed PCD")
        csize, usize = struct.unpack("<II", body[:8])
        layout = list(zip(fields, dtypes, sizes, counts, strict=True))
        row = sum(s * c for _, _, s, c in layout)
        if usize != n * row:
            # PCL leaves padding fields ("_") out of the compressed data
            layout = [f for f in layout if f[0] != "_"]
            if usize != n * sum(s * c for _, _, s, c in layout):
                raise InvalidInputError(
                    f"{where}: uncompressed size {usize} is not {n} points x {row} bytes"
                )
        if len(body) < 8 + csize:
            raise InvalidInputError(f"{where}: compressed block is truncated")
        raw = lzf_decompress(body[8 : 8 + csize], usize)
        # PCL stores each field's values for all points together (structure of arrays).
        out = {}
        off = 0
        for f, d, s, c in layout:
            if f in ("x", "y", "z"):
                out[f] = np.frombuffer(raw, dtype="<" + d, count=n * c, offset=off)[::c]
            off += n * s * c
        return np.stack([out["x"], out["y"], out["z"]], axis=1).astype(np.float64)

    raise InvalidInputError(f"{where}: unknown PCD DATA type {mode!r}")


def _pcd_bytes(points: np.ndarray, encoding: str) -> bytes:
    n = len(points)
    if encoding not in ("ascii", "binary", "binary_compressed"):
        raise UnsupportedFormatError(f"unknown PCD encoding {encoding!r}")
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z\n"
        "SIZE 8 8 8\nTYPE F F F\nCOUNT 1 1 1\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {encoding}\n"
    ).encode("ascii")
    pts = np.ascontiguousarray(points, dtype="<f8")
    if encoding == "ascii":
        return header + _text_rows(pts).encode("ascii")
    if encoding == "binary":
        return header + pts.tobytes()
    raw = np.ascontiguousarray(pts.T).tobytes()  # structure of arrays, as PCL does
    comp = lzf_compress(raw)
    return header + struct.pack("<II", len(comp), len(raw)) + comp


# --------------------------------------------------------------------------------------------
# XYZ / TXT and NPY


def _text_rows(points: np.ndarray) -> str:
    if len(points) == 0:
        return ""
    # repr-precision: 17 significant digits round-trip float64 exactly.
    return "\n".join(" ".join(f"{v:.17g}" for v in row) for row in points) + "\n"


def _parse_text(data: bytes, where: str) -> np.ndarray:
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise UnsupportedFormatError(f"{where}: not a recognised point cloud format") from exc
    if "\x00" in text:
        raise UnsupportedFormatError(f"{where}: not a recognised point cloud format")
    rows = []
    for line in text.splitlines():
        s = line.split("#", 1)[0].strip()
        if not s or s.startswith("//"):
            continue
        rows.append(s.replace(",", " ").replace(";", " ").split())
    if not rows:
        raise InvalidInputError(f"{where}: the cloud has no points")
    # Allow one header line of column names ("x y z").
    try:
        float(rows[0][0])
    except ValueError:
        rows = rows[1:]
        if not rows:
            raise InvalidInputError(f"{where}: the cloud has no points") from None
    widths = {len(r) for r in rows}
    if len(widths) != 1:
        raise InvalidInputError(f"{where}: rows have different numbers of columns {sorted(widths)}")
    width = widths.pop()
    if width < 3:
        raise InvalidInputError(f"{where}: expected at least 3 columns (x y z), got {width}")
    try:
        table = np.array(rows, dtype=np.float64)
    except ValueError as exc:
        raise InvalidInputError(f"{where}: rows must be numbers: {exc}") from exc
    return table[:, :3]


def _parse_npy(data: bytes, where: str) -> np.ndarray:
    try:
        arr = np.load(io.BytesIO(data), allow_pickle=False)
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
        raise InvalidInputError(f"{where}: cannot read NPY: {exc}") from exc
    if isinstance(arr, np.lib.npyio.NpzFile):
        raise UnsupportedFormatError(f"{where}: NPZ archives are not clouds; use one .npy array")
    if arr.dtype.names and {"x", "y", "z"} <= set(arr.dtype.names):
        arr = np.stack([arr["x"], arr["y"], arr["z"]], axis=-1)
    if arr.dtype.kind not in "iuf":
        raise InvalidInputError(f"{where}: NPY array must be numeric, got dtype {arr.dtype}")
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InvalidInputError(f"{where}: expected an (N, 3) array, got shape {arr.shape}")
    return arr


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
    parser = {"ply": _parse_ply, "pcd": _parse_pcd, "xyz": _parse_text, "npy": _parse_npy}[f]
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
        return _ply_bytes(pts, binary=enc == "binary")
    if f == "pcd":
        return _pcd_bytes(pts, encoding or "binary")
    if f == "xyz":
        return _text_rows(pts).encode("ascii")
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

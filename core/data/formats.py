"""Cloud file formats, one reader and one writer each: PLY, PCD (with LZF), XYZ/TXT and NPY.

Readers take the whole file's bytes and return points ``(N, 3)`` (any float dtype; the caller,
:mod:`shapespace.core.data.io`, validates and converts them), raising :class:`InvalidInputError` /
:class:`UnsupportedFormatError` with a clear message for every malformed file. Writers take
float64 points ``(N, 3)`` that are already validated and write them losslessly.

Libraries where they pass the bad-input tests: PLY is read by trimesh after a check of the
header; LZF is liblzf (``python-neo-lzf``, the C codec ``pypcd4`` uses). Kept here, and why:

- PCD's header and layout: ``pypcd4`` 1.5 reads a truncated binary body as fewer points
  without an error, accepts a truncated compressed block, allocates what a header declares
  before checking it, cannot read PCL's compressed files whose ``_`` padding fields are left
  out, and writes ASCII with 10 decimals (not lossless).
- the writers: trimesh writes PLY as float32 (lossy); plyfile's writer is lossless but its
  ASCII output is ~5x slower than :func:`text_rows` (42 s vs 7.6 s for 1M points) and it
  would be one more dependency for a ten-line header.
"""

from __future__ import annotations

import io
import itertools
import re
import struct
import zipfile

import numpy as np
from shapespace.core.errors import InvalidInputError, UnsupportedFormatError

# The largest cloud any reader accepts; guards against headers that claim absurd sizes.
MAX_POINTS = 50_000_000
# LZF expands at most 88x (3 bytes -> 264); a declared size above this ratio is rejected.
LZF_MAX_RATIO = 100
# The most values one PCD field may hold per point (PCL's largest descriptor, ESF, has 640).
MAX_PCD_COUNT = 1 << 16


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


def parse_ply(data: bytes, where: str) -> np.ndarray:
    """Vertices ``(N, 3)`` of a PLY file, read by trimesh after a check of the header.

    The header check gives the clear errors (and the size limit) before trimesh reads any
    data; trimesh's reader is vectorised (faces after the vertices cost milliseconds, plyfile
    takes seconds) but lax, hence the checks after it: it raises odd types on bad files,
    reads a short ASCII body as fewer vertices and a short ASCII row as an object array.
    (Values past the declared ones on an ASCII row are ignored, as trimesh does.)
    """
    from trimesh.exchange.ply import load_ply

    if not re.match(rb"ply\r?\n", data):
        raise InvalidInputError(f"{where}: not a PLY file (no 'ply' magic)")
    lines, _, _ = _read_header(data, rb"end_header", where, "'end_header'")
    tokens = [line.split() for line in lines[1:]]
    encoding = next((t[1] for t in tokens if len(t) > 1 and t[0] == "format"), None)
    if encoding not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise InvalidInputError(f"{where}: unknown PLY format {encoding!r}")
    start = next((i for i, t in enumerate(tokens) if t[:2] == ["element", "vertex"]), None)
    if start is None or len(tokens[start]) != 3 or not re.fullmatch(r"-?\d+", tokens[start][2]):
        raise InvalidInputError(f"{where}: no 'vertex' element with a count")
    n = int(tokens[start][2])
    props = itertools.takewhile(lambda t: t[:1] != ["element"], tokens[start + 1 :])
    if not {"x", "y", "z"} <= {t[2] for t in props if len(t) == 3 and t[0] == "property"}:
        raise InvalidInputError(f"{where}: vertices need scalar x, y, z properties")
    if n <= 0:
        raise InvalidInputError(f"{where}: the cloud has no points")
    if n > MAX_POINTS:
        raise InvalidInputError(f"{where}: {n} vertices is more than the limit {MAX_POINTS}")
    try:
        vertices = load_ply(io.BytesIO(data)).get("vertices")
    except Exception as exc:  # trimesh raises many different types on bad files
        raise InvalidInputError(f"{where}: cannot read PLY: {exc!r}") from exc
    got = 0 if vertices is None else len(vertices)
    if got != n:
        raise InvalidInputError(f"{where}: header says {n} vertices, file has {got}")
    if vertices.dtype.kind not in "iuf" or vertices.shape != (n, 3):
        raise InvalidInputError(f"{where}: vertex rows are not x, y, z numbers")
    return vertices


def ply_bytes(points: np.ndarray, binary: bool) -> bytes:
    n = len(points)
    fmt = "binary_little_endian" if binary else "ascii"
    header = (
        f"ply\nformat {fmt} 1.0\ncomment shapespace\nelement vertex {n}\n"
        "property double x\nproperty double y\nproperty double z\nend_header\n"
    ).encode("ascii")
    if binary:
        return header + np.ascontiguousarray(points, dtype="<f8").tobytes()
    return header + text_rows(points).encode("ascii")


# --------------------------------------------------------------------------------------------
# LZF (PCL's binary_compressed)


def lzf_decompress(data: bytes, expected_size: int) -> bytes:
    """Decompress an LZF block (liblzf format) whose decompressed size is ``expected_size``.

    Decoded by liblzf (``python-neo-lzf``). The declared size is checked against the block's
    size before anything is allocated: one 3-byte LZF token yields at most 264 bytes, so a
    declaration above :data:`LZF_MAX_RATIO` × the block is a lie (a tiny upload must not cost
    gigabytes). Raises InvalidInputError on a corrupt block or a size that does not match.
    """
    import lzf

    if expected_size < 0 or expected_size > LZF_MAX_RATIO * len(data):
        raise InvalidInputError(
            f"LZF: header says {expected_size} bytes, more than {LZF_MAX_RATIO} x the "
            f"{len(data)}-byte block can hold"
        )
    if expected_size == 0:  # liblzf cannot decode into an empty buffer
        if data:
            raise InvalidInputError("LZF: header says 0 bytes, the block is not empty")
        return b""
    try:
        out = lzf.decompress(data, expected_size)
    except ValueError as exc:
        raise InvalidInputError(f"LZF: corrupt block ({exc})") from exc
    if out is None or len(out) != expected_size:
        got = "more" if out is None else len(out)
        raise InvalidInputError(f"LZF: decompressed {got} bytes, header says {expected_size}")
    return out


def lzf_compress(data: bytes) -> bytes:
    """Compress ``data`` into an LZF block (liblzf, as PCL's ``binary_compressed`` uses).

    Always a valid block: the output bound is liblzf's worst case for incompressible data.
    """
    import lzf

    if not data:
        return b""
    return lzf.compress(bytes(data), len(data) + len(data) // 16 + 64)


# --------------------------------------------------------------------------------------------
# PCD


_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4",
              ("I", 8): "i8", ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}


def parse_pcd(data: bytes, where: str) -> np.ndarray:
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
    if min(counts) < 1 or max(counts) > MAX_PCD_COUNT or n < 0:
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


def pcd_bytes(points: np.ndarray, encoding: str) -> bytes:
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
        return header + text_rows(pts).encode("ascii")
    if encoding == "binary":
        return header + pts.tobytes()
    raw = np.ascontiguousarray(pts.T).tobytes()  # structure of arrays, as PCL does
    comp = lzf_compress(raw)
    return header + struct.pack("<II", len(comp), len(raw)) + comp


# --------------------------------------------------------------------------------------------
# XYZ / TXT and NPY


def text_rows(points: np.ndarray) -> str:
    if len(points) == 0:
        return ""
    # repr-precision: 17 significant digits round-trip float64 exactly.
    return "\n".join(" ".join(f"{v:.17g}" for v in row) for row in points) + "\n"


def parse_text(data: bytes, where: str) -> np.ndarray:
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


def parse_npy(data: bytes, where: str) -> np.ndarray:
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

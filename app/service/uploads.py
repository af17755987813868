"""Uploaded files: the folder they are staged in for a fit worker to read
(``UploadsFolder``: fresh names, bytes checked before they are written, removed after), the
safe name an upload is known by (only the client's extension is kept; it is never a path) and
its decoding by ``core.data.io`` (in the fit worker for the API)."""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from shapespace.core.errors import InvalidInputError, ShapespaceError, UnsupportedFormatError

from .validation import check_upload_size


class UploadsFolder:
    """The folder (``folder``, the service's ``uploads_dir``) where uploads are written for
    a fit worker to read; emptied when made (what a killed server left) and made again when
    it is gone."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        shutil.rmtree(folder, ignore_errors=True)  # left by a killed server
        folder.mkdir(exist_ok=True)

    def new_path(self) -> Path:
        """A fresh file name in the folder (the caller writes and removes it)."""
        self.folder.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(prefix="upload-", suffix=".tmp", dir=self.folder)
        os.close(fd)
        return Path(name)

    @contextlib.contextmanager
    def staged(self, data: bytes, filename: str | None, fmt: str | None,
               max_upload_bytes: int) -> Iterator[Path]:
        """``data`` checked (413 beyond ``max_upload_bytes``, 415 by name) and written to a
        fresh file in the folder for a worker to read; removed afterwards."""
        check_upload_size(len(data), max_upload_bytes, f"the upload has {len(data)} bytes")
        safe_upload_name(filename, fmt)  # 415 before staging
        path = self.new_path()
        try:
            path.write_bytes(data)
            yield path
        finally:
            path.unlink(missing_ok=True)


def safe_upload_name(filename: str | None, fmt: str | None) -> str | None:
    """``upload.<ext>`` from a client's file name (only its extension is looked at; it is
    never a path), after checking ``fmt``; ``UnsupportedFormatError`` for a malformed one."""
    if fmt is not None and (
        not isinstance(fmt, str) or not re.fullmatch(r"[A-Za-z]{1,8}", fmt)
    ):
        raise UnsupportedFormatError(f"unknown cloud format {str(fmt)[:16]!r}")
    if filename:
        ext = Path(str(filename)).suffix.lower()
        if re.fullmatch(r"\.[a-z0-9]{1,8}", ext):
            return f"upload{ext}"
    return None


def decode_upload(
    data: bytes, safe_name: str | None, fmt: str | None
) -> tuple[np.ndarray, tuple[str, ...]]:
    """``(points (N, 3), notes)`` of an upload (PLY, PCD, XYZ, NPY) by ``core.data.io``; any
    decoding failure is ``InvalidInputError``."""
    from shapespace.core.data.io import parse_cloud_with_notes

    if not data:
        raise InvalidInputError("the uploaded file is empty")
    try:
        return parse_cloud_with_notes(data, safe_name, fmt)
    except ShapespaceError:
        raise
    except (ValueError, TypeError, IndexError, OverflowError) as exc:
        raise InvalidInputError(f"the cloud could not be read: {exc}") from exc

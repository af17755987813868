"""Uploaded clouds: the safe name an upload is known by (only the client's extension is
kept; it is never a path) and its decoding by ``core.data.io`` (in the fit worker for the API)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
from shapespace.core.errors import InvalidInputError, ShapespaceError, UnsupportedFormatError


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

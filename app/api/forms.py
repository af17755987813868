"""Multipart forms the routes parse themselves (depth frames, grasp trials): unknown or
repeated parts are 422, files are staged to disk in chunks (the fit worker reads them), small
text parts (or small files standing for them) are parsed as JSON or plain numbers."""

from __future__ import annotations

import re
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from shapespace.app.api.bodies import load_json
from shapespace.app.service import Service
from shapespace.core.errors import InvalidInputError

MAX_TEXT_PART = 64 * 1024  # intrinsics / pose / fit files are a few hundred bytes
# the ``refine`` query parameter of the cloud and depth completions: one meaning, one text
REFINE_HELP = ("refine the grasps on the completed mesh (a model with a surface): centred on "
               "the part, opened to its width + a margin, backed off until the gripper is "
               "free; `refinement` says what changed (default false)")


def check_parts(form: Any, known: Sequence[str], hint: str = "") -> None:
    """422 naming the unknown parts, or the parts given more than once."""
    keys = list(form.keys())
    unknown = sorted(set(keys) - set(known))
    if unknown:
        raise InvalidInputError(
            f"unknown multipart parts {unknown[:8]} (known: {', '.join(known)}"
            + (f"; {hint}" if hint else "") + ")"
        )
    repeated = sorted({k for k in keys if len(form.getlist(k)) > 1})
    if repeated:
        raise InvalidInputError(f"multipart parts given more than once: {repeated}")


def text(value: Any, key: str) -> str:
    """A text part, or a small file part's content, as text."""
    if isinstance(value, str):
        return value
    value.file.seek(0)
    raw = value.file.read(MAX_TEXT_PART + 1)
    if len(raw) > MAX_TEXT_PART:
        raise InvalidInputError(f"{key}: at most {MAX_TEXT_PART} bytes")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        raise InvalidInputError(f"{key}: expected UTF-8 text") from None


def value(text: str, key: str) -> Any:
    """A field's value: JSON (``[...]``, ``{...}``, a number) or numbers separated by commas
    or spaces (``"200, 150, 320, 280"``)."""
    t = text.strip()
    if not t:
        raise InvalidInputError(f"{key}: empty")
    try:
        return load_json(t.encode())
    except InvalidInputError:
        pass
    parts = [p for p in re.split(r"[,\s]+", t) if p]
    try:
        return [int(p) if re.fullmatch(r"[+-]?\d+", p) else float(p) for p in parts]
    except ValueError:
        raise InvalidInputError(f"{key}: expected JSON or numbers, got {t[:40]!r}") from None


def number(text: str, key: str) -> float | int:
    v = value(text, key)
    if isinstance(v, list) and len(v) == 1:
        v = v[0]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise InvalidInputError(f"{key}: expected a number")
    return v


def stage(svc: Service, upload: Any, key: str, paths: list[Path]) -> Path:
    if upload is None or isinstance(upload, str):
        raise InvalidInputError(f"{key}: expected a file part")
    path = svc.new_upload_path()
    paths.append(path)
    upload.file.seek(0)
    with path.open("wb") as fh:
        shutil.copyfileobj(upload.file, fh, 1024 * 1024)
    if path.stat().st_size == 0:
        raise InvalidInputError(f"{key}: the file is empty")
    return path



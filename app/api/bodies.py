"""Reading request bodies the routes parse themselves: strict JSON (no NaN/Infinity) validated
into a schema, with pydantic's errors turned into one-line InvalidInputError (422) messages.
"""

from __future__ import annotations

import json
from typing import Any

from pydantic import ValidationError
from shapespace.app.api.schemas import CompleteJSON
from shapespace.core.errors import InvalidInputError


def load_json(raw: bytes) -> Any:
    """``raw`` parsed as JSON; InvalidInputError when it is not JSON (or uses NaN/Infinity)."""
    try:
        return json.loads(raw, parse_constant=_reject_constant)
    except (ValueError, RecursionError) as exc:
        raise InvalidInputError(f"the body is not valid JSON: {exc}") from None


def complete_json(raw: bytes) -> CompleteJSON:
    """The JSON body of ``/complete`` validated; InvalidInputError says what is wrong."""
    try:
        return CompleteJSON.model_validate(load_json(raw))
    except ValidationError as exc:
        raise InvalidInputError(pydantic_message(exc)) from None


def _reject_constant(name: str) -> float:
    raise ValueError(f"{name} is not a number JSON allows")


def pydantic_message(exc: Exception) -> str:
    """A pydantic ValidationError as one line: ``loc: msg; ...`` (the first 8)."""
    errors = getattr(exc, "errors", None)
    if not callable(errors):
        return str(exc)
    parts = []
    for err in errors()[:8]:
        loc = ".".join(str(p) for p in err.get("loc", ())) or "body"
        parts.append(f"{loc}: {err.get('msg', 'invalid')}")
    return "; ".join(parts)

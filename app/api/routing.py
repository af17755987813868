"""``StrictRoute``: the route class of every API route. Before FastAPI's own handling it

- answers 422 naming any query parameter the route does not take (a mistyped option must not
  be silently ignored; unknown JSON fields are already 422 through the schemas'
  ``extra="forbid"``), and
- parses a JSON body in a worker thread (strict JSON: no NaN/Infinity), so that a large body
  never blocks the event loop; the body-limit middleware bounds JSON bodies far below the
  cloud limit, so pydantic's validation that follows on the loop is short.
"""

from __future__ import annotations

from collections.abc import Callable, Coroutine
from typing import Any

import anyio.to_thread
from fastapi import Request, Response
from fastapi.routing import APIRoute
from shapespace.app.api.bodies import load_json
from shapespace.core.errors import InvalidInputError


def query_names(dependant: Any) -> set[str]:
    """The query parameter names (aliases) a route's dependency tree takes."""
    names = {f.alias for f in getattr(dependant, "query_params", ())}
    for sub in getattr(dependant, "dependencies", ()):
        names |= query_names(sub)
    return names


def is_json(request: Request) -> bool:
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    return ctype == "application/json" or ctype.endswith("+json")


class StrictRoute(APIRoute):
    """An ``APIRoute`` that refuses unknown query parameters and parses JSON off the loop."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()
        known = query_names(self.dependant)
        takes_body = self.body_field is not None

        async def strict_handler(request: Request) -> Response:
            unknown = sorted(set(request.query_params.keys()) - known)
            if unknown:
                takes = ", ".join(sorted(known)) or "none"
                raise InvalidInputError(
                    f"unknown query parameter{'s' if len(unknown) > 1 else ''} "
                    f"{', '.join(repr(u[:40]) for u in unknown[:8])} (this endpoint takes: "
                    f"{takes})"
                )
            if takes_body and is_json(request):
                raw = await request.body()
                if raw:
                    # Starlette's Request.json() returns this cached value to FastAPI
                    request._json = await anyio.to_thread.run_sync(load_json, raw)
            return await handler(request)

        return strict_handler

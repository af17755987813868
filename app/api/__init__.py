"""The REST API (FastAPI) over :class:`app.service.Service`.

``create_app(models_dir)`` builds the app; on shutdown it stops the fit workers (and closes a
service it created). Every error answers ``{"detail": "<what is wrong>"}`` with 404 (unknown
model or job), 409 (stale grasp version, existing model name), 413 (body over the limit), 415
(unknown cloud/mesh format), 422 (unusable input), 503 (all fit workers busy) or 504 (fit time
limit). Quaternions are ``[w, x, y, z]``; lengths are metres. The API never imports the viewer:
the two front ends meet only in ``app.service``, and ``app.cli.serve`` runs both.

Modules: ``factory`` (create_app), ``schemas`` (bodies), ``errors`` (status mapping,
handlers), ``middleware`` (body limit), ``fit_gate`` (fit admission), ``bodies`` (JSON
parsing), ``paths`` (models/ and static/), ``routes_*`` (one per resource).
"""

from shapespace.app.api.factory import Companion, create_app
from shapespace.app.api.middleware import DEFAULT_MAX_BODY
from shapespace.app.api.paths import DEFAULT_MODELS_DIR, STATIC_DIR

__all__ = ["DEFAULT_MAX_BODY", "DEFAULT_MODELS_DIR", "STATIC_DIR", "Companion", "create_app"]

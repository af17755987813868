"""Where the package's data folders are: ``models/`` (the shipped models, read-only: edits go
to the user's models folder, ``app.service.user_data``) and
``static/`` (the index page), beside ``app/`` in the repository, and beside
``shapespace/app`` (as ``shapespace/models``, ``shapespace/static``) in an installed wheel.
"""

from __future__ import annotations

from pathlib import Path

# this file is <root>/app/api/paths.py: parents[2] is <root> (the repo, or site-packages/shapespace)
ROOT = Path(__file__).resolve().parents[2]
DEFAULT_MODELS_DIR = ROOT / "models"
STATIC_DIR = ROOT / "static"

"""Where user data lives: the shipped models are read-only; edits and trained models go to the
user's models folder, which overlays the shipped ones (a user model of the same name wins).

The user's models folder is, in this order: the ``--models DIR`` a front end was given, the
``SHAPESPACE_MODELS`` environment variable, or ``platformdirs.user_data_dir("shapespace")/
models`` (``~/.local/share/shapespace/models`` on Linux; ``XDG_DATA_HOME`` is honoured). It is
created on the first write, never merely by reading.

Saving grasps of a shipped model first copies its folder into the user's folder
(:func:`copy_model_folder`: a temporary sibling renamed into place, so a reader never sees a
half-copied model), then saves there; the shipped folder is never written.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

from shapespace.core.errors import ConflictError

ENV_MODELS = "SHAPESPACE_MODELS"
SOURCES = ("shipped", "user")


def user_models_dir() -> Path:
    """The user's models folder: ``$SHAPESPACE_MODELS`` or the platform's user data folder."""
    env = os.environ.get(ENV_MODELS)
    if env:
        return Path(env).expanduser()
    import platformdirs

    return Path(platformdirs.user_data_dir("shapespace")) / "models"


def shipped_models_dir() -> Path:
    """The folder of the models shipped with the package (read-only)."""
    from shapespace.core.space.store import SHIPPED_MODELS_DIR

    return SHIPPED_MODELS_DIR


def copy_model_folder(src: Path, dest_root: Path) -> Path:
    """Copy the model folder ``src`` to ``dest_root/<src.name>`` atomically and return it.

    The files are copied into a temporary sibling and renamed into place; they get the mode
    the umask gives (not the source's, which may be read-only). ``ConflictError`` when the
    destination exists already.
    """
    dest_root.mkdir(parents=True, exist_ok=True)
    dest = dest_root / src.name
    if dest.exists():
        raise ConflictError(f"{dest} exists already")
    tmp = Path(tempfile.mkdtemp(prefix=f".{src.name}.", suffix=".tmp", dir=dest_root))
    try:
        tmp.rmdir()  # copytree makes it again
        shutil.copytree(src, tmp, copy_function=shutil.copyfile)
        os.replace(tmp, dest)  # fails if dest appeared meanwhile (a non-empty folder)
    except OSError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if dest.exists():
            raise ConflictError(f"{dest} exists already") from exc
        raise
    return dest

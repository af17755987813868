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


def _model_folders(root: Path) -> dict[str, Path]:
    """The model folders under ``root`` by name (valid names, no hidden or temporary ones)."""
    from .validation import is_name

    if not root.is_dir():
        return {}
    return {d.name: d for d in sorted(root.iterdir())
            if d.is_dir() and not d.name.startswith(".") and is_name(d.name)
            and (d / "model.json").is_file()}


def model_copies(user_dir: Path | None = None) -> list[dict[str, object]]:
    """Every model a name resolves to, the user's copy first (as ``serve`` and the CLI load
    them): ``{name, source, folder, shadows}`` sorted by name; ``source`` is the copy used
    (``"user"`` or ``"shipped"``), ``shadows`` whether a user copy hides a shipped model of
    its name (``shapespace models reset NAME`` drops it)."""
    user = _model_folders(user_models_dir() if user_dir is None else Path(user_dir))
    shipped = _model_folders(shipped_models_dir())
    rows = []
    for name in sorted(set(user) | set(shipped)):
        source = "user" if name in user else "shipped"
        folder = user[name] if name in user else shipped[name]
        rows.append({"name": name, "source": source, "folder": str(folder),
                     "shadows": name in user and name in shipped})
    return rows


def drop_user_copy(name: str, user_dir: Path | None = None, *, only_copy: bool = False) -> Path:
    """Remove the user's copy of model ``name`` (edited grasps, or a model trained there) and
    return the folder removed; the shipped model of that name is used again from then on.

    ``NotFoundError`` when the user's folder has no model ``name`` (names are looked up, never
    joined into a path unchecked); ``ConflictError`` when there is no shipped model of that
    name, unless ``only_copy`` (then the model is gone for good). The folder is first renamed
    to a hidden sibling (so no reader sees half a model), then deleted. A running ``serve``
    keeps what it loaded until it restarts.
    """
    from shapespace.core.errors import NotFoundError

    root = user_models_dir() if user_dir is None else Path(user_dir)
    user = _model_folders(root)
    if not isinstance(name, str) or name not in user:
        raise NotFoundError(f"no user copy of model {name!r} in {root} "
                            f"(user models: {', '.join(sorted(user)) or 'none'})")
    if name not in _model_folders(shipped_models_dir()) and not only_copy:
        raise ConflictError(f"{user[name]} is the only copy of model {name!r} (no shipped model "
                            "of that name): removing it deletes the model; confirm to do so")
    doomed = Path(tempfile.mkdtemp(prefix=f".{name}.", suffix=".removing", dir=root))
    doomed.rmdir()
    os.replace(user[name], doomed)
    shutil.rmtree(doomed, ignore_errors=True)
    return user[name]


def source_of(folder: Path) -> str:
    """``"shipped"`` for a folder inside the shipped models, else ``"user"`` (the user's
    models folder, or any folder given by path)."""
    inside = Path(folder).resolve().is_relative_to(shipped_models_dir().resolve())
    return "shipped" if inside else "user"

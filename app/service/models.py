"""The loaded models: one registry keyed by validated name (client input is never joined into
a path), and the read-only queries on them (list, info, canonical, shape, interpolate).

Two folders: the user's models folder (``models_dir``: edits and trained models go there) over
the read-only shipped models (``shipped_dir``, optional); a user model of the same name wins
(``user_data.py``). Every entry knows its ``source`` (``"shipped"`` or ``"user"``) and folder.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from shapespace.core.errors import NotFoundError, ShapespaceError

from .events import Listeners
from .output import finite_or_raise, flatten_grasps, jsonable, rows
from .validation import is_name, validate_alpha, validate_latent

log = logging.getLogger("shapespace.service")

GRASPS_FILE = "grasps.json"


@dataclass
class ModelEntry:
    """A loaded model with its folder and its (cached) grasp annotations.

    ``grasps_version`` and ``grasps`` change together under ``lock`` (see ``grasps.py``).
    """

    model: Any  # core.space.ShapeModel
    folder: Path
    grasps_version: int
    grasps: tuple  # tuple[core.data.grasps.Grasp, ...]
    lock: threading.Lock
    source: str = "user"  # "shipped" (read-only) or "user"; folder and source change together

    def stamp(self) -> float:
        """Modification time of the model's arrays (0.0 if unreadable): a worker's cache key."""
        try:
            return (self.folder / "arrays.npz").stat().st_mtime
        except OSError:
            return 0.0


class ModelRegistry:
    """Model folders under ``models_dir`` loaded once, by name. Thread-safe.

    ``load_all()`` loads every valid folder (those that fail are logged and skipped);
    ``add_folder`` adds one more (a trained model) and notifies ``"model_added"``.
    """

    def __init__(
        self, models_dir: Path, events: Listeners, shipped_dir: Path | None = None
    ) -> None:
        self.models_dir = models_dir
        self.shipped_dir = shipped_dir
        self._events = events
        self._lock = threading.Lock()
        self._models: dict[str, ModelEntry] = {}
        # user folder -> arrays.npz mtime when last loaded (or tried): what refresh() skips
        self._seen: dict[Path, float] = {}
        # one folder scan or load at a time: the watch thread, a request and a finished
        # training job seeing a new folder at once would each load (and announce) it.
        # Re-entrant: a scan loads through add_folder. Listeners are called outside it.
        self._refresh_lock = threading.RLock()

    # ------------------------------------------------------------------ loading

    def load_all(self) -> None:
        """The shipped models, then the user's (a user model of the same name replaces the
        shipped one)."""
        roots = []
        if self.shipped_dir is not None and self.shipped_dir.resolve() != self.models_dir.resolve():
            roots.append((self.shipped_dir, "shipped"))
        roots.append((self.models_dir, "user"))
        if not any(root.is_dir() for root, _ in roots):
            log.warning("models folder %s does not exist; starting with no models", self.models_dir)
            return
        for root, source in roots:
            if not root.is_dir():
                continue
            for folder in sorted(p for p in root.iterdir() if p.is_dir()):
                if folder.name.startswith("."):
                    continue  # temporary folders of an interrupted copy or save
                if not is_name(folder.name):
                    log.warning("skipping %s: not a valid model name", folder)
                    continue
                try:
                    self.add_folder(folder, notify=False, source=source)
                except (ShapespaceError, OSError, ValueError) as exc:
                    log.warning("skipping model folder %s: %s", folder, exc)

    def add_folder(self, folder: Path, *, notify: bool = True, source: str = "user",
                   if_changed: bool = False) -> str:
        """Load the model folder ``folder`` (and its grasps) under its folder name;
        ``source`` says whose it is (``"shipped"``: read-only). ``if_changed``: not again
        when a folder scan has already loaded this version of it (a training job's result the
        watch found first)."""
        from shapespace.core.data.grasps import read_grasp_file
        from shapespace.core.space import load_model

        name = folder.name
        with self._refresh_lock:
            if source == "user":
                stamp = _arrays_mtime(folder)
                if if_changed and self._seen.get(folder.resolve()) == stamp:
                    with self._lock:
                        if name in self._models and self._models[name].folder == folder:
                            return name
                self._seen[folder.resolve()] = stamp
            model = load_model(folder)
            gpath = folder / GRASPS_FILE
            version, grasps = read_grasp_file(gpath) if gpath.exists() else (0, ())
            with self._lock:
                self._models[name] = ModelEntry(
                    model, folder, int(version), tuple(grasps), threading.Lock(), source
                )
        log.info("loaded %s model %s (%s, q=%d, M=%d) from %s", source, name, model.category,
                 model.q, model.points, folder)
        if notify:
            self._events.notify("model_added", name)
        return name

    def refresh(self) -> list[str]:
        """Load the user's model folders that appeared or were rewritten since they were last
        loaded (a model the CLI trained into the folder while the service runs), notifying
        ``"model_added"`` for each; the names loaded. A folder that fails to load is logged
        once per version of its arrays."""
        root = self.models_dir
        if not root.is_dir():
            return []
        loaded = []
        with self._refresh_lock:
            for folder in sorted(p for p in root.iterdir() if p.is_dir()):
                if folder.name.startswith(".") or not is_name(folder.name):
                    continue
                stamp = _arrays_mtime(folder)
                if stamp == 0.0 or self._seen.get(folder.resolve()) == stamp:
                    continue
                try:
                    loaded.append(self.add_folder(folder, source="user", notify=False))
                except (ShapespaceError, OSError, ValueError) as exc:
                    log.warning("skipping model folder %s: %s", folder, exc)
        for name in loaded:  # outside the lock: a listener may ask the registry for more
            self._events.notify("model_added", name)
        return loaded

    def watch(self, interval_s: float) -> Callable[[], None]:
        """Call ``refresh`` every ``interval_s`` in a daemon thread (a model trained by the
        CLI shows without a restart); returns the function that stops it."""
        stop = threading.Event()

        def loop() -> None:
            while not stop.wait(interval_s):
                try:
                    self.refresh()
                except Exception:  # a watcher never takes the service down
                    log.exception("model folder watch failed")

        threading.Thread(target=loop, name="shapespace-model-watch", daemon=True).start()
        return stop.set

    # ------------------------------------------------------------------ lookup

    def entry(self, name: Any) -> ModelEntry:
        """The entry of a loaded model; ``NotFoundError`` otherwise."""
        # an invalid name cannot name a loaded model: same answer as an unknown one
        with self._lock:
            entry = self._models.get(name) if isinstance(name, str) else None
        if entry is None:
            raise NotFoundError(f"unknown model {name!r}")
        return entry

    def make_user_copy(self, e: ModelEntry) -> None:
        """Copy the shipped model of entry ``e`` into the user's folder and point ``e`` at the
        copy (the caller holds ``e.lock``). No-op for a user model."""
        from .user_data import copy_model_folder

        if e.source != "shipped":
            return
        # a folder of that name in the user's folder that did not load (broken, or made by
        # another process since) is never overwritten: ConflictError
        with self._refresh_lock:  # a scan between the copy and the mark would load it again
            dest = copy_model_folder(e.folder, self.models_dir)
            self._seen[dest.resolve()] = _arrays_mtime(dest)  # the same model: refresh() skips it
        log.info("copied shipped model %s to %s (edits go there)", e.folder.name, dest)
        e.folder, e.source = dest, "user"

    def copy_of(self, name: str) -> dict[str, str]:
        """``{source, folder}``: which copy of model ``name`` is loaded (``NotFoundError``)."""
        e = self.entry(name)
        with e.lock:
            return {"source": e.source, "folder": str(e.folder)}

    def has(self, name: str) -> bool:
        with self._lock:
            return name in self._models

    def names(self) -> list[str]:
        with self._lock:
            return sorted(self._models)

    # ------------------------------------------------------------------ queries

    def list_models(self) -> list[dict[str, Any]]:
        """``[{name, category, instances, q, points}]`` sorted by name."""
        with self._lock:
            entries = sorted(self._models.items())
        return [
            {
                "name": name,
                "category": str(e.model.category),
                "instances": len(e.model.instances),
                "q": int(e.model.q),
                "points": int(e.model.points),
                "source": e.source,
            }
            for name, e in entries
        ]

    def model_info(self, name: str) -> dict[str, Any]:
        """Card, latent spreads, explained variance and the training instances' latents."""
        e = self.entry(name)
        m = e.model
        with e.lock:
            source, folder = e.source, str(e.folder)
        return {
            "name": name,
            "source": source,
            "folder": folder,
            "category": str(m.category),
            "q": int(m.q),
            "points": int(m.points),
            "instances": [str(s) for s in m.instances],
            "latent_std": [float(v) for v in m.latent_std],
            "explained_variance": [float(v) for v in m.explained_variance],
            "training_latents": {
                str(inst): [float(v) for v in row]
                for inst, row in zip(m.instances, np.asarray(m.training_latents), strict=False)
            },
            "grasps_version": e.grasps_version,
            "card": jsonable(m.card),
        }

    def canonical(self, name: str) -> dict[str, Any]:
        """``{name, points (M, 3), grasps}``: the canonical shape in metres."""
        from shapespace.core.data.grasps import grasps_to_json
        from shapespace.core.space import canonical_shape

        e = self.entry(name)
        return {
            "name": name,
            "points": rows(canonical_shape(e.model)),
            "grasps": grasps_to_json(e.grasps),
        }

    def shape(self, name: str, latent: Any) -> dict[str, Any]:
        """``{latent, points (M, 3), grasps}``: the deformed canonical for ``latent`` ``(q,)``
        and the model's grasps warped onto it (canonical frame, metres)."""
        e = self.entry(name)
        return _shape_of(e, validate_latent(e.model.q, latent))

    def interpolate(self, name: str, a: Any, b: Any, alpha: Any) -> dict[str, Any]:
        """Shape at ``(1 - alpha) a + alpha b``; ``a``/``b`` are instance names or latents."""
        from shapespace.core.space import instance_latent
        from shapespace.core.space import interpolate as core_interpolate

        e = self.entry(name)
        alpha = validate_alpha(alpha)

        def end(v: Any, key: str) -> np.ndarray:
            if isinstance(v, str):
                if v not in e.model.instances:
                    raise NotFoundError(f"{key}: unknown instance {v!r} of model {name!r}")
                return np.asarray(instance_latent(e.model, v), dtype=float)
            return validate_latent(e.model.q, v)

        xa, xb = end(a, "a"), end(b, "b")
        x = np.asarray(core_interpolate(e.model, xa, xb, float(alpha)), dtype=float)
        out = _shape_of(e, x)
        out["alpha"] = float(alpha)
        return out


def _arrays_mtime(folder: Path) -> float:
    """Modification time of a model folder's arrays (0.0 if unreadable)."""
    try:
        return (folder / "arrays.npz").stat().st_mtime
    except OSError:
        return 0.0


def _shape_of(e: ModelEntry, x: np.ndarray) -> dict[str, Any]:
    """``{latent, points (M, 3), grasps}`` of entry ``e`` at latent ``x`` ``(q,)``."""
    from shapespace.core.data.grasps import grasps_to_json
    from shapespace.core.grasping.warp import warp_poses
    from shapespace.core.space import deform

    with np.errstate(all="ignore"):
        points = finite_or_raise(np.asarray(deform(e.model, x), dtype=float), "the shape")
        grasps = warp_poses(e.model, x, e.grasps) if e.grasps else ()
    out = grasps_to_json(grasps)
    finite_or_raise(np.asarray(flatten_grasps(out), dtype=float), "a warped grasp")
    return {"latent": [float(v) for v in x], "points": rows(points), "grasps": out}

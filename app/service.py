"""The service layer: the one object both front ends (REST API, viser viewer) call.

``Service(models_dir)`` loads every model folder under ``models_dir`` once, keeps them in a
dict keyed by validated name (client input is never joined into a path), and offers:

- ``list_models()``, ``model_info(name)``, ``get_model(name) -> ShapeModel`` (for the viewer's
  fast in-process slider path), ``canonical(name)``, ``shape(name, latent)``,
  ``interpolate(name, a, b, alpha)``;
- ``complete(name, points, options)`` / ``complete_bytes(name, data, filename, fmt, options)``:
  shape inference in a pool of worker *processes* (``max_concurrent_fits`` of them): at most that
  many fits run at once, a caller waits at most ``queue_timeout_s`` for a free worker
  (``ServiceBusyError``), and a fit running past ``fit_timeout_s`` is killed
  (``FitTimeoutError``) — a killed process cannot leave the server hung;
- ``get_grasps(name) -> (version, grasps_json)``, ``put_grasps(name, grasps_json,
  expected_version) -> new_version`` (validated, atomic, ``ConflictError`` when stale),
  ``warp(name, latent, poses, ...)``;
- ``start_training(name, category, files, params) -> job_id`` (background thread; uploads are
  written under generated names such as ``mesh_000.ply``) and ``job(job_id)``;
- ``add_listener(callback)``: ``callback(event, name)`` for ``"grasps"`` (grasps of model
  ``name`` changed), ``"model_added"`` (model ``name`` loaded), ``"job"`` (job ``name`` changed
  state). Called from whatever thread made the change; exceptions in listeners are logged.

Every method returns JSON-ready plain Python (lists of floats, no numpy, no NaN), so the API can
return it unchanged. Errors are ``core.errors`` types plus the few below.
"""

from __future__ import annotations

import logging
import math
import os
import queue
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
import traceback
import uuid
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
from shapespace.core.errors import (
    ConflictError,
    InvalidInputError,
    ModelFormatError,
    NotFoundError,
    ShapespaceError,
    UnsupportedFormatError,
)
from shapespace.core.shape_space import TrainParams

log = logging.getLogger("shapespace.service")

MODEL_NAME = re.compile(r"^[a-z0-9][a-z0-9_-]{0,63}$")
JOB_ID = re.compile(r"^[0-9a-f]{32}$")
MESH_EXTENSIONS = ("obj", "ply", "stl", "off", "glb")
MAX_LATENT_ABS = 1e4  # far beyond any sensible latent; keeps deformations finite
MAX_ALPHA_ABS = 100.0
MAX_COORD_ABS = 1e6  # metres; rejects absurd inputs before they overflow
MAX_POSES = 4096
MAX_JOBS_KEPT = 64
MAX_TRAINING_FILES = 256
GRASPS_FILE = "grasps.json"

Listener = Callable[[str, str], None]


class ServiceBusyError(ShapespaceError):
    """All fit workers are busy and none became free in time. HTTP 503."""


class FitTimeoutError(ShapespaceError):
    """A fit ran past the per-request time limit and was stopped. HTTP 504."""


class PayloadTooLargeError(ShapespaceError):
    """An upload is larger than ``max_upload_bytes``. HTTP 413."""


class FitFailedError(ShapespaceError):
    """The fit worker crashed (a bug, not bad input). HTTP 500."""


@dataclass(frozen=True)
class CompleteOptions:
    """Per-request options of ``complete``; ``None`` keeps the ``InferenceParams`` default.

    ``estimate_scale``: fit a uniform scale too; ``starts``: number of starting rotations;
    ``max_iterations``: per start; ``energy``: ``"cpd"`` or ``"paper"``; ``rotations``:
    ``"yaw"`` (starts about the up axis: the object stands upright) or ``"full"`` (starts over
    all of SO(3), for clouds in any orientation; about 6x slower); ``retry``: with yaw starts,
    redo a poor fit with tilted starts (default true; false bounds the latency of objects
    known to stand upright); ``occlusion``: on a partial view, leave the shape's points hidden
    behind the observed surface out of the refinement (default true); ``viewpoint``: the
    sensor's position in the cloud's frame, metres (``[0, 0, 0]`` for camera coordinates;
    default: estimated from the fit).
    """

    estimate_scale: bool | None = None
    starts: int | None = None
    max_iterations: int | None = None
    energy: str | None = None
    rotations: str | None = None
    retry: bool | None = None
    occlusion: bool | None = None
    viewpoint: tuple[float, float, float] | None = None

    def validated(self) -> CompleteOptions:
        if self.viewpoint is not None:
            from shapespace.core.inference import validate_viewpoint

            vp = validate_viewpoint(self.viewpoint)
            if max(abs(v) for v in vp) > MAX_COORD_ABS:
                raise InvalidInputError(f"viewpoint: beyond {MAX_COORD_ABS:g} m")
            if vp != self.viewpoint:
                return replace(self, viewpoint=vp).validated()
        for key in ("estimate_scale", "retry", "occlusion"):
            v = getattr(self, key)
            if v is not None and not isinstance(v, bool):
                raise InvalidInputError(f"{key} must be true or false")
        for key, lo, hi in (("starts", 1, 64), ("max_iterations", 1, 1000)):
            v = getattr(self, key)
            if v is not None and (
                isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi
            ):
                raise InvalidInputError(f"{key} must be an integer in [{lo}, {hi}]")
        if self.energy is not None and self.energy not in ("cpd", "paper"):
            raise InvalidInputError("energy must be 'cpd' or 'paper'")
        if self.rotations is not None and self.rotations not in ("yaw", "full"):
            raise InvalidInputError("rotations must be 'yaw' or 'full'")
        return self

    def as_params(self) -> dict[str, Any]:
        """The ``InferenceParams`` overrides (only the options that were set)."""
        out = {
            f.name: getattr(self, f.name) for f in fields(self)
            if getattr(self, f.name) is not None and f.name != "retry"
        }
        if self.retry is False:
            out["retry_quality"] = None
        return out


@dataclass(frozen=True)
class TrainingOptions:
    """Options of ``start_training`` (a subset of ``core.shape_space.TrainParams``)."""

    points: int = 500
    canonical: str = "auto"
    variance: float = TrainParams.variance
    components: int | None = None
    beta: float = TrainParams.beta
    lam: float = TrainParams.lam
    max_iterations: int = 150

    def validated(self) -> TrainingOptions:
        def _int(v: Any, lo: int, hi: int, key: str) -> None:
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                raise InvalidInputError(f"{key} must be an integer in [{lo}, {hi}]")

        def _float(v: Any, lo: float, hi: float, key: str) -> None:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not lo < v <= hi:
                raise InvalidInputError(f"{key} must be a number in ({lo}, {hi}]")

        _int(self.points, 50, 5000, "points")
        _int(self.max_iterations, 1, 1000, "max_iterations")
        if self.components is not None:
            _int(self.components, 1, 256, "components")
        _float(self.variance, 0.0, 1.0, "variance")
        _float(self.beta, 0.0, 100.0, "beta")
        _float(self.lam, 0.0, 1e6, "lam")
        if not isinstance(self.canonical, str) or not (
            self.canonical == "auto" or MODEL_NAME.match(self.canonical)
        ):
            raise InvalidInputError("canonical must be 'auto' or an instance name")
        return self


@dataclass
class _Entry:
    """A loaded model with its folder and its (cached) grasp annotations."""

    model: Any  # core.shape_space.ShapeModel
    folder: Path
    grasps_version: int
    grasps: tuple  # tuple[core.grasps.Grasp, ...]
    lock: threading.Lock


@dataclass
class _Job:
    id: str
    name: str
    category: str
    state: str = "queued"  # queued | running | done | failed
    progress: float = 0.0
    stage: str = "queued"
    result: dict[str, Any] | None = None
    error: str | None = None
    created: float = 0.0
    finished: float | None = None

    def as_json(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "name": self.name,
            "category": self.category,
            "state": self.state,
            "progress": round(float(self.progress), 4),
            "stage": self.stage,
            "result": self.result,
            "error": self.error,
        }


# ----------------------------------------------------------------------------- validation


def validate_model_name(name: Any) -> str:
    """``name`` if it matches ``MODEL_NAME``, else ``InvalidInputError``."""
    if not isinstance(name, str) or not MODEL_NAME.match(name):
        raise InvalidInputError(
            "model name must be 1-64 characters of a-z, 0-9, '_' or '-', starting with a letter "
            "or digit"
        )
    return name


def _numbers(value: Any, where: str) -> np.ndarray:
    """A flat list of finite non-boolean numbers as ``(n,)`` float64."""
    if isinstance(value, np.ndarray):
        arr = np.asarray(value, dtype=float).ravel()
    else:
        if not isinstance(value, (list, tuple)) or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in value
        ):
            raise InvalidInputError(f"{where}: expected a list of numbers")
        arr = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{where}: numbers must be finite")
    return arr


def validate_points(points: Any, where: str = "points") -> np.ndarray:
    """``(N, 3)`` finite float64 (at least 10 points) from a list of triples or an array.

    Checked here, before a fit worker is taken: the fit's own checks
    (``core.inference.validate_observation``: shape, size, finite, extent) plus JSON's list
    form and a bound on the coordinates.
    """
    from shapespace.core.inference import validate_observation

    if not isinstance(points, np.ndarray):
        if not isinstance(points, (list, tuple)) or not all(
            isinstance(p, (list, tuple))
            and len(p) == 3
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in p)
            for p in points
        ):
            raise InvalidInputError(f"{where}: expected a list of [x, y, z] number triples")
    try:
        arr = validate_observation(points)
    except InvalidInputError as exc:
        raise InvalidInputError(f"{where}: {exc}") from None
    if np.abs(arr).max() > MAX_COORD_ABS:
        raise InvalidInputError(f"{where}: coordinates beyond {MAX_COORD_ABS:g} m")
    return arr


def _scalar(value: Any, where: str) -> float:
    """A finite real number (Python or numpy; never a boolean) as ``float``."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(
        value, (int, float, np.integer, np.floating)
    ):
        raise InvalidInputError(f"{where}: expected a number")
    v = float(value)
    if not math.isfinite(v):
        raise InvalidInputError(f"{where}: expected a finite number")
    return v


def _check_pose_bounds(poses: Sequence[Any], where: str) -> None:
    """Positions within ``MAX_COORD_ABS`` and parameters within 1e9, so warps stay finite."""
    for i, p in enumerate(poses):
        if np.abs(p.position).max() > MAX_COORD_ABS:
            raise InvalidInputError(f"{where}[{i}].position: beyond {MAX_COORD_ABS:g} m")
        if any(abs(v) > 1e9 for v in p.params.values()):
            raise InvalidInputError(f"{where}[{i}].params: values beyond 1e9")


def _finite_or_raise(arr: np.ndarray, what: str) -> np.ndarray:
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{what} is not finite (the input is too extreme)")
    return arr


def _rows(arr: np.ndarray) -> list[list[float]]:
    return np.asarray(arr, dtype=float).tolist()


# ----------------------------------------------------------------------------- fit workers


def _fit_worker_main(conn: Any) -> None:
    """Worker process loop: ``(folder, stamp, points, overrides)`` in, result or error out.

    Loaded models are cached by folder and file stamp, so a worker loads each model once.
    """
    from shapespace.core.inference import InferenceParams, infer
    from shapespace.core.shape_space import load_model

    cache: dict[str, tuple[float, Any]] = {}
    known = {f.name for f in fields(InferenceParams)}
    while True:
        try:
            request = conn.recv()
        except (EOFError, OSError):
            return
        if request is None:
            return
        folder, stamp, points, overrides = request
        try:
            hit = cache.get(folder)
            if hit is None or hit[0] != stamp:
                cache[folder] = (stamp, load_model(Path(folder)))
            model = cache[folder][1]
            params = replace(
                InferenceParams(), **{k: v for k, v in overrides.items() if k in known}
            )
            r = infer(model, points, params)
            reply: tuple = (
                "ok",
                {
                    "latent": np.asarray(r.latent, dtype=float),
                    "rotation": np.asarray(r.rotation, dtype=float),
                    "translation": np.asarray(r.translation, dtype=float),
                    "scale": float(r.scale),
                    "energy": float(r.energy),
                    "sigma2": float(r.sigma2),
                    "fit_quality": float(r.fit_quality),
                    "iterations": int(r.iterations),
                    "seconds": float(r.seconds),
                    "start": str(r.start),
                    "notes": [str(n) for n in r.notes],
                    "energy_gap": None if r.energy_gap is None else float(r.energy_gap),
                    "ambiguous": bool(r.ambiguous),
                    "completed": np.asarray(r.completed, dtype=float),
                },
            )
        except ShapespaceError as exc:
            reply = ("error", type(exc).__name__, str(exc))
        except Exception:  # a bug in core: report it, keep the worker alive
            reply = ("crash", traceback.format_exc(limit=8))
        try:
            conn.send(reply)
        except (EOFError, OSError):
            return


_ERROR_TYPES: dict[str, type[ShapespaceError]] = {
    "InvalidInputError": InvalidInputError,
    "UnsupportedFormatError": UnsupportedFormatError,
    "NotFoundError": NotFoundError,
    "ModelFormatError": ModelFormatError,
    "ConflictError": ConflictError,
}


def _fit_worker_entry(fd: int) -> None:
    """Entry point of a worker process started by :class:`_Worker` (``fd``: its socket)."""
    from multiprocessing.connection import Connection

    os.dup2(2, 1)  # stray prints go to stderr, never into the protocol
    _fit_worker_main(Connection(fd))


class _Worker:
    """One fit worker process (started lazily, killed and replaced after a timeout).

    A plain ``python -c`` subprocess talking over a socket pair, not ``multiprocessing``'s
    spawn/forkserver: those re-import the parent's ``__main__``, which breaks callers whose
    script has no ``if __name__ == "__main__"`` guard, and fork is unsafe in a threaded server.
    """

    def __init__(self) -> None:
        self._proc: subprocess.Popen | None = None
        self._conn: Any = None

    def _ensure(self) -> None:
        if self._proc is not None and self._proc.poll() is None:
            return
        self.kill()
        from multiprocessing.connection import Connection

        ours, theirs = socket.socketpair()
        env = dict(os.environ)
        env.setdefault("OMP_NUM_THREADS", "1")  # one fit per core; no oversubscription
        env.setdefault("OPENBLAS_NUM_THREADS", "1")
        env.setdefault("MKL_NUM_THREADS", "1")
        try:
            self._proc = subprocess.Popen(
                [
                    sys.executable,
                    "-c",
                    "import sys; from shapespace.app.service import _fit_worker_entry; "
                    "_fit_worker_entry(int(sys.argv[1]))",
                    str(theirs.fileno()),
                ],
                pass_fds=(theirs.fileno(),),
                stdin=subprocess.DEVNULL,
                env=env,
                close_fds=True,
            )
        finally:
            theirs.close()
        self._conn = Connection(ours.detach())

    def run(self, request: tuple, timeout_s: float) -> tuple:
        self._ensure()
        try:
            self._conn.send(request)
            if not self._conn.poll(timeout_s):
                self.kill()
                raise FitTimeoutError(f"the fit took longer than {timeout_s:g} s and was stopped")
            return self._conn.recv()
        except (EOFError, OSError) as exc:
            self.kill()
            raise FitFailedError("the fit worker exited unexpectedly") from exc

    def kill(self) -> None:
        if self._proc is not None:
            try:
                if self._proc.poll() is None:
                    self._proc.kill()
                self._proc.wait(timeout=5)
            except (OSError, subprocess.TimeoutExpired):
                pass
        if self._conn is not None:
            try:
                self._conn.close()
            except OSError:
                pass
        self._proc = self._conn = None

    def stop(self) -> None:
        if self._proc is not None and self._proc.poll() is None and self._conn is not None:
            try:
                self._conn.send(None)
                self._proc.wait(timeout=2)
            except (OSError, subprocess.TimeoutExpired):
                pass
        self.kill()

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None and self._proc.poll() is None else None


# ----------------------------------------------------------------------------- the service


class Service:
    """Loaded shape models plus the operations on them; thread-safe.

    ``models_dir``: a folder of model folders (``<name>/arrays.npz``, ``model.json``,
    optional ``grasps.json``); folders that fail to load are logged and skipped.
    ``max_concurrent_fits``: number of fit worker processes; ``queue_timeout_s``: how long a
    ``complete`` call waits for a free one; ``fit_timeout_s``: per-fit time limit;
    ``max_upload_bytes``: limit of one uploaded cloud / the sum of a training upload;
    ``jobs_dir``: where training uploads are staged (a private temp folder by default).
    """

    def __init__(
        self,
        models_dir: Path | str,
        *,
        max_concurrent_fits: int = 2,
        fit_timeout_s: float = 30.0,
        max_upload_bytes: int = 64 * 1024 * 1024,
        jobs_dir: Path | str | None = None,
        queue_timeout_s: float = 10.0,
        max_training_jobs: int = 1,
        default_model: str | None = "mug",
    ) -> None:
        if max_concurrent_fits < 1:
            raise ValueError("max_concurrent_fits must be >= 1")
        self.models_dir = Path(models_dir).resolve()
        self.default_model = default_model  # what a new viewer tab shows first, if loaded
        self.max_concurrent_fits = int(max_concurrent_fits)
        self.fit_timeout_s = float(fit_timeout_s)
        self.max_upload_bytes = int(max_upload_bytes)
        self.queue_timeout_s = float(queue_timeout_s)
        self._own_jobs_dir = jobs_dir is None
        self.jobs_dir = (
            Path(tempfile.mkdtemp(prefix="shapespace-jobs-"))
            if jobs_dir is None
            else Path(jobs_dir)
        )
        self.jobs_dir.mkdir(parents=True, exist_ok=True)

        self._lock = threading.RLock()
        self._models: dict[str, _Entry] = {}
        self._jobs: dict[str, _Job] = {}
        self._reserved: set[str] = set()  # names of models being trained
        self._listeners: list[Listener] = []
        self._training_slots = threading.BoundedSemaphore(max(1, int(max_training_jobs)))
        self._idle: queue.Queue[_Worker] = queue.Queue()
        self._workers = [_Worker() for _ in range(self.max_concurrent_fits)]
        for w in self._workers:
            self._idle.put(w)
        self._running_fits = 0
        self._load_all()

    # ------------------------------------------------------------------ lifecycle

    def _load_all(self) -> None:
        if not self.models_dir.is_dir():
            log.warning("models folder %s does not exist; starting with no models", self.models_dir)
            return
        for folder in sorted(p for p in self.models_dir.iterdir() if p.is_dir()):
            if not MODEL_NAME.match(folder.name):
                log.warning("skipping %s: not a valid model name", folder)
                continue
            try:
                self._add_folder(folder, notify=False)
            except (ShapespaceError, OSError, ValueError) as exc:
                log.warning("skipping model folder %s: %s", folder, exc)

    def _add_folder(self, folder: Path, *, notify: bool = True) -> str:
        from shapespace.core.grasps import read_grasp_file
        from shapespace.core.shape_space import load_model

        model = load_model(folder)
        gpath = folder / GRASPS_FILE
        version, grasps = read_grasp_file(gpath) if gpath.exists() else (0, ())
        name = folder.name
        with self._lock:
            self._models[name] = _Entry(
                model, folder, int(version), tuple(grasps), threading.Lock()
            )
        log.info("loaded model %s (%s, q=%d, M=%d)", name, model.category, model.q, model.points)
        if notify:
            self._notify("model_added", name)
        return name

    def warm_up(self) -> None:
        """Start the fit worker processes now instead of on the first fit."""
        for w in self._workers:
            w._ensure()

    def stop_workers(self) -> None:
        """Stop the fit worker processes (they restart on the next fit)."""
        for w in self._workers:
            w.stop()

    def close(self) -> None:
        """Stop the fit workers and remove the private jobs folder. Idempotent; the service
        stays usable (workers and the folder are made again when needed)."""
        self.stop_workers()
        if self._own_jobs_dir:
            shutil.rmtree(self.jobs_dir, ignore_errors=True)

    def __enter__(self) -> Service:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ listeners

    def add_listener(self, callback: Listener) -> Callable[[], None]:
        """Call ``callback(event, name)`` on changes; returns a function that unsubscribes."""
        with self._lock:
            self._listeners.append(callback)

        def remove() -> None:
            with self._lock:
                if callback in self._listeners:
                    self._listeners.remove(callback)

        return remove

    def _notify(self, event: str, name: str) -> None:
        with self._lock:
            listeners = list(self._listeners)
        for cb in listeners:
            try:
                cb(event, name)
            except Exception:  # a broken listener must not break the service
                log.exception("listener %r failed on %s %s", cb, event, name)

    # ------------------------------------------------------------------ models

    def _entry(self, name: Any) -> _Entry:
        # an invalid name cannot name a loaded model: same answer as an unknown one
        with self._lock:
            entry = self._models.get(name) if isinstance(name, str) else None
        if entry is None:
            raise NotFoundError(f"unknown model {name!r}")
        return entry

    def get_model(self, name: str) -> Any:
        """The loaded ``ShapeModel`` (immutable; for fast in-process use by the viewer)."""
        return self._entry(name).model

    def model_names(self) -> list[str]:
        with self._lock:
            return sorted(self._models)

    def default_model_name(self) -> str | None:
        """``default_model`` if it is loaded, else the first model by name (None: no models)."""
        names = self.model_names()
        if self.default_model in names:
            return self.default_model
        return names[0] if names else None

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
            }
            for name, e in entries
        ]

    def model_info(self, name: str) -> dict[str, Any]:
        """Card, latent spreads, explained variance and the training instances' latents."""
        e = self._entry(name)
        m = e.model
        return {
            "name": name,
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
            "card": _jsonable(m.card),
        }

    def _latent(self, model: Any, latent: Any) -> np.ndarray:
        x = _numbers(latent, "latent")
        if x.shape != (model.q,):
            raise InvalidInputError(f"latent: expected {model.q} numbers, got {x.size}")
        if np.abs(x).max(initial=0.0) > MAX_LATENT_ABS:
            raise InvalidInputError(f"latent: values beyond ±{MAX_LATENT_ABS:g}")
        return x

    def canonical(self, name: str) -> dict[str, Any]:
        """``{name, points (M, 3), grasps}``: the canonical shape in metres."""
        from shapespace.core.grasps import grasps_to_json
        from shapespace.core.shape_space import canonical_shape

        e = self._entry(name)
        return {
            "name": name,
            "points": _rows(canonical_shape(e.model)),
            "grasps": grasps_to_json(e.grasps),
        }

    def _shape_of(self, e: _Entry, x: np.ndarray) -> dict[str, Any]:
        from shapespace.core.grasps import grasps_to_json, warp_poses
        from shapespace.core.shape_space import deform

        with np.errstate(all="ignore"):
            points = _finite_or_raise(np.asarray(deform(e.model, x), dtype=float), "the shape")
            grasps = warp_poses(e.model, x, e.grasps) if e.grasps else ()
        out = grasps_to_json(grasps)
        _finite_or_raise(np.asarray(_flatten_grasps(out), dtype=float), "a warped grasp")
        return {"latent": [float(v) for v in x], "points": _rows(points), "grasps": out}

    def shape(self, name: str, latent: Any) -> dict[str, Any]:
        """``{latent, points (M, 3), grasps}``: the deformed canonical for ``latent`` ``(q,)``
        and the model's grasps warped onto it (canonical frame, metres)."""
        e = self._entry(name)
        return self._shape_of(e, self._latent(e.model, latent))

    def interpolate(self, name: str, a: Any, b: Any, alpha: Any) -> dict[str, Any]:
        """Shape at ``(1 - alpha) a + alpha b``; ``a``/``b`` are instance names or latents."""
        from shapespace.core.shape_space import instance_latent
        from shapespace.core.shape_space import interpolate as core_interpolate

        e = self._entry(name)
        alpha = _scalar(alpha, "alpha")
        if abs(alpha) > MAX_ALPHA_ABS:
            raise InvalidInputError(f"alpha must be within ±{MAX_ALPHA_ABS:g}")

        def end(v: Any, key: str) -> np.ndarray:
            if isinstance(v, str):
                if v not in e.model.instances:
                    raise NotFoundError(f"{key}: unknown instance {v!r} of model {name!r}")
                return np.asarray(instance_latent(e.model, v), dtype=float)
            return self._latent(e.model, v)

        xa, xb = end(a, "a"), end(b, "b")
        x = np.asarray(core_interpolate(e.model, xa, xb, float(alpha)), dtype=float)
        out = self._shape_of(e, x)
        out["alpha"] = float(alpha)
        return out

    # ------------------------------------------------------------------ grasps

    def get_grasps(self, name: str) -> tuple[int, list[dict[str, Any]]]:
        """``(version, grasps_json)`` of the model's canonical grasps (version 0: none saved)."""
        from shapespace.core.grasps import grasps_to_json

        e = self._entry(name)
        with e.lock:
            return e.grasps_version, grasps_to_json(e.grasps)

    def put_grasps(self, name: str, grasps_json: Any, expected_version: Any) -> int:
        """Validate and save grasps atomically; ``ConflictError`` if ``expected_version`` is
        not the current version. Returns the new version."""
        from shapespace.core.grasps import grasps_from_json, write_grasp_file

        e = self._entry(name)
        if isinstance(expected_version, bool) or not isinstance(expected_version, int):
            raise InvalidInputError("version must be an integer")
        grasps = grasps_from_json(grasps_json)
        for i, g in enumerate(grasps):
            _check_pose_bounds(g.poses, f"grasps[{i}].poses")
        with e.lock:
            if expected_version != e.grasps_version:
                raise ConflictError(
                    f"grasps of {name!r} are at version {e.grasps_version}, not "
                    f"{expected_version}: reload them and apply your change again"
                )
            new_version = int(write_grasp_file(e.folder / GRASPS_FILE, grasps, expected_version))
            e.grasps_version, e.grasps = new_version, tuple(grasps)
        self._notify("grasps", name)
        return new_version

    def warp(
        self,
        name: str,
        latent: Any,
        poses: Any,
        *,
        rotation: Any = (1.0, 0.0, 0.0, 0.0),
        translation: Any = (0.0, 0.0, 0.0),
        scale: Any = 1.0,
        carry: str = "anchor",
    ) -> list[dict[str, Any]]:
        """Warp canonical-frame poses (a list of pose objects) through the deformation of
        ``latent`` and then the rigid transform ``x' = s R x + t``; returns the poses.

        ``carry``: ``"anchor"`` treats the poses as one grasp motion (as grasps are warped
        everywhere else), ``"field"`` warps each pose on its own (``core.grasps.warp_poses``).
        """
        from shapespace.core.grasps import Grasp, grasps_to_json, pose_from_json, warp_poses
        from shapespace.core.transforms import normalize_quaternion

        e = self._entry(name)
        x = self._latent(e.model, latent)
        if not isinstance(poses, (list, tuple)) or not 1 <= len(poses) <= MAX_POSES:
            raise InvalidInputError(f"poses: expected a list of 1-{MAX_POSES} poses")
        parsed = tuple(pose_from_json(p, f"poses[{i}]") for i, p in enumerate(poses))
        _check_pose_bounds(parsed, "poses")
        q = _numbers(rotation, "rotation")
        if q.shape != (4,) or np.linalg.norm(q) < 1e-9:
            raise InvalidInputError("rotation: expected a non-zero quaternion [w, x, y, z]")
        t = _numbers(translation, "translation")
        if t.shape != (3,) or np.abs(t).max() > MAX_COORD_ABS:
            raise InvalidInputError("translation: expected 3 finite numbers (metres)")
        scale = _scalar(scale, "scale")
        if not 1e-6 < scale < 1e6:
            raise InvalidInputError("scale: expected a positive number in (1e-6, 1e6)")
        with np.errstate(all="ignore"):
            (g,) = warp_poses(
                e.model,
                x,
                (Grasp("warp", parsed),),
                rotation=normalize_quaternion(q),
                translation=t,
                scale=float(scale),
                carry=carry,
            )
        out = grasps_to_json((g,))[0]["poses"]
        _finite_or_raise(np.asarray(_flatten_grasps([{"poses": out}]), dtype=float), "a pose")
        return out

    # ------------------------------------------------------------------ completion

    def parse_cloud(
        self, data: bytes, filename: str | None = None, fmt: str | None = None
    ) -> tuple[np.ndarray, tuple[str, ...]]:
        """Decode an uploaded cloud (PLY, PCD, XYZ, NPY) after checking its size.

        Returns ``(points (N, 3), notes)``; notes say e.g. how many NaN rows were dropped."""
        from shapespace.core.io import parse_cloud_with_notes

        if len(data) > self.max_upload_bytes:
            raise PayloadTooLargeError(
                f"the upload has {len(data)} bytes; the limit is {self.max_upload_bytes}"
            )
        if not data:
            raise InvalidInputError("the uploaded file is empty")
        if fmt is not None and (
            not isinstance(fmt, str) or not re.fullmatch(r"[A-Za-z]{1,8}", fmt)
        ):
            raise UnsupportedFormatError(f"unknown cloud format {str(fmt)[:16]!r}")
        # only the extension of the client's file name is looked at; it is never a path
        safe_name = None
        if filename:
            ext = Path(str(filename)).suffix.lower()
            if re.fullmatch(r"\.[a-z0-9]{1,8}", ext):
                safe_name = f"upload{ext}"
        try:
            return parse_cloud_with_notes(data, safe_name, fmt)
        except ShapespaceError:
            raise
        except (ValueError, TypeError, IndexError, OverflowError, MemoryError) as exc:
            raise InvalidInputError(f"the cloud could not be read: {exc}") from exc

    def complete(
        self,
        name: str,
        points: Any,
        options: CompleteOptions | Mapping[str, Any] | None = None,
    ) -> dict[str, Any]:
        """Fit the model to an observed cloud ``(N, 3)`` (metres, any pose).

        Returns ``{model, latent (q,), rotation [w,x,y,z], translation (3,), scale, energy,
        sigma2, fit_quality, iterations, seconds, start, notes, ambiguous, energy_gap (see
        ``core.inference.InferenceResult``), points (M, 3) completed shape in
        the observation's frame, grasps (warped into the observation's frame),
        observed_points, wait_seconds}``.
        """
        from shapespace.core.grasps import grasps_to_json, warp_poses

        e = self._entry(name)
        opts = _options(options)
        observed = validate_points(points)
        t0 = time.perf_counter()
        try:
            worker = self._idle.get(timeout=self.queue_timeout_s)
        except queue.Empty:
            raise ServiceBusyError(
                f"all {self.max_concurrent_fits} fit workers are busy; try again shortly"
            ) from None
        waited = time.perf_counter() - t0
        with self._lock:
            self._running_fits += 1
        try:
            stamp = _stamp(e.folder)
            reply = worker.run(
                (str(e.folder), stamp, observed, opts.as_params()), self.fit_timeout_s
            )
        finally:
            with self._lock:
                self._running_fits -= 1
            self._idle.put(worker)
        if reply[0] == "error":
            raise _ERROR_TYPES.get(reply[1], InvalidInputError)(reply[2])
        if reply[0] == "crash":
            log.error("fit of %s crashed:\n%s", name, reply[1])
            raise FitFailedError("the fit failed with an internal error (see the server log)")
        r = reply[1]
        with np.errstate(all="ignore"):
            grasps = (
                warp_poses(
                    e.model,
                    r["latent"],
                    e.grasps,
                    rotation=r["rotation"],
                    translation=r["translation"],
                    scale=r["scale"],
                )
                if e.grasps
                else ()
            )
        out = {
            "model": name,
            "latent": [float(v) for v in r["latent"]],
            "rotation": [float(v) for v in r["rotation"]],
            "translation": [float(v) for v in r["translation"]],
            "scale": r["scale"],
            "energy": r["energy"],
            "sigma2": r["sigma2"],
            "fit_quality": r["fit_quality"],
            "iterations": r["iterations"],
            "seconds": r["seconds"],
            "start": r["start"],
            "notes": r["notes"],
            "ambiguous": r["ambiguous"],
            "energy_gap": r["energy_gap"],
            "grasps": grasps_to_json(grasps),
            "points": _rows(r["completed"]),
            "observed_points": int(len(observed)),
            "wait_seconds": float(waited),
        }
        _finite_or_raise(
            np.asarray(
                [
                    out["scale"],
                    out["sigma2"],
                    out["fit_quality"],
                    *out["latent"],
                    *out["rotation"],
                    *out["translation"],
                    *_flatten_grasps(out["grasps"]),
                ],
                dtype=float,
            ),
            "the fit result",
        )
        if not math.isfinite(out["energy"]):
            out["energy"] = float(np.nan_to_num(out["energy"], posinf=1e300, neginf=-1e300))
        return out

    def complete_bytes(
        self,
        name: str,
        data: bytes,
        filename: str | None = None,
        fmt: str | None = None,
        options: CompleteOptions | Mapping[str, Any] | None = None,
    ) -> dict[str, Any]:
        """``complete`` on an uploaded file's bytes (format from ``fmt``, name or content)."""
        self._entry(name)  # 404 before parsing a large upload
        points, notes = self.parse_cloud(data, filename, fmt)
        out = self.complete(name, points, options)
        out["notes"] = [*notes, *out["notes"]]
        return out

    def busy(self) -> dict[str, int]:
        with self._lock:
            return {
                "running_fits": self._running_fits,
                "max_concurrent_fits": self.max_concurrent_fits,
            }

    # ------------------------------------------------------------------ training

    def start_training(
        self,
        name: str,
        category: str,
        files: Mapping[str, bytes] | Sequence[tuple[str, bytes]],
        params: TrainingOptions | Mapping[str, Any] | None = None,
    ) -> str:
        """Start training model ``name`` from mesh files ``{file name: bytes}`` (or a list of
        ``(file name, bytes)`` pairs).

        The client's file names give only the extension (format) and a sanitised instance
        name; files are written as ``mesh_000.<ext>`` in a private job folder. Returns the job
        id; ``job(id)`` reports progress. The model is saved to ``models_dir/<name>`` (a
        validated name) and added when done.
        """
        name = validate_model_name(name)
        if not isinstance(category, str) or not MODEL_NAME.match(category):
            raise InvalidInputError("category must be 1-64 characters of a-z, 0-9, '_' or '-'")
        opts = _training_options(params)
        items = list(files.items()) if isinstance(files, Mapping) else list(files)
        if len(items) < 2:
            raise InvalidInputError("training needs at least 2 mesh files")
        if len(items) > MAX_TRAINING_FILES:
            raise InvalidInputError(f"at most {MAX_TRAINING_FILES} mesh files")
        total = sum(len(b) for _, b in items)
        if total > self.max_upload_bytes:
            raise PayloadTooLargeError(
                f"the meshes have {total} bytes in all; the limit is {self.max_upload_bytes}"
            )
        staged: list[tuple[str, str, bytes]] = []  # (instance name, extension, data)
        used: set[str] = set()
        for i, (client_name, data) in enumerate(items):
            ext = Path(str(client_name)).suffix.lower().lstrip(".")
            if ext not in MESH_EXTENSIONS:
                raise UnsupportedFormatError(
                    f"file {i}: unsupported mesh format {ext or '(none)'!r}; use one of "
                    f"{', '.join(MESH_EXTENSIONS)}"
                )
            if not data:
                raise InvalidInputError(f"file {i}: empty")
            staged.append((_instance_name(client_name, i, used), ext, bytes(data)))
        if opts.canonical != "auto" and opts.canonical not in used:
            raise InvalidInputError(f"canonical: no uploaded instance named {opts.canonical!r}")

        with self._lock:
            if name in self._models or name in self._reserved or (self.models_dir / name).exists():
                raise ConflictError(f"a model named {name!r} already exists")
            self._reserved.add(name)
            job = _Job(uuid.uuid4().hex, name, category, created=time.time())
            self._jobs[job.id] = job
            self._prune_jobs()
        folder = self.jobs_dir / job.id
        try:
            folder.mkdir(parents=True)  # parents: the jobs folder may have been cleaned up
            paths = []
            for i, (inst, ext, data) in enumerate(staged):
                p = folder / f"mesh_{i:03d}.{ext}"
                p.write_bytes(data)
                paths.append((inst, p))
        except OSError as exc:
            with self._lock:
                self._reserved.discard(name)
                self._jobs.pop(job.id, None)
            shutil.rmtree(folder, ignore_errors=True)
            raise InvalidInputError(f"could not stage the uploads: {exc}") from exc
        threading.Thread(
            target=self._train_job,
            args=(job, paths, opts, folder),
            name=f"train-{name}",
            daemon=True,
        ).start()
        self._notify("job", job.id)
        return job.id

    def _set_job(self, job: _Job, **changes: Any) -> None:
        with self._lock:
            for k, v in changes.items():
                setattr(job, k, v)
        self._notify("job", job.id)

    def _train_job(
        self, job: _Job, paths: list[tuple[str, Path]], opts: TrainingOptions, folder: Path
    ) -> None:
        from shapespace.core.io import load_mesh
        from shapespace.core.sampling import full_view
        from shapespace.core.shape_space import TrainParams, save_model, train

        try:
            with self._training_slots:
                self._set_job(job, state="running", stage="sampling meshes", progress=0.01)
                clouds: dict[str, np.ndarray] = {}
                for i, (inst, path) in enumerate(paths):
                    try:
                        mesh = load_mesh(path)
                    except ShapespaceError as exc:
                        raise InvalidInputError(f"mesh {inst!r}: {exc}") from exc
                    # about twice M: train() reduces instance clouds to ~1.5 M points
                    clouds[inst] = np.asarray(
                        full_view(mesh, n_points=2 * opts.points), dtype=float
                    )
                    self._set_job(job, progress=0.3 * (i + 1) / len(paths))
                self._set_job(job, stage="registering and PCA", progress=0.3)
                known = {f.name for f in fields(TrainParams)}
                tp = replace(
                    TrainParams(),
                    **{
                        k: getattr(opts, k)
                        for k in (
                            "points",
                            "canonical",
                            "variance",
                            "components",
                            "beta",
                            "lam",
                            "max_iterations",
                        )
                        if k in known
                    },
                )
                if "workers" in known:  # no process pool forked from a threaded server
                    tp = replace(tp, workers=1)
                model = train(
                    clouds,
                    tp,
                    name=job.name,
                    category=job.category,
                    progress=False,
                    log=lambda msg: self._set_job(job, stage=str(msg)[:200]),
                )
                self._set_job(job, stage="saving", progress=0.95)
                target = self.models_dir / job.name
                # the name was validated by MODEL_NAME; make sure it cannot leave models_dir
                if target.resolve().parent != self.models_dir:
                    raise InvalidInputError("invalid model name")
                save_model(model, target)  # atomic: the model appears whole or not at all
                self._add_folder(target)
                final: dict[str, Any] = {
                    "state": "done",
                    "stage": "done",
                    "progress": 1.0,
                    "result": {
                        "model": job.name,
                        "category": job.category,
                        "instances": len(model.instances),
                        "q": int(model.q),
                        "points": int(model.points),
                    },
                }
        except ShapespaceError as exc:
            final = {"state": "failed", "stage": "failed", "error": str(exc)}
        except Exception as exc:  # report, never kill the server
            log.exception("training job %s failed", job.id)
            final = {"state": "failed", "stage": "failed", "error": f"internal error: {exc}"}
        finally:
            # clean up first: a job that reads as finished has left nothing behind
            shutil.rmtree(folder, ignore_errors=True)
            with self._lock:
                self._reserved.discard(job.name)
        self._set_job(job, finished=time.time(), **final)

    def _prune_jobs(self) -> None:
        finished = sorted(
            (j for j in self._jobs.values() if j.finished is not None), key=lambda j: j.finished
        )
        while len(self._jobs) > MAX_JOBS_KEPT and finished:
            self._jobs.pop(finished.pop(0).id, None)

    def job(self, job_id: str) -> dict[str, Any]:
        """``{id, name, category, state, progress (0..1), stage, result, error}``."""
        if not isinstance(job_id, str) or not JOB_ID.match(job_id):
            raise NotFoundError(f"unknown job {job_id!r}")
        with self._lock:
            job = self._jobs.get(job_id)
            if job is None:
                raise NotFoundError(f"unknown job {job_id!r}")
            return job.as_json()

    def jobs(self) -> list[dict[str, Any]]:
        with self._lock:
            return [j.as_json() for j in self._jobs.values()]


# ----------------------------------------------------------------------------- helpers


def _options(options: CompleteOptions | Mapping[str, Any] | None) -> CompleteOptions:
    if options is None:
        return CompleteOptions()
    if isinstance(options, CompleteOptions):
        return options.validated()
    if not isinstance(options, Mapping):
        raise InvalidInputError("options must be an object")
    known = {f.name for f in fields(CompleteOptions)}
    unknown = set(options) - known
    if unknown:
        raise InvalidInputError(f"unknown options {sorted(unknown)}")
    return CompleteOptions(**{k: v for k, v in options.items() if v is not None}).validated()


def _training_options(params: TrainingOptions | Mapping[str, Any] | None) -> TrainingOptions:
    if params is None:
        return TrainingOptions()
    if isinstance(params, TrainingOptions):
        return params.validated()
    if not isinstance(params, Mapping):
        raise InvalidInputError("params must be an object")
    known = {f.name for f in fields(TrainingOptions)}
    unknown = set(params) - known
    if unknown:
        raise InvalidInputError(f"unknown training options {sorted(unknown)}")
    return TrainingOptions(**{k: v for k, v in params.items() if v is not None}).validated()


def _instance_name(client_name: Any, index: int, used: set[str]) -> str:
    """A safe, unique instance name from a client's file name (letters, digits, '_', '-')."""
    stem = Path(str(client_name)).name.rsplit(".", 1)[0].lower()
    stem = re.sub(r"[^a-z0-9_-]+", "_", stem).strip("_-")[:48]
    name = stem if stem and MODEL_NAME.match(stem) else f"instance_{index:03d}"
    base, k = name, 1
    while name in used:
        name, k = f"{base}_{k}", k + 1
    used.add(name)
    return name


def _stamp(folder: Path) -> float:
    try:
        return (folder / "arrays.npz").stat().st_mtime
    except OSError:
        return 0.0


def _flatten_grasps(grasps: Sequence[Mapping[str, Any]]) -> list[float]:
    vals: list[float] = []
    for g in grasps:
        for p in g.get("poses", ()):
            vals.extend(p["position"])
            vals.extend(p["quaternion"])
            vals.extend(p.get("params", {}).values())
    return vals


def _jsonable(obj: Any) -> Any:
    """Plain JSON types from a card (mappings, sequences, numpy scalars; NaN -> None)."""
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(float(obj)) else None
    if obj is None or isinstance(obj, str):
        return obj
    return str(obj)

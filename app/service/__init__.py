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
return it unchanged. Errors are ``core.errors`` types plus those of ``errors.py``.

The package, one resource per module; this facade only composes them and holds the limits
(``fit_timeout_s``, ``queue_timeout_s``, ``max_upload_bytes``), which it passes on each call so
that changing them on a running service takes effect at once:

- ``validation``: checks of client input (names, numbers, clouds, latents, poses, sizes) and
  the limits constants; ``output``: JSON-ready results; ``errors``: the service's error types;
- ``options``: ``CompleteOptions``, ``TrainingOptions``; ``events``: the listeners;
- ``models``: the registry of loaded models and the queries on them (and the watch of the
  user's folder); ``grasps``: read, save, warp; ``workers``: the fit worker processes and
  their pool; ``uploads``: the folder uploads are staged in, their names and decoding;
  ``completion``: cloud parsing and fits; ``training``: training jobs; ``job_folders``: the
  private jobs folder and the removal of those left by killed services; ``live``: the live
  feed (``live_feed``) of a ``live_source.LiveSource``, a camera or a recording.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .completion import Completion
from .depth import DepthInput
from .errors import FitFailedError, FitTimeoutError, PayloadTooLargeError, ServiceBusyError
from .events import Listener, Listeners
from .grasp_trial import DEFAULT_TRIAL_TIMEOUT_S, TrialInput
from .grasps import Grasps
from .job_folders import (
    JOBS_PREFIX,
    OWNER_FILE,
    STALE_UNOWNED_S,
    new_private_jobs_dir,
    remove_stale_job_folders,
)
from .live import LiveFeed, LiveFeeds, LiveUpdate
from .live_source import LiveSource
from .models import GRASPS_FILE, ModelRegistry
from .options import CompleteOptions, TrainingOptions
from .training import DEFAULT_TRAIN_MEMORY_MB, DEFAULT_TRAIN_TIMEOUT_S, TrainingJobs
from .trial_pool import run_trial_in_pool
from .uploads import UploadsFolder
from .validation import (
    JOB_ID,
    MAX_ALPHA_ABS,
    MAX_COORD_ABS,
    MAX_JOBS_KEPT,
    MAX_LATENT_ABS,
    MAX_POSES,
    MAX_TRAINING_FILES,
    MESH_EXTENSIONS,
    MODEL_NAME,
    validate_model_name,
    validate_points,
)
from .workers import DEFAULT_FIT_MEMORY_MB, FitPool

__all__ = [
    "GRASPS_FILE",
    "JOBS_PREFIX",
    "JOB_ID",
    "MAX_ALPHA_ABS",
    "MAX_COORD_ABS",
    "MAX_JOBS_KEPT",
    "MAX_LATENT_ABS",
    "MAX_POSES",
    "MAX_TRAINING_FILES",
    "MESH_EXTENSIONS",
    "MODEL_NAME",
    "OWNER_FILE",
    "STALE_UNOWNED_S",
    "CompleteOptions",
    "DepthInput",
    "FitFailedError",
    "FitTimeoutError",
    "Listener",
    "LiveFeed",
    "LiveSource",
    "LiveUpdate",
    "PayloadTooLargeError",
    "Service",
    "ServiceBusyError",
    "TrainingOptions",
    "TrialInput",
    "remove_stale_job_folders",
    "validate_model_name",
    "validate_points",
]


class Service:
    """Loaded shape models plus the operations on them; thread-safe.

    ``models_dir``: a folder of model folders (``<name>/arrays.npz``, ``model.json``,
    optional ``grasps.json``); folders that fail to load are logged and skipped. Grasp edits
    and trained models are written there (it is made when first written).
    ``shipped_dir``: a read-only folder of model folders beneath ``models_dir`` (the shipped
    models, ``user_data.shipped_models_dir()``; ``None``: none); a model of the same name in
    ``models_dir`` wins, and saving grasps of a shipped model copies its folder into
    ``models_dir`` first (``user_data.py``). ``model_info`` says which copy is shown.
    ``max_concurrent_fits``: number of fit worker processes; ``queue_timeout_s``: how long a
    ``complete`` call waits for a free one; ``fit_timeout_s``: per-fit time limit;
    ``max_upload_bytes``: limit of one uploaded cloud / the sum of a training upload;
    ``jobs_dir``: where training uploads are staged and job records kept (JSON files: a
    service restarted on the same folder still answers for its jobs); by default a private
    temp folder, removed on close (and, if the process was killed, by the next service).
    ``fit_memory_mb``: address-space bound of each fit worker; ``train_timeout_s`` and
    ``train_memory_mb``: time limit and address-space bound of each training process.
    ``trial_timeout_s``: time limit of a grasp trial (in a fit worker); ``hulls_cache_dir``:
    where trial meshes' convex decompositions are cached (default: the user cache folder).
    ``live_source``: the camera or recording ``live_feed`` fits (``live_source.LiveSource``).
    """

    def __init__(
        self,
        models_dir: Path | str,
        *,
        shipped_dir: Path | str | None = None,
        max_concurrent_fits: int = 2,
        fit_timeout_s: float = 30.0,
        max_upload_bytes: int = 64 * 1024 * 1024,
        jobs_dir: Path | str | None = None,
        queue_timeout_s: float = 10.0,
        max_training_jobs: int = 1,
        default_model: str | None = "mug",
        fit_memory_mb: int = DEFAULT_FIT_MEMORY_MB,
        train_timeout_s: float = DEFAULT_TRAIN_TIMEOUT_S,
        train_memory_mb: int = DEFAULT_TRAIN_MEMORY_MB,
        trial_timeout_s: float = DEFAULT_TRIAL_TIMEOUT_S,
        hulls_cache_dir: Path | str | None = None,
        live_source: LiveSource | None = None,
    ) -> None:
        # first: it checks max_concurrent_fits >= 1
        self._pool = FitPool(max_concurrent_fits, fit_memory_mb)
        self.models_dir = Path(models_dir).resolve()
        self.shipped_dir = Path(shipped_dir).resolve() if shipped_dir is not None else None
        self.default_model = default_model  # what a new viewer tab shows first, if loaded
        self.max_concurrent_fits = self._pool.size
        self.fit_timeout_s = float(fit_timeout_s)
        self.max_upload_bytes = int(max_upload_bytes)
        self.queue_timeout_s = float(queue_timeout_s)
        self.trial_timeout_s = float(trial_timeout_s)
        # convex decompositions of trial meshes, by content hash (None: the user cache folder)
        self.hulls_cache_dir = None if hulls_cache_dir is None else str(hulls_cache_dir)
        self.live_source = live_source  # the operator's live camera / recording (live_source.py)
        self._own_jobs_dir = jobs_dir is None
        # job_folders.py: a private one is removed on close, or by the next service if killed
        self.jobs_dir = new_private_jobs_dir() if jobs_dir is None else Path(jobs_dir)
        self.jobs_dir.mkdir(parents=True, exist_ok=True)
        self.uploads_dir = self.jobs_dir / "uploads"  # uploads streamed to disk
        self._uploads = UploadsFolder(self.uploads_dir)

        self._events = Listeners()
        self._registry = ModelRegistry(self.models_dir, self._events, self.shipped_dir)
        self._grasps = Grasps(self._registry, self._events)
        self._completion = Completion(self._registry, self._pool)
        self._training = TrainingJobs(
            self._registry,
            self._events,
            self.jobs_dir,
            max_training_jobs,
            timeout_s=train_timeout_s,
            memory_mb=train_memory_mb,
        )
        self._live = LiveFeeds(self._registry, self._pool)
        self._registry.load_all()

    # ------------------------------------------------------------------ lifecycle

    def warm_up(self) -> None:
        """Start the fit worker processes now instead of on the first fit."""
        self._pool.warm_up()

    def stop_workers(self) -> None:
        """Stop the fit worker processes (they restart on the next fit)."""
        self._pool.stop()

    def close(self) -> None:
        """Stop the live feeds (up to ``fit_timeout_s``), the fit workers, and remove the jobs
        folder. Idempotent; the service stays usable (all are made again when needed)."""
        self._live.stop_all(self.fit_timeout_s)
        self.stop_workers()
        if self._own_jobs_dir:
            shutil.rmtree(self.jobs_dir, ignore_errors=True)

    def __enter__(self) -> Service:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def add_listener(self, callback: Listener) -> Callable[[], None]:
        """Call ``callback(event, name)`` on changes; returns a function that unsubscribes."""
        return self._events.add(callback)

    # ------------------------------------------------------------------ models

    def completed_mesh(self, name: str, result: dict, fmt: str) -> tuple[bytes, dict]:
        """The completed mesh file of a completion ``result`` of model ``name`` (``meshes``)."""
        from .meshes import mesh_download

        return mesh_download(self._registry.entry(name).model, result, fmt)

    def get_model(self, name: str) -> Any:
        """The loaded ``ShapeModel`` (immutable; for fast in-process use by the viewer)."""
        return self._registry.entry(name).model

    def model_names(self) -> list[str]:
        return self._registry.names()

    def default_model_name(self) -> str | None:
        """``default_model`` if it is loaded, else the first model by name (None: no models)."""
        names = self.model_names()
        if self.default_model in names:
            return self.default_model
        return names[0] if names else None

    def list_models(self) -> list[dict[str, Any]]:
        """``[{name, category, instances, q, points, source}]`` sorted by name (models trained
        into the user's folder since are loaded first)."""
        self._registry.refresh()
        return self._registry.list_models()

    def refresh_models(self) -> list[str]:
        """Load models that appeared in (or were rewritten into) the user's folder since;
        each notifies ``"model_added"``. The names loaded."""
        return self._registry.refresh()

    def watch_models(self, interval_s: float = 2.0) -> Callable[[], None]:
        """Call ``refresh_models`` every ``interval_s`` in a daemon thread (a model trained
        by the CLI shows in the viewer without a restart); returns the function that stops
        it."""
        return self._registry.watch(interval_s)

    def model_info(self, name: str) -> dict[str, Any]:
        """Card, latent spreads, explained variance and the training instances' latents;
        ``source`` (``"shipped"`` or ``"user"``) and ``folder``: which copy this is."""
        return self._registry.model_info(name)

    def model_copy(self, name: str) -> dict[str, str]:
        """``{source, folder}``: which copy of the model is loaded now (after a grasp save of
        a shipped model: the user's copy it made)."""
        return self._registry.copy_of(name)

    def canonical(self, name: str) -> dict[str, Any]:
        """``{name, points (M, 3), grasps}``: the canonical shape in metres."""
        return self._registry.canonical(name)

    def shape(self, name: str, latent: Any) -> dict[str, Any]:
        """``{latent, points (M, 3), grasps}``: the deformed canonical for ``latent`` ``(q,)``
        and the model's grasps warped onto it (canonical frame, metres)."""
        return self._registry.shape(name, latent)

    def interpolate(self, name: str, a: Any, b: Any, alpha: Any) -> dict[str, Any]:
        """Shape at ``(1 - alpha) a + alpha b``; ``a``/``b`` are instance names or latents."""
        return self._registry.interpolate(name, a, b, alpha)

    # ------------------------------------------------------------------ grasps

    def get_grasps(self, name: str) -> tuple[int, list[dict[str, Any]]]:
        """``(version, grasps_json)`` of the model's canonical grasps (version 0: none saved)."""
        return self._grasps.get(name)

    def put_grasps(self, name: str, grasps_json: Any, expected_version: Any) -> int:
        """Validate and save grasps atomically; ``ConflictError`` if ``expected_version`` is
        not the current version. Returns the new version."""
        return self._grasps.put(name, grasps_json, expected_version)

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
        everywhere else), ``"field"`` warps each pose on its own
        (``core.grasping.warp.warp_poses``).
        """
        return self._grasps.warp(
            name, latent, poses, rotation=rotation, translation=translation, scale=scale,
            carry=carry,
        )

    def prepare_warp(self, name: str, grasps_json: Any) -> Any:
        """A grasp document validated and prepared for warping to any latent of the model
        (``core.grasping.warp.GraspWarp``; its ``warp`` is O(grasps × q))."""
        return self._grasps.prepare_warp(name, grasps_json)

    # ------------------------------------------------------------------ completion

    def parse_cloud(
        self, data: bytes, filename: str | None = None, fmt: str | None = None
    ) -> tuple[np.ndarray, tuple[str, ...]]:
        """Decode an uploaded cloud (PLY, PCD, XYZ, NPY) after checking its size, in a fit
        worker (under its time and memory limits, as the API's uploads are).

        Returns ``(points (N, 3), notes)``; notes say e.g. how many NaN rows were dropped."""
        with self._uploads.staged(data, filename, fmt, self.max_upload_bytes) as path:
            return self._completion.decode_file(
                path, filename, fmt, max_upload_bytes=self.max_upload_bytes,
                fit_timeout_s=self.fit_timeout_s, queue_timeout_s=self.queue_timeout_s,
            )

    def complete(
        self,
        name: str,
        points: Any,
        options: CompleteOptions | Mapping[str, Any] | None = None,
    ) -> dict[str, Any]:
        """Fit the model to an observed cloud ``(N, 3)`` (metres, any pose).

        Returns ``{model, latent (q,), rotation [w,x,y,z], translation (3,), scale, energy,
        sigma2, fit_quality, iterations, seconds, start, notes, ambiguous, energy_gap (see
        ``core.fit.inference.InferenceResult``), points (M, 3) completed shape in
        the observation's frame, grasps (warped into the observation's frame),
        observed_points, wait_seconds}``.
        """
        return self._completion.complete(name, points, options, fit_timeout_s=self.fit_timeout_s,
                                         queue_timeout_s=self.queue_timeout_s)

    def complete_bytes(
        self,
        name: str,
        data: bytes,
        filename: str | None = None,
        fmt: str | None = None,
        options: CompleteOptions | Mapping[str, Any] | None = None,
    ) -> dict[str, Any]:
        """``complete`` on an uploaded file's bytes (format from ``fmt``, name or content);
        decoded in the fit worker, under its time and memory limits."""
        self._registry.entry(name)  # 404 before anything else
        with self._uploads.staged(data, filename, fmt, self.max_upload_bytes) as path:
            return self.complete_file(name, path, filename, fmt, options)

    def new_upload_path(self) -> Path:
        """A fresh file name in the uploads folder (the caller writes and removes it)."""
        return self._uploads.new_path()

    def complete_file(
        self,
        name: str,
        path: Path | str,
        filename: str | None = None,
        fmt: str | None = None,
        options: CompleteOptions | Mapping[str, Any] | None = None,
    ) -> dict[str, Any]:
        """``complete`` on an uploaded file at ``path`` (streamed to disk by the caller, who
        removes it); the fit worker reads and decodes it."""
        return self._completion.complete_file(
            name, Path(path), filename, fmt, options, max_upload_bytes=self.max_upload_bytes,
            fit_timeout_s=self.fit_timeout_s, queue_timeout_s=self.queue_timeout_s)

    def complete_depth(
        self,
        name: str,
        frame: DepthInput | Sequence[DepthInput],
        options: CompleteOptions | Mapping[str, Any] | None = None,
    ) -> dict[str, Any]:
        """Complete model ``name`` from a depth frame (``depth.DepthInput``: the depth image
        and mask as staged files, intrinsics, box / seed pixel, camera pose, up), in the fit
        worker under its limits (``core.perception.depth.complete_depth``). Several frames
        (a sequence, each with its camera pose, at most ``depth.MAX_DEPTH_FRAMES``, 413
        beyond; their files together within ``max_upload_bytes``) are fitted as one
        observation in the base frame (``core.perception.frames.complete_frames``,
        ``frame: "base"``). A flagged fit with a camera pose has ``next_view``.

        Returns the fit as ``complete`` does, in the camera frame (``frame: "camera"``), plus
        ``mask`` (``core.perception.depth.mask_json``: pixels, bbox, run-length, PNG),
        ``up``/``up_source``, ``plane``, ``camera_pose`` and, with a camera pose, ``base``
        (``frame: "base"``: rotation, translation, points, grasps, alternatives in the robot's
        base frame): ``DepthCompletion.to_dict``, the one result schema."""
        return self._completion.complete_depth(
            name, frame, options, max_upload_bytes=self.max_upload_bytes,
            fit_timeout_s=self.fit_timeout_s, queue_timeout_s=self.queue_timeout_s)

    def live_feed(self, name: str, on_update: Callable[[LiveUpdate], None], *,
                  every: int = 1, rate_hz: float | None = None) -> LiveFeed:
        """Start fitting model ``name`` to the frames of ``live_source`` in the fit workers,
        as ``shapespace track`` fits them; ``on_update(LiveUpdate)`` gets each newest result,
        skip and end (``live.LiveFeed``: bounded, frames dropped when the fit is slower;
        ``stop()`` ends it). ``NotFoundError`` without a source; ``ServiceBusyError`` while
        ``max(1, max_concurrent_fits - 1)`` run."""
        return self._live.start(self.live_source, name, on_update,
                                fit_timeout_s=self.fit_timeout_s, every=every, rate_hz=rate_hz,
                                queue_timeout_s=self.queue_timeout_s)

    def grasp_trial(self, name: str, trial: TrialInput) -> dict[str, Any]:
        """Try one of model ``name``'s grasps in MuJoCo on an uploaded mesh
        (``grasp_trial.TrialInput``: the grasp placed by fitting a view, or by a given fit),
        in a fit worker under its memory bound and ``trial_timeout_s``.

        Returns ``{model, grasp, method, frame: "mesh", outcome ("success" | "failure"),
        success, cause (success, collision, empty_closure, slip), detail, lifted, contacts,
        grip_opening, phases [{name, time}], sim_time, seconds, hulls, trajectory {times (T,),
        hand_pos (T, 3), hand_quat (T, 4), fingers (T, 2), object_pos (T, 3), object_quat
        (T, 4)}, wait_seconds}`` (``core.grasping.physics.trial``; the mesh's frame).
        """
        return run_trial_in_pool(
            self._registry,
            self._pool,
            name,
            trial,
            max_upload_bytes=self.max_upload_bytes,
            trial_timeout_s=self.trial_timeout_s,
            queue_timeout_s=self.queue_timeout_s,
            hulls_cache_dir=self.hulls_cache_dir,
        )

    def busy(self) -> dict[str, int]:
        return {
            "running_fits": self._pool.running(),
            "max_concurrent_fits": self.max_concurrent_fits,
        }

    # ------------------------------------------------------------------ training

    def start_training(
        self,
        name: str,
        category: str,
        files: Mapping[str, bytes | Path] | Sequence[tuple[str, bytes | Path]],
        params: TrainingOptions | Mapping[str, Any] | None = None,
    ) -> str:
        """Start training model ``name`` from mesh files ``{file name: bytes}`` (or a list of
        ``(file name, bytes)`` pairs; a ``Path`` instead of bytes is copied from disk).

        The client's file names give only the extension (format) and a sanitised instance
        name; files are written as ``mesh_000.<ext>`` in a private job folder. Returns the job
        id; ``job(id)`` reports progress. The model is saved to ``models_dir/<name>`` (a
        validated name) and added when done.
        """
        return self._training.start(
            name, category, files, params, max_upload_bytes=self.max_upload_bytes
        )

    def job(self, job_id: str) -> dict[str, Any]:
        """``{id, name, category, state, progress (0..1), stage, result, error}``."""
        return self._training.job(job_id)

    def jobs(self) -> list[dict[str, Any]]:
        return self._training.jobs()

    def cancel_job(self, job_id: str) -> dict[str, Any]:
        """Cancel a queued or running job (state ``cancelled``; nothing is saved) or remove a
        finished job's record; returns the record."""
        return self._training.cancel(job_id)


"""Training jobs: mesh uploads staged under generated names, trained in a background thread
(at most ``max_training_jobs`` at once), saved atomically into the models folder and added to
the registry; a job record reports progress."""

from __future__ import annotations

import logging
import re
import shutil
import threading
import time
import uuid
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
from shapespace.core.errors import (
    ConflictError,
    InvalidInputError,
    NotFoundError,
    ShapespaceError,
    UnsupportedFormatError,
)

from .events import Listeners
from .models import ModelRegistry
from .options import TrainingOptions, training_options
from .validation import (
    MAX_JOBS_KEPT,
    MAX_TRAINING_FILES,
    MESH_EXTENSIONS,
    check_upload_size,
    is_job_id,
    is_name,
    validate_category,
    validate_model_name,
)

log = logging.getLogger("shapespace.service")


@dataclass
class Job:
    """A training job's record; changed only under ``TrainingJobs``' lock."""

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


class TrainingJobs:
    """Training jobs whose models go into ``registry``; uploads are staged in ``jobs_dir``.
    Thread-safe; notifies ``"job"`` on every change of a job."""

    def __init__(
        self,
        registry: ModelRegistry,
        events: Listeners,
        jobs_dir: Path,
        max_training_jobs: int = 1,
    ) -> None:
        self._registry = registry
        self._events = events
        self.jobs_dir = jobs_dir
        self._lock = threading.Lock()
        self._jobs: dict[str, Job] = {}
        self._reserved: set[str] = set()  # names of models being trained
        self._slots = threading.BoundedSemaphore(max(1, int(max_training_jobs)))

    def start(
        self,
        name: str,
        category: str,
        files: Mapping[str, bytes] | Sequence[tuple[str, bytes]],
        params: TrainingOptions | Mapping[str, Any] | None,
        *,
        max_upload_bytes: int,
    ) -> str:
        """Validate and stage the uploads, start the job, return its id; see
        ``Service.start_training``."""
        name = validate_model_name(name)
        validate_category(category)
        opts = training_options(params)
        items = list(files.items()) if isinstance(files, Mapping) else list(files)
        if len(items) < 2:
            raise InvalidInputError("training needs at least 2 mesh files")
        if len(items) > MAX_TRAINING_FILES:
            raise InvalidInputError(f"at most {MAX_TRAINING_FILES} mesh files")
        total = sum(len(b) for _, b in items)
        check_upload_size(total, max_upload_bytes, f"the meshes have {total} bytes in all")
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

        models_dir = self._registry.models_dir
        with self._lock:
            # reserved before loaded: a finishing job adds its model before it releases the
            # name, so at every moment a taken name is in one of the two
            if name in self._reserved or self._registry.has(name) or (models_dir / name).exists():
                raise ConflictError(f"a model named {name!r} already exists")
            self._reserved.add(name)
            job = Job(uuid.uuid4().hex, name, category, created=time.time())
            self._jobs[job.id] = job
            self._prune()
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
            target=self._run,
            args=(job, paths, opts, folder),
            name=f"train-{name}",
            daemon=True,
        ).start()
        self._events.notify("job", job.id)
        return job.id

    def job(self, job_id: str) -> dict[str, Any]:
        """``{id, name, category, state, progress (0..1), stage, result, error}``."""
        if not is_job_id(job_id):
            raise NotFoundError(f"unknown job {job_id!r}")
        with self._lock:
            job = self._jobs.get(job_id)
            if job is None:
                raise NotFoundError(f"unknown job {job_id!r}")
            return job.as_json()

    def jobs(self) -> list[dict[str, Any]]:
        with self._lock:
            return [j.as_json() for j in self._jobs.values()]

    # ------------------------------------------------------------------ the job thread

    def _set(self, job: Job, **changes: Any) -> None:
        with self._lock:
            for k, v in changes.items():
                setattr(job, k, v)
        self._events.notify("job", job.id)

    def _run(
        self, job: Job, paths: list[tuple[str, Path]], opts: TrainingOptions, folder: Path
    ) -> None:
        from shapespace.core.io import load_mesh
        from shapespace.core.sampling import full_view
        from shapespace.core.shape_space import TrainParams, save_model, train

        try:
            with self._slots:
                self._set(job, state="running", stage="sampling meshes", progress=0.01)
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
                    self._set(job, progress=0.3 * (i + 1) / len(paths))
                self._set(job, stage="registering and PCA", progress=0.3)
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
                    log=lambda msg: self._set(job, stage=str(msg)[:200]),
                )
                self._set(job, stage="saving", progress=0.95)
                models_dir = self._registry.models_dir
                target = models_dir / job.name
                # the name was validated by MODEL_NAME; make sure it cannot leave models_dir
                if target.resolve().parent != models_dir:
                    raise InvalidInputError("invalid model name")
                save_model(model, target)  # atomic: the model appears whole or not at all
                self._registry.add_folder(target)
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
        self._set(job, finished=time.time(), **final)

    def _prune(self) -> None:
        """Drop the oldest finished jobs beyond ``MAX_JOBS_KEPT`` (caller holds the lock)."""
        finished = sorted(
            (j for j in self._jobs.values() if j.finished is not None), key=lambda j: j.finished
        )
        while len(self._jobs) > MAX_JOBS_KEPT and finished:
            self._jobs.pop(finished.pop(0).id, None)


def _instance_name(client_name: Any, index: int, used: set[str]) -> str:
    """A safe, unique instance name from a client's file name (letters, digits, '_', '-')."""
    stem = Path(str(client_name)).name.rsplit(".", 1)[0].lower()
    stem = re.sub(r"[^a-z0-9_-]+", "_", stem).strip("_-")[:48]
    name = stem if stem and is_name(stem) else f"instance_{index:03d}"
    base, k = name, 1
    while name in used:
        name, k = f"{base}_{k}", k + 1
    used.add(name)
    return name

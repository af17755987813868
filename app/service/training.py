"""Training jobs: mesh uploads staged under generated names, trained in a child *process*
(``training_worker``: at most ``max_training_jobs`` at once, each under a time limit and an
address-space bound, cancellable), saved atomically into the models folder and added to the
registry. A job record reports progress; records are JSON files in the jobs folder (atomic
writes), so a restarted service on the same folder still answers for earlier jobs (those cut
off by the restart read as failed)."""

from __future__ import annotations

import json
import logging
import re
import select
import shutil
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from shapespace.core.errors import (
    ConflictError,
    InvalidInputError,
    NotFoundError,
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

ACTIVE = ("queued", "running")
DEFAULT_TRAIN_TIMEOUT_S = 1800.0
DEFAULT_TRAIN_MEMORY_MB = 4096


@dataclass
class Job:
    """A training job's record; changed only under ``TrainingJobs``' lock."""

    id: str
    name: str
    category: str
    state: str = "queued"  # queued | running | done | failed | cancelled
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
        *,
        timeout_s: float = DEFAULT_TRAIN_TIMEOUT_S,
        memory_mb: int = DEFAULT_TRAIN_MEMORY_MB,
    ) -> None:
        self._registry = registry
        self._events = events
        self.jobs_dir = jobs_dir
        self.timeout_s = float(timeout_s)
        self.memory_mb = int(memory_mb)
        self._lock = threading.Lock()
        self._jobs: dict[str, Job] = {}
        self._reserved: set[str] = set()  # names of models being trained
        self._cancel: dict[str, threading.Event] = {}
        self._slots = threading.BoundedSemaphore(max(1, int(max_training_jobs)))
        self._load_records()

    # ------------------------------------------------------------------ records

    def _record_path(self, job_id: str) -> Path:
        return self.jobs_dir / f"{job_id}.json"

    def _save(self, job: Job) -> None:
        """Write the job's record atomically (caller holds the lock)."""
        from shapespace.core.data.io import atomic_write_text

        try:
            atomic_write_text(self._record_path(job.id), json.dumps(asdict(job)))
        except OSError as exc:  # a full disk must not fail the job itself
            log.warning("could not write the record of job %s: %s", job.id, exc)

    def _load_records(self) -> None:
        """Jobs of an earlier run on this folder; those it left unfinished become failed."""
        if not self.jobs_dir.is_dir():
            return
        for path in sorted(self.jobs_dir.glob("*.json")):
            job_id = path.stem
            if not is_job_id(job_id):
                continue
            try:
                raw = json.loads(path.read_text())
                job = Job(**{k: raw[k] for k in raw if k in Job.__dataclass_fields__})
            except (OSError, ValueError, TypeError) as exc:
                log.warning("skipping job record %s: %s", path, exc)
                continue
            if job.id != job_id:
                continue
            if job.state in ACTIVE:
                job.state, job.stage = "failed", "failed"
                job.error = "the server stopped before the job finished; start it again"
                job.finished = time.time()
                self._save(job)
            shutil.rmtree(self.jobs_dir / job_id, ignore_errors=True)  # its staged uploads
            self._jobs[job.id] = job
        self._prune()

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
        total = sum(_size(b) for _, b in items)
        check_upload_size(total, max_upload_bytes, f"the meshes have {total} bytes in all")
        staged: list[tuple[str, str, bytes | Path]] = []  # (instance name, extension, data)
        used: set[str] = set()
        for i, (client_name, data) in enumerate(items):
            ext = Path(str(client_name)).suffix.lower().lstrip(".")
            if ext not in MESH_EXTENSIONS:
                raise UnsupportedFormatError(
                    f"file {i}: unsupported mesh format {ext or '(none)'!r}; use one of "
                    f"{', '.join(MESH_EXTENSIONS)}"
                )
            if not _size(data):
                raise InvalidInputError(f"file {i}: empty")
            staged.append((
                _instance_name(client_name, i, used),
                ext,
                Path(data) if isinstance(data, Path) else bytes(data),
            ))
        if opts.canonical != "auto" and opts.canonical not in used:
            raise InvalidInputError(f"canonical: no uploaded instance named {opts.canonical!r}")
        if opts.overrides:  # before any work: each names an uploaded instance, known keys
            from shapespace.core.space.alignment import check_overrides

            check_overrides(opts.overrides, sorted(used))

        models_dir = self._registry.models_dir
        with self._lock:
            # reserved before loaded: a finishing job adds its model before it releases the
            # name, so at every moment a taken name is in one of the two
            if name in self._reserved or self._registry.has(name) or (models_dir / name).exists():
                raise ConflictError(f"a model named {name!r} already exists")
            self._reserved.add(name)
            job = Job(uuid.uuid4().hex, name, category, created=time.time())
            self._jobs[job.id] = job
            self._cancel[job.id] = threading.Event()
            self._prune()
            self._save(job)
        folder = self.jobs_dir / job.id
        try:
            folder.mkdir(parents=True)  # parents: the jobs folder may have been cleaned up
            paths = []
            for i, (inst, ext, data) in enumerate(staged):
                p = folder / f"mesh_{i:03d}.{ext}"
                if isinstance(data, Path):
                    shutil.copyfile(data, p)  # an upload streamed to disk: copied in chunks
                else:
                    p.write_bytes(data)
                paths.append((inst, p))
        except OSError as exc:
            with self._lock:
                self._reserved.discard(name)
                self._jobs.pop(job.id, None)
                self._cancel.pop(job.id, None)
            self._record_path(job.id).unlink(missing_ok=True)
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

    def cancel(self, job_id: str) -> dict[str, Any]:
        """Cancel a queued or running job (its process is killed, nothing is saved; the record
        stays, state ``cancelled``); a finished job's record is removed. Returns the record."""
        if not is_job_id(job_id):
            raise NotFoundError(f"unknown job {job_id!r}")
        with self._lock:
            job = self._jobs.get(job_id)
            if job is None:
                raise NotFoundError(f"unknown job {job_id!r}")
            if job.state not in ACTIVE:
                self._jobs.pop(job_id, None)
                self._record_path(job_id).unlink(missing_ok=True)
                return job.as_json()
            event = self._cancel.get(job_id)
            job.state, job.stage = "cancelled", "cancelled"
            job.finished = time.time()
            self._save(job)
            out = job.as_json()
        if event is not None:
            event.set()
        self._events.notify("job", job_id)
        return out

    # ------------------------------------------------------------------ the job thread

    def _set(self, job: Job, **changes: Any) -> None:
        with self._lock:
            if job.state == "cancelled":  # cancellation is final
                return
            for k, v in changes.items():
                setattr(job, k, v)
            self._save(job)
        self._events.notify("job", job.id)

    def _run(
        self, job: Job, paths: list[tuple[str, Path]], opts: TrainingOptions, folder: Path
    ) -> None:
        cancel = self._cancel.get(job.id) or threading.Event()
        models_dir = self._registry.models_dir
        target = models_dir / job.name
        final: dict[str, Any] | None = None
        try:
            # the name was validated by MODEL_NAME; make sure it cannot leave models_dir
            if target.resolve().parent != models_dir.resolve():
                raise InvalidInputError("invalid model name")
            while not self._slots.acquire(timeout=0.2):
                if cancel.is_set():
                    return
            try:
                if cancel.is_set():
                    return
                self._set(job, state="running", stage="starting", progress=0.01)
                final = self._supervise(job, paths, opts, folder, target, cancel)
            finally:
                self._slots.release()
        except InvalidInputError as exc:
            final = {"state": "failed", "stage": "failed", "error": str(exc)}
        except Exception as exc:  # report, never kill the server
            log.exception("training job %s failed", job.id)
            final = {"state": "failed", "stage": "failed", "error": f"internal error: {exc}"}
        finally:
            if cancel.is_set() or (final or {}).get("state") != "done":
                # nothing of a stopped job stays: a model saved in its last instant, or the
                # temporary sibling folder of an interrupted save
                if final is None or final.get("state") != "done":
                    if target.exists() and not self._registry.has(job.name):
                        shutil.rmtree(target, ignore_errors=True)
                for tmp in models_dir.glob(f".{job.name}.*.tmp"):
                    shutil.rmtree(tmp, ignore_errors=True)
            # clean up first: a job that reads as finished has left nothing behind
            shutil.rmtree(folder, ignore_errors=True)
            with self._lock:
                self._reserved.discard(job.name)
                self._cancel.pop(job.id, None)
        if final is not None:
            self._set(job, finished=time.time(), **final)

    def _supervise(
        self,
        job: Job,
        paths: list[tuple[str, Path]],
        opts: TrainingOptions,
        folder: Path,
        target: Path,
        cancel: threading.Event,
    ) -> dict[str, Any] | None:
        """Run the child process for ``job``; the final record changes (``None``: cancelled)."""
        from shapespace.core.data.io import atomic_write_text

        from .training_worker import ENTRY_CODE

        spec = {
            "meshes": [(inst, str(p)) for inst, p in paths],
            "options": asdict(opts),
            "name": job.name,
            "category": job.category,
            "target": str(target),
        }
        spec_path = atomic_write_text(folder / "spec.json", json.dumps(spec))
        proc = subprocess.Popen(
            [sys.executable, "-c", ENTRY_CODE, str(spec_path), str(self.memory_mb)],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            close_fds=True,
            env=_child_env(),
        )
        deadline = time.monotonic() + self.timeout_s
        result: dict[str, Any] | None = None
        error: str | None = None
        try:
            assert proc.stdout is not None
            while True:
                if cancel.is_set():
                    return None
                if time.monotonic() > deadline:
                    return {
                        "state": "failed",
                        "stage": "failed",
                        "error": f"training took longer than {self.timeout_s:g} s and was "
                        "stopped",
                    }
                ready, _, _ = select.select([proc.stdout], [], [], 0.2)
                if not ready:
                    continue
                line = proc.stdout.readline()
                if not line:
                    break  # the child exited
                try:
                    msg = json.loads(line)
                except ValueError:
                    continue
                if "result" in msg:
                    result = msg["result"]
                elif "error" in msg:
                    error = str(msg["error"])[:500]
                else:
                    changes = {}
                    if "progress" in msg:
                        changes["progress"] = float(msg["progress"])
                    if "stage" in msg:
                        changes["stage"] = str(msg["stage"])[:200]
                    self._set(job, **changes)
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.wait()
            if proc.stdout is not None:
                proc.stdout.close()
        if result is not None and target.is_dir():
            self._set(job, stage="loading", progress=0.98)
            self._registry.add_folder(target, if_changed=True)  # the watch may have been first
            return {"state": "done", "stage": "done", "progress": 1.0, "result": result}
        if error is None:
            error = f"the training process exited unexpectedly (status {proc.returncode})"
        return {"state": "failed", "stage": "failed", "error": error}

    def _prune(self) -> None:
        """Drop the oldest finished jobs beyond ``MAX_JOBS_KEPT`` (caller holds the lock)."""
        finished = sorted(
            (j for j in self._jobs.values() if j.finished is not None), key=lambda j: j.finished
        )
        while len(self._jobs) > MAX_JOBS_KEPT and finished:
            old = finished.pop(0).id
            self._jobs.pop(old, None)
            self._record_path(old).unlink(missing_ok=True)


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


def _size(data: Any) -> int:
    """Bytes of an upload given as bytes or as the path of a file."""
    return Path(data).stat().st_size if isinstance(data, Path) else len(data)


def _child_env() -> dict[str, str]:
    import os

    env = dict(os.environ)
    for key in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        env.setdefault(key, "1")  # one core per job
    return env


ALIGNMENT_FILES = {"alignment.md": "text/markdown; charset=utf-8",
                   "contact_sheet.png": "image/png",
                   "alignment.json": "application/json"}


def alignment_file(models_dir: Path, name: str, file: str) -> tuple[Path, str]:
    """``(path, media type)`` of a trained model's alignment output (``MODEL/alignment/``:
    the report, the contact sheet, the record); ``NotFoundError`` for an unknown model or
    file, or a model trained without ``align``. Neither name becomes a path unchecked."""
    if not is_name(name) or file not in ALIGNMENT_FILES:
        raise NotFoundError(f"no alignment file {file!r} of model {name!r} (files: "
                            f"{', '.join(ALIGNMENT_FILES)})")
    path = Path(models_dir) / name / "alignment" / file
    if not path.is_file():
        raise NotFoundError(f"model {name!r} has no {file} (trained without align?)")
    return path, ALIGNMENT_FILES[file]


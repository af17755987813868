"""Private jobs folders on disk: the temp folder a service stages training uploads and keeps
job records in when it is given no ``jobs_dir`` (``shapespace-jobs-*``, with the owner's PID
in ``owner.pid``), and the clean-up of those left by services that were killed before they
could remove theirs (``remove_stale_job_folders``, run when a new one is made)."""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from pathlib import Path

JOBS_PREFIX = "shapespace-jobs-"
OWNER_FILE = "owner.pid"
STALE_UNOWNED_S = 3600.0  # a private jobs folder without an owner file, older than this


def new_private_jobs_dir() -> Path:
    """A fresh private jobs folder in the temp folder, owned by this process (its PID in
    ``owner.pid``), after removing the stale ones (``remove_stale_job_folders``)."""
    remove_stale_job_folders()
    folder = Path(tempfile.mkdtemp(prefix=JOBS_PREFIX))
    (folder / OWNER_FILE).write_text(str(os.getpid()))
    return folder


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        return True
    return True


def remove_stale_job_folders(root: Path | str | None = None) -> list[Path]:
    """Remove private jobs folders (``shapespace-jobs-*`` in ``root``, default the temp
    folder) left by services that died without closing (killed with -9): those whose owner
    process is gone, or, without an owner file, untouched for an hour. Returns them."""
    root = Path(root if root is not None else tempfile.gettempdir())
    removed = []
    try:
        candidates = list(root.glob(JOBS_PREFIX + "*"))
    except OSError:
        return removed
    for d in candidates:
        try:
            if not d.is_dir() or d.is_symlink() or d.stat().st_uid != os.getuid():
                continue
            owner = d / OWNER_FILE
            if owner.is_file():
                try:
                    stale = not _pid_alive(int(owner.read_text().strip()))
                except ValueError:
                    stale = True
            else:
                stale = time.time() - d.stat().st_mtime > STALE_UNOWNED_S
        except OSError:
            continue
        if stale:
            shutil.rmtree(d, ignore_errors=True)
            removed.append(d)
    return removed

"""Private jobs folders (``app/service/job_folders.py``): a service given no ``jobs_dir``
removes the folders left by killed services when it starts (owner process gone, or no owner
file and untouched for an hour), keeps a running service's, and writes its own PID into its
own; the removal looks only at real folders of this user, never through a link.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from shapespace.app.service import Service, remove_stale_job_folders


def _dead_pid() -> int:
    """The PID of a process that has exited (and been reaped)."""
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    return dead.pid


def test_stale_private_job_folders_are_removed_on_start(models_dir: Path, tmp_path: Path,
                                                        monkeypatch) -> None:
    # the temp folder is this test's own: another service killed meanwhile (another test
    # run on the machine) cannot leave a stale folder where the last check looks
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    stale = Path(tempfile.mkdtemp(prefix="shapespace-jobs-"))
    (stale / "owner.pid").write_text(str(_dead_pid()))
    (stale / "mesh_000.ply").write_bytes(b"x" * 100)
    old = Path(tempfile.mkdtemp(prefix="shapespace-jobs-"))  # no owner file, 2 h old
    os.utime(old, (time.time() - 7200, time.time() - 7200))
    alive = Path(tempfile.mkdtemp(prefix="shapespace-jobs-"))  # a running service's
    (alive / "owner.pid").write_text(str(os.getpid()))
    with Service(models_dir) as svc:
        assert svc.jobs_dir.parent == tmp_path  # the service's own folder is there too
        assert not stale.exists() and not old.exists()
        assert alive.exists() and svc.jobs_dir.exists()
        assert (svc.jobs_dir / "owner.pid").read_text() == str(os.getpid())
    assert not svc.jobs_dir.exists()  # removed on close
    assert remove_stale_job_folders() == []  # nothing else stale left to find
    assert sorted(tmp_path.glob("shapespace-jobs-*")) == [alive]


def test_only_real_folders_of_the_prefix_are_judged(tmp_path: Path) -> None:
    """In a folder of its own: a garbled owner file is stale, a fresh unowned folder and a
    live owner's are kept; a link to a stale folder, a plain file of the prefix and another
    name are left alone (the link's target too)."""
    garbled = tmp_path / "shapespace-jobs-garbled"
    garbled.mkdir()
    (garbled / "owner.pid").write_text("not a pid")
    fresh = tmp_path / "shapespace-jobs-fresh"  # no owner file, just made
    fresh.mkdir()
    alive = tmp_path / "shapespace-jobs-alive"
    alive.mkdir()
    (alive / "owner.pid").write_text(str(os.getpid()))
    target = tmp_path / "elsewhere"  # a dead owner's folder, under another name
    target.mkdir()
    (target / "owner.pid").write_text(str(_dead_pid()))
    link = tmp_path / "shapespace-jobs-link"
    link.symlink_to(target, target_is_directory=True)
    plain = tmp_path / "shapespace-jobs-file"
    plain.write_text("x")
    assert remove_stale_job_folders(tmp_path) == [garbled]
    assert not garbled.exists()
    assert fresh.is_dir() and alive.is_dir() and target.is_dir() and link.is_symlink()
    assert plain.is_file()
    assert remove_stale_job_folders(tmp_path / "missing") == []  # no such folder: nothing

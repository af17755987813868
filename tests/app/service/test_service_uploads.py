"""The uploads folder (``app/service/uploads.py``, ``UploadsFolder``): emptied when made (what
a killed server left), made again when it is gone, fresh names; a staged upload is checked
(size 413, format name 415) before anything is written and removed after use, also when the
use fails.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from shapespace.app.service import PayloadTooLargeError
from shapespace.app.service.uploads import UploadsFolder
from shapespace.core.errors import UnsupportedFormatError


def test_the_folder_is_emptied_when_made_and_made_again_when_gone(tmp_path: Path) -> None:
    folder = tmp_path / "uploads"
    folder.mkdir()
    (folder / "upload-left.tmp").write_bytes(b"left by a killed server")
    uploads = UploadsFolder(folder)
    assert folder.is_dir() and not any(folder.iterdir())
    a, b = uploads.new_path(), uploads.new_path()
    assert a != b and a.parent == b.parent == folder and a.is_file()
    folder.joinpath(a.name).unlink()
    folder.joinpath(b.name).unlink()
    folder.rmdir()  # the jobs folder removed under a running service (close)
    c = uploads.new_path()
    assert c.is_file() and c.parent == folder


def test_a_staged_upload_is_checked_first_and_removed_after(tmp_path: Path) -> None:
    folder = tmp_path / "uploads"
    uploads = UploadsFolder(folder)
    with uploads.staged(b"0 0 0\n", "cloud.xyz", None, max_upload_bytes=6) as path:
        assert path.parent == folder and path.read_bytes() == b"0 0 0\n"
    assert not path.exists()
    with pytest.raises(RuntimeError), uploads.staged(b"abc", None, None, 10) as path:
        raise RuntimeError("the fit failed")
    assert not path.exists()
    with pytest.raises(PayloadTooLargeError), uploads.staged(b"x" * 11, None, None, 10):
        pass
    with pytest.raises(UnsupportedFormatError), uploads.staged(b"x", None, "p/l/y", 10):
        pass
    assert not any(folder.iterdir())  # nothing written for the refused ones

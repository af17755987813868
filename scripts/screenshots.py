"""Regenerate the README's viewer screenshots from the browser tests (one command).

    python scripts/screenshots.py

runs ``tests/app/viewer/test_viewer_browser.py`` and ``tests/app/viewer/test_viewer_explorer.py``
in headless
Chromium (under the heavy lock when ``flock`` exists), which write their screenshots to
``artifacts/screenshots/``, then copies the ones the README shows into ``docs/images/``.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHOTS = ROOT / "artifacts" / "screenshots"
IMAGES = ROOT / "docs" / "images"
# README image -> the test screenshot it is taken from
README_IMAGES = {
    "explore.png": "14_latent_map.png",
    "complete.png": "03_complete_result.png",
    "viewer_framed.png": "10_upload_framed.png",
    "viewer_error.png": "11_error_overlay_good.png",
    "viewer_doubtful.png": "13_doubtful_badge.png",
}


def main() -> int:
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
           "tests/app/viewer/test_viewer_browser.py", "tests/app/viewer/test_viewer_explorer.py"]
    if shutil.which("flock"):
        cmd = ["flock", "/tmp/shapespace-heavy.lock", *cmd]
    rc = subprocess.call(cmd, cwd=ROOT)
    if rc != 0:
        print("browser tests failed: screenshots not copied", file=sys.stderr)
        return rc
    IMAGES.mkdir(parents=True, exist_ok=True)
    for dst, src in README_IMAGES.items():
        shutil.copyfile(SHOTS / src, IMAGES / dst)
        print(f"docs/images/{dst} <- artifacts/screenshots/{src}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

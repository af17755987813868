"""CLI manners and user copies, through the real ``shapespace`` command in subprocesses: a
closed pipe ends quietly, each note once, ``info``/``complete`` say which copy of a model they
loaded, ``models list``/``reset`` drop a user copy, ``make run`` takes the ports, ``evaluate
--quick`` says how many instances it uses."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from shapespace.core.space.store import SHIPPED_MODELS_DIR

from tests.conftest import ROOT

pytestmark = pytest.mark.skipif(
    not (ROOT / "models" / "mug" / "model.json").is_file(), reason="models/mug not built"
)


def _env(user: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env["SHAPESPACE_MODELS"] = str(user)
    env["OPENBLAS_NUM_THREADS"] = "1"
    return env


def _ss(user: Path, *args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(["shapespace", *args], env=_env(user), capture_output=True, text=True,
                          timeout=300, **kw)


@pytest.fixture(scope="module")
def view(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("manners")
    out = _ss(tmp / "none", "generate", "mug", "--count", "1", "--seed", "1000", "--start", "1",
              "--views", "1", "--out", str(tmp / "v"), "--quiet")
    assert out.returncode == 0, out.stderr
    return tmp / "v" / "views" / "mug_001_view0.ply"


def test_json_into_a_closed_pipe_ends_quietly(tmp_path, view):
    """``shapespace complete ... --json | head -c 10``, a real pipe whose reader leaves after
    10 bytes of the ~100 kB answer: no BrokenPipeError, no traceback, exit 0."""
    cmd = f"shapespace complete mug {view} --json | head -c 10; echo; echo rc=${{PIPESTATUS[0]}}"
    out = subprocess.run(["bash", "-c", cmd], env=_env(tmp_path), capture_output=True,
                         text=True, timeout=300)
    assert out.stdout.startswith("{\n  \"mod"), out.stdout
    assert "rc=0" in out.stdout
    assert "Traceback" not in out.stderr and "BrokenPipe" not in out.stderr, out.stderr


def test_text_output_says_the_copy_and_each_note_once(tmp_path, view):
    out = _ss(tmp_path, "complete", "mug", str(view))
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert f"the shipped copy: {(SHIPPED_MODELS_DIR / 'mug').resolve()}" in lines[0]
    notes = [ln for ln in lines if ln.startswith("note ")]
    assert notes and len(notes) == len(set(notes))
    assert not any("% of the shape near" in ln for ln in lines)  # one coverage figure
    assert any("coverage 0." in ln for ln in lines)


def test_a_user_copy_is_named_everywhere_and_reset_drops_it(tmp_path, view):
    user = tmp_path / "user"
    shutil.copytree(SHIPPED_MODELS_DIR / "mug", user / "mug")  # what a grasp save makes
    info = json.loads(_ss(user, "info", "mug", "--json").stdout)
    assert info["source"] == "user" and Path(info["folder"]) == (user / "mug").resolve()
    assert info["name"] == "mug"  # the card is still there
    assert "copy          user:" in _ss(user, "info", "mug").stdout
    done = json.loads(_ss(user, "complete", "mug", str(view), "--json").stdout)
    assert done["source"] == "user" and Path(done["folder"]) == (user / "mug").resolve()
    listed = json.loads(_ss(user, "models", "list", "--json").stdout)
    mug = next(m for m in listed["models"] if m["name"] == "mug")
    assert mug == {"name": "mug", "source": "user", "folder": str(user / "mug"),
                   "shadows": True}
    out = _ss(user, "models", "reset", "mug")
    assert out.returncode == 0, out.stderr
    assert "now loads the shipped copy" in out.stdout and not (user / "mug").exists()
    assert json.loads(_ss(user, "info", "mug", "--json").stdout)["source"] == "shipped"
    # nothing left to drop; a name is never a path
    assert _ss(user, "models", "reset", "mug").returncode == 2
    assert _ss(user, "models", "reset", "../mug").returncode == 2
    assert (SHIPPED_MODELS_DIR / "mug" / "model.json").is_file()


def test_reset_of_the_only_copy_needs_confirmation(tmp_path):
    from shapespace.app.service.user_data import drop_user_copy, model_copies
    from shapespace.core.errors import ConflictError

    user = tmp_path / "user"
    shutil.copytree(SHIPPED_MODELS_DIR / "mug", user / "my_mug")  # a model trained there
    with pytest.raises(ConflictError):
        drop_user_copy("my_mug", user)
    assert (user / "my_mug").is_dir()
    assert {"name": "my_mug", "source": "user", "folder": str(user / "my_mug"),
            "shadows": False} in model_copies(user)
    assert drop_user_copy("my_mug", user, only_copy=True) == user / "my_mug"
    assert not (user / "my_mug").exists() and not list(user.iterdir())  # no leftovers


def test_make_run_takes_the_ports():
    if shutil.which("make") is None:
        pytest.skip("no make")
    out = subprocess.run(["make", "-n", "run", "PORT=9123", "VIEWER_PORT=9124"], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "shapespace serve --port 9123 --viewer-port 9124" in out.stdout
    plain = subprocess.run(["make", "-n", "run"], cwd=ROOT, capture_output=True, text=True)
    assert "shapespace serve --port 8000 --viewer-port 8080" in plain.stdout


def test_evaluate_quick_says_how_many_instances(tmp_path):
    out = _ss(tmp_path, "evaluate", "--help")
    assert "1 instance" in " ".join(out.stdout.split())
    gen = _ss(tmp_path, "generate", "mug", "--count", "2", "--seed", "1000", "--start", "1",
              "--out", str(tmp_path / "ev"), "--quiet")
    assert gen.returncode == 0, gen.stderr
    run = _ss(tmp_path, "evaluate", "mug", str(tmp_path / "ev"), "--out", str(tmp_path / "r"),
              "--quick", "--methods", "cls", "--partial-views", "1", "--no-full",
              "--no-progress", "--workers", "1")
    assert run.returncode == 0, run.stderr
    assert "quick run: 1 of 2 held-out instances (--instances N for more)" in run.stdout

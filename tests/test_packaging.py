"""The wheel works away from the checkout (``pip install .``, not editable).

The wheel is built from a copy of the package's sources (so the build leaves nothing in the
checkout), installed into a virtual environment of its own, and run from an empty directory
that is not the checkout: the ``shapespace`` command finds the shipped models and static
files, completes a view it generated, and ``load_model("mug")`` resolves a shipped name.

Where the dependencies come from:

- CI (``.ci/run``) builds the wheel once, installs it into a second fresh venv with the
  runtime lock (``requirements/run.lock``), and points this test at both with
  ``SHAPESPACE_WHEEL`` (the ``.whl``) and ``SHAPESPACE_WHEEL_VENV`` (the venv): a truly
  fresh install, smoke-tested once.
- Elsewhere the test builds the wheel itself and installs it ``--no-deps`` into a new venv
  whose dependencies come from the running venv through a ``.pth`` line naming the running
  venv's site-packages. A ``.pth`` line only appends a directory to ``sys.path``; the ``.pth``
  files inside that directory are not processed, so the running venv's *editable*
  shapespace (an import hook installed by such a file) is not visible: ``shapespace`` can
  only come from the wheel, which the test checks. Installing the whole lock there instead
  would cost a minute or more per run for no extra coverage of the wheel itself.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import sysconfig
import time
import urllib.request
import venv
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = ("setup.py", "pyproject.toml", "README.md", "core", "app", "models", "static")
pytestmark = pytest.mark.slow


def _shipped_files() -> list[str]:
    """Paths inside the wheel that must be there: every shipped model's files, static/*."""
    want = []
    for card in sorted((ROOT / "models").glob("*/model.json")):
        for f in ("arrays.npz", "model.json", "grasps.json"):
            want.append(f"shapespace/models/{card.parent.name}/{f}")
    for f in sorted((ROOT / "static").rglob("*")):
        if f.is_file():
            want.append(f"shapespace/static/{f.relative_to(ROOT / 'static').as_posix()}")
    return want


def _build_wheel(out: Path) -> Path:
    src = out / "src"
    src.mkdir()
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for name in SOURCES:
        p = ROOT / name
        if p.is_dir():
            shutil.copytree(p, src / name, ignore=ignore)
        else:
            shutil.copy2(p, src / name)
    run = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", str(src), "-w", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stdout + run.stderr
    (wheel,) = out.glob("shapespace-*.whl")
    return wheel


def _make_venv(root: Path, wheel: Path) -> Path:
    """A venv with the wheel installed (no deps); deps come from the running venv (see top)."""
    env_dir = root / "venv"
    venv.EnvBuilder(with_pip=False, clear=True).create(env_dir)
    py = env_dir / "bin" / "python"
    purelib = subprocess.run(
        [str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    ours = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
    Path(purelib, "_running_venv_deps.pth").write_text("\n".join(sorted(ours)) + "\n")
    run = subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(py), "install", "-q", "--no-deps",
         str(wheel)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stdout + run.stderr
    return env_dir


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> tuple[Path, Path]:
    """(the wheel file, a venv it is installed in)."""
    wheel_env, venv_env = os.environ.get("SHAPESPACE_WHEEL"), os.environ.get(
        "SHAPESPACE_WHEEL_VENV"
    )
    if wheel_env or venv_env:
        assert wheel_env and venv_env, "set both SHAPESPACE_WHEEL and SHAPESPACE_WHEEL_VENV"
        return Path(wheel_env), Path(venv_env)
    root = tmp_path_factory.mktemp("wheel")
    wheel = _build_wheel(root)
    return wheel, _make_venv(root, wheel)


@pytest.fixture()
def away(tmp_path) -> Path:
    """An empty working directory outside the checkout."""
    d = tmp_path / "elsewhere"
    d.mkdir()
    assert ROOT not in d.parents
    return d


def _env(venv_dir: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["PATH"] = f"{venv_dir / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    env["VIRTUAL_ENV"] = str(venv_dir)
    env["OPENBLAS_NUM_THREADS"] = "1"
    return env


def _run(venv_dir: Path, cwd: Path, *cmd: str, timeout: float = 300) -> str:
    out = subprocess.run(
        list(cmd), cwd=cwd, env=_env(venv_dir), capture_output=True, text=True, timeout=timeout
    )
    assert out.returncode == 0, f"{cmd}: exit {out.returncode}\n{out.stdout}\n{out.stderr}"
    return out.stdout


def test_wheel_holds_the_shipped_models_and_static_files(installed):
    wheel, _ = installed
    names = set(zipfile.ZipFile(wheel).namelist())
    want = _shipped_files()
    assert any("/models/mug/" in w for w in want) and any("/static/" in w for w in want)
    missing = [w for w in want if w not in names]
    assert not missing, f"not in {wheel.name}: {missing}"
    # one top-level name: nothing installs as a bare `core` or `app`
    tops = {n.split("/")[0] for n in names if not n.startswith("shapespace-")}
    assert tops == {"shapespace"}, tops


def test_installed_package_is_the_wheel_not_the_checkout(installed, away):
    _, env_dir = installed
    where = _run(
        env_dir, away, str(env_dir / "bin" / "python"), "-c",
        "import shapespace.core, shapespace.app.cli as c; "
        "print(shapespace.core.__file__); print(c.SHIPPED_MODELS)",
    ).split()
    for p in where:
        p = Path(p).resolve()
        assert p.is_relative_to(env_dir.resolve()), where  # CI's venv may sit in build/
        for folder in ("core", "app", "models", "static"):
            assert not p.is_relative_to(ROOT / folder), where


def test_load_model_resolves_a_shipped_name(installed, away):
    _, env_dir = installed
    out = _run(
        env_dir, away, str(env_dir / "bin" / "python"), "-c",
        "from shapespace.core.space import load_model; m = load_model('mug'); "
        "print(m.q, m.canonical.shape[0])",
    )
    q, m = (int(v) for v in out.split())
    assert q >= 1 and m >= 100
    assert list(away.iterdir()) == []


def test_generate_and_complete_from_another_directory(installed, away):
    _, env_dir = installed
    version = _run(env_dir, away, "shapespace", "-V")
    assert version.startswith("shapespace ")
    _run(env_dir, away, "shapespace", "generate", "mug", "--count", "1", "--seed", "5",
         "--start", "1", "--views", "1", "--out", "d", "--quiet")
    (view,) = (away / "d" / "views").glob("*.ply")
    fit = json.loads(
        _run(env_dir, away, "shapespace", "complete", "mug", str(view.relative_to(away)),
             "--out", "completed.ply", "--json")
    )
    assert len(fit["latent"]) >= 1 and len(fit["rotation"]) == 4
    assert fit["grasps"], "the shipped mug's grasps were not warped"
    assert (away / "completed.ply").stat().st_size > 1000


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _get(url: str) -> tuple[int, bytes]:
    with urllib.request.urlopen(url, timeout=5) as r:  # loopback only
        return r.status, r.read()


def test_serve_finds_shipped_models_and_static_files(installed, away):
    _, env_dir = installed
    api, viewer = _free_port(), _free_port()
    proc = subprocess.Popen(
        ["shapespace", "serve", "--port", str(api), "--viewer-port", str(viewer), "--fits", "1"],
        cwd=away, env=_env(env_dir), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    try:
        deadline = time.monotonic() + 120
        while True:
            assert proc.poll() is None, f"serve exited {proc.returncode}: {proc.stdout.read()}"
            try:
                status, _ = _get(f"http://127.0.0.1:{api}/health")
                if status == 200:
                    break
            except OSError:
                pass
            assert time.monotonic() < deadline, "serve did not answer in 120 s"
            time.sleep(0.5)
        status, page = _get(f"http://127.0.0.1:{api}/")
        assert status == 200 and b"<html" in page.lower()
        status, body = _get(f"http://127.0.0.1:{api}/models")
        names = {m["name"] for m in json.loads(body)}
        assert {"mug", "drill"} <= names, names
        status, page = _get(f"http://127.0.0.1:{viewer}/")
        assert status == 200 and page
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()

"""The README is executable and current.

Every ``bash`` and ``python`` block of README.md runs, in order, in one temporary directory
(a newcomer's empty working directory: the blocks may only use files that earlier blocks
made). A block right after ``<!-- readme-test: skip (reason) -->`` is not run, and must say
why; a block after ``<!-- readme-test: server -->`` runs against a real ``shapespace serve``
of a *copy* of the shipped models, on a free port substituted for ``localhost:8000``. The
measured figures must be the ones ``scripts/readme_figures.py`` makes from
``benchmarks/results/``.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.M | re.S)
MARKER = re.compile(r"<!-- readme-test: (skip|server)\b\s*(.*?)-->\s*$")


@dataclass(frozen=True)
class Block:
    line: int  # 1-based line of the opening fence
    lang: str
    code: str
    mode: str  # "run" | "skip" | "server"
    reason: str


def readme_blocks(text: str) -> list[Block]:
    """The fenced code blocks of ``text`` with the marker on the line before each."""
    blocks = []
    for m in FENCE.finditer(text):
        before = text[: m.start()].rstrip("\n").rsplit("\n", 1)[-1]
        marker = MARKER.search(before)
        mode, reason = (marker[1], marker[2].strip(" ()")) if marker else ("run", "")
        line = text.count("\n", 0, m.start()) + 1
        blocks.append(Block(line, m[1], m[2], mode, reason))
    return blocks


BLOCKS = readme_blocks(README.read_text())
RUNNABLE = [b for b in BLOCKS if b.lang in ("bash", "sh", "python")]


def test_blocks_are_found_and_every_skip_says_why():
    assert len(RUNNABLE) >= 6
    run = [b for b in RUNNABLE if b.mode != "skip"]
    assert len(run) >= 4, "nearly every README block is skipped"
    for b in RUNNABLE:
        if b.mode == "skip":
            assert len(b.reason) >= 10, f"README line {b.line}: a skip needs a reason"
    for b in BLOCKS:
        if b.mode != "run":
            assert b.lang in ("bash", "sh", "python"), f"README line {b.line}: marker on {b.lang!r}"


def test_no_block_writes_outside_its_working_directory():
    for b in RUNNABLE:
        if b.mode == "skip":
            continue
        for path in re.findall(r"--out\s+(\S+)", b.code) + re.findall(r"-o\s+(\S+)", b.code):
            assert not path.startswith(("/", "..")), f"README line {b.line}: writes to {path}"


def test_the_figures_are_the_recorded_ones():
    script = ROOT / "scripts" / "readme_figures.py"
    spec = importlib.util.spec_from_file_location("readme_figures", script)
    figures = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(figures)
    text = README.read_text()
    assert figures.fill(text) == text, "run: python scripts/readme_figures.py"
    # the training time shown is the one recorded in benchmarks/results/shape_space.md
    recorded = (ROOT / "benchmarks" / "results" / "shape_space.md").read_text()
    train = re.search(r"^\| (train mug[^|]*)\| ([^|]+) \|", recorded, re.M)
    assert train and f"| {train[1]}| {train[2]} |" in text


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    bindir = str(Path(sys.executable).parent)  # the venv's `shapespace` command
    env["PATH"] = f"{bindir}{os.pathsep}{env.get('PATH', '')}"
    env["OPENBLAS_NUM_THREADS"] = "1"
    return env


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _tree_digest(folder: Path) -> str:
    h = hashlib.sha256()
    for f in sorted(folder.rglob("*")):
        if f.is_file():
            h.update(f.relative_to(folder).as_posix().encode())
            h.update(f.read_bytes())
    return h.hexdigest()


class _Server:
    """``shapespace serve --models data/scratch-models`` (the README's scratch models folder,
    over the shipped models), API only, on a free port."""

    def __init__(self, workdir: Path):
        self.models = workdir / "data" / "scratch-models"
        self.models.mkdir(parents=True, exist_ok=True)  # the README's mkdir -p
        self.port = _free_port()
        self.proc = subprocess.Popen(
            ["shapespace", "serve", "--models", str(self.models), "--port", str(self.port),
             "--no-viewer", "--fits", "1"],
            cwd=workdir, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        )
        deadline = time.monotonic() + 120
        while True:
            assert self.proc.poll() is None, f"serve exited: {self.proc.stdout.read()}"
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{self.port}/health", timeout=5):
                    return
            except OSError:
                assert time.monotonic() < deadline, "serve did not answer in 120 s"
                time.sleep(0.5)

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def _run_block(b: Block, cwd: Path, port: int | None) -> subprocess.CompletedProcess:
    code = b.code
    if port is not None:
        code = re.sub(r"\blocalhost:8000\b", f"127.0.0.1:{port}", code)
    if b.lang == "python":
        cmd = [sys.executable, "-c", code]
    else:
        cmd = ["bash", "-e", "-u", "-o", "pipefail", "-c", code]
    return subprocess.run(cmd, cwd=cwd, env=_env(), capture_output=True, text=True, timeout=900)


@pytest.mark.slow
def test_every_readme_block_runs_in_order(tmp_path):
    if shutil.which("curl") is None:
        pytest.fail("the README's HTTP block needs curl (apt-get install -y curl)")
    from shapespace.app.cli import SHIPPED_MODELS

    shipped_before = _tree_digest(SHIPPED_MODELS)
    work = tmp_path / "newcomer"
    work.mkdir()
    ran = 0
    for b in RUNNABLE:
        if b.mode == "skip":
            continue
        server = _Server(work) if b.mode == "server" else None
        try:
            out = _run_block(b, work, server.port if server else None)
        finally:
            if server:
                server.stop()
        assert out.returncode == 0, (
            f"README block at line {b.line} failed (exit {out.returncode}):\n{b.code}\n"
            f"--- stdout\n{out.stdout[-3000:]}\n--- stderr\n{out.stderr[-3000:]}"
        )
        ran += 1
        if server and "align=true" in b.code:
            # REST training with align: one report line per mesh, and the contact sheet
            sheet = work / "data" / "messy_sheet.png"
            assert sheet.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", "no contact sheet"
            assert len([ln for ln in out.stdout.splitlines() if "mug_" in ln]) >= 2, out.stdout
        elif server:
            # the saved grasps went to a user copy in the scratch folder (the shipped model is
            # checked untouched below), round-tripped unchanged in content, and said so
            saved = json.loads((server.models / "mug" / "grasps.json").read_text())
            sent = json.loads((work / "data" / "http" / "grasps.json").read_text())
            assert saved["grasps"] == sent["grasps"]
            # (curl's answers end without a newline: the block's last print ends the output)
            assert out.stdout.rstrip().endswith(f"user {server.models / 'mug'}"), out.stdout[-300:]
    assert ran == len([b for b in RUNNABLE if b.mode != "skip"])
    # what the blocks wrote stayed in the working directory, under data/
    assert sorted(p.name for p in work.iterdir()) == ["data"]
    assert (work / "data" / "try" / "completed.ply").is_file()
    assert _tree_digest(SHIPPED_MODELS) == shipped_before, "a README block changed models/"

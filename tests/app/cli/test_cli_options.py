"""The ``shapespace`` command line: ``-V``/``--version``, and unknown options fail loudly.

Every subcommand is parsed by the real parser (``build_parser``); an unknown option, a
misspelt one or a prefix of a real one must exit with status 2 and name the offending
argument, never run the command with the option silently dropped.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest
from shapespace.app.cli import COMMANDS, build_parser, main
from shapespace.core import __version__

CLI = Path(__file__).resolve().parents[3] / "app" / "cli"

# a minimal valid argument list per subcommand (never run: an extra option is added to each)
VALID = {
    "generate": ["mug", "--out", "d"],
    "cpd": ["a.ply", "b.ply"],
    "train": ["d", "--out", "m"],
    "info": ["mug"],
    "models": ["list"],
    "complete": ["mug", "view.ply"],
    "evaluate": ["mug", "d", "--out", "r"],
    "serve": [],
    "trials": ["mug", "--out", "r"],
    "track": ["mug", "run.bag", "--depth-topic", "/d", "--info-topic", "/i", "--base-frame",
              "base", "--out", "r.mcap"],
    "align": ["d", "--out", "a"],
}


@pytest.mark.parametrize("flag", ["-V", "--version"])
def test_version(flag, capsys):
    with pytest.raises(SystemExit) as exc:
        main([flag])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"shapespace {__version__}"


def test_every_subcommand_is_covered():
    registered = set(build_parser()._subparsers._group_actions[0].choices)  # noqa: SLF001
    assert registered == set(COMMANDS) == set(VALID)


@pytest.mark.parametrize("command", sorted(VALID))
@pytest.mark.parametrize("extra", [["--bogus"], ["--bogus", "1"], ["-Z"], ["surplus_arg"]])
def test_unknown_arguments_fail_loudly(command, extra, capsys):
    parser = build_parser()
    parser.parse_args([command, *VALID[command]])  # the valid line parses
    with pytest.raises(SystemExit) as exc:
        parser.parse_args([command, *VALID[command], *extra])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert f"shapespace {command}: error: unrecognized arguments: {extra[0]}" in err


def test_a_prefix_of_a_real_option_is_not_accepted(capsys):
    parser = build_parser()
    assert parser.parse_args(["complete", "mug", "v.ply", "--max-iterations", "3"])
    with pytest.raises(SystemExit) as exc:
        parser.parse_args(["complete", "mug", "v.ply", "--max-it", "3"])
    assert exc.value.code == 2
    assert "unrecognized arguments: --max-it" in capsys.readouterr().err


def test_no_cli_module_parses_leniently():
    """``parse_known_args`` would drop unknown options silently; only the strict parser may."""
    for path in sorted(CLI.glob("*.py")):
        tree = ast.parse(path.read_text())
        calls = [
            n for n in ast.walk(tree)
            if isinstance(n, ast.Call) and getattr(n.func, "attr", "") == "parse_known_args"
        ]
        allowed = 1 if path.name == "__init__.py" else 0  # _StrictParser's own super() call
        assert len(calls) <= allowed, f"{path.name} calls parse_known_args"


def test_the_installed_command_exits_2_on_an_unknown_option(tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "shapespace.app.cli", "info", "mug", "--bogus"],
        cwd=tmp_path, capture_output=True, text=True, timeout=60,
    )
    assert out.returncode == 2
    assert "unrecognized arguments: --bogus" in out.stderr


def test_a_camera_pose_file_is_read_one_way_for_every_command(tmp_path):
    """``complete --camera-pose``, ``track --realsense --camera-pose`` and ``serve
    --live-source realsense --camera-pose`` read the file with one function: a 4×4 or
    position + quaternion; a missing, non-JSON or non-pose file names the file."""
    import json

    import numpy as np
    import pytest
    from shapespace.app.cli import read_camera_pose
    from shapespace.core.errors import InvalidInputError

    m = np.eye(4)
    m[:3, 3] = (0.1, -0.2, 0.5)
    (tmp_path / "m.json").write_text(json.dumps(m.tolist()))
    np.testing.assert_allclose(read_camera_pose(str(tmp_path / "m.json")), m)
    (tmp_path / "q.json").write_text(json.dumps({"position": [0.1, -0.2, 0.5],
                                                 "quaternion": [1, 0, 0, 0]}))
    np.testing.assert_allclose(read_camera_pose(str(tmp_path / "q.json")), m)
    with pytest.raises(InvalidInputError, match="cannot read the camera pose .*nope.json"):
        read_camera_pose(str(tmp_path / "nope.json"))
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(InvalidInputError, match="camera pose .*bad.json is not JSON"):
        read_camera_pose(str(tmp_path / "bad.json"))
    (tmp_path / "odd.json").write_text(json.dumps([1, 2, 3]))
    with pytest.raises(InvalidInputError, match="the camera pose .*odd.json: "):
        read_camera_pose(str(tmp_path / "odd.json"))

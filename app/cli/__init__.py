"""The ``shapespace`` command: one CLI, one module per subcommand.

Each module ``app/cli/<name>.py`` defines ``add_parser(subparsers)``, which registers its
subcommand and sets ``func`` to a function ``(args) -> int``. Heavy imports happen inside
those functions so that ``shapespace --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import re
import sys
from pathlib import Path
from typing import Any

from shapespace.core import __version__
from shapespace.core.errors import NotFoundError, ShapespaceError

COMMANDS = ("generate", "cpd", "align", "train", "info", "models", "complete", "evaluate",
            "trials", "serve", "track")
SHIPPED_MODELS = Path(__file__).resolve().parents[2] / "models"
MODEL_NAME = re.compile(r"[a-z0-9][a-z0-9_-]{0,63}")  # fullmatch only ("$" allows "x\n")


def resolve_model(value: str) -> Path:
    """A model folder from a path, or from a model's name: the user's models folder
    (``$SHAPESPACE_MODELS`` or the platform's user data folder, where the server saves edits
    and trained models) first, then the shipped models (``mug`` -> models/mug).

    The name is looked up among the existing folders, never joined into a path unchecked.
    """
    p = Path(value)
    if p.is_dir():
        return p
    if MODEL_NAME.fullmatch(value):
        from shapespace.app.service.user_data import user_models_dir

        found: dict[str, Path] = {}
        for root in (SHIPPED_MODELS, user_models_dir()):  # the user's copy wins
            if root.is_dir():
                found.update({d.name: d for d in root.iterdir() if d.is_dir()})
        if value in found:
            return found[value]
        shipped = sorted(d.name for d in SHIPPED_MODELS.iterdir() if d.is_dir()) if (
            SHIPPED_MODELS.is_dir()) else []
        raise NotFoundError(
            f"no model folder {value!r} and no user or shipped model of that name "
            f"(shipped: {', '.join(shipped) or 'none'})"
        )
    raise NotFoundError(f"model folder {value!r} does not exist")


def read_camera_pose(path: str) -> Any:
    """The camera → base transform ``(4, 4)`` in the JSON file at ``path`` (a 4×4, or
    ``{"position", "quaternion"}``: ``core.perception.camera.parse_camera_pose``);
    ``InvalidInputError`` naming the file when it cannot be read, is not JSON or not a pose."""
    import json

    from shapespace.core.errors import InvalidInputError
    from shapespace.core.perception.camera import parse_camera_pose

    try:
        text = Path(path).read_bytes()
    except OSError as exc:
        raise InvalidInputError(f"cannot read the camera pose {path}: {exc.strerror}") from None
    try:
        doc = json.loads(text)
    except ValueError as exc:
        raise InvalidInputError(f"the camera pose {path} is not JSON: {exc}") from None
    try:
        return parse_camera_pose(doc)
    except InvalidInputError as exc:
        raise InvalidInputError(f"the camera pose {path}: {exc}") from None


class _StrictParser(argparse.ArgumentParser):
    """A subcommand's parser that rejects what it does not know itself.

    argparse hands a subcommand's leftovers back to the main parser, whose error then shows
    the main usage; this reports them with the subcommand's usage instead.
    """

    def parse_known_args(self, args=None, namespace=None):  # type: ignore[override]
        namespace, extras = super().parse_known_args(args, namespace)
        if extras:
            self.error(f"unrecognized arguments: {' '.join(extras)}")
        return namespace, extras


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser; with ``argv`` naming a subcommand, only that subcommand's module is
    imported (a subcommand's ``add_parser`` may import its defaults from core: the cold start
    of every ``shapespace complete`` should not pay for ``train`` and ``trials``)."""
    parser = argparse.ArgumentParser(
        prog="shapespace",
        allow_abbrev=False,
        description="Latent shape spaces of object categories: complete partial point clouds "
        "and transfer grasps to novel instances.",
    )
    parser.add_argument(
        "-V", "--version", action="version", version=f"shapespace {__version__}"
    )
    sub = parser.add_subparsers(
        dest="command", required=True, metavar="COMMAND", parser_class=_StrictParser
    )
    wanted = next((a for a in (argv or []) if not a.startswith("-")), None)
    names = (wanted,) if wanted in COMMANDS else COMMANDS
    for name in names:
        try:
            module = importlib.import_module(f"shapespace.app.cli.{name}")
        except ModuleNotFoundError as exc:  # a subcommand still being written
            if exc.name != f"shapespace.app.cli.{name}":
                raise
            continue
        module.add_parser(sub)
    # Unknown options fail loudly: every subcommand rejects arguments it does not know
    # (_StrictParser), and with abbreviations off a prefix (`--view` for `--viewpoint`) is an
    # error too rather than a silent match.
    for command in sub.choices.values():
        command.allow_abbrev = False
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser(argv).parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ShapespaceError as exc:
        print(f"shapespace {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except FileNotFoundError as exc:
        print(f"shapespace {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        return _closed_pipe()


def _closed_pipe() -> int:
    """The reader of stdout went away (``shapespace complete --json | head``): end quietly.

    What is still buffered goes to /dev/null, so that the interpreter's final flush does not
    print a second BrokenPipeError; the exit status is 0, as the command did its work and only
    the reader stopped reading (a ``set -o pipefail`` pipeline with ``head`` stays green)."""
    import os

    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):  # stdout already closed or replaced
        pass
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

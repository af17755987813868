"""An import of a module of the old flat ``core/`` fails with a message naming its new place
(``core/_moved.py``), and every new place it names exists."""

from __future__ import annotations

import importlib
import subprocess
import sys

import pytest
from shapespace.core._moved import MOVED, moved_message


@pytest.mark.parametrize("old", sorted(MOVED))
def test_every_new_place_imports(old):
    new, _ = MOVED[old]
    importlib.import_module(f"shapespace.core.{new}")


def test_an_old_import_names_the_new_place():
    with pytest.raises(ModuleNotFoundError, match=r"moved to shapespace\.core\.fit\.inference"
                       r".*from shapespace\.core\.fit import infer"):
        importlib.import_module("shapespace.core.inference")
    with pytest.raises(ImportError, match="shapespace.core.space"):
        exec("from shapespace.core.shape_space import load_model", {})  # noqa: S102


def test_an_old_import_fails_so_in_a_fresh_interpreter():
    """As a user's script meets it: a new process, the usual ``from ... import``."""
    out = subprocess.run(
        [sys.executable, "-c", "from shapespace.core.grasp_warp import warp_poses"],
        capture_output=True, text=True, timeout=120)
    assert out.returncode != 0
    assert "moved to shapespace.core.grasping.warp" in out.stderr


def test_unknown_names_are_left_alone():
    assert moved_message("shapespace.core.no_such_thing") is None
    assert moved_message("numpy.inference") is None
    with pytest.raises(ModuleNotFoundError, match="No module named"):
        importlib.import_module("shapespace.core.no_such_thing")

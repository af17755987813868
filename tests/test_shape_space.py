"""Tests of core/shape_space.py, the facade: it re-exports, defines nothing, and the modules
behind it import one another in one direction only (space <- grasps <- model_store <- training).

The behaviour itself is tested module by module: tests/test_space.py, tests/test_training.py,
tests/test_model_store.py.
"""

from __future__ import annotations

import ast
import inspect
from pathlib import Path

import pytest
from shapespace.core import model_store, shape_space, space, training

CORE = Path(__file__).resolve().parents[1] / "core"


def test_every_public_name_is_the_owning_modules_object():
    owners = (space, training, model_store)
    for name in shape_space.__all__:
        obj = getattr(shape_space, name)
        homes = [m for m in owners if getattr(m, name, None) is obj]
        assert homes, f"{name} is not one of the three modules' objects"
        if inspect.isfunction(obj) or inspect.isclass(obj):
            # Defined in its owning module, not in the facade (nor re-exported twice over).
            assert obj.__module__ in {m.__name__ for m in owners}, name
    # The names callers use today.
    for name in ("ShapeModel", "TrainParams", "train", "fit_shape_space", "save_model",
                 "load_model", "deform", "displacement", "field_jacobian", "project",
                 "reduce_cloud", "select_canonical", "pca_em", "model_arrays", "FORMAT"):
        assert name in shape_space.__all__


def test_facade_defines_nothing():
    tree = ast.parse((CORE / "shape_space.py").read_text(encoding="utf-8"))
    defined = [n for n in tree.body if isinstance(n, (ast.FunctionDef, ast.ClassDef))]
    assert defined == []


def _core_imports(module: str) -> set[str]:
    """The ``shapespace.core`` modules that ``core/<module>.py`` imports anywhere (also inside
    functions and under ``TYPE_CHECKING``)."""
    tree = ast.parse((CORE / f"{module}.py").read_text(encoding="utf-8"))
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            if node.module == "shapespace.core":
                out |= {a.name for a in node.names}
            elif node.module.startswith("shapespace.core."):
                out.add(node.module.split(".")[2])
        elif isinstance(node, ast.Import):
            out |= {a.name.split(".")[2] for a in node.names
                    if a.name.startswith("shapespace.core.")}
    return out


@pytest.mark.parametrize(
    ("module", "forbidden"),
    [
        ("space", {"grasps", "grasp_warp", "model_store", "training", "shape_space"}),
        ("grasps", {"space", "grasp_warp", "model_store", "training", "shape_space"}),
        ("grasp_warp", {"model_store", "training", "shape_space"}),
        ("model_store", {"training", "shape_space"}),
        ("training", {"shape_space"}),
    ],
)
def test_import_directions_have_no_circle(module, forbidden):
    assert not (_core_imports(module) & forbidden), _core_imports(module) & forbidden


def test_the_checker_sees_imports():
    # So the direction test above can fail: it finds the imports that are there.
    assert {"space", "io", "grasps"} <= _core_imports("model_store")
    assert {"space", "model_store", "sampling"} <= _core_imports("training")
    assert {"space", "grasps"} <= _core_imports("grasp_warp")

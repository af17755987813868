"""Tests of core/space/__init__.py, the package's public face: it re-exports the objects of
its modules and defines nothing; the names callers of the old ``core.shape_space`` facade
used are all there. The behaviour itself is tested module by module:
tests/core/space/test_model.py, test_training.py, test_store.py; the import directions by
tests/test_architecture.py."""

from __future__ import annotations

import ast
import inspect
from pathlib import Path

from shapespace.core import space
from shapespace.core.space import (
    alignment,
    alignment_report,
    canonical,
    model,
    params,
    pca,
    registrations,
    store,
    surface,
    training,
)

SPACE = Path(__file__).resolve().parents[3] / "core" / "space"


def test_every_public_name_is_the_owning_modules_object():
    owners = (model, training, store, params, pca, registrations, canonical, surface, alignment,
              alignment_report)
    for name in space.__all__:
        obj = getattr(space, name)
        homes = [m for m in owners if getattr(m, name, None) is obj]
        assert homes, f"{name} is not one of the modules' objects"
        if inspect.isfunction(obj) or inspect.isclass(obj):
            assert obj.__module__ in {m.__name__ for m in owners}, name
    # the names callers of the old facade use
    for name in ("ShapeModel", "TrainParams", "train", "fit_shape_space", "save_model",
                 "load_model", "deform", "displacement", "field_jacobian", "project",
                 "reduce_cloud", "select_canonical", "pca_em", "model_arrays", "FORMAT"):
        assert name in space.__all__


def test_the_package_defines_nothing():
    tree = ast.parse((SPACE / "__init__.py").read_text(encoding="utf-8"))
    defined = [n for n in tree.body if isinstance(n, (ast.FunctionDef, ast.ClassDef))]
    assert defined == []

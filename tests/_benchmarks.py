"""Load a benchmark script (``benchmarks/<name>.py``) as a module, for the tests of its helpers:
the scripts are not a package and import ``_common`` by its bare name."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def load_benchmark(name: str) -> ModuleType:
    """``benchmarks/<name>.py``, loaded once per test session (``sys.modules``): its
    dataclasses look their module up by name, and ``_common`` is imported by its bare name."""
    if name in sys.modules:
        return sys.modules[name]
    sys.path.insert(0, str(BENCHMARKS))
    try:
        spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        try:
            spec.loader.exec_module(mod)
        except BaseException:
            sys.modules.pop(name, None)  # never hand a half-loaded module to a later test
            raise
        return mod
    finally:
        sys.path.remove(str(BENCHMARKS))

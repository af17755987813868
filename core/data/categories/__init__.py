"""Procedural object categories (``mug``, ``drill``) with ground-truth grasps.

Each category module has a frozen ``Params`` dataclass, ``canonical_params()``,
``sample_params(rng)``, ``make_mesh(params)`` and ``ground_truth_grasps(params)``.

:func:`generate` writes, for instance ``i`` of a category, into ``out_dir``:

- ``<category>_<iii>.ply``: the mesh (binary PLY, metres, canonical frame);
- ``<category>_<iii>.grasps.json``: ``{"version": 1, "grasps": [...]}`` (``core.data.grasps`` form);
- ``<category>_<iii>.params.json``: ``{"category", "name", "index", "seed", "params": {...}}``.

Instance 0 uses the canonical (mid-range) parameters; instance ``i > 0`` draws its parameters
from ``np.random.default_rng([seed, i])``, so an instance does not depend on ``count``.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from types import ModuleType

import numpy as np
from shapespace.core.data.categories import drill, mug
from shapespace.core.errors import InvalidInputError, NotFoundError

CATEGORIES: dict[str, ModuleType] = {"mug": mug, "drill": drill}
MAX_COUNT = 1000  # names have three digits


def get_category(name: str) -> ModuleType:
    """The category module called ``name`` (``NotFoundError`` otherwise)."""
    try:
        return CATEGORIES[name]
    except (KeyError, TypeError):
        raise NotFoundError(
            f"unknown category {name!r} (known: {', '.join(sorted(CATEGORIES))})"
        ) from None


def instance_params(category: str, index: int, seed: int):
    """The parameters of instance ``index`` for ``seed`` (canonical ones for index 0)."""
    module = get_category(category)
    if index == 0:
        return module.canonical_params()
    return module.sample_params(np.random.default_rng([int(seed), int(index)]))


def params_to_json(params) -> dict:
    """A ``Params`` dataclass as a JSON-ready dict."""
    return {k: (float(v) if isinstance(v, (int, float)) else v)
            for k, v in dataclasses.asdict(params).items()}


def params_from_json(category: str, obj: dict):
    """The ``Params`` of ``category`` from :func:`params_to_json`'s dict (validated)."""
    module = get_category(category)
    fields = {f.name for f in dataclasses.fields(module.Params)}
    if not isinstance(obj, dict) or set(obj) - fields:
        raise InvalidInputError(f"{category} params: unknown keys {sorted(set(obj) - fields)}")
    return module._validate(module.Params(**obj))


def generate(
    category: str,
    count: int,
    seed: int,
    out_dir: str | Path,
    progress: bool = False,
    start: int = 0,
) -> list[Path]:
    """Write ``count`` instances of ``category`` into ``out_dir``; returns the mesh paths.

    Instances ``start .. start + count - 1`` are written (``start=1`` leaves out the canonical
    instance 0, e.g. for a held-out test set). Deterministic for ``(category, seed)``; files
    are written atomically.
    """
    from shapespace.core.data.grasps import grasps_to_json
    from shapespace.core.data.io import atomic_write_bytes, atomic_write_text

    module = get_category(category)
    if not isinstance(count, int) or not 1 <= count <= MAX_COUNT:
        raise InvalidInputError(f"count must be an integer in 1..{MAX_COUNT}")
    if not isinstance(start, int) or not 0 <= start <= 999 - count + 1:
        raise InvalidInputError("start must be >= 0 and start + count <= 1000")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    indices = range(start, start + count)
    if progress:
        from tqdm import tqdm

        indices = tqdm(indices, desc=f"generate {category}", unit="mesh")
    paths = []
    for i in indices:
        name = f"{category}_{i:03d}"
        params = instance_params(category, i, seed)
        mesh = module.make_mesh(params)
        path = atomic_write_bytes(out / f"{name}.ply", mesh.export(file_type="ply"))
        grasps = module.ground_truth_grasps(params)
        atomic_write_text(
            out / f"{name}.grasps.json",
            json.dumps({"version": 1, "grasps": grasps_to_json(grasps)}, indent=2) + "\n",
        )
        atomic_write_text(
            out / f"{name}.params.json",
            json.dumps({"category": category, "name": name, "index": i, "seed": int(seed),
                        "params": params_to_json(params)}, indent=2) + "\n",
        )
        paths.append(path)
    return paths

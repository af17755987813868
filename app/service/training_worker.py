"""The training child process: one training job outside the server process, under an
address-space bound (``RLIMIT_AS``) set before anything heavy is imported; the server kills it
past its time limit or on cancellation.

Protocol: the server runs ``python -c ENTRY_CODE <spec.json> <memory MiB>``; the spec names the
staged meshes, the options and the target model folder. The child writes one JSON object per
line to stdout: ``{"progress": p, "stage": s}`` while it works, then ``{"result": {...}}`` or
``{"error": message}``; the model folder is written atomically (``save_model``) before the
result line.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Any

ENTRY_CODE = (
    "import sys; from shapespace.app.service.training_worker import main; "
    "main(sys.argv[1], int(sys.argv[2]))"
)
# meshes beyond this many faces are decimated before sampling: the ray-cast sampling costs
# time and memory linear in the faces, and a few hundred points per instance need far fewer
MAX_SAMPLING_FACES = 100_000


def _emit(out: Any, **message: Any) -> None:
    out.write(json.dumps(message) + "\n")
    out.flush()


def decimated(mesh: Any, max_faces: int = MAX_SAMPLING_FACES) -> tuple[Any, bool]:
    """``(mesh, changed)``: ``mesh`` with at most about ``max_faces`` faces (quadric
    decimation; a random face subset if the decimator is unavailable or fails)."""
    import numpy as np

    n = len(mesh.faces)
    if n <= max_faces:
        return mesh, False
    try:
        small = mesh.simplify_quadric_decimation(face_count=max_faces)
        if 0 < len(small.faces) <= 2 * max_faces:
            return small, True
    except Exception:  # decimator missing or failed: fall back to a face subset
        pass
    keep = np.sort(np.random.default_rng(0).choice(n, size=max_faces, replace=False))
    return mesh.submesh([keep], append=True), True


def run(spec: dict[str, Any], out: Any) -> dict[str, Any]:
    """Load, decimate, sample, train and save; returns the result summary."""
    from dataclasses import fields, replace

    import numpy as np
    from shapespace.core.data.io import load_mesh
    from shapespace.core.data.sampling import full_view
    from shapespace.core.errors import InvalidInputError, ShapespaceError
    from shapespace.core.space import TrainParams, save_model, train

    opts = spec["options"]
    meshes = spec["meshes"]
    clouds: dict[str, np.ndarray] = {}
    loaded: dict[str, Any] = {}  # the canonical instance's becomes the model's surface
    _emit(out, progress=0.01, stage="sampling meshes")
    for i, (inst, path) in enumerate(meshes):
        try:
            mesh = load_mesh(Path(path))
        except ShapespaceError as exc:
            raise InvalidInputError(f"mesh {inst!r}: {exc}") from exc
        mesh, changed = decimated(mesh)
        if changed:
            _emit(out, stage=f"decimated mesh {inst!r} to {len(mesh.faces)} faces")
        # about twice M: train() reduces instance clouds to ~1.5 M points
        clouds[inst] = np.asarray(full_view(mesh, n_points=2 * opts["points"]), dtype=float)
        loaded[inst] = Path(path)
        _emit(out, progress=0.3 * (i + 1) / len(meshes))
    _emit(out, progress=0.3, stage="registering and PCA")
    known = {f.name for f in fields(TrainParams)}
    tp = replace(TrainParams(), **{k: v for k, v in opts.items() if k in known})
    if "workers" in known:
        tp = replace(tp, workers=1)  # one core per job; the server bounds the jobs
    model = train(
        clouds,
        tp,
        name=spec["name"],
        category=spec["category"],
        progress=False,
        meshes=loaded,
        log=lambda msg: _emit(out, stage=str(msg)[:200]),
    )
    _emit(out, progress=0.95, stage="saving")
    save_model(model, Path(spec["target"]))  # atomic: the model appears whole or not at all
    return {
        "model": spec["name"],
        "category": spec["category"],
        "instances": len(model.instances),
        "q": int(model.q),
        "points": int(model.points),
    }


def main(spec_path: str, memory_mb: int) -> None:
    """Entry point of the child (see the module docstring)."""
    from shapespace.app.service.workers import limit_memory

    limit_memory(memory_mb)
    out = os.fdopen(os.dup(1), "w")
    os.dup2(2, 1)  # stray prints go to stderr, never into the protocol
    try:
        spec = json.loads(Path(spec_path).read_text())
        _emit(out, result=run(spec, out))
    except MemoryError:
        _emit(out, error=f"training needs more memory than the limit of {memory_mb} MiB; "
              "use fewer points or smaller meshes")
    except Exception as exc:
        from shapespace.core.errors import ShapespaceError

        if isinstance(exc, ShapespaceError):
            _emit(out, error=str(exc))
        else:
            import traceback

            traceback.print_exc(limit=8, file=sys.stderr)
            _emit(out, error=f"internal error: {exc}", internal=True)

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
    known = {f.name for f in fields(TrainParams)}
    tp = replace(TrainParams(), **{k: v for k, v in opts.items() if k in known})
    if "workers" in known:
        tp = replace(tp, workers=1)  # one core per job; the server bounds the jobs
    alignment = None
    if opts.get("align"):
        alignment, clouds, tp = _align(clouds, opts, tp, out)
        if tp.canonical in loaded:  # its surface, moved like its points
            m = alignment.by_name()[tp.canonical]
            loaded = {tp.canonical: m.apply_mesh(load_mesh(Path(loaded[tp.canonical])))}
        else:
            loaded = {}
    _emit(out, progress=0.3, stage="registering and PCA")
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
    target = Path(spec["target"])
    if alignment is None:
        save_model(model, target)  # atomic: the model appears whole or not at all
    else:  # the report and contact sheet inside the model folder, saved with it
        import shutil
        import tempfile

        from shapespace.core.space.alignment_report import write_outputs

        with tempfile.TemporaryDirectory(dir=target.parent, prefix=f".{target.name}.",
                                         suffix=".tmp") as tmp:
            write_outputs(alignment, clouds, Path(tmp) / "alignment",
                          drop_outliers=bool(opts.get("drop_outliers")))
            save_model(model, target)
            shutil.move(str(Path(tmp) / "alignment"), target / "alignment")
    result = {
        "model": spec["name"],
        "category": spec["category"],
        "instances": len(model.instances),
        "q": int(model.q),
        "points": int(model.points),
        "canonical": model.card["canonical_instance"],
    }
    if alignment is not None:
        from shapespace.core.space.alignment_report import alignment_record

        rec = alignment_record(alignment, bool(opts.get("drop_outliers")))
        result["alignment"] = {
            "reference": rec["canonical"], "mixed_units": rec["mixed_units"],
            "outliers": rec["outliers"], "notes": rec["notes"],
            "dropped": sorted(set(rec["meshes"]) - set(clouds)),
            "lines": [m["line"] for m in rec["meshes"].values()],
            "meshes": rec["meshes"],
            "report": f"/models/{spec['name']}/alignment/alignment.md",
            "contact_sheet": f"/models/{spec['name']}/alignment/contact_sheet.png",
        }
    return result


def _align(clouds: dict, opts: dict[str, Any], tp: Any, out: Any):
    """``(Alignment, kept aligned clouds, train params)``: ``core.space.align_for_training``
    (units, up, yaw; outliers left out with ``drop_outliers``; the canonical chosen after
    aligning unless one is named), as ``train --align`` runs it."""
    from shapespace.core.space.alignment import AlignParams, align_for_training

    _emit(out, progress=0.3, stage="aligning the meshes (units, up, yaw)")
    params = AlignParams(up=tuple(opts["up"]) if opts.get("up") else None,
                         units=opts.get("units"))
    al, kept, chosen = align_for_training(clouds, params, tp,
                                          overrides=opts.get("overrides") or {},
                                          drop_outliers=bool(opts.get("drop_outliers")))
    for note in al.notes:
        _emit(out, stage=f"alignment: {note}"[:200])
    if tp.canonical == "auto":
        _emit(out, stage=f"canonical after aligning: {chosen.canonical}")
    return al, kept, chosen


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

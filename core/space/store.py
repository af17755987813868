"""Model folders: ``arrays.npz``, ``model.json`` (the card) and ``grasps.json``.

A model on disk is a folder: ``arrays.npz`` (loaded with ``allow_pickle=False``; the basis is
recomputed on load, not stored; since format version 2 also the closed canonical surface,
``surface_vertices (V, 3)`` normalised frame and ``surface_faces (F, 3)`` int64, when the
model has one: ``core/space/surface.py``), ``model.json`` (the card: format, parameters, variance,
normalisation, provenance) and ``grasps.json`` (canonical grasp annotations, schema in
``core/data/grasps.py``). ``save_model`` replaces a folder atomically; ``load_model`` refuses a
broken one with ``ModelFormatError`` and also takes the name of a shipped model (``"mug"``).

Older folders: format version 1 (before the surface) still loads, *points-only* (``surface``
``None``; asking it for a completed mesh says so and to retrain from meshes).
"""

from __future__ import annotations

import io
import json
import os
import re
import shutil
import tempfile
import time
import zipfile
from collections.abc import Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import shapespace.core
from shapespace.core import __version__
from shapespace.core.data.grasps import Grasp, grasps_from_json, grasps_to_json, read_grasp_file
from shapespace.core.data.io import atomic_write_bytes
from shapespace.core.errors import InvalidInputError, ModelFormatError, NotFoundError
from shapespace.core.space.model import ShapeModel, compute_basis
from shapespace.core.space.surface import CanonicalSurface

FORMAT = "shapespace-model"
FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)  # 1: before the canonical surface (loads points-only)
ARRAYS_FILE = "arrays.npz"
CARD_FILE = "model.json"
GRASPS_FILE = "grasps.json"
FRAME_DESCRIPTION = (
    "canonical frame of the category, metres; arrays are stored in the normalised frame "
    "x_n = (x_m - center) / scale (center = canonical centroid, scale = canonical RMS radius)"
)
# Arrays in arrays.npz and their shapes in terms of M (points), q (components), n (instances).
_ARRAY_SHAPES: dict[str, tuple[str, ...]] = {
    "canonical": ("M", "3"),
    "center": ("3",),
    "scale": (),
    "weights_mean": ("M", "3"),
    "weights_std": ("M", "3"),
    "components": ("q", "M", "3"),
    "explained_variance": ("q",),
    "latent_std": ("q",),
    "training_latents": ("n", "q"),
}

# The shipped models: ``models/`` beside ``core/`` in the checkout, ``shapespace/models`` in an
# installed wheel (the same place as seen from this package).
SHIPPED_MODELS_DIR = Path(shapespace.core.__file__).resolve().parent.parent / "models"
# A name that may be looked up among the shipped models (never joined into a path unchecked).
MODEL_NAME = re.compile(r"^[a-z0-9][a-z0-9_-]{0,63}$")


# --------------------------------------------------------------------------------------------
# The card


def iso_time(created: float | None) -> str:
    """``created`` (Unix seconds; ``None``: now) as the card's UTC time ``YYYY-MM-DDTHH:MM:SSZ``."""
    if created is None:
        created = time.time()
    return datetime.fromtimestamp(created, tz=UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def make_card(
    *,
    name: str,
    category: str,
    instances: Sequence[str],
    parameters: Mapping[str, Any],
    points: int,
    ratio: np.ndarray,
    latent_std: np.ndarray,
    center: np.ndarray,
    scale: float,
) -> dict[str, Any]:
    """A new model's card; ``parameters`` are the training settings, ``ratio (q,)`` the
    explained variance per component, ``latent_std (q,)``, ``center (3,)`` metres."""
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "name": name,
        "category": category,
        "canonical_instance": instances[0] if instances else None,
        "instances": list(instances),
        "parameters": dict(parameters),
        "points": int(points),
        "q": int(ratio.shape[0]),
        "variance_explained": {
            "per_component": [float(v) for v in ratio],
            "total": float(np.sum(ratio)),
        },
        "latent_std": [float(v) for v in latent_std],
        "units": "m",
        "frame": FRAME_DESCRIPTION,
        "normalisation": {
            "center": [float(v) for v in center],
            "scale": float(scale),
        },
        "created": iso_time(None),
        "software_version": __version__,
    }


# --------------------------------------------------------------------------------------------
# Model folders


def _npz_bytes(arrays: Mapping[str, np.ndarray]) -> bytes:
    """An ``.npz`` archive with fixed member timestamps (np.savez stamps the current time,
    which would make rebuilt models differ byte-wise)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for key in sorted(arrays):
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            member = io.BytesIO()
            np.lib.format.write_array(member, np.asarray(arrays[key], order="C"),
                                      allow_pickle=False)
            zf.writestr(info, member.getvalue())
    return buf.getvalue()


def model_arrays(model: ShapeModel) -> dict[str, np.ndarray]:
    """The arrays stored in ``arrays.npz`` (the basis is recomputed on load)."""
    surface = {} if model.surface is None else {
        "surface_vertices": np.asarray(model.surface.vertices, dtype=np.float64),
        "surface_faces": np.asarray(model.surface.faces, dtype=np.int64),
    }
    return surface | {
        "canonical": model.canonical,
        "center": np.asarray(model.center, dtype=float),
        "scale": np.asarray(model.scale, dtype=float),
        "weights_mean": model.weights_mean,
        "weights_std": model.weights_std,
        "components": model.components,
        "explained_variance": model.explained_variance,
        "latent_std": model.latent_std,
        "training_latents": model.training_latents,
    }


def _write_file(path: Path, data: bytes) -> None:
    atomic_write_bytes(path, data)
    # The atomic writer's temp file is private (0600); a model folder is for every reader.
    os.chmod(path, 0o644)


def save_model(
    model: ShapeModel, folder: str | os.PathLike, *, grasps: Sequence[Grasp] | None = None
) -> Path:
    """Write ``folder`` (``arrays.npz``, ``model.json``, ``grasps.json``) atomically.

    Everything goes into a temporary sibling folder first, which then replaces ``folder``;
    a crash leaves either the old model or the new one, never a mixture. ``grasps`` overrides
    ``model.grasps``.
    """
    folder = Path(folder)
    parent = folder.resolve().parent
    parent.mkdir(parents=True, exist_ok=True)
    card = dict(model.card)
    card.update(
        {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "name": model.name,
            "category": model.category,
            "q": model.q,
            "points": model.points,
            "instances": list(model.instances),
            "surface": None if model.surface is None else {
                "vertices": int(len(model.surface.vertices)),
                "faces": int(len(model.surface.faces)),
                "source": model.surface.source,
                "notes": list(model.surface.notes),
            },
        }
    )
    grasp_list = tuple(grasps) if grasps is not None else tuple(model.grasps)
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", suffix=".tmp", dir=parent))
    try:
        _write_file(tmp / ARRAYS_FILE, _npz_bytes(model_arrays(model)))
        _write_file(tmp / CARD_FILE, (json.dumps(card, indent=2) + "\n").encode())
        payload = grasps_to_json(grasp_list)
        version = _next_grasp_version(parent / folder.name / GRASPS_FILE, payload)
        grasp_doc = {"version": version, "grasps": payload}
        _write_file(tmp / GRASPS_FILE, (json.dumps(grasp_doc, indent=2) + "\n").encode())
        os.chmod(tmp, 0o755)
        target = parent / folder.name
        if target.exists():
            # Directories cannot be os.replace'd onto a non-empty one: swap via a backup.
            backup = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", suffix=".old", dir=parent))
            os.rmdir(backup)
            os.rename(target, backup)
            os.rename(tmp, target)
            shutil.rmtree(backup, ignore_errors=True)
        else:
            os.rename(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return folder


def _read_card(folder: Path) -> dict[str, Any]:
    path = folder / CARD_FILE
    if not path.is_file():
        raise ModelFormatError(f"{folder}: not a model folder (no {CARD_FILE})")
    try:
        card = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelFormatError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(card, dict):
        raise ModelFormatError(f"{path}: expected a JSON object")
    if card.get("format") != FORMAT:
        raise ModelFormatError(f"{path}: not a shapespace model card")
    version = card.get("format_version")
    if version not in READABLE_VERSIONS:
        raise ModelFormatError(
            f"{path}: model format version {version!r} is not supported "
            f"(this shapespace {__version__} reads versions "
            f"{', '.join(map(str, READABLE_VERSIONS))})"
        )
    for key, kind in (("name", str), ("category", str), ("instances", list)):
        if not isinstance(card.get(key), kind):
            raise ModelFormatError(f"{path}: missing or invalid {key!r}")
    if not all(isinstance(v, str) for v in card["instances"]) or len(
        set(card["instances"])
    ) != len(card["instances"]):
        raise ModelFormatError(f"{path}: 'instances' must be distinct names")
    params = card.get("parameters")
    if not isinstance(params, dict):
        raise ModelFormatError(f"{path}: missing 'parameters'")
    for key in ("beta", "lam"):
        v = params.get(key)
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not v > 0:
            raise ModelFormatError(f"{path}: parameters.{key} must be a positive number")
    return card


def _read_arrays(folder: Path) -> dict[str, np.ndarray]:
    path = folder / ARRAYS_FILE
    if not path.is_file():
        raise ModelFormatError(f"{folder}: missing {ARRAYS_FILE}")
    arrays: dict[str, np.ndarray] = {}
    try:
        with np.load(path, allow_pickle=False) as npz:
            missing = sorted(set(_ARRAY_SHAPES) - set(npz.files))
            if missing:
                raise ModelFormatError(f"{path}: missing arrays {missing}")
            for key in _ARRAY_SHAPES:
                arrays[key] = npz[key]
            for key in ("surface_vertices", "surface_faces"):
                if key in npz.files:
                    arrays[key] = npz[key]
    except ModelFormatError:
        raise
    except Exception as exc:  # zipfile/npy errors of a truncated or foreign file
        raise ModelFormatError(f"{path}: unreadable ({type(exc).__name__}: {exc})") from None
    return arrays


def _check_arrays(path: Path, arrays: Mapping[str, np.ndarray], card: Mapping) -> None:
    dims: dict[str, int] = {"3": 3}
    for key, spec in _ARRAY_SHAPES.items():
        a = arrays[key]
        if a.dtype != np.float64:
            raise ModelFormatError(f"{path}: array {key!r} has dtype {a.dtype}, expected float64")
        if a.ndim != len(spec):
            raise ModelFormatError(f"{path}: array {key!r} has shape {a.shape}, expected {spec}")
        for size, sym in zip(a.shape, spec, strict=True):
            if dims.setdefault(sym, size) != size:
                raise ModelFormatError(
                    f"{path}: array {key!r} has shape {a.shape}, inconsistent with "
                    f"{', '.join(f'{k}={v}' for k, v in dims.items() if k != '3')}"
                )
        if not np.all(np.isfinite(a)):
            raise ModelFormatError(f"{path}: array {key!r} has non-finite values")
    if dims.get("q", 0) < 1 or dims.get("M", 0) < 1:
        raise ModelFormatError(f"{path}: empty model")
    if dims["n"] != len(card["instances"]):
        raise ModelFormatError(
            f"{path}: {dims['n']} training latents but {len(card['instances'])} instances"
        )
    for key, sym in (("q", "q"), ("points", "M")):
        if key in card and card[key] != dims[sym]:
            raise ModelFormatError(f"{path}: card says {key}={card[key]}, arrays have {dims[sym]}")
    if not float(arrays["scale"]) > 0 or not np.all(arrays["weights_std"] > 0):
        raise ModelFormatError(f"{path}: scale and weights_std must be positive")


def _read_surface(path: Path, arrays: Mapping[str, np.ndarray],
                  card: Mapping) -> CanonicalSurface | None:
    """The canonical surface of a version-2 folder, checked; ``None`` when it has none."""
    has = [k in arrays for k in ("surface_vertices", "surface_faces")]
    if not any(has):
        return None
    if not all(has):
        raise ModelFormatError(f"{path}: surface_vertices and surface_faces come together")
    V, F = arrays["surface_vertices"], arrays["surface_faces"]
    if V.dtype != np.float64 or V.ndim != 2 or V.shape[1] != 3 or len(V) < 4:
        raise ModelFormatError(f"{path}: surface_vertices must be (V >= 4, 3) float64")
    if not np.all(np.isfinite(V)):
        raise ModelFormatError(f"{path}: surface_vertices has non-finite values")
    if F.dtype.kind not in "iu" or F.ndim != 2 or F.shape[1] != 3 or len(F) < 4:
        raise ModelFormatError(f"{path}: surface_faces must be (F >= 4, 3) integers")
    if F.min() < 0 or F.max() >= len(V):
        raise ModelFormatError(f"{path}: surface_faces index vertices that are not there")
    info = card.get("surface") if isinstance(card.get("surface"), dict) else {}
    notes = info.get("notes", [])
    return CanonicalSurface(
        np.ascontiguousarray(V), np.ascontiguousarray(F, dtype=np.int64),
        str(info.get("source", "canonical instance mesh")),
        tuple(str(n) for n in notes) if isinstance(notes, list) else (),
    )


def _read_grasps(folder: Path) -> tuple[Grasp, ...]:
    path = folder / GRASPS_FILE
    try:
        return read_grasp_file(path)[1]  # a missing file: no grasps
    except InvalidInputError as exc:
        raise ModelFormatError(f"{path}: broken grasp file ({exc})") from None


def _next_grasp_version(path: Path, payload: list) -> int:
    """Version for a rewritten grasp file: unchanged content keeps its version (so rebuilds
    are byte-identical), changed content gets the next one (clients holding the old version
    then see a conflict instead of silently overwriting)."""
    try:
        old = json.loads(path.read_text(encoding="utf-8"))
        version = int(old["version"])
        same = grasps_to_json(grasps_from_json(old)) == payload
    except Exception:  # absent or unreadable: start afresh
        return 1
    return version if same else version + 1


def shipped_models() -> dict[str, Path]:
    """The shipped model folders by name (``{"drill": .../models/drill, "mug": ...}``)."""
    if not SHIPPED_MODELS_DIR.is_dir():
        return {}
    return {
        d.name: d for d in sorted(SHIPPED_MODELS_DIR.iterdir())
        if d.is_dir() and MODEL_NAME.match(d.name)
    }


def shipped_model_dir(name: str) -> Path:
    """The folder of the shipped model ``name``; ``NotFoundError`` naming the shipped ones."""
    shipped = shipped_models()
    if isinstance(name, str) and name in shipped:
        return shipped[name]
    raise NotFoundError(
        f"no model folder {name!r} and no shipped model of that name "
        f"(shipped: {', '.join(sorted(shipped)) or 'none'})"
    )


def resolve_model_folder(name_or_folder: str | os.PathLike) -> Path:
    """A model folder from a path, or from a shipped model's name (``"mug"`` -> models/mug).

    An existing folder wins; a bare name (``MODEL_NAME``) is looked up among the shipped
    models (``NotFoundError`` if there is none of that name); anything else is returned as
    a path, for ``load_model`` to refuse.
    """
    folder = Path(name_or_folder)
    if folder.is_dir():
        return folder
    text = os.fspath(name_or_folder)
    if isinstance(text, str) and MODEL_NAME.match(text):
        return shipped_model_dir(text)
    return folder


def load_model(name_or_folder: str | os.PathLike) -> ShapeModel:
    """Read a model folder written by ``save_model``, or a shipped model by name (``"mug"``).

    ``ModelFormatError`` if the folder is missing or broken, ``NotFoundError`` for a bare
    name that is neither a folder nor a shipped model.
    """
    folder = resolve_model_folder(name_or_folder)
    if not folder.is_dir():
        raise ModelFormatError(f"{folder}: not a model folder")
    card = _read_card(folder)
    arrays = _read_arrays(folder)
    _check_arrays(folder / ARRAYS_FILE, arrays, card)
    params = card["parameters"]
    beta = float(params["beta"])
    features = params.get("features", "weights")  # models from before the choice existed
    if features not in ("displacement", "weights"):
        raise ModelFormatError(f"{folder}: unknown features {features!r} in the card")
    canonical = arrays["canonical"]
    surface = (_read_surface(folder / ARRAYS_FILE, arrays, card)
               if card["format_version"] >= 2 else None)
    basis0, basis = compute_basis(
        canonical, beta, arrays["weights_mean"], arrays["weights_std"], arrays["components"]
    )
    return ShapeModel(
        name=card["name"],
        category=card["category"],
        canonical=canonical,
        center=arrays["center"],
        scale=float(arrays["scale"]),
        beta=beta,
        lam=float(params["lam"]),
        weights_mean=arrays["weights_mean"],
        weights_std=arrays["weights_std"],
        components=arrays["components"],
        basis0=basis0,
        basis=basis,
        explained_variance=arrays["explained_variance"],
        latent_std=arrays["latent_std"],
        training_latents=arrays["training_latents"],
        instances=tuple(card["instances"]),
        card=card,
        features=features,
        grasps=_read_grasps(folder),
        surface=surface,
    )

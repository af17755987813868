"""Shape completion: fit a model to an observed cloud (or a depth frame: ``depth.py``) in the
worker pool and return the completed shape with the model's grasps carried into the
observation's frame, the fit's judgement (``suspect``, ``reasons``) and its alternatives.

An uploaded file is never decoded in the server process: ``upload_source`` checks its size,
format and name, and the worker decodes it (``decode_upload``) under its time and memory
limits, as it warps the grasps (``workers._fit_one``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from shapespace.core.errors import InvalidInputError

from .depth import MAX_DEPTH_FRAMES, DepthInput
from .models import ModelRegistry
from .options import CompleteOptions, complete_options
from .output import alternatives_numbers, finite_or_raise, flatten_grasps
from .uploads import safe_upload_name
from .validation import check_upload_size, validate_points
from .workers import FitPool, fit_result


class Completion:
    """Fits of the models in ``registry`` run in ``pool``. Thread-safe (the pool bounds how
    many run at once; everything else here is per call)."""

    def __init__(self, registry: ModelRegistry, pool: FitPool) -> None:
        self._registry = registry
        self._pool = pool

    def complete(
        self,
        name: str,
        points: Any,
        options: CompleteOptions | Mapping[str, Any] | None,
        *,
        fit_timeout_s: float,
        queue_timeout_s: float,
    ) -> dict[str, Any]:
        """Fit model ``name`` to an observed cloud ``(N, 3)``; see ``Service.complete``."""
        self._registry.entry(name)
        opts = complete_options(options)
        observed = validate_points(points)
        return self._fit(name, ("points", observed), opts, fit_timeout_s, queue_timeout_s)

    def decode_file(
        self, path: Path, filename: str | None, fmt: str | None, *, max_upload_bytes: int,
        fit_timeout_s: float, queue_timeout_s: float,
    ) -> tuple[np.ndarray, tuple[str, ...]]:
        """``(points (N, 3), notes)`` of the upload at ``path``, decoded in a fit worker under
        its time and memory limits (a decompression bomb or a huge file costs the worker, not
        the server)."""
        size = Path(path).stat().st_size
        check_upload_size(size, max_upload_bytes, f"the upload has {size} bytes")
        if size == 0:
            raise InvalidInputError("the uploaded file is empty")
        request = {"kind": "decode",
                   "source": ("file", str(path), safe_upload_name(filename, fmt), fmt)}
        reply, _ = self._pool.run(
            request, fit_timeout_s=fit_timeout_s, queue_timeout_s=queue_timeout_s
        )
        r = fit_result(reply, "an upload")
        return np.asarray(r["points"], dtype=float), tuple(r["notes"])

    def complete_file(
        self,
        name: str,
        path: Path,
        filename: str | None,
        fmt: str | None,
        options: CompleteOptions | Mapping[str, Any] | None,
        *,
        max_upload_bytes: int,
        fit_timeout_s: float,
        queue_timeout_s: float,
    ) -> dict[str, Any]:
        """Fit model ``name`` to the cloud in the file ``path`` (an upload streamed to disk),
        decoded in the worker."""
        self._registry.entry(name)
        opts = complete_options(options)
        size = Path(path).stat().st_size
        check_upload_size(size, max_upload_bytes, f"the upload has {size} bytes")
        if size == 0:
            raise InvalidInputError("the uploaded file is empty")
        source = ("file", str(path), safe_upload_name(filename, fmt), fmt)
        return self._fit(name, source, opts, fit_timeout_s, queue_timeout_s)

    def complete_depth(
        self,
        name: str,
        frame: DepthInput | Sequence[DepthInput],
        options: CompleteOptions | Mapping[str, Any] | None,
        *,
        max_upload_bytes: int,
        fit_timeout_s: float,
        queue_timeout_s: float,
    ) -> dict[str, Any]:
        """Complete model ``name`` from a depth frame (``depth.py``), in the worker; the
        result is JSON-ready (camera frame; ``base`` with a camera pose)."""
        e = self._registry.entry(name)
        opts = complete_options(options)
        _check_refine(e, opts)
        for key in ("viewpoint", "rescale", "up"):
            if getattr(opts, key) is not None:
                raise InvalidInputError(
                    f"{key}: not an option of a depth frame (the viewpoint is the camera, "
                    "depths are metres, and up is a field of the frame)"
                )
        frames = [frame] if isinstance(frame, DepthInput) else list(frame)
        if not frames:
            raise InvalidInputError("no depth frame")
        check_upload_size(len(frames), MAX_DEPTH_FRAMES,
                          f"{len(frames)} depth frames in one request")
        frames = [f.validated() for f in frames]
        if len(frames) > 1 and any(f.camera_pose is None for f in frames):
            raise InvalidInputError("several depth frames need a camera_pose each: they meet "
                                    "only in the base frame")
        if len(frames) > 1 and any(f.up is not None for f in frames):
            raise InvalidInputError("up: not a field of several frames (up is the base's +z)")
        total = 0
        for f in frames:
            for path in (f.depth, f.mask):
                if path is not None:
                    total += Path(path).stat().st_size
        check_upload_size(total, max_upload_bytes, f"the upload has {total} bytes")
        frame = frames[0]
        with e.lock:
            grasps, folder, copy = e.grasps, str(e.folder), e.source
        request = {
            "kind": "depth",
            "folder": folder,
            "stamp": e.stamp(),
            "frame": frame.as_request(),
            **({"frames": [f.as_request() for f in frames[1:]]} if len(frames) > 1 else {}),
            "overrides": opts.as_params(),
            "grasps": grasps,
        }
        reply, waited = self._pool.run(
            request, fit_timeout_s=fit_timeout_s, queue_timeout_s=queue_timeout_s
        )
        out = self._answer(name, copy, folder, fit_result(reply, name), waited)
        nums = [out["scale"], out["sigma2"], out["fit_quality"], *out["latent"],
                *out["rotation"], *out["translation"], *flatten_grasps(out["grasps"]),
                *alternatives_numbers(out["alternatives"])]
        if out["base"] is not None:
            nums += [*out["base"]["rotation"], *out["base"]["translation"],
                     *flatten_grasps(out["base"]["grasps"])]
        finite_or_raise(np.asarray(nums, dtype=float), "the fit result")
        return out

    @staticmethod
    def _answer(name: str, source: str, folder: str, r: dict[str, Any],
                waited: float) -> dict[str, Any]:
        """The worker's ``to_dict`` result (the one result schema) with which model and which
        copy of it answered (``source``, ``folder``: the one the fit loaded) and the time
        queued for a worker."""
        return {**r, "model": name, "source": source, "folder": folder,
                "wait_seconds": float(waited)}

    def _fit(
        self,
        name: str,
        source: tuple,
        opts: CompleteOptions,
        fit_timeout_s: float,
        queue_timeout_s: float,
    ) -> dict[str, Any]:
        e = self._registry.entry(name)
        _check_refine(e, opts)
        with e.lock:
            grasps, folder, copy = e.grasps, str(e.folder), e.source
        request = {
            "folder": folder,
            "stamp": e.stamp(),
            "source": source,
            "overrides": opts.as_params(),
            "grasps": grasps,
            "rescale": bool(opts.rescale),
            "up": opts.up,
        }
        reply, waited = self._pool.run(
            request, fit_timeout_s=fit_timeout_s, queue_timeout_s=queue_timeout_s
        )
        out = self._answer(name, copy, folder, fit_result(reply, name), waited)
        finite_or_raise(
            np.asarray(
                [
                    out["scale"],
                    out["sigma2"],
                    out["fit_quality"],
                    *out["latent"],
                    *out["rotation"],
                    *out["translation"],
                    *flatten_grasps(out["grasps"]),
                    *alternatives_numbers(out["alternatives"]),
                ],
                dtype=float,
            ),
            "the fit result",
        )
        return out


def _check_refine(entry, opts: CompleteOptions) -> None:
    """``refine`` needs the model's surface: a points-only model is refused before the fit."""
    if opts.refine:
        from shapespace.core.space.surface import require_surface

        require_surface(entry.model)

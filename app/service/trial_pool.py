"""Sending a grasp trial (``grasp_trial.TrialInput``) to a fit worker: checked, then run
under the trial's time limit; the worker side is ``grasp_trial.run_grasp_trial``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from shapespace.core.errors import InvalidInputError

from .grasp_trial import TrialInput
from .validation import check_upload_size
from .workers import fit_result


def run_trial_in_pool(
    registry: Any,
    pool: Any,
    name: str,
    trial: TrialInput,
    *,
    max_upload_bytes: int,
    trial_timeout_s: float,
    queue_timeout_s: float,
    hulls_cache_dir: str | None,
) -> dict[str, Any]:
    """Check ``trial`` and run it in a fit worker of ``pool`` (at most ``trial_timeout_s``);
    the JSON-ready answer with ``model`` and ``wait_seconds``."""
    e = registry.entry(name)
    trial = trial.validated(int(e.model.q))
    for path in (trial.mesh, trial.view):
        if path is not None:
            size = Path(path).stat().st_size
            check_upload_size(size, max_upload_bytes, f"the upload has {size} bytes")
            if size == 0:
                raise InvalidInputError("an uploaded file is empty")
    with e.lock:
        grasps, folder = e.grasps, str(e.folder)
    request = {
        "kind": "trial",
        "folder": folder,
        "stamp": e.stamp(),
        "trial": trial.as_request(),
        "grasps": grasps,
        "overrides": {},
        "hulls_cache_dir": hulls_cache_dir,
    }
    reply, waited = pool.run(request, fit_timeout_s=trial_timeout_s,
                             queue_timeout_s=queue_timeout_s)
    return {"model": name, **fit_result(reply, name), "wait_seconds": float(waited)}

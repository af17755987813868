"""Where the modules of the flat ``core/`` went: an old import fails with the new place.

``core/`` was one folder of modules (``shapespace.core.inference``, ``.shape_space``, ...);
it is now packages by concept. A user's ``from shapespace.core.inference import infer``
meets an ``ImportError`` that names the new home instead of a bare "No module named". The
finder sits at the end of ``sys.meta_path``, so it is asked only about names nothing else
can import, and it answers only for the old module names below.
"""

from __future__ import annotations

import sys
from importlib.abc import MetaPathFinder

# old module (under shapespace.core) -> (new module, what to import from the package)
MOVED: dict[str, tuple[str, str]] = {
    "camera": ("perception.camera", "from shapespace.core.perception import look_at, read_depth"),
    "confidence": ("fit.confidence", "from shapespace.core.fit import assess"),
    "cpd": ("registration.cpd", "from shapespace.core.registration import nonrigid_cpd"),
    "cpd_common": ("registration.common", "shapespace.core.registration.common"),
    "cpd_estep": ("registration.estep", "shapespace.core.registration.estep"),
    "cpd_kernel": ("registration.kernel",
                   "from shapespace.core.registration import gaussian_kernel"),
    "cpd_rigid": ("registration.rigid", "from shapespace.core.registration import rigid_cpd"),
    "depth_sim": ("perception.depth_sim", "from shapespace.core.perception import depth_sim"),
    "em": ("fit.em", "shapespace.core.fit.em"),
    "em_steps": ("fit.em_steps", "shapespace.core.fit.em_steps"),
    "experiments": ("evaluation.experiments", "from shapespace.core.evaluation import EvalParams"),
    "grasp_trials": ("evaluation.grasp_trials",
                     "from shapespace.core.evaluation import run_grasp_trials"),
    "grasp_trials_cases": ("evaluation.grasp_cases", "shapespace.core.evaluation.grasp_cases"),
    "grasp_trials_report": ("evaluation.grasp_report", "shapespace.core.evaluation.grasp_report"),
    "grasp_warp": ("grasping.warp", "from shapespace.core.grasping import warp_poses"),
    "grasps": ("data.grasps", "from shapespace.core.data import Grasp, Pose"),
    "inference": ("fit.inference", "from shapespace.core.fit import infer, InferenceParams"),
    "inference_params": ("fit.params", "from shapespace.core.fit import InferenceParams"),
    "io": ("data.io", "from shapespace.core.data import read_cloud, load_mesh"),
    "io_formats": ("data.formats", "shapespace.core.data.formats"),
    "model_store": ("space.store", "from shapespace.core.space import load_model, save_model"),
    "report": ("evaluation.report", "shapespace.core.evaluation.report"),
    "sampling": ("data.sampling", "from shapespace.core.data import partial_view, full_view"),
    "segmentation": ("perception.segmentation", "from shapespace.core.perception import segment"),
    "shape_space": ("space", "from shapespace.core.space import load_model, deform, train"),
    "strays": ("fit.strays", "from shapespace.core.fit import drop_strays"),
    "training": ("space.training", "from shapespace.core.space import train, TrainParams"),
    "trials": ("evaluation.fits", "shapespace.core.evaluation.fits"),
    "yaw_sweep": ("fit.yaw_sweep", "shapespace.core.fit.yaw_sweep"),
    "categories": ("data.categories", "from shapespace.core.data.categories import CATEGORIES"),
    "physics": ("grasping.physics", "from shapespace.core.grasping.physics import run_trial"),
}
PREFIX = "shapespace.core."


def moved_message(fullname: str) -> str | None:
    """The message for an import of an old module name (``None``: not one of ours)."""
    if not fullname.startswith(PREFIX):
        return None
    rest = fullname[len(PREFIX):]
    head, _, tail = rest.partition(".")
    if head not in MOVED:
        return None
    new, hint = MOVED[head]
    target = PREFIX + new + ("." + tail if tail else "")
    use = hint if hint.startswith("from ") else f"import {hint}"
    return f"{fullname} has moved to {target} (core/ is now packages by concept): {use}"


class MovedModuleFinder(MetaPathFinder):
    """Raises ``ModuleNotFoundError`` naming the new place for an old ``core`` module."""

    def find_spec(self, fullname, path=None, target=None):  # noqa: ARG002 - the finder API
        message = moved_message(fullname)
        if message is not None:
            raise ModuleNotFoundError(message, name=fullname)
        return None


def install() -> None:
    """Append one finder to ``sys.meta_path`` (idempotent: a reload adds no second one)."""
    if not any(isinstance(f, MovedModuleFinder) for f in sys.meta_path):
        sys.meta_path.append(MovedModuleFinder())

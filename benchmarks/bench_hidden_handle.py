"""The view that hides a mug's handle: where CLS puts the handle grasp, with and without a
viewpoint and an orientation prior.

    flock /tmp/shapespace-heavy.lock python benchmarks/bench_hidden_handle.py   # ~1 min

The grasp trials' ``partial_1`` (``core.data.sampling.view_directions(6)[1]``: the camera 154°
round from the handle, so the body hides it) of the held-out procedural mugs (seed 1000,
indices 1..5) under the trials' four conditions (``core.evaluation.grasp_trials.make_grasp_cases``,
seed 0). For each, CLS fits the view four ways: with or without the camera's position
(``viewpoint``: the free-space sweep) and with or without ``rotation_prior`` (the mug stands roughly
as the canonical one). Reported: the handle grasp's pose error against the instance's ground truth
(``grasp_pose_error``, mm / degrees) and the fit time. Fits only, no physics: the lift rates are
``bench_trials.py``'s. Writes ``benchmarks/results/hidden_handle.md``.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np
from _common import ROOT, write_table_report
from shapespace.core.evaluation.grasp_trials import (
    GraspTrialParams,
    grasp_pose_error,
    make_grasp_cases,
    procedural_instances,
)
from shapespace.core.fit.inference import infer
from shapespace.core.fit.params import ORIENTATION_PRIOR, InferenceParams
from shapespace.core.grasping.warp import warp_poses
from shapespace.core.space import load_model

SETTINGS = (("no viewpoint, no prior", False, 0.0),
            ("viewpoint, no prior (the default with a known sensor)", True, 0.0),
            ("no viewpoint, orientation prior", False, ORIENTATION_PRIOR),
            ("viewpoint, orientation prior", True, ORIENTATION_PRIOR))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mugs", type=int, default=5)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "hidden_handle.md"))
    args = ap.parse_args()
    model = load_model(ROOT / "models" / "mug")
    (canonical,) = [g for g in model.grasps if g.name == "handle"]
    instances = procedural_instances("mug", args.mugs)
    cases = [c for c in make_grasp_cases(instances, GraspTrialParams()) if c.view == "partial_1"]
    rows = []
    for label, with_viewpoint, prior in SETTINGS:
        errors, seconds = [], []
        for c in cases:
            params = InferenceParams(rotation_prior=prior)
            if with_viewpoint:
                params = replace(params, viewpoint=tuple(float(v) for v in c.viewpoint))
            t0 = time.perf_counter()
            r = infer(model, c.observed, params)
            seconds.append(time.perf_counter() - t0)
            (g,) = warp_poses(model, r.latent, [canonical], r.rotation, r.translation, r.scale)
            (truth,) = [t for t in instances[c.instance].grasps if t.name == "handle"]
            errors.append(grasp_pose_error(c.to_mesh([g])[0], truth))
        e = np.asarray(errors)
        rows.append([label, f"{np.median(e[:, 0]):.0f}", f"{np.median(e[:, 1]):.0f}",
                     f"{e[:, 0].min():.0f}–{e[:, 0].max():.0f}",
                     f"{int((e[:, 0] <= 15.0).sum())}/{len(e)}",
                     f"{np.median(seconds) * 1000:.0f}"])
        print(rows[-1], flush=True)
    text = write_table_report(
        args.out, "The view that hides the handle: handle grasp error",
        f"`partial_1` of {len(instances)} held-out mugs × 4 conditions (clean, noise 4 mm, "
        f"translation 3 cm, rotation 22.5°) = {len(cases)} views; CLS with the shipped mug "
        "model. Error of the warped handle grasp against the instance's ground truth, in the "
        "instance's frame.",
        ["setting", "median mm", "median °", "range mm", "≤ 15 mm", "fit p50 ms"], rows,
        "bench_hidden_handle.py")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

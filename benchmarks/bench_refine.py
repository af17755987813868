"""Grasps refined on the completed surface, tried in MuJoCo: do rim and handle grasps hold on
the views that show the handle, and where does CLS beat the rigid pose alone?

    flock /tmp/shapespace-heavy.lock python benchmarks/bench_refine.py            # run + page
    python benchmarks/bench_refine.py --from-csv DIR/trials.csv                   # page only
    flock /tmp/shapespace-heavy.lock python benchmarks/bench_refine.py --timing   # its cost

Runs ``core.evaluation.grasp_trials`` for the shipped ``mug`` model on held-out procedural mugs
(seed 1000, indices 1..``--mugs``) and the YCB mug scan from ../shared (made one closed solid
by ``core.data.repair`` when the physics refuses it; its handle grasp annotated by hand),
every partial view (6) clean and with noise σ = 4 mm, with the methods ``cls``,
``cls-refined`` (its grasps refined on the completed mesh, ``core.grasping.refine``),
``rigid``, ``rigid-refined`` (the rigid pose's grasps refined on the canonical surface under
that pose) and ``truth``. ``handle_in_view`` marks the views that show the handle (≥ 5
observed points within 15 mm of the true handle grasp). Writes
``benchmarks/results/trials_refined.md`` and ``trials_refined.csv``; ``--from-csv`` writes the
page from finished runs' ``trials.csv`` (``shapespace trials mug --methods cls cls-refined
rigid rigid-refined truth ...``, e.g. one run per pair of conditions) instead of running.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from _common import ROOT, markdown_table, write_result
from shapespace.core.evaluation.grasp_report import rows_from_csv, rows_to_csv, summary_markdown

YCB_MUG = ROOT.parent / "shared" / "data" / "ycb" / "mug_025.ply"
RESULTS = ROOT / "benchmarks" / "results"
METHODS = ("cls", "cls-refined", "rigid", "rigid-refined", "truth")


def _rate(rows: Sequence[Mapping[str, Any]]) -> str:
    if not rows:
        return "–"
    ok = sum(int(r.get("success", 0)) for r in rows)
    return f"{ok / len(rows):.2f} ({ok}/{len(rows)})"


KINDS = ("procedural mugs", "YCB mug (real scan)", "GSO mugs (real scans)")


def _kind_of(instance: str) -> str:
    if instance.startswith("ycb"):
        return KINDS[1]
    return KINDS[0] if instance.startswith("mug_") else KINDS[2]


def _kind(r: Mapping[str, Any]) -> str:
    return _kind_of(r["instance"])


def per_instance(rows: Sequence[Mapping[str, Any]]) -> str:
    """Markdown: the real scans one by one, on the views that show the handle: success per
    grasp and method, and CLS refined against the rigid pose refined (paired)."""
    real = sorted({r["instance"] for r in rows if _kind(r) != KINDS[0]})
    if not real:
        return ""
    grasps = sorted({r["grasp"] for r in rows})
    methods = [m for m in METHODS if any(r["method"] == m for r in rows)]
    body = []
    for inst in real:
        for g in grasps:
            sel = [r for r in rows if r["instance"] == inst and r["grasp"] == g
                   and r.get("handle_in_view") == 1]
            if not sel:
                continue
            by = {(r["view"], r["perturbation"], r["level"], r["method"]): int(r["success"])
                  for r in sel}
            cases = sorted({k[:3] for k in by})
            pairs = [(by.get((*c, "cls-refined")), by.get((*c, "rigid-refined"))) for c in cases]
            pairs = [(x, y) for x, y in pairs if x is not None and y is not None]
            a = sum(1 for x, y in pairs if x and not y)
            b = sum(1 for x, y in pairs if y and not x)
            body.append([inst, g, *(_rate([r for r in sel if r["method"] == m])
                                    for m in methods),
                         f"{a} / {b} ({(a - b) / len(pairs):+.2f})" if pairs else "–"])
    return "\n".join([
        "## Real scans one by one (views that show the handle)", "",
        "`CLS-r only / rigid-r only`: cases where refined CLS lifted and the refined rigid pose "
        "did not, and the reverse (paired, same view and condition).", "",
        markdown_table(["instance", "grasp", *methods, "CLS-r only / rigid-r only"], body), ""])


def analysis(rows: Sequence[Mapping[str, Any]]) -> str:
    """Markdown: success on the views that show the handle / hide it, per object kind, grasp
    and method; paired comparisons CLS vs the rigid pose and refined vs as warped."""
    kinds = [k for k in KINDS if any(_kind(r) == k for r in rows)]
    grasps = sorted({r["grasp"] for r in rows})
    methods = [m for m in METHODS if any(r["method"] == m for r in rows)]
    out = ["## Views that show the handle", "",
           "Success rate per object kind and grasp, on the views that show the handle "
           "(`handle_in_view` = 1) and on those that hide it (0):", ""]
    body = []
    for k in kinds:
        for g in grasps:
            for seen in (1, 0):
                sel = [r for r in rows if _kind(r) == k and r["grasp"] == g
                       and r.get("handle_in_view") == seen]
                if sel:
                    body.append([k, g, "shows" if seen else "hides",
                                 *(_rate([r for r in sel if r["method"] == m])
                                   for m in methods)])
    out += [markdown_table(["objects", "grasp", "view", *methods], body), ""]
    # paired: the same case (instance, view, condition, grasp) under two methods
    by = {}
    for r in rows:
        by[(r["instance"], r["view"], r["perturbation"], r["level"], r["grasp"],
            r["method"])] = int(r.get("success", 0))
    cases = sorted({k[:5] for k in by})
    out += ["## Paired: the same case under two methods", "",
            "Each case is one (instance, view, condition, grasp); `A only` counts the cases "
            "where A lifted and B did not.", ""]
    body = []
    for a, b in (("cls-refined", "rigid-refined"), ("cls", "rigid"), ("cls-refined", "cls"),
                 ("rigid-refined", "rigid")):
        if a not in methods or b not in methods:
            continue
        for k in kinds:
            for g in grasps:
                for seen in (1, 0):
                    cs = [c for c in cases if c[4] == g and _kind_of(c[0]) == k and any(
                        r.get("handle_in_view") == seen for r in rows
                        if (r["instance"], r["view"], r["perturbation"], r["level"],
                            r["grasp"]) == c)]
                    pairs = [(by.get((*c, a)), by.get((*c, b))) for c in cs]
                    pairs = [(x, y) for x, y in pairs if x is not None and y is not None]
                    if not pairs:
                        continue
                    a_only = sum(1 for x, y in pairs if x and not y)
                    b_only = sum(1 for x, y in pairs if y and not x)
                    body.append([f"{a} vs {b}", k, g, "shows" if seen else "hides",
                                 len(pairs), a_only, b_only,
                                 f"{(a_only - b_only) / len(pairs):+.2f}"])
    out += [markdown_table(["A vs B", "objects", "grasp", "view", "cases", "A only",
                            "B only", "A − B"], body), ""]
    for a, b in (("cls-refined", "cls"), ("rigid-refined", "rigid")):
        pairs = [(by.get((*c, a)), by.get((*c, b))) for c in cases]
        pairs = [(x, y) for x, y in pairs if x is not None and y is not None]
        if pairs:
            out += [f"Refining changed the outcome of {sum(x != y for x, y in pairs)} of "
                    f"{len(pairs)} `{b}` trials.", ""]
    return "\n".join(out)


def timing() -> str:
    """One line: p50 of a fit and of the refinement (surface warp + both mug grasps) over the
    clean partial views of two held-out mugs and the YCB scan, in the same run."""
    import numpy as np
    from shapespace.core.evaluation.grasp_trials import (
        make_grasp_cases,
        procedural_instances,
        quick_grasp_params,
        ycb_mug_instance,
    )
    from shapespace.core.fit.inference import InferenceParams, infer
    from shapespace.core.grasping import refine_for_fit, warp_poses
    from shapespace.core.space import load_model

    m = load_model(ROOT / "models" / "mug")
    insts = procedural_instances("mug", 2)
    if YCB_MUG.exists():
        insts += (ycb_mug_instance(YCB_MUG),)
    cases = make_grasp_cases(insts, quick_grasp_params(partial_views=6,
                                                       conditions=(("none", 0.0),)))
    refine_for_fit(m, m.grasps, np.zeros(len(m.training_latents[0])))  # surface maps, once
    fit_t, ref_t = [], []
    for c in cases:
        t = time.perf_counter()
        r = infer(m, c.observed, InferenceParams(viewpoint=tuple(c.viewpoint)))
        fit_t.append(time.perf_counter() - t)
        w = warp_poses(m, r.latent, m.grasps, rotation=r.rotation, translation=r.translation,
                       scale=r.scale)
        t = time.perf_counter()
        refine_for_fit(m, w, r.latent, r.rotation, r.translation, r.scale)
        ref_t.append(time.perf_counter() - t)
    return (f"{len(cases)} fits: fit p50 {1000 * np.median(fit_t):.0f} ms; surface warp + "
            f"refinement of {len(m.grasps)} grasps p50 {1000 * np.median(ref_t):.1f} ms (max "
            f"{1000 * max(ref_t):.1f}); ratio {np.median(ref_t) / np.median(fit_t):.2f}; "
            f"{len(m.surface.faces)} surface faces")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mugs", type=int, default=4)
    ap.add_argument("--views", type=int, default=6)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--from-csv", type=Path, nargs="+", default=None,
                    help="write the page from these trials.csv files (runs of other "
                    "conditions, concatenated) instead of running")
    ap.add_argument("--command", default=None, help="the command to name on the page")
    ap.add_argument("--out", type=Path, default=RESULTS)
    ap.add_argument("--page", default="trials_refined",
                    help="name of the page (and CSV) written into --out")
    ap.add_argument("--real", type=Path, default=None,
                    help="also the real mug scans of this folder (scripts/extract_real_mugs.py)")
    ap.add_argument("--note", default=None,
                    help="a paragraph under the page's title (e.g. where real scans come from)")
    ap.add_argument("--no-procedural", action="store_true",
                    help="without the procedural mugs and the YCB scan (with --real)")
    ap.add_argument("--timing", action="store_true",
                    help="only time the refinement against a fit (printed, no page)")
    args = ap.parse_args()
    if args.timing:
        print(timing())
        return 0
    if args.from_csv is not None:
        import json

        rows, info = [], None
        for path in args.from_csv:
            rows += rows_from_csv(path.read_text())
            run = path.with_name("run.json")
            part = json.loads(run.read_text()) if run.exists() else {"models": ["mug"]}
            if info is None:
                info = part
            else:  # the runs' conditions and seconds add up; the rest is the first's
                info["conditions"] = info.get("conditions", []) + part.get("conditions", [])
                info["seconds"] = info.get("seconds", 0) + part.get("seconds", 0)
        command = args.command or ("python benchmarks/bench_refine.py --from-csv "
                                   + " ".join(map(str, args.from_csv)))
    else:
        from shapespace.core.evaluation.grasp_trials import (
            GraspTrialParams,
            folder_instances,
            grasp_trial_rows,
            procedural_instances,
            run_info,
            ycb_mug_instance,
        )
        from shapespace.core.space import load_model

        model = load_model(ROOT / "models" / "mug")
        instances = () if args.no_procedural else procedural_instances("mug", args.mugs)
        if YCB_MUG.exists() and not args.no_procedural:
            instances += (ycb_mug_instance(YCB_MUG),)
        if args.real is not None and args.real.is_dir():
            instances += folder_instances(args.real)
        if not instances:
            raise SystemExit("no instances (is --real a folder of scans?)")
        params = GraspTrialParams(methods=METHODS, partial_views=args.views,
                                  conditions=(("none", 0.0), ("noise", 0.004)),
                                  workers=args.workers, seed=args.seed)
        t0 = time.perf_counter()
        rows = grasp_trial_rows(model, instances, params)
        info = run_info(model, instances, params, time.perf_counter() - t0)
        command = args.command or (f"flock /tmp/shapespace-heavy.lock python "
                                   f"benchmarks/bench_refine.py --mugs {args.mugs} --views "
                                   f"{args.views}")
    write_result(args.out / f"{args.page}.csv", rows_to_csv(rows))
    text = summary_markdown(rows, info)
    text = text.replace("# Grasp trials:", "# Grasp trials, refined on the completed surface:", 1)
    if args.note:
        head, _, rest = text.partition("\n")
        text = f"{head}\n\n{args.note}\n{rest}"
    text += "\n" + analysis(rows)
    text += "\n" + per_instance(rows)
    text += f"\nCommand: `{command}` (this machine: 2 shared cores).\n"
    write_result(args.out / f"{args.page}.md", text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""``shapespace complete MODEL CLOUD``: infer the full shape and the grasps of a partial cloud.

``MODEL`` is a model folder, or the name of a shipped model (``mug``, ``drill`` ->
``models/<name>``). ``CLOUD`` is a point-cloud file (PLY, PCD, XYZ/TXT, NPY), metres.
``shapespace complete MODEL --depth D --intrinsics CAM [--mask M] [--camera-pose P]`` takes a
depth frame instead: the object is segmented (mask, box, seed pixel, or support plane), the
fit runs in the camera frame with the camera as viewpoint, and with a camera pose the grasps
are also given in the base frame. ``--depth`` and ``--camera-pose`` repeated in pairs take
several frames, fitted as one observation in the base frame (one ``--intrinsics`` for all, or
one per frame; frames of one pose are fused first). A flagged fit with a known camera pose
comes with ``next_view``: the camera pose (camera → base) that would best settle it.
"""

from __future__ import annotations

import argparse


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "complete",
        help="fit a model to a (partial) cloud: completed shape, pose, latent and grasps",
        description="Fit latent shape and rigid pose of MODEL to CLOUD; print the fit and the "
        "grasps warped into the cloud's frame.",
    )
    p.add_argument("model", metavar="MODEL", help="model folder or shipped model name")
    p.add_argument("cloud", metavar="CLOUD", nargs="?",
                   help="point cloud file (ply, pcd, xyz, txt, npy); or use --depth")
    d = p.add_argument_group("depth frame (instead of CLOUD)")
    d.add_argument("--depth", metavar="FILE", action="append",
                   help="depth image: 16-bit PNG (see --depth-scale) or float .npy/TIFF metres; "
                   "repeat with --camera-pose for several frames of one object")
    d.add_argument("--intrinsics", metavar="FILE", action="append",
                   help="camera intrinsics: JSON/YAML (fx fy cx cy, K, ROS CameraInfo) or text; "
                   "one for all frames or one per --depth")
    d.add_argument("--depth-scale", type=float, default=0.001,
                   help="metres per unit of an integer depth image (default 0.001)")
    d.add_argument("--mask", metavar="FILE", action="append",
                   help="object mask image (non-zero = object); none or one per --depth")
    d.add_argument("--mask-label", type=int, metavar="ID",
                   help="the masks are label images (an instance segmenter's ids, 0 = "
                   "background): the object is the pixels of this id")
    d.add_argument("--rgb", metavar="FILE",
                   help="the colour image registered to the depth (PNG/JPEG, the depth's "
                   "size): with --bbox, splits a touching neighbour of another colour off the "
                   "object; one frame only")
    d.add_argument("--bbox", type=int, nargs=4, metavar=("U0", "V0", "U1", "V1"),
                   help="object bounding box in pixels")
    d.add_argument("--seed-pixel", type=int, nargs=2, metavar=("U", "V"),
                   help="a pixel on the object")
    d.add_argument("--camera-pose", metavar="FILE", action="append",
                   help="camera-to-base pose JSON: 4x4, or position + quaternion [w, x, y, z]; "
                   "one per --depth")
    p.add_argument("--up", type=float, nargs=3, metavar=("X", "Y", "Z"),
                   help="the up direction in the cloud's (or camera's) frame; with a depth "
                   "frame it defaults to the camera pose's or the support plane's")
    p.add_argument("--out", metavar="FILE",
                   help="write the completed shape (format from suffix): .obj/.stl/.glb the "
                   "completed mesh (closed surface), .ply/.pcd/.xyz/.txt/.npy the completed "
                   "points (.ply the mesh with --mesh)")
    p.add_argument("--mesh", action="store_true",
                   help="with --out FILE.ply: write the completed mesh, not the points")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--starts", type=int, default=8, help="starting rotations (default 8)")
    p.add_argument("--no-scale", action="store_true", help="do not estimate a uniform scale")
    p.add_argument(
        "--energy",
        choices=("cpd", "paper"),
        default="cpd",
        help="sum order of the energy (default cpd)",
    )
    p.add_argument("--max-iterations", type=int, default=100, help="EM iterations (default 100)")
    p.add_argument(
        "--full-rotations",
        action="store_true",
        help="also start from tilted rotations (for clouds that are not upright)",
    )
    p.add_argument(
        "--no-retry",
        action="store_true",
        help="do not redo a poor yaw-start fit with tilted starts (bounds the latency)",
    )
    p.add_argument(
        "--viewpoint",
        type=float,
        nargs=3,
        metavar=("X", "Y", "Z"),
        help="sensor position in the cloud's frame, metres (0 0 0 for a cloud in camera "
        "coordinates); default: estimated from the fit",
    )
    p.add_argument(
        "--no-occlusion",
        action="store_true",
        help="on a partial view, keep the shape's points hidden behind the observed surface "
        "in the refinement",
    )
    p.add_argument(
        "--no-free-space",
        action="store_true",
        help="on an ambiguous view with a known sensor, do not choose the pose by what the "
        "sensor saw around the object (for a cloud occluded by something else)",
    )
    p.add_argument(
        "--rotation-prior",
        type=float,
        default=0.0,
        metavar="W",
        help="the object stands roughly in the model's canonical orientation in the cloud's "
        "frame (with --depth: the base frame of --camera-pose) (weight W, e.g. 20; default 0: "
        "none): what the view leaves open, such as a hidden handle's yaw, is decided towards it",
    )
    p.add_argument(
        "--refine",
        action="store_true",
        help="refine the grasps on the completed mesh (a model with a surface): centred on "
        "the part between the fingers, opened to its width + a margin, backed off along the "
        "approach until the gripper is free; the answer's refinement says what changed",
    )
    p.set_defaults(func=run)


def result_json(done, model, folder, next_view=None, refine: bool = False) -> dict:
    """The JSON object printed by ``--json``: the one result schema
    (``app.api.schemas.CompletionOut``), from the core result's own ``to_dict`` (an
    ``InferenceResult`` of a cloud or a ``DepthCompletion`` of a depth frame), or for several
    frames the service's ``frames_answer`` (the same as REST's)."""
    from shapespace.core.perception.depth import DepthCompletion

    if isinstance(done, DepthCompletion):
        return done.to_dict(model, folder=folder, next_view=next_view, refine=refine)
    if hasattr(done, "to_dict"):
        return done.to_dict(model, folder=folder, refine=refine)
    from shapespace.app.service.depth import frames_answer

    return frames_answer(done, model, folder=folder, refine=refine)


def _copy_line(out: dict) -> str:
    """Which copy of the model answered, in words."""
    where = {"shipped": "the shipped copy", "user": "a user copy"}.get(out["source"], "a copy")
    return f"{where}: {out['folder']}"


def _depth_completion(args: argparse.Namespace, model, params):
    """Read the depth-frame files and complete them: one frame (core.perception.depth), or
    several (core.perception.frames). Returns ``(completion, next_view or None)``."""
    from pathlib import Path

    from shapespace.app.cli import read_camera_pose
    from shapespace.core.errors import InvalidInputError
    from shapespace.core.perception.camera import (
        parse_intrinsics,
        read_depth,
        read_mask,
        read_rgb,
    )
    from shapespace.core.perception.depth import complete_depth
    from shapespace.core.perception.frames import MAX_FRAMES, Frame, complete_frames
    from shapespace.core.perception.next_view import next_view_of_depth

    if args.cloud:
        raise InvalidInputError("give either CLOUD or --depth, not both")
    if not args.intrinsics:
        raise InvalidInputError("--depth needs --intrinsics")
    n = len(args.depth)
    poses_given = args.camera_pose or []
    masks_given = args.mask or []
    if n > MAX_FRAMES:
        raise InvalidInputError(f"{n} frames; at most {MAX_FRAMES}")
    if len(args.intrinsics) not in (1, n):
        raise InvalidInputError(f"give one --intrinsics for all frames or one per --depth "
                                f"({n}), not {len(args.intrinsics)}")
    if len(masks_given) not in (0, n):
        raise InvalidInputError(f"give no --mask or one per --depth ({n})")
    if len(poses_given) > 1 and len(poses_given) != n or n > 1 and len(poses_given) != n:
        raise InvalidInputError(f"several frames need --depth and --camera-pose in pairs: "
                                f"{n} --depth, {len(poses_given)} --camera-pose")

    def data(path: str) -> bytes:
        try:
            return Path(path).read_bytes()
        except OSError as exc:
            raise InvalidInputError(f"cannot read {path}: {exc.strerror}") from exc


    depths = [read_depth(data(d), d, args.depth_scale) for d in args.depth]
    intrs = [parse_intrinsics(data(i), i) for i in args.intrinsics]
    intrs = intrs * n if len(intrs) == 1 else intrs
    if args.mask_label is not None and not masks_given:
        raise InvalidInputError("--mask-label needs --mask (the label image)")
    masks = [read_mask(data(m), m, label=args.mask_label) for m in masks_given] or [None] * n
    rgb = None if args.rgb is None else read_rgb(data(args.rgb), args.rgb)
    poses = [read_camera_pose(p) for p in poses_given]
    if n == 1:
        done = complete_depth(model, depths[0], intrs[0], mask=masks[0], bbox=args.bbox,
                              seed_pixel=args.seed_pixel, camera_pose=poses[0] if poses else None,
                              up=args.up, params=params, rgb=rgb)
        return done, next_view_of_depth(done, depths[0], intrs[0])
    if args.bbox or args.seed_pixel or args.up or args.rgb:
        raise InvalidInputError("--bbox, --seed-pixel, --up and --rgb are for one frame; with "
                                "several, give a --mask per frame (up is the base frame's +z)")
    done = complete_frames(model, [Frame(d, i, p, mask=m) for d, i, p, m
                                   in zip(depths, intrs, poses, masks, strict=True)],
                           params=params)
    return done, done.next_view


def _write_out(args: argparse.Namespace, model, result):
    """Write ``--out``: the completed mesh (returned) for a mesh suffix or ``--mesh``, else
    the completed points (``None`` returned)."""
    from pathlib import Path

    from shapespace.core.data.io import atomic_write_bytes, write_cloud
    from shapespace.core.errors import InvalidInputError
    from shapespace.core.space.surface import completed_mesh, mesh_bytes

    ext = Path(args.out).suffix.lower().lstrip(".")
    if ext in ("obj", "stl", "glb") or (args.mesh and ext == "ply"):
        surface = completed_mesh(model, result)
        atomic_write_bytes(args.out, mesh_bytes(surface, ext))
        return surface
    if args.mesh:
        raise InvalidInputError("--mesh writes .ply, .obj, .stl or .glb files")
    write_cloud(args.out, result.completed)
    return None


def run(args: argparse.Namespace) -> int:
    import json
    from dataclasses import replace

    from shapespace.core.data.io import read_cloud
    from shapespace.core.errors import InvalidInputError
    from shapespace.core.fit.inference import InferenceParams, infer
    from shapespace.core.perception.depth import DEPTH_PARAMS
    from shapespace.core.space import load_model

    if args.starts < 1 or args.max_iterations < 1:
        raise InvalidInputError("--starts and --max-iterations must be at least 1")
    from shapespace.app.cli import resolve_model

    folder = resolve_model(args.model)
    model = load_model(folder)
    if not args.cloud and not args.depth:
        raise InvalidInputError("give a CLOUD file or --depth with --intrinsics")
    wants_mesh = args.out and (args.mesh or args.out.lower().endswith((".obj", ".stl", ".glb")))
    if wants_mesh or args.refine:  # a points-only model: refused before the fit, not after it
        from shapespace.core.space.surface import require_surface

        require_surface(model)
    # a depth frame's fit starts from DEPTH_PARAMS (fewer points, looser stop), a cloud's from
    # the plain defaults: the same figures as the Python and REST calls of each
    base = DEPTH_PARAMS if args.depth else InferenceParams()
    params = replace(
        base,
        energy=args.energy,
        starts=args.starts,
        estimate_scale=not args.no_scale,
        max_iterations=args.max_iterations,
        rotations="full" if args.full_rotations else "yaw",
        retry_quality=None if args.no_retry else base.retry_quality,
        occlusion=not args.no_occlusion,
        free_space=not args.no_free_space,
        rotation_prior=args.rotation_prior,
        viewpoint=None if args.viewpoint is None else tuple(args.viewpoint),
    )
    next_view = None
    if args.depth:
        done, next_view = _depth_completion(args, model, params)
        result = done.result
    else:
        from shapespace.core.perception.depth import infer_upright

        cloud = read_cloud(args.cloud)
        result = done = infer(model, cloud, params) if args.up is None else \
            infer_upright(model, cloud, args.up, params)
    surface = _write_out(args, model, result) if args.out else None
    out = result_json(done, model, folder, next_view, refine=args.refine)
    if surface is not None:
        out["mesh"] = {"vertices": len(surface.vertices), "faces": len(surface.faces),
                       "folded": bool(surface.folded), "notes": list(surface.notes)}
        if surface.folded:
            out["suspect"] = True
            out["reasons"] = [*out["reasons"], surface.suspect_reason]
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    _print_text(out, model, args.out)
    return 0


def _print_text(out: dict, model, written: str | None) -> None:
    """The result in lines for a person: each fact once (a reason is not repeated as a note)."""
    import math

    angle = 2.0 * math.degrees(math.acos(min(1.0, abs(float(out["rotation"][0])))))
    print(f"model        {model.name} ({model.category}), {_copy_line(out)}")
    print(f"observed     {out['observed_points']} points ({out['frame']} frame)")
    print(f"fit quality  {out['fit_quality']:.3f}   sigma {1000 * math.sqrt(out['sigma2']):.2f} mm"
          f"   energy {out['energy']:.4g}   coverage {out['coverage']:.2f}")
    print(f"pose         rotation {angle:.1f} deg (start {out['start']}), translation "
          f"{[round(v, 4) for v in out['translation']]} m, scale {out['scale']:.3f}")
    print("latent       " + " ".join(f"{v:+.3g}" for v in out["latent"]))
    for reason in out["reasons"]:
        print(f"SUSPECT      {reason}")
    if out["ambiguous"] and not any(r.startswith("another pose") for r in out["reasons"]):
        print(f"ambiguous    energy gap {out['energy_gap']:.3f} < 0.15: another pose explains "
              "the view almost as well (listed below)"
              + ("" if out["suspect"] else "; not suspect, the gap being >= 0.1"))
    for h in out["alternatives"]:
        print(f"alternative  start {h['start']}, energy gap {h['energy_gap']:.3f}, fit quality "
              f"{h['fit_quality']:.2f}")
    print(f"time         {1000 * out['seconds']:.0f} ms, {out['iterations']} iterations")
    for g in out["grasps"]:
        for p in g["poses"]:
            print(f"grasp        {g['name']}/{p['name']}: position "
                  f"{[round(v, 4) for v in p['position']]}")
    for r in out.get("refinement") or ():
        if r["feasible"]:
            print(f"refined      {r['name']}: backed off {1000 * r['backoff']:.1f} mm, moved "
                  f"{1000 * r['shift']:+.1f} mm across, opening {1000 * r['opening_before']:.1f}"
                  f" -> {1000 * r['opening_after']:.1f} mm")
        else:
            print(f"refined      {r['name']}: not feasible, kept as warped ({r['reason']})")
    if out.get("base") is not None:
        for g in out["base"]["grasps"]:
            for p in g["poses"]:
                print(f"grasp (base) {g['name']}/{p['name']}: position "
                      f"{[round(v, 4) for v in p['position']]}")
    nv = out.get("next_view")
    if nv is not None:
        eye = [round(float(row[3]), 3) for row in nv["camera_pose"][:3]]
        print(f"next view    camera at {eye} m (base frame), azimuth "
              f"{nv['azimuth_deg']:.0f} deg, elevation {nv['elevation_deg']:.0f} deg, "
              f"{nv['distance']:.2f} m from the object: expected depth disagreement "
              f"{1000 * nv['gain']:.1f} mm (--json: its camera pose)")
    mesh = out.get("mesh")
    if mesh is not None:
        print(f"completed    mesh of {mesh['vertices']} vertices, {mesh['faces']} faces -> "
              f"{written}")
        for note in mesh["notes"]:
            print(f"note         {note}")
    elif written:
        print(f"completed    {len(out['points'])} points -> {written}")
    for note in out["notes"]:
        if note.startswith("pose ambiguous"):
            continue  # said above, as a reason or the ambiguous line
        print(f"note         {note}")

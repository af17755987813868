"""Copy real mug scans out of a fetched public repository into a folder *outside* this one.

    python scripts/extract_real_mugs.py --git-dir /work/.mirror/SaumyaSaxena+robosuite/repo
    python scripts/extract_real_mugs.py --git-dir ... --out ../shared_extra/mugs   # the default

The meshes are four Google Scanned Objects mugs (Downie et al., "Google Scanned Objects: A
High-Quality Dataset of 3D Scanned Household Items", ICRA 2022; CC BY 4.0, Google LLC) as
converted for MuJoCo by kevinzakka/mujoco_scanned_objects (``model.obj``, the scans decimated by
obj2mjcf; conversion MIT) and vendored by the public robosuite fork SaumyaSaxena/robosuite
(MIT) at the commit below. This repository ships none of them: benchmarks and the trials read
the folder when it exists and skip it when it does not.

For each mug the script writes, in ``--out``:

* ``<name>.ply``: the scan's geometry only (texture dropped), moved into the canonical frame of
  ``core.data.categories.mug`` by ``core.evaluation.real_mugs.to_canonical_mug`` (metres as
  published, z up, opening at +z, bottom at z = 0, body axis through the origin, handle
  towards +x); the rigid map is in the manifest; nothing else is changed (duplicate vertices
  merged; the manifest says whether the result is closed — the trials make an open one solid
  with ``core.data.repair``);
* ``<name>.grasps.json``: the handle and rim grasps annotated from the geometry by
  ``core.evaluation.real_mugs.annotate_mug_grasps`` (the procedural mugs' definitions,
  measured by ray casts);
* ``manifest.json``: per mesh the source repository, path, commit, blob, licence, units, the
  transform, the annotated grasps' positions and widths.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import math
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

REPO = "SaumyaSaxena/robosuite"
COMMIT = "ee561811d6f2a364cc0648560f0f65e8f6fe7d16"  # "white mug added", branch safe_learning
FOLDER = "robosuite/models/assets/objects/mujoco_scanned_objects"
MUGS = (
    "ACE_Coffee_Mug_Kristen_16_oz_cup",
    "Cole_Hardware_Mug_Classic_Blue",
    "Room_Essentials_Mug_White_Yellow",
    "Threshold_Porcelain_Coffee_Mug_All_Over_Bead_White",
)
LICENCE = ("mesh: Google Scanned Objects, CC BY 4.0 (Google LLC); MJCF/OBJ conversion: "
           "kevinzakka/mujoco_scanned_objects, MIT; vendored by SaumyaSaxena/robosuite, MIT")
DEFAULT_OUT = ROOT.parent / "shared_extra" / "mugs"


def _git_show(git_dir: Path, commit: str, path: str) -> bytes:
    return subprocess.run(["git", "--git-dir", str(git_dir), "show", f"{commit}:{path}"],
                          check=True, capture_output=True).stdout


def _blob(git_dir: Path, commit: str, path: str) -> str:
    return subprocess.run(["git", "--git-dir", str(git_dir), "rev-parse", f"{commit}:{path}"],
                          check=True, capture_output=True, text=True).stdout.strip()


def extract(git_dir: Path, out: Path, commit: str = COMMIT) -> list[dict]:
    """Write every mug of :data:`MUGS` into ``out``; the manifest's entries."""
    import numpy as np
    import trimesh
    from shapespace.core.data.grasps import grasps_to_json
    from shapespace.core.data.io import atomic_write_bytes, atomic_write_text
    from shapespace.core.evaluation.real_mugs import annotate_mug_grasps, to_canonical_mug

    out.mkdir(parents=True, exist_ok=True)
    entries = []
    for name in MUGS:
        path = f"{FOLDER}/{name}/model.obj"
        raw = _git_show(git_dir, commit, path)
        mesh = trimesh.load(io.BytesIO(raw), file_type="obj", force="mesh", process=True)
        mesh = trimesh.Trimesh(mesh.vertices, mesh.faces, process=True)  # geometry only
        ext = mesh.bounds[1] - mesh.bounds[0]
        if not 0.03 < float(ext.max()) < 0.5:
            raise SystemExit(f"{name}: extent {ext.max():.3f} is not a mug in metres")
        canon, frame = to_canonical_mug(mesh)
        handle, rim = annotate_mug_grasps(canon)
        stem = name.lower()
        atomic_write_bytes(out / f"{stem}.ply", canon.export(file_type="ply"))
        atomic_write_text(out / f"{stem}.grasps.json",
                          json.dumps({"grasps": grasps_to_json((handle, rim))}, indent=1))
        b = canon.bounds
        entries.append({
            "name": stem, "file": f"{stem}.ply", "grasps": f"{stem}.grasps.json",
            "object": name.replace("_", " "),
            "source": {"repository": REPO, "path": path, "commit": commit,
                       "blob": _blob(git_dir, commit, path),
                       "sha256": hashlib.sha256(raw).hexdigest()},
            "licence": LICENCE, "units": "metres (as published)",
            "vertices": len(canon.vertices), "faces": len(canon.faces),
            "watertight": bool(canon.is_watertight),
            "size_mm": [round(1000 * float(v), 1) for v in (b[1] - b[0])],
            "body_radius_mm": round(1000 * frame.body_radius, 1),
            "handle_azimuth_deg": round(math.degrees(frame.handle_azimuth), 1),
            "flipped": frame.flipped,
            "to_canonical": np.round(frame.transform, 9).tolist(),
            "annotated": {g.name: {"position_mm": [round(1000 * float(v), 1)
                                                   for v in g.poses[-1].position],
                                   "width_mm": round(1000 * dict(g.poses[-1].params)["opening"],
                                                     1)}
                          for g in (handle, rim)},
        })
        print(f"{stem}: {len(canon.faces)} faces, size {entries[-1]['size_mm']} mm, handle at "
              f"{entries[-1]['handle_azimuth_deg']}° turned to +x")
    atomic_write_text(out / "manifest.json", json.dumps({
        "what": "real mug scans in the canonical mug frame, with grasps annotated from the "
                "geometry (scripts/extract_real_mugs.py)",
        "meshes": entries}, indent=1))
    return entries


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--git-dir", required=True,
                    help=f"git directory of a checkout of {REPO} (e.g. a fetched mirror)")
    ap.add_argument("--commit", default=COMMIT)
    ap.add_argument("--out", default=str(DEFAULT_OUT),
                    help="folder outside the repository (created)")
    args = ap.parse_args()
    out = Path(args.out).resolve()
    if out == ROOT or ROOT in out.parents:
        raise SystemExit(f"{out}: inside the repository; the meshes must stay outside it")
    extract(Path(args.git_dir), out, args.commit)
    print(f"wrote {out}/manifest.json")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

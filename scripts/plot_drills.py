"""Picture of the procedural drill category: the canonical drill and training instances.

    python scripts/plot_drills.py                      # writes docs/images/drills.png
    python scripts/plot_drills.py --out x.png --seed 1000 --count 7

Each panel is a shaded mesh (``core.data.categories.drill.make_mesh``) seen from the front
left, with its ground-truth ``handle`` grasp (red: grasp point, arrow: approach) and its size.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main(argv: list[str] | None = None) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection
    from shapespace.core.data.categories import drill, instance_params
    from shapespace.core.transforms import quaternion_to_matrix

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(ROOT / "docs" / "images" / "drills.png"))
    ap.add_argument("--seed", type=int, default=0, help="seed of the instances (0: training)")
    ap.add_argument("--count", type=int, default=7, help="instances after the canonical one")
    args = ap.parse_args(argv)
    indices = [0, *range(1, args.count + 1)]
    cols = 4
    rows = -(-len(indices) // cols)
    fig = plt.figure(figsize=(3.2 * cols, 3.3 * rows))
    light = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    for k, i in enumerate(indices):
        p = instance_params("drill", i, args.seed)
        mesh = drill.make_mesh(p)
        ax = fig.add_subplot(rows, cols, k + 1, projection="3d")
        shade = np.clip(mesh.face_normals @ light, 0.0, 1.0)
        ax.add_collection3d(Poly3DCollection(mesh.vertices[mesh.faces], edgecolor="none",
                                             facecolors=plt.cm.Greys(0.75 - 0.5 * shade)))
        (handle,) = drill.ground_truth_grasps(p)
        g = handle.poses[1]
        approach = quaternion_to_matrix(g.quaternion)[:, 2]
        start = g.position - 0.09 * approach
        ax.quiver(*start, *(0.07 * approach), color="red", linewidth=2)
        ax.scatter(*g.position, color="red", s=25, depthshade=False)
        ax.set_xlim(-0.13, 0.13)
        ax.set_ylim(-0.09, 0.21)
        ax.set_zlim(-0.015, 0.285)
        ax.set_box_aspect((0.26, 0.30, 0.30), zoom=1.35)
        ax.view_init(elev=12, azim=-35)
        ax.set_axis_off()
        e = mesh.extents * 100
        name = "canonical" if i == 0 else f"drill_{i:03d}"
        ax.set_title(f"{name}: {e[1]:.0f} cm long, {e[2]:.0f} cm high,\n"
                     f"battery {100 * p.battery_width:.1f} cm wide, grip {p.handle_tilt:.0f}°",
                     fontsize=8)
    fig.tight_layout()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=80)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

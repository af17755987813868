"""A stereo frame of the canonical mug with a box touching it (the clutter the depth path's
colour split and label-image masks are tested on), shared by the CLI and REST tests."""

from __future__ import annotations

import numpy as np
from shapespace.core.data.categories import CATEGORIES
from shapespace.core.perception import depth_sim
from shapespace.core.perception.camera import look_at


def touching_frame() -> depth_sim.DepthFrame:
    """The rendered frame: ``labels`` 0 the mug, 1 the box (8 × 8 × 12 cm, touching the mug at
    200° about it), −1 the table."""
    import trimesh

    mug = CATEGORIES["mug"]
    placed, _ = depth_sim.place_on_table(mug.make_mesh(mug.canonical_params()))
    r = float(np.max(np.hypot(*placed.vertices[:, :2].T)))
    a, d = np.radians(200.0), r + 0.048
    box, _ = depth_sim.place_on_table(trimesh.creation.box((0.08, 0.08, 0.12)),
                                      xy=(d * np.cos(a), d * np.sin(a)))
    return depth_sim.render_stereo_frame([placed, box], look_at((0.6, 0.05, 0.35), (0, 0, 0.05)),
                                         rng=np.random.default_rng(2))


def label_image(frame: depth_sim.DepthFrame) -> np.ndarray:
    """An instance segmenter's label image of the frame: mug 5, box 9, table 0 (uint16)."""
    return np.select([frame.labels == 0, frame.labels == 1], [5, 9], 0).astype(np.uint16)

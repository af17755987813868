"""The completed shape as a shaded surface, with the error colours on it.

After a completion, a model with a canonical surface shows the completed mesh: the canonical
surface carried through the same field to the shown latent and displayed frame
(``core.space.surface.warp_surface``, about 1 ms, the slider path's cost), one GLB node with a
colour per vertex — the shape's green, or with "Error colours" each vertex's distance to the
reference (observed or true shape) on the same colour bar as the points layer
(``overlay.distance_colors``). The green points stay an optional layer ("Shape / completed").

A points-only model (trained from clouds, or saved in model format 1) has no surface: the
points stay the view, and the layer's note says why.

Pure part: ``colored_glb`` (the mesh file viser draws).
"""

from __future__ import annotations

from typing import Any

import numpy as np

SURFACE_GREEN = (120, 195, 120)
MATTE = {"pbrMetallicRoughness": {"baseColorFactor": [1.0, 1.0, 1.0, 1.0],
                                  "metallicFactor": 0.0, "roughnessFactor": 0.75},
         "doubleSided": True}
POINTS_ONLY_NOTE = ("This model has points only (trained from clouds, or saved by an older "
                    "shapespace): the completion is shown as points. Retrain it from meshes "
                    "for a completed surface.")


def colored_glb(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None) -> bytes:
    """A GLB of the mesh ``vertices (V, 3)``, ``faces (F, 3)`` with per-vertex ``colors
    (V, 3)`` uint8 (None: ``SURFACE_GREEN``) and vertex normals (smooth shading)."""
    import trimesh
    from trimesh.exchange.gltf import export_glb

    v = np.asarray(vertices, dtype=float)
    rgb = np.broadcast_to(np.asarray(SURFACE_GREEN if colors is None else colors, np.uint8),
                          (len(v), 3))
    rgba = np.concatenate([rgb, np.full((len(v), 1), 255, np.uint8)], axis=1)
    mesh = trimesh.Trimesh(v, np.asarray(faces), vertex_colors=rgba, process=False)

    def matte(tree: dict) -> None:  # glTF's default material is fully metallic: black
        tree["materials"] = [MATTE]  # without an environment map; a matte one instead
        for m in tree.get("meshes", []):
            for prim in m["primitives"]:
                prim["material"] = 0

    return export_glb(mesh, include_normals=True, tree_postprocessor=matte)


class SurfaceLayer:
    """The "/surface" node of one client and its checkbox (in the "Layers" folder)."""

    def __init__(self, client: Any) -> None:
        self.client = client
        self.node: Any = None
        self.light: Any = None
        # what is drawn now (tests and the framing read these): displayed frame
        self.vertices: np.ndarray | None = None
        self.faces: np.ndarray | None = None
        self.colors: np.ndarray | None = None  # (V, 3) uint8, or None: plain green

    def add_controls(self, gui: Any) -> None:
        """The checkbox and the note (the session recomputes on the checkbox)."""
        self.show = gui.add_checkbox(
            "Completed surface", True,
            hint="The completed shape as a shaded surface (the model's canonical surface "
            "through the fitted field), with the error colours on it")
        self.note = gui.add_markdown("", visible=False)

    def draw(self, vertices: np.ndarray, faces: np.ndarray,
             colors: np.ndarray | None) -> None:
        """Show the surface (replacing the previous one)."""
        if self.light is None:  # without an environment map, only the default lights:
            self.light = self.client.scene.add_light_hemisphere(  # too dim for a mesh
                "/surface_light", sky_color=(255, 255, 255), ground_color=(150, 150, 150),
                intensity=1.6)
        node = self.client.scene.add_glb("/surface", colored_glb(vertices, faces, colors))
        self.vertices = np.asarray(vertices, dtype=float)
        self.faces = np.asarray(faces)
        self.colors = None if colors is None else np.asarray(colors, dtype=np.uint8)
        # Set last: whoever sees the node drawn sees the vertices, faces and colours it has.
        self.node = node

    def clear(self) -> None:
        """No surface (nothing completed, a points-only model, or the checkbox off)."""
        if self.node is not None:
            self.node.remove()
            self.node = None
        self.vertices = self.faces = self.colors = None

    def say(self, text: str) -> None:
        """The layer's note (empty: none)."""
        if self.note.content != text:
            self.note.content = text
        if self.note.visible != bool(text):
            self.note.visible = bool(text)

"""Data in and out: point-cloud and mesh files, views sampled from meshes, grasp annotations,
procedural categories.

- ``io``: meshes and clouds read and written (format sniffing, atomic writes);
- ``formats``: one reader and one writer per cloud format (PLY, PCD, XYZ/TXT, NPY);
- ``sampling``: full and partial views of meshes, voxel filters, the paper's perturbations,
  the occlusion and silhouette tests;
- ``repair``: real-world meshes made one closed solid (``repair_mesh``);
- ``stable_poses``: the faces a convex hull can rest on and their shares (``stable_faces``);
- ``grasps``: grasp poses on the canonical shape and their versioned JSON files;
- ``categories/``: procedural mugs and drills with ground-truth grasps.

The lowest package: it imports only ``core.errors`` and ``core.transforms``.
"""

from __future__ import annotations

from shapespace.core.data.grasps import (
    Grasp,
    Pose,
    grasps_from_json,
    grasps_to_json,
    is_length_param,
    read_grasp_file,
    write_grasp_file,
)
from shapespace.core.data.io import (
    atomic_write_bytes,
    atomic_write_text,
    cloud_to_bytes,
    load_mesh,
    parse_cloud,
    parse_cloud_with_notes,
    parse_mesh,
    read_cloud,
    sniff_format,
    write_cloud,
)
from shapespace.core.data.repair import RepairedMesh, repair_mesh
from shapespace.core.data.sampling import (
    add_noise,
    farthest_point_indices,
    full_view,
    misalign,
    partial_view,
    random_axis_rotation,
    random_translation,
    silhouette_violation,
    unoccluded_indices,
    view_directions,
    view_eye,
    voxel_downsample,
    voxel_filter,
)
from shapespace.core.data.stable_poses import solid_angles, stable_faces

__all__ = [
    "Grasp",
    "Pose",
    "RepairedMesh",
    "add_noise",
    "atomic_write_bytes",
    "atomic_write_text",
    "cloud_to_bytes",
    "farthest_point_indices",
    "full_view",
    "grasps_from_json",
    "grasps_to_json",
    "is_length_param",
    "load_mesh",
    "misalign",
    "parse_cloud",
    "parse_cloud_with_notes",
    "parse_mesh",
    "partial_view",
    "random_axis_rotation",
    "random_translation",
    "read_cloud",
    "read_grasp_file",
    "repair_mesh",
    "silhouette_violation",
    "sniff_format",
    "solid_angles",
    "stable_faces",
    "unoccluded_indices",
    "view_directions",
    "view_eye",
    "voxel_downsample",
    "voxel_filter",
    "write_cloud",
    "write_grasp_file",
]

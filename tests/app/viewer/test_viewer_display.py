"""The viewer's display frames and surface file without a browser: a depth frame turned
table-down, the side a depth frame is framed from, fit frames composed, the fused view's
points, the coloured surface GLB — against closed forms and independent constructions."""

from __future__ import annotations

import json
import struct

import numpy as np
from shapespace.app.viewer.depth_upload import display_pose, read_rgb, transform_points
from shapespace.app.viewer.frames import Rigid
from shapespace.app.viewer.layers import view_direction
from shapespace.app.viewer.look_again import near, sim_camera_pose
from shapespace.app.viewer.surface_layer import SURFACE_GREEN, colored_glb
from shapespace.core.errors import InvalidInputError
from shapespace.core.perception.camera import look_at
from shapespace.core.transforms import random_rotation


def test_a_camera_pose_is_the_display_frame():
    pose = look_at((0.5, -0.3, 0.4), (0.0, 0.0, 0.05))
    np.testing.assert_allclose(display_pose(pose, up=[0.0, 1.0, 0.0]), pose)


def test_the_support_planes_up_becomes_plus_z():
    # a camera looking down at a table (world z up): the plane's normal in the camera frame is
    # R^T e_z; turned by display_pose it must be +z, and the display differs from the world
    # only by a turn about z (the yaw a single frame cannot know)
    for eye in ((0.5, -0.3, 0.4), (0.0, 0.6, 0.2), (-0.3, -0.1, 0.7)):
        pose = look_at(eye, (0.0, 0.0, 0.05))
        R = pose[:3, :3]
        up_cam = R.T @ np.array([0.0, 0.0, 1.0])
        D = display_pose(None, up_cam)
        np.testing.assert_allclose(D[:3, :3] @ up_cam, [0.0, 0.0, 1.0], atol=1e-12)
        np.testing.assert_allclose(D[:3, :3] @ D[:3, :3].T, np.eye(3), atol=1e-12)
        assert np.isclose(np.linalg.det(D[:3, :3]), 1.0)
        yaw = D[:3, :3] @ R.T  # world -> display
        np.testing.assert_allclose(yaw[2], [0.0, 0.0, 1.0], atol=1e-12)
        # the camera looks along +y (horizontally)
        fwd = D[:3, :3] @ np.array([0.0, 0.0, 1.0])
        assert fwd[1] > 0 and abs(fwd[0]) < 1e-12
    # no up known: the image's up (-y) is up
    np.testing.assert_allclose(display_pose()[:3, :3] @ [0.0, -1.0, 0.0], [0, 0, 1],
                               atol=1e-12)
    # looking straight down still gives a rotation
    D = display_pose(None, [0.0, 0.0, -1.0])
    np.testing.assert_allclose(D[:3, :3] @ [0.0, 0.0, -1.0], [0, 0, 1], atol=1e-12)


def test_transform_points_and_rigid_composition(rng):
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = random_rotation(rng), rng.normal(size=3)
    inner = Rigid(random_rotation(rng), rng.normal(size=3), 0.8)
    pts = rng.normal(size=(30, 3))
    expected = (inner.scale * pts @ inner.rotation.T + inner.translation) @ pose[:3, :3].T \
        + pose[:3, 3]
    np.testing.assert_allclose(transform_points(pose, inner.apply(pts)), expected, atol=1e-12)
    np.testing.assert_allclose(Rigid.from_matrix(pose).after(inner).apply(pts), expected,
                               atol=1e-12)


def test_a_depth_frame_is_framed_from_its_cameras_side():
    center = np.array([0.1, 0.2, 0.05])
    camera = center + np.array([-0.4, 0.0, 0.3])  # the camera looks from -x
    d = view_direction(center, camera, np.array([1.0, 0.0, 0.0]), turn_deg=30.0,
                       elevation_deg=35.0)
    np.testing.assert_allclose(np.linalg.norm(d), 1.0)
    az = np.degrees(np.arctan2(d[1], d[0]))
    assert np.isclose(abs(az), 150.0)  # 180° turned by 30°
    assert np.isclose(np.degrees(np.arcsin(d[2])), 35.0)
    default = np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(view_direction(center, center + [0, 0, 1.0], default), default)


def test_sim_camera_looks_at_the_centre_from_the_angles():
    c = np.array([0.0, 0.1, 0.05])
    pose = sim_camera_pose(c, 180.0, 30.0, 0.6)
    eye = pose[:3, 3]
    np.testing.assert_allclose(np.linalg.norm(eye - c), 0.6)
    np.testing.assert_allclose(pose[:3, 2], (c - eye) / 0.6, atol=1e-12)  # optical axis
    assert eye[0] < c[0] and np.isclose(eye[2] - c[2], 0.3)


def test_near_keeps_points_within_the_radius():
    shape = np.zeros((1, 3))
    pts = np.array([[0.01, 0, 0], [0.0, 0.02, 0], [0, 0, -0.014]])
    np.testing.assert_allclose(near(pts, shape, 0.015), pts[[0, 2]])


def _glb(data: bytes) -> tuple[dict, bytes]:
    """The JSON and the binary chunk of a GLB (the container's layout, read by hand)."""
    n = struct.unpack("<I", data[12:16])[0]
    doc = json.loads(data[20:20 + n])
    m = struct.unpack("<I", data[20 + n:24 + n])[0]
    return doc, data[28 + n:28 + n + m]


def _accessor(doc: dict, blob: bytes, k: int) -> np.ndarray:
    acc = doc["accessors"][k]
    view = doc["bufferViews"][acc["bufferView"]]
    dtype = {5121: np.uint8, 5125: np.uint32, 5126: np.float32}[acc["componentType"]]
    width = {"SCALAR": 1, "VEC3": 3, "VEC4": 4}[acc["type"]]
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    flat = np.frombuffer(blob, dtype=dtype, count=acc["count"] * width, offset=start)
    return flat.reshape(acc["count"], width)


def test_colored_glb_carries_a_colour_per_vertex_and_normals():
    import trimesh

    box = trimesh.creation.box((0.1, 0.1, 0.1))
    colors = np.arange(len(box.vertices) * 3, dtype=np.uint8).reshape(-1, 3)
    doc, blob = _glb(colored_glb(box.vertices, box.faces, colors))
    (prim,) = doc["meshes"][0]["primitives"]
    attrs = prim["attributes"]
    assert {"POSITION", "NORMAL", "COLOR_0"} <= set(attrs)
    # a matte material: glTF's default (metallic 1) renders black without an environment map
    assert doc["materials"][prim["material"]]["pbrMetallicRoughness"]["metallicFactor"] == 0
    pos = _accessor(doc, blob, attrs["POSITION"])
    rgba = _accessor(doc, blob, attrs["COLOR_0"])
    assert len(pos) == len(box.vertices) and np.all(rgba[:, 3] == 255)
    for v, c in zip(box.vertices, colors, strict=True):  # the same colour at the same place
        k = int(np.argmin(np.linalg.norm(pos - v, axis=1)))
        np.testing.assert_array_equal(rgba[k, :3], c)
    normals = _accessor(doc, blob, attrs["NORMAL"])
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)
    doc, blob = _glb(colored_glb(box.vertices, box.faces, None))
    plain = _accessor(doc, blob, doc["meshes"][0]["primitives"][0]["attributes"]["COLOR_0"])
    assert np.all(plain[:, :3] == SURFACE_GREEN)


def test_read_rgb_decodes_and_refuses(tmp_path):
    import io

    import pytest
    from PIL import Image

    img = np.zeros((4, 6, 3), np.uint8)
    img[1, 2] = (10, 200, 30)
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    np.testing.assert_array_equal(read_rgb(buf.getvalue(), "c.png"), img)
    # the viewer's upload goes through the core reader REST and the CLI use (one set of limits)
    with pytest.raises(InvalidInputError, match="could not be decoded"):
        read_rgb(b"not a png", "c.png")

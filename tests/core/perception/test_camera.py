"""core.perception.camera: intrinsics in every accepted layout, depth/mask files, back-projection
against ray casting, camera poses."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
from shapespace.core.errors import InvalidInputError, UnsupportedFormatError
from shapespace.core.perception import camera, depth_sim
from shapespace.core.perception.camera import (
    back_project,
    intrinsics_from_matrix,
    look_at,
    make_intrinsics,
    parse_camera_pose,
    parse_intrinsics,
    read_depth,
    read_mask,
    read_rgb,
)

K = [[525.0, 0.0, 319.5], [0.0, 530.0, 239.5], [0.0, 0.0, 1.0]]


@pytest.mark.parametrize(
    "text",
    [
        "525 530 319.5 239.5",
        json.dumps({"fx": 525, "fy": 530, "cx": 319.5, "cy": 239.5}),
        json.dumps({"K": K}),
        json.dumps({"height": 480, "width": 640, "K": sum(K, [])}),  # ROS 1 CameraInfo
        json.dumps({"height": 480, "width": 640, "k": sum(K, [])}),  # ROS 2
        "image_width: 640\nimage_height: 480\ncamera_matrix:\n  rows: 3\n  cols: 3\n"
        "  data: [525, 0, 319.5, 0, 530, 239.5, 0, 0, 1]\n",  # camera_calibration_parsers
    ],
)
def test_intrinsics_layouts(text):
    intr = parse_intrinsics(text.encode())
    assert (intr.fx, intr.fy, intr.cx, intr.cy) == (525.0, 530.0, 319.5, 239.5)
    np.testing.assert_allclose(intr.matrix, K)


@pytest.mark.parametrize(
    "text",
    ["", "1 2 3", "{}", json.dumps({"fx": -1, "fy": 1, "cx": 0, "cy": 0}),
     json.dumps({"K": [[1, 0.5, 0], [0, 1, 0], [0, 0, 1]]}), json.dumps({"fx": "nan", "fy": 1,
     "cx": 0, "cy": 0}), "[: not yaml"],
)
def test_bad_intrinsics_are_clear(text):
    with pytest.raises(InvalidInputError):
        parse_intrinsics(text.encode())


def test_image_size_is_checked():
    intr = intrinsics_from_matrix(K, 640, 480)
    with pytest.raises(InvalidInputError, match="640x480"):
        back_project(np.ones((100, 200)), intr)


def _png(arr: np.ndarray, mode: str | None = None) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(arr, mode=mode).save(buf, format="PNG")
    return buf.getvalue()


def test_depth_png_npy_tiff_agree():
    rng = np.random.default_rng(0)
    mm = rng.integers(300, 2000, size=(48, 64)).astype(np.uint16)
    mm[0, 0] = 0  # invalid
    from_png = read_depth(_png(mm))
    assert np.isnan(from_png[0, 0])
    np.testing.assert_allclose(from_png[1:, 1:], mm[1:, 1:] / 1000.0)
    # a different depth scale (e.g. 0.1 mm units)
    np.testing.assert_allclose(read_depth(_png(mm), depth_scale=1e-4)[5, 5], mm[5, 5] * 1e-4)
    metres = (mm / 1000.0).astype(np.float32)
    buf = io.BytesIO()
    np.save(buf, metres)
    np.testing.assert_allclose(read_depth(buf.getvalue())[1:, 1:], metres[1:, 1:])
    from PIL import Image

    tif = io.BytesIO()
    Image.fromarray(metres, mode="F").save(tif, format="TIFF")
    np.testing.assert_allclose(read_depth(tif.getvalue())[1:, 1:], metres[1:, 1:])


def test_bad_depth_images_are_clear():
    with pytest.raises(InvalidInputError, match="8-bit"):
        read_depth(_png(np.full((4, 4), 100, np.uint8)))
    with pytest.raises(InvalidInputError, match="no valid pixel"):
        read_depth(_png(np.zeros((4, 4), np.uint16)))
    with pytest.raises(InvalidInputError, match="one channel"):
        read_depth(_png(np.zeros((4, 4, 3), np.uint8)))
    with pytest.raises(UnsupportedFormatError):
        read_depth(b"hello world")
    with pytest.raises(InvalidInputError):
        read_depth(b"\x89PNG\r\n\x1a\n" + b"\x00" * 20)  # truncated PNG
    buf = io.BytesIO()
    np.save(buf, np.full((4, 4), 500.0, np.float32))  # millimetres saved as float metres
    with pytest.raises(InvalidInputError, match="depth scale"):
        read_depth(buf.getvalue())
    buf = io.BytesIO()
    np.save(buf, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(InvalidInputError):
        read_depth(buf.getvalue())


def test_mask():
    m = np.zeros((8, 8), np.uint8)
    m[2:4, 3:6] = 255
    assert read_mask(_png(m)).sum() == 6
    with pytest.raises(InvalidInputError, match="no pixel"):
        read_mask(_png(np.zeros((8, 8), np.uint8)))


def test_a_label_image_mask_keeps_the_pixels_of_its_id():
    """16-bit, 8-bit palette and .npy label images: the id's pixels exactly; an id that is
    not there, or a non-positive one, is a clear error."""
    from PIL import Image

    labels = np.zeros((8, 10), np.uint16)
    labels[1:3, 2:5], labels[5:7, 6:9], labels[0, 0] = 3, 700, 3
    want = labels == 3
    np.testing.assert_array_equal(read_mask(_png(labels), label=3), want)
    np.testing.assert_array_equal(read_mask(_png(labels), label=700), labels == 700)
    pal = Image.fromarray((labels == 3).astype(np.uint8) * 2 + (labels == 700), mode="P")
    pal.putpalette([0, 0, 0, 255, 0, 0, 0, 255, 0] + [0] * 759)
    buf = io.BytesIO()
    pal.save(buf, format="PNG")
    np.testing.assert_array_equal(read_mask(buf.getvalue(), label=2), want)
    buf = io.BytesIO()
    np.save(buf, labels.astype(np.int32))
    np.testing.assert_array_equal(read_mask(buf.getvalue(), "l.npy", label=3), want)
    assert read_mask(_png(labels)).sum() == (labels != 0).sum()  # no label: any object
    with pytest.raises(InvalidInputError, match="ids 3, 700"):
        read_mask(_png(labels), label=5)
    with pytest.raises(InvalidInputError, match="positive"):
        read_mask(_png(labels), label=0)


def test_rgb_images_are_read_as_colour_and_bounded():
    from PIL import Image

    rgb = np.random.default_rng(0).integers(0, 256, (6, 9, 3), dtype=np.uint8)
    np.testing.assert_array_equal(read_rgb(_png(rgb)), rgb)
    buf = io.BytesIO()
    flat = np.full((16, 16, 3), (200, 40, 30), np.uint8)
    Image.fromarray(flat).save(buf, format="JPEG", quality=95)
    assert np.abs(read_rgb(buf.getvalue()).astype(int) - flat).max() < 8  # lossy
    grey = read_rgb(_png(rgb[..., 0]))
    assert grey.shape == (6, 9, 3) and (grey[..., 0] == rgb[..., 0]).all()
    buf = io.BytesIO()
    np.save(buf, rgb)
    np.testing.assert_array_equal(read_rgb(buf.getvalue()), rgb)
    buf = io.BytesIO()
    np.save(buf, rgb.astype(float))
    with pytest.raises(InvalidInputError, match="uint8"):
        read_rgb(buf.getvalue())
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="GIF")
    with pytest.raises(UnsupportedFormatError):
        read_rgb(buf.getvalue(), "x.gif")
    with pytest.raises((InvalidInputError, UnsupportedFormatError)):
        read_rgb(b"not an image")
    with pytest.raises(InvalidInputError, match="empty"):
        read_rgb(b"")
    big = io.BytesIO()  # a header claiming more pixels than any camera: refused undecoded
    Image.new("RGB", (5000, 4000)).save(big, format="PNG")
    with pytest.raises(InvalidInputError, match="out of range"):
        read_rgb(big.getvalue())


def test_back_projection_matches_ray_casting_to_the_quantisation():
    """Back-projected depth pixels land on the ray-cast surface points within the depth
    quantum (measured along z) — the reference is trimesh's own ray hits in the world."""
    import trimesh

    box = trimesh.creation.box((0.3, 0.2, 0.1))
    box.apply_translation([0, 0, 0.05])
    intr = make_intrinsics(300.0, 310.0, 79.5, 59.5, 160, 120)
    pose = look_at((0.5, 0.3, 0.6), (0, 0, 0.05))
    noise = depth_sim.SensorNoise(sigma0=0, sigma2=0, quantum=0.001, flying_fraction=0,
                                  missing_fraction=0, grazing_deg=90)
    frame = depth_sim.render_frame(box, pose, intr, noise, table=False)
    pts, pix = back_project(frame.depth, intr)
    assert len(pts) > 2000
    # reference: hit the box along each pixel's ray, independently of the depth image
    rays_cam = np.stack([(pix[:, 0] - intr.cx) / intr.fx, (pix[:, 1] - intr.cy) / intr.fy,
                         np.ones(len(pix))], axis=1)
    dirs = rays_cam @ pose[:3, :3].T
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    hits, idx, _ = box.ray.intersects_location(np.broadcast_to(pose[:3, 3], dirs.shape), dirs,
                                               multiple_hits=False)
    ref = np.full((len(pix), 3), np.nan)
    ref[idx] = camera.to_frame(hits, np.linalg.inv(pose))
    ok = np.isfinite(ref[:, 0])
    assert ok.mean() > 0.99
    err_z = np.abs(pts[ok, 2] - ref[ok, 2])
    assert err_z.max() <= 0.0005 + 1e-9
    # and off-axis too: the whole point moves by at most the quantum along its ray
    ray_len = np.linalg.norm(rays_cam[ok], axis=1)
    assert np.all(np.linalg.norm(pts[ok] - ref[ok], axis=1) <= 0.0005 * ray_len + 1e-9)
    # round trip through the projection
    np.testing.assert_allclose(camera.project(pts, intr), pix, atol=1e-9)


def test_camera_pose_forms_agree():
    T = look_at((1.0, 0.5, 0.8), (0, 0, 0))
    from shapespace.core.transforms import matrix_to_quaternion

    q = matrix_to_quaternion(T[:3, :3])
    as_quat = parse_camera_pose({"position": T[:3, 3].tolist(), "quaternion": list(q)})
    ros = parse_camera_pose({"position": dict(zip("xyz", T[:3, 3], strict=True)),
                             "orientation": dict(zip("wxyz", q, strict=True))})
    np.testing.assert_allclose(as_quat, T, atol=1e-12)
    np.testing.assert_allclose(ros, T, atol=1e-12)
    np.testing.assert_allclose(parse_camera_pose(T.ravel().tolist()), T)
    bad = T.copy()
    bad[:3, :3] *= 2
    with pytest.raises(InvalidInputError, match="orthonormal"):
        parse_camera_pose(bad)
    with pytest.raises(InvalidInputError):
        parse_camera_pose({"position": [0, 0, 0]})


def test_look_at_is_an_optical_frame():
    eye, target = np.array([0.6, 0.2, 0.4]), np.array([0.0, 0.0, 0.05])
    T = look_at(eye, target)
    intr = make_intrinsics(500, 500, 320, 240, 640, 480)
    to_cam = np.linalg.inv(T)
    c = camera.to_frame(target[None], to_cam)
    np.testing.assert_allclose(camera.project(c, intr), [[320, 240]], atol=1e-9)
    above = camera.to_frame((target + [0, 0, 0.1])[None], to_cam)
    assert camera.project(above, intr)[0, 1] < 240  # world up is image up (smaller v)
    np.testing.assert_allclose(np.linalg.det(T[:3, :3]), 1.0)
    np.testing.assert_allclose(camera.up_in_camera(T), T[:3, :3].T @ [0, 0, 1])


def test_label_pixels_picks_the_id_asked_for_under_the_seed_or_filling_the_box():
    """One rule for label images (read_mask's and segment's): an id asked for, else the
    only id, else the id under the seed pixel, else the one filling most of the box, else
    an error; a bool mask is itself."""
    from shapespace.core.perception.camera import label_pixels

    labels = np.zeros((8, 10), np.int32)
    labels[1:4, 1:4], labels[4:8, 5:10] = 2, 9
    np.testing.assert_array_equal(label_pixels(labels, 9), labels == 9)
    np.testing.assert_array_equal(label_pixels(labels, seed_pixel=(2, 2)), labels == 2)
    np.testing.assert_array_equal(label_pixels(labels, bbox=(3, 2, 10, 8)), labels == 9)
    np.testing.assert_array_equal(label_pixels(labels, any_id=True), labels != 0)
    np.testing.assert_array_equal(label_pixels(labels == 2), labels == 2)
    np.testing.assert_array_equal(label_pixels(np.where(labels == 9, 4, 0)), labels == 9)
    with pytest.raises(InvalidInputError, match="2 objects"):
        label_pixels(labels)
    with pytest.raises(InvalidInputError, match="mask_label 5 is not in the label image"):
        label_pixels(labels, 5)
    with pytest.raises(InvalidInputError, match="boolean"):
        label_pixels(labels == 2, 3)
    with pytest.raises(InvalidInputError, match="integer ids"):
        label_pixels(labels + 0.5, 2)

"""core.perception.segmentation: RANSAC plane against a known plane, object masks against the
renderer's true masks (IoU), seeds, boxes, masks and clear failures."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from shapespace.core.data.categories import CATEGORIES
from shapespace.core.errors import InvalidInputError
from shapespace.core.perception import depth_sim
from shapespace.core.perception.camera import look_at
from shapespace.core.perception.segmentation import fit_plane, segment

YCB_MUG = Path(__file__).resolve().parents[4] / "shared" / "data" / "ycb" / "mug_025.ply"
VIEWS = {"side": (0.6, 0.2, 0.35), "above": (0.05, 0.0, 0.7), "oblique": (0.4, -0.4, 0.5)}


def _mug():
    mug = CATEGORIES["mug"]
    return mug.make_mesh(mug.canonical_params())


def _iou(a: np.ndarray, b: np.ndarray, ignore: np.ndarray | None = None) -> float:
    """Intersection over union, leaving out the ``ignore`` pixels (flying pixels: a mixed
    depth is neither the object's nor the background's)."""
    if ignore is not None:
        a, b = a & ~ignore, b & ~ignore
    return float((a & b).sum() / (a | b).sum())


def test_plane_against_a_known_plane():
    rng = np.random.default_rng(0)
    n = np.array([0.1, -0.2, 1.0])
    n /= np.linalg.norm(n)
    base = rng.uniform(-1, 1, size=(4000, 3))
    on = base - np.outer(base @ n - 0.3, n) + rng.normal(0, 0.001, (4000, 1)) * n
    outliers = rng.uniform(-1, 1, size=(2000, 3))
    plane = fit_plane(np.vstack([on, outliers]), threshold=0.005, rng=rng)
    assert abs(abs(plane.normal @ n) - 1) < 1e-4
    assert abs(plane.height(on)).max() < 0.006
    assert plane.offset > 0  # oriented towards the origin (the camera)
    with pytest.raises(InvalidInputError):
        fit_plane(np.zeros((2, 3)))


def _frame(mesh, view: str, seed: int = 1):
    placed, _ = depth_sim.place_on_table(mesh)
    return depth_sim.render_frame(placed, look_at(VIEWS[view], (0, 0, 0.05)),
                                  rng=np.random.default_rng(seed))


@pytest.mark.parametrize("view", sorted(VIEWS))
def test_plane_removal_finds_the_object(view):
    """IoU ≥ 0.95 with the true mask (the object's valid pixels; flying pixels left out)."""
    frame = _frame(_mug(), view)
    seg = segment(frame.depth, frame.intrinsics)
    truth = frame.object_mask & np.isfinite(frame.depth)
    assert _iou(seg.mask, truth, frame.flying) >= 0.95
    assert seg.plane is not None and seg.plane.normal @ frame.camera_pose[:3, :3].T @ [0, 0, 1] \
        > 0.99  # the table's normal is the world's up
    assert len(seg.points) == seg.mask.sum()


@pytest.mark.skipif(not YCB_MUG.exists(), reason="needs ../shared/data/ycb")
@pytest.mark.parametrize("view", sorted(VIEWS))
def test_plane_removal_on_the_ycb_scan(view):
    import trimesh

    frame = _frame(trimesh.load(YCB_MUG, force="mesh"), view)
    seg = segment(frame.depth, frame.intrinsics)
    truth = frame.object_mask & np.isfinite(frame.depth)
    assert _iou(seg.mask, truth, frame.flying) >= 0.95


def test_seed_pixel_and_bbox_choose_among_objects():
    import trimesh

    mug = _mug()
    a, _ = depth_sim.place_on_table(mug, xy=(0.0, -0.12))
    b, _ = depth_sim.place_on_table(mug, xy=(0.0, 0.12))
    scene = trimesh.util.concatenate([a, b])
    pose = look_at((0.7, 0.0, 0.45), (0, 0, 0.05))
    frame = depth_sim.render_frame(scene, pose, rng=np.random.default_rng(2))
    truth = frame.object_mask & np.isfinite(frame.depth) & ~frame.flying
    # the two mugs fall on either side of the image's centre column
    left = truth & (np.arange(truth.shape[1]) < truth.shape[1] // 2)
    right = truth & ~left
    v, u = np.argwhere(left).mean(axis=0)
    by_seed = segment(frame.depth, frame.intrinsics, seed_pixel=(int(u), int(v)))
    assert _iou(by_seed.mask, left) > 0.9
    box = segment(frame.depth, frame.intrinsics, bbox=(truth.shape[1] // 2, 0, truth.shape[1],
                                                       truth.shape[0]))
    assert _iou(box.mask, right) > 0.9


def test_a_given_mask_keeps_the_connected_object():
    frame = _frame(_mug(), "side")
    truth = frame.object_mask & np.isfinite(frame.depth)
    bleed = truth.copy()
    bleed[:10, :10] = True  # a stray blob far from the object
    seg = segment(frame.depth, frame.intrinsics, mask=bleed)
    assert not seg.mask[:10, :10].any()
    assert _iou(seg.mask, truth & ~frame.flying) > 0.95
    # the table around the mask still gives the support plane: the world's up, in the camera
    up = frame.camera_pose[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    assert seg.plane is not None and float(seg.plane.normal @ up) > np.cos(np.radians(1.0))


def test_no_object_is_a_clear_error():
    intr = depth_sim.KINECT
    pose = look_at((0.0, 0.3, 0.8), (0, 0, 0))
    ideal, _, _ = depth_sim.render_depth([depth_sim.table_mesh()], intr, pose)
    with pytest.raises(InvalidInputError, match="no object"):
        segment(ideal, intr)
    with pytest.raises(InvalidInputError, match="bbox"):
        segment(ideal, intr, bbox=(0, 0, 10_000, 10))


def test_a_label_image_is_a_mask_with_ids():
    frame = _frame(_mug(), "side")
    truth = frame.object_mask & np.isfinite(frame.depth)
    labels = np.zeros(truth.shape, np.uint16)
    labels[truth] = 7
    labels[:40, :40] = 3  # another instance
    v, u = np.argwhere(truth).mean(axis=0)
    for kw in ({"mask_label": 7}, {"seed_pixel": (int(u), int(v))}):
        seg = segment(frame.depth, frame.intrinsics, mask=labels, **kw)
        assert _iou(seg.mask, truth & ~frame.flying) > 0.95
    with pytest.raises(InvalidInputError, match="label image"):
        segment(frame.depth, frame.intrinsics, mask=labels)
    with pytest.raises(InvalidInputError, match="mask_label 5"):
        segment(frame.depth, frame.intrinsics, mask=labels, mask_label=5)


def test_a_box_holds_the_object_that_stands_not_one_floating_above():
    """A box drawn around a mug that also holds a board floating 25 cm above the table (a
    shelf, an arm): the mug, though the board has more pixels."""
    import trimesh

    mug, _ = depth_sim.place_on_table(_mug())
    plate = trimesh.creation.box((0.02, 0.3, 0.15))
    plate.apply_translation([-0.1, 0.0, 0.33])
    pose = look_at((0.7, 0.0, 0.35), (0, 0, 0.15))
    frame = depth_sim.render_stereo_frame([mug, plate], pose, rng=np.random.default_rng(3))
    mine = (frame.labels == 0) & np.isfinite(frame.depth)
    both = (frame.labels >= 0) & np.isfinite(frame.depth)
    vv, uu = np.nonzero(both)
    assert (frame.labels == 1).sum() > mine.sum()
    seg = segment(frame.depth, frame.intrinsics,
                  bbox=(max(0, uu.min() - 5), max(0, vv.min() - 5), uu.max() + 6,
                        vv.max() + 6))
    assert _iou(seg.mask, mine) > 0.85


def test_an_object_running_through_the_box_edge_is_noted():
    frame = _frame(_mug(), "side")
    truth = frame.object_mask & np.isfinite(frame.depth)
    vv, uu = np.nonzero(truth)
    whole = segment(frame.depth, frame.intrinsics,
                    bbox=(uu.min() - 1, vv.min() - 1, uu.max() + 2, vv.max() + 2))
    assert whole.clipped == ()  # a tight box: the table follows outside it
    mid = (uu.min() + uu.max()) // 2
    cut = segment(frame.depth, frame.intrinsics,
                  bbox=(uu.min() - 5, vv.min() - 5, mid, vv.max() + 5))
    assert cut.clipped == ("right",)
    assert any("runs into the box's right edge" in n for n in cut.notes)


def _touching_scene(seed: int = 2):
    """A mug and a box touching it behind-left, a stereo frame, and a colour image made from
    the renderer's labels (red mug, blue box, grey table; shading and sensor noise)."""
    import trimesh

    mug, _ = depth_sim.place_on_table(_mug())
    r = float(np.max(np.hypot(*mug.vertices[:, :2].T)))
    a, d = np.radians(200.0), r + 0.048
    box, _ = depth_sim.place_on_table(trimesh.creation.box((0.08, 0.08, 0.12)),
                                      xy=(d * np.cos(a), d * np.sin(a)))
    frame = depth_sim.render_stereo_frame([mug, box], look_at((0.6, 0.05, 0.35), (0, 0, 0.05)),
                                          rng=np.random.default_rng(seed))
    rng = np.random.default_rng(0)
    colours = np.array([[200, 40, 30], [40, 60, 190], [150, 140, 130]], float)
    rgb = colours[np.where(frame.labels >= 0, frame.labels, 2)]
    rgb *= (0.75 + 0.25 * rng.random(frame.labels.shape))[..., None]
    rgb = np.clip(rgb + rng.normal(0, 6, rgb.shape), 0, 255).astype(np.uint8)
    truth = (frame.labels == 0) & np.isfinite(frame.depth)
    vv, uu = np.nonzero(truth)
    return frame, rgb, truth, (uu.min() - 4, vv.min() - 4, uu.max() + 5, vv.max() + 5)


def test_depth_steps_split_a_touching_neighbour_off_the_boxed_object():
    """Without colour: the box behind the mug is depth-separate from it but their footprints
    touch, so the footprint grouping joins them and the segment runs through the box's
    edges; the depth parts that run out of the box are dropped, the mug's are kept whole."""
    for seed in (2, 3):
        frame, _, truth, box = _touching_scene(seed)
        seg = segment(frame.depth, frame.intrinsics, bbox=box)
        assert (seg.mask & (frame.labels == 1)).sum() < 60, seed  # of ~300 before the split
        assert seg.clipped == ()
        assert _iou(seg.mask, truth, frame.flying) > 0.95
        assert any("split the cluster at its depth steps" in n for n in seg.notes)


def test_the_colour_image_splits_a_touching_neighbour_off_the_boxed_object():
    """Joined by their touching footprints, the box touching the mug runs through the box's
    edges; with the colour image (which then decides, before the depth parts) the mug alone
    is kept and nothing runs out of the box."""
    frame, rgb, truth, box = _touching_scene()
    split = segment(frame.depth, frame.intrinsics, bbox=box, rgb=rgb)
    assert (split.mask & (frame.labels == 1)).sum() < 20
    assert split.clipped == ()
    assert _iou(split.mask, truth, frame.flying) > 0.9
    assert any("split the cluster by colour" in n for n in split.notes)


def test_colour_never_splits_an_object_the_box_holds_whole():
    """A two-tone mug (top half another colour) in its own box, and one colour everywhere:
    the segment is the depth's, with or without the colour image."""
    frame = _frame(_mug(), "side")
    truth = frame.object_mask & np.isfinite(frame.depth)
    vv, uu = np.nonzero(truth)
    box = (uu.min() - 4, vv.min() - 4, uu.max() + 5, vv.max() + 5)
    rgb = np.full(frame.depth.shape + (3,), 140, np.uint8)
    rgb[truth] = (30, 160, 40)
    top = truth & (np.arange(truth.shape[0])[:, None] < (vv.min() + vv.max()) // 2)
    rgb[top] = (220, 30, 200)
    plain = segment(frame.depth, frame.intrinsics, bbox=box)
    coloured = segment(frame.depth, frame.intrinsics, bbox=box, rgb=rgb)
    np.testing.assert_array_equal(plain.mask, coloured.mask)
    with pytest.raises(InvalidInputError, match="rgb must be"):
        segment(frame.depth, frame.intrinsics, bbox=box, rgb=rgb[:, :-1])


def test_a_mask_whose_base_a_depth_step_cuts_off_still_stands_on_the_table():
    """A masked object whose largest depth-connected part floats 15 cm above the table (a
    drill's body seen over its battery) and whose other part stands on it: the mask's lowest
    pixels stand on the table, so its plane is the support (up and noise known)."""
    import trimesh

    body = trimesh.creation.box((0.04, 0.16, 0.05))
    body.apply_translation([0.0, 0.0, 0.20])
    base, _ = depth_sim.place_on_table(trimesh.creation.box((0.05, 0.05, 0.05)),
                                       xy=(-0.10, 0.0))
    pose = look_at((0.5, 0.0, 0.45), (0, 0, 0.1))
    frame = depth_sim.render_stereo_frame([body, base], pose, rng=np.random.default_rng(4))
    mask = (frame.labels >= 0) & np.isfinite(frame.depth)
    assert (frame.labels == 0).sum() > (frame.labels == 1).sum() > 200
    seg = segment(frame.depth, frame.intrinsics, mask=mask)
    assert seg.plane is not None
    up_world = frame.camera_pose[:3, :3] @ seg.plane.normal
    assert up_world[2] > np.cos(np.radians(3))

"""core.perception.depth_sim: the rendered frame's geometry and each sensor effect, measured."""

from __future__ import annotations

import numpy as np
import pytest
from shapespace.core.perception import depth_sim
from shapespace.core.perception.camera import look_at, read_depth


def _plane_frame(noise, seed=0):
    pose = look_at((0.0, 0.0, 1.0), (0.0, 0.0, 0.0), up=(0, 1, 0))  # straight down, 1 m
    ideal, label, cos = depth_sim.render_depth([depth_sim.table_mesh()], depth_sim.KINECT, pose)
    return ideal, depth_sim.apply_sensor_noise(ideal, cos, noise, np.random.default_rng(seed))


def test_ideal_depth_of_a_plane_is_exact():
    ideal, _ = _plane_frame(depth_sim.NO_NOISE)
    np.testing.assert_allclose(ideal, 1.0, atol=1e-9)  # depth along z, not along the ray


def test_noise_follows_the_kinect_model():
    noise = depth_sim.SensorNoise(quantum=0.0, flying_fraction=0.0, missing_fraction=0.0)
    ideal, (z, fly) = _plane_frame(noise)
    expected = noise.sigma0 + noise.sigma2 * (1.0 - 0.4) ** 2
    assert abs(np.nanstd(z - ideal) / expected - 1) < 0.05
    assert not fly.any()


def test_quantisation_and_dropouts():
    noise = depth_sim.SensorNoise(flying_fraction=0.0, missing_fraction=0.1)
    _, (z, _) = _plane_frame(noise)
    ok = np.isfinite(z)
    np.testing.assert_allclose(z[ok] * 1000, np.round(z[ok] * 1000), atol=1e-6)
    assert abs((~ok).mean() - 0.1) < 0.01


def test_flying_pixels_lie_between_foreground_and_background():
    import trimesh

    box = trimesh.creation.box((0.2, 0.2, 0.2))
    box.apply_translation([0, 0, 0.1])
    pose = look_at((0.0, 0.0, 1.0), (0.0, 0.0, 0.0), up=(0, 1, 0))
    noise = depth_sim.SensorNoise(sigma0=0, sigma2=0, quantum=0, flying_fraction=1.0,
                                  missing_fraction=0)
    frame = depth_sim.render_frame(box, pose, noise=noise)
    assert frame.flying.sum() > 100
    z = frame.depth[frame.flying]
    assert np.all((z > 0.8 - 1e-9) & (z < 1.0 + 1e-9))  # between the box top and the table


def test_png_round_trip():
    _, (z, _) = _plane_frame(depth_sim.SensorNoise())
    back = read_depth(depth_sim.depth_png(z))
    np.testing.assert_allclose(back, z, atol=1e-9, equal_nan=True)


# ----------------------------------------------------------------------------- stereo


def _stereo_plane(noise, depth=0.8, seed=0):
    pose = look_at((0.0, 0.0, depth), (0.0, 0.0, 0.0), up=(0, 1, 0))  # straight down
    intr = depth_sim.STEREO_D415
    ideal, label, cos = depth_sim.render_depth([depth_sim.table_mesh()], intr, pose)
    z, _ = depth_sim.apply_stereo_noise(ideal, label, cos, intr, noise,
                                        np.random.default_rng(seed))
    return ideal, z


def test_stereo_noise_grows_with_the_square_of_depth():
    """σ_z = z² σ_d / (f b), measured on a flat table at two depths (closed form)."""
    noise = depth_sim.StereoNoise(quantum=0.0, flying_fraction=0.0, missing_fraction=0.0)
    for depth in (0.5, 1.0):
        ideal, z = _stereo_plane(noise, depth)
        expected = depth ** 2 * noise.sigma_d / (depth_sim.STEREO_D415.fx * noise.baseline)
        assert abs(np.nanstd(z - ideal) / expected - 1) < 0.06
        assert float(depth_sim.stereo_sigma(depth, depth_sim.STEREO_D415.fx, noise)) == \
            pytest.approx(expected)


def test_stereo_noise_is_spatially_correlated():
    noise = depth_sim.StereoNoise(quantum=0.0, flying_fraction=0.0, missing_fraction=0.0)
    ideal, z = _stereo_plane(noise)
    e = (z - ideal)[100:400, 200:600]
    e = e - np.nanmean(e)
    lag1 = np.nanmean(e[:, 1:] * e[:, :-1]) / np.nanmean(e * e)
    assert 0.3 < lag1 < 0.9  # neighbours alike, far pixels not (white noise: ~0)
    assert abs(np.nanmean(e[:, 20:] * e[:, :-20]) / np.nanmean(e * e)) < 0.1


def test_stereo_left_band_and_occlusion_shadow_left_of_an_object():
    """The right imager is at +x: no depth in the image's left band of width f b / z, nor on
    the background just left of a box (its shadow), but right of it there is."""
    import trimesh

    box = trimesh.creation.box((0.1, 0.1, 0.2))
    box.apply_translation([0, 0, 0.1])
    pose = look_at((0.0, 0.0, 0.8), (0.0, 0.0, 0.0), up=(0, 1, 0))
    frame = depth_sim.render_stereo_frame([box], pose, noise=depth_sim.StereoNoise(
        sigma_d=0.0, window_px=0, flying_fraction=0.0, missing_fraction=0.0, table_wave=0.0,
        quantum=0.0))
    intr = frame.intrinsics
    band = intr.fx * 0.055 / 0.8  # px: the table at 0.8 m
    assert np.isnan(frame.depth[:, : int(band) - 1]).all()
    assert np.isfinite(frame.depth[:, int(band) + 2: int(band) + 40]).mean() > 0.99
    row = frame.depth[int(intr.cy)]
    cols = np.nonzero(frame.object_mask[int(intr.cy)])[0]
    left, right = cols.min(), cols.max()
    # the shadow's width: the disparity difference of box top (0.6 m) and table (0.8 m)
    shadow = intr.fx * 0.055 * (1 / 0.6 - 1 / 0.8)
    assert np.isnan(row[left - int(shadow) + 2: left]).all()
    assert np.isfinite(row[right + 1: right + 20]).all()


def test_stereo_holes_fattening_and_labels():
    import trimesh

    box = trimesh.creation.box((0.1, 0.1, 0.1))
    box.apply_translation([0, 0, 0.05])
    other = trimesh.creation.box((0.05, 0.05, 0.05))
    other.apply_translation([0.15, 0, 0.025])
    pose = look_at((0.0, -0.3, 0.5), (0.0, 0.0, 0.05))
    frame = depth_sim.render_stereo_frame([box, other], pose,
                                          surfaces=(depth_sim.Surface(dark=0.2),))
    seen = frame.object_mask & np.isfinite(frame.depth)
    assert 0.7 < seen.sum() / frame.object_mask.sum() < 0.85  # a fifth lost in dark blobs
    assert set(np.unique(frame.labels)) == {-1, 0, 1}
    assert frame.flying.any()  # fattened or flying edge pixels
    wavy = depth_sim.wavy_table_mesh(amplitude=0.002, rng=np.random.default_rng(1))
    z = np.asarray(wavy.vertices)[:, 2]
    assert 0.0015 < z.std() < 0.0025

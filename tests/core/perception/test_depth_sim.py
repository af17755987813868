"""core.perception.depth_sim: the rendered frame's geometry and each sensor effect, measured."""

from __future__ import annotations

import numpy as np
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

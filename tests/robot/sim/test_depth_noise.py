"""The D415-like depth noise model on synthetic depth images."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from robot.sim.depth_noise import DepthNoiseConfig, apply_depth_noise

K = np.array([[616.0, 0.0, 319.5], [0.0, 616.0, 239.5], [0.0, 0.0, 1.0]])
H, W = 480, 640
FB = 616.0 * 0.055  # focal (px) times baseline (m)


def wall(z_m: float) -> np.ndarray:
    return np.full((H, W), z_m, dtype=np.float32)


def tilted_plane(angle_deg: float, z_center_m: float = 0.6) -> np.ndarray:
    """Depth of a plane whose normal makes ``angle_deg`` with the optical axis (tilted about y)."""
    a = np.radians(angle_deg)
    x = (np.arange(W) - K[0, 2]) / K[0, 0]
    denom = np.sin(a) * x + np.cos(a)
    z = np.where(denom > 1e-3, z_center_m * np.cos(a) / np.maximum(denom, 1e-3), 0.0)
    z[z > 2.5] = 0.0
    return np.repeat(z[None, :], H, axis=0).astype(np.float32)


def test_disabled_is_identity() -> None:
    depth = wall(0.7)
    out = apply_depth_noise(depth, K, np.random.default_rng(0), DepthNoiseConfig(enabled=False))
    assert out is depth


def test_noise_std_grows_with_square_of_depth() -> None:
    cfg = DepthNoiseConfig(subpixel_px=0.0, sigma_disparity_px=0.08)
    rng = np.random.default_rng(1)
    core = (slice(40, -40), slice(40, -40))
    stds = {}
    for z in (0.5, 1.0):
        out = apply_depth_noise(wall(z), K, rng, cfg)[core]
        assert np.mean(out > 0) > 0.999  # a flat fronto-parallel wall keeps its pixels
        stds[z] = float(np.std(out[out > 0]))
        assert stds[z] == pytest.approx(z**2 * cfg.sigma_disparity_px / FB, rel=0.05)
    assert stds[1.0] / stds[0.5] == pytest.approx(4.0, rel=0.1)


def test_disparity_is_quantised() -> None:
    cfg = DepthNoiseConfig(sigma_disparity_px=0.0, edge_width_px=-1)
    ramp = np.repeat(np.linspace(0.9, 1.1, W, dtype=np.float32)[None], 8, axis=0)
    out = apply_depth_noise(ramp, K, np.random.default_rng(0), cfg)
    valid = out > 0
    disparity_steps = FB / out[valid] / cfg.subpixel_px
    np.testing.assert_allclose(disparity_steps, np.round(disparity_steps), atol=1e-3)
    levels = np.unique(out[valid])
    assert 5 < len(levels) < 100  # a smooth ramp comes back as a staircase
    spacing = np.median(np.diff(levels))
    assert spacing == pytest.approx(1.0**2 * cfg.subpixel_px / FB, rel=0.15)  # ~3.7 mm at 1 m


def test_depth_edges_drop_out() -> None:
    depth = wall(0.8)
    depth[:, W // 2 :] = 0.5  # a step of 30 cm between columns 319 and 320
    out = apply_depth_noise(depth, K, np.random.default_rng(2), DepthNoiseConfig())
    rows = slice(20, -20)
    kept = (out[rows] > 0).mean(axis=0)
    assert kept[W // 2 - 1] < 0.1 and kept[W // 2] < 0.1  # the two edge columns are gone
    assert 0.1 < kept[W // 2 + 2] < 0.9  # the band fades out randomly
    assert kept[W // 2 + 10] > 0.999 and kept[W // 2 - 10] > 0.999


def test_grazing_plane_loses_most_pixels() -> None:
    crop = (slice(190, 290), slice(270, 370))
    rng = np.random.default_rng(3)
    steep = apply_depth_noise(tilted_plane(84.0), K, rng, DepthNoiseConfig())[crop]
    assert np.mean(steep > 0) < 0.2
    frontal = apply_depth_noise(tilted_plane(20.0), K, rng, DepthNoiseConfig())[crop]
    assert np.mean(frontal > 0) > 0.99


def test_range_limits_and_invalid_input() -> None:
    depth = wall(1.0)
    depth[:100] = 0.1  # too close
    depth[100:200] = 3.5  # too far
    depth[200:220] = 0.0  # already invalid
    out = apply_depth_noise(depth, K, np.random.default_rng(4), DepthNoiseConfig())
    assert np.all(out[:100] == 0) and np.all(out[100:220] == 0)
    assert np.mean(out[240:] > 0) > 0.98
    assert out.dtype == np.float32


def test_deterministic_for_a_seed() -> None:
    depth = tilted_plane(60.0)
    depth[200:260, 300:360] -= 0.1
    cfg = replace(DepthNoiseConfig(), baseline_m=0.05)
    a = apply_depth_noise(depth, K, np.random.default_rng(7), cfg)
    b = apply_depth_noise(depth, K, np.random.default_rng(7), cfg)
    c = apply_depth_noise(depth, K, np.random.default_rng(8), cfg)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)

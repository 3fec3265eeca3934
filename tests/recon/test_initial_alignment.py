"""The initial alignment's tight step (recon.initial_alignment._tight_refine): two partial views of a mug-like
shape, the display's one started 2.5 mm / 1 degree off, are brought together within the noise."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from recon.initial_alignment import _tight_refine
from recon.tracking import TrackerConfig
from robot.transforms import pose_error, transform_points


def _mug(rng: np.random.Generator, n: int = 40000) -> np.ndarray:
    """Points on a 40 mm-radius, 90 mm-high open cylinder with a handle-like ring (metres, O at the base)."""
    t = rng.uniform(0, 2 * np.pi, n)
    z = rng.uniform(0, 0.09, n)
    wall = np.stack([0.04 * np.cos(t), 0.04 * np.sin(t), z], 1)
    a, b = rng.uniform(0, 2 * np.pi, (2, n // 4))
    ring = np.stack(
        [
            0.055 + (0.015 + 0.005 * np.cos(b)) * np.cos(a),
            0.005 * np.sin(b),
            0.045 + (0.015 + 0.005 * np.cos(b)) * np.sin(a),
        ],
        1,
    )
    return np.concatenate([wall, ring[ring[:, 0] > 0.04]])


def _seen_from(P: np.ndarray, direction: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The points on the side facing ``direction`` (horizontal), with 0.3 mm noise."""
    d = np.asarray(direction, dtype=float) / np.linalg.norm(direction)
    keep = P[:, :2] @ d[:2] > -0.01
    return P[keep] + rng.normal(0, 3e-4, (int(keep.sum()), 3))


def test_tight_step_corrects_a_millimetre_error_the_coarse_score_cannot_see() -> None:
    rng = np.random.default_rng(0)
    P = _mug(rng)
    src = _seen_from(P, np.array([1.0, 0.3, 0.0]), rng)  # the display's partial model (in O)
    tgt = _seen_from(P, np.array([0.6, -1.0, 0.0]), rng)  # the stage observation (in O)
    colors = np.full((len(src), 3), 128, np.uint8), np.full((len(tgt), 3), 128, np.uint8)
    T0 = np.eye(4)
    T0[:3, :3] = Rotation.from_euler("y", 1.0, degrees=True).as_matrix()
    T0[:3, 3] = [0.0025, 0.0, 0.0]
    T, info = _tight_refine(src, colors[0], tgt, colors[1], T0, TrackerConfig())
    dt, da = pose_error(T, np.eye(4))
    assert info["applied"] and info["near_after"] > info["near_before"] + 0.1
    assert dt < 4e-4 and np.degrees(da) < 0.2, (dt, np.degrees(da))
    # from the truth it stays there
    T1, _ = _tight_refine(src, colors[0], tgt, colors[1], np.eye(4), TrackerConfig())
    assert pose_error(T1, np.eye(4))[0] < 3e-4
    assert np.allclose(transform_points(T1, src[:3]), src[:3], atol=5e-4)

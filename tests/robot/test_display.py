"""Place-flipped pose (Algorithm 3) and the display wrist sweep."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from robot.display import place_flipped_pose, wrist_sweep
from robot.gripper import WSG50
from robot.transforms import make_pose, rot_x, rot_y, rot_z

angles = st.floats(-np.pi, np.pi)


@settings(max_examples=40, deadline=None)
@given(angles, angles, angles, st.lists(st.floats(-1, 1), min_size=3, max_size=3))
def test_alg3_is_half_turn_about_world_z_through_center(a: float, b: float, c: float, p: list[float]) -> None:
    X = make_pose(rot_z(a) @ rot_y(b) @ rot_x(c), p)
    Xp = place_flipped_pose(X)
    center = X @ np.append(WSG50.grasp_center_G(), 1.0)
    np.testing.assert_allclose(Xp @ np.append(WSG50.grasp_center_G(), 1.0), center, atol=1e-12)  # fixed
    R = Xp[:3, :3] @ X[:3, :3].T  # the applied world rotation
    np.testing.assert_allclose(R, rot_z(np.pi), atol=1e-12)
    angle = np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))
    assert angle == pytest.approx(np.pi)
    np.testing.assert_allclose(place_flipped_pose(Xp), X, atol=1e-12)  # two half turns: identity


def test_alg3_vertical_grasp_keeps_position() -> None:
    X = make_pose(rot_y(np.pi / 2), [0.5, 0.2, 0.3])  # G_x straight down: centre below the origin
    Xp = place_flipped_pose(X)
    np.testing.assert_allclose(Xp[:3, 3], X[:3, 3], atol=1e-12)
    np.testing.assert_allclose(Xp[:3, 0], X[:3, 0], atol=1e-12)
    np.testing.assert_allclose(Xp[:3, 1], -X[:3, 1], atol=1e-12)


@pytest.mark.parametrize("profile", ["trapezoid", "cosine"])
def test_wrist_sweep_schedule(profile: str) -> None:
    speed, dt = 0.8, 0.01
    t, q = wrist_sweep(speed, dt, profile=profile)
    assert t[0] == 0.0 and q[0] == 0.0 and q[-1] == pytest.approx(0.0, abs=1e-12)
    assert np.all(np.diff(t) > 0) and np.diff(t).max() <= dt + 1e-12
    assert q.max() == pytest.approx(np.deg2rad(165), abs=1e-3)
    assert q.min() == pytest.approx(np.deg2rad(-165), abs=1e-3)
    v = np.diff(q) / np.diff(t)
    assert np.abs(v).max() <= speed * 1.001
    assert np.abs(np.diff(v)).max() / dt < 20 * speed  # bounded acceleration: no steps
    i_hi, i_lo = int(np.argmax(q)), int(np.argmin(q))
    assert i_hi < i_lo
    total_rad = np.deg2rad(165 * 4)
    assert t[-1] >= total_rad / speed  # cannot beat cruising all the way


def test_wrist_sweep_custom_angles_and_triangle_profile() -> None:
    t, q = wrist_sweep(10.0, 0.001, angles_rad=(0.0, 0.1), accel_rad_s2=1.0)  # never reaches 10 rad/s
    assert q[-1] == pytest.approx(0.1)
    assert t[-1] == pytest.approx(2 * np.sqrt(0.1 / 1.0))
    with pytest.raises(ValueError):
        wrist_sweep(-1.0, 0.01)

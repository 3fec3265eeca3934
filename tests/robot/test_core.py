"""Transforms, registry and trajectory basics."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from robot.cell import JointTrajectory
from robot.errors import UnknownNameError
from robot.registry import Registry
from robot.transforms import (
    invert,
    look_at,
    make_pose,
    matrix_to_quat_wxyz,
    pose_error,
    quat_wxyz_to_matrix,
    rot_x,
    rot_z,
    transform_points,
)

angles = st.floats(-np.pi, np.pi)


@settings(max_examples=50, deadline=None)
@given(angles, angles, st.lists(st.floats(-2, 2), min_size=3, max_size=3))
def test_invert_is_inverse(a: float, b: float, p: list[float]) -> None:
    X = make_pose(rot_z(a) @ rot_x(b), p)
    np.testing.assert_allclose(X @ invert(X), np.eye(4), atol=1e-12)


@settings(max_examples=50, deadline=None)
@given(angles, angles)
def test_quaternion_round_trip(a: float, b: float) -> None:
    R = rot_z(a) @ rot_x(b)
    q = matrix_to_quat_wxyz(R)
    assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
    np.testing.assert_allclose(quat_wxyz_to_matrix(q), R, atol=1e-12)


def test_look_at_is_opencv() -> None:
    X_WC = look_at([1.0, 0.0, 0.5], [0.0, 0.0, 0.5])
    np.testing.assert_allclose(X_WC[:3, 2], [-1, 0, 0], atol=1e-12)  # z forward
    np.testing.assert_allclose(X_WC[:3, 1], [0, 0, -1], atol=1e-12)  # y down
    p_C = transform_points(invert(X_WC), [[0.0, 0.0, 0.5]])
    np.testing.assert_allclose(p_C, [[0, 0, 1]], atol=1e-12)


def test_pose_error() -> None:
    dt, da = pose_error(np.eye(4), make_pose(rot_z(0.3), [0.0, 0.0, 0.01]))
    assert dt == pytest.approx(0.01) and da == pytest.approx(0.3)


def test_registry_lists_missing_backend_and_names_extra() -> None:
    reg: Registry[int] = Registry("widget")

    @reg.register("ok")
    def _ok() -> int:
        return 1

    @reg.register("gpu", requires=("definitely_not_a_module_xyz",), extra="neural")
    def _gpu() -> int:
        return 2

    assert reg.names() == ["gpu", "ok"]
    assert reg.create("ok") == 1
    assert not reg.entry("gpu").available
    with pytest.raises(ImportError, match=r"scancell\[neural\]"):
        reg.create("gpu")
    with pytest.raises(UnknownNameError, match="known: gpu, ok"):
        reg.create("nope")


def test_trajectory_sampling_and_validation() -> None:
    traj = JointTrajectory([0.0, 1.0, 2.0], np.array([[0.0] * 7, [1.0] * 7, [1.0] * 7]))
    np.testing.assert_allclose(traj.sample(0.5), [0.5] * 7)
    np.testing.assert_allclose(traj.sample(5.0), [1.0] * 7)
    assert traj.duration_s == 2.0
    with pytest.raises(ValueError, match="strictly increasing"):
        JointTrajectory([0.0, 0.0], np.zeros((2, 7)))
    with pytest.raises(ValueError, match="2 times but 3 positions"):
        JointTrajectory([0.0, 1.0], np.zeros((3, 7)))

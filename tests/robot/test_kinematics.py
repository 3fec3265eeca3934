"""FK, Jacobian and IK of robot.kinematics on a small self-built scene (tests/robot/planning_scene.py)."""

from __future__ import annotations

import time

import mujoco
import numpy as np
import pytest

from robot.collision import CollisionChecker
from robot.errors import UnreachableError
from robot.kinematics import IKConfig, Kinematics
from robot.sim.arm import ARM_JOINTS
from robot.transforms import make_pose, pose_error, rot_x
from tests.robot.planning_scene import GRIPPER_SITE, build_model, gripper_down_pose

HOME = np.array([0.0, 0.3, 0.0, -1.5, 0.0, 1.3, 0.0])
POS_TOL = 1e-3
ANG_TOL = np.deg2rad(0.5)


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return build_model()


@pytest.fixture(scope="module")
def kin(model: mujoco.MjModel) -> Kinematics:
    return Kinematics(model, ARM_JOINTS, GRIPPER_SITE)


def test_fk_matches_mujoco_and_leaves_caller_data_alone(model: mujoco.MjModel, kin: Kinematics) -> None:
    data = mujoco.MjData(model)
    q = np.array([0.3, -0.5, 0.2, -1.2, 0.4, 0.9, -0.7])
    data.qpos[:7] = q
    mujoco.mj_kinematics(model, data)
    before = data.qpos.copy(), data.site("gripper").xpos.copy()
    X = kin.fk(q)
    np.testing.assert_allclose(X[:3, 3], data.site("gripper").xpos, atol=1e-12)
    np.testing.assert_allclose(X[:3, :3], data.site("gripper").xmat.reshape(3, 3), atol=1e-12)
    kin.ik(kin.fk(HOME), q)
    np.testing.assert_array_equal(data.qpos, before[0])
    np.testing.assert_array_equal(data.site("gripper").xpos, before[1])


def test_site_frame_is_0075_m_along_flange_z(kin: Kinematics) -> None:
    X = kin.fk(np.zeros(7))  # arm straight up: flange +z is world +z
    np.testing.assert_allclose(X[:3, 0], [0, 0, 1], atol=1e-9)
    flange = Kinematics(kin.model, ARM_JOINTS, "lbr_iiwa_link_7", frame_type="body").fk(np.zeros(7))
    np.testing.assert_allclose(X[:3, 3] - flange[:3, 3], [0, 0, 0.075], atol=1e-9)


def test_jacobian_matches_finite_differences(kin: Kinematics) -> None:
    q = np.array([0.2, 0.4, -0.3, -1.0, 0.5, 0.8, 0.1])
    J = kin.jacobian(q)
    eps = 1e-6
    X0 = kin.fk(q)
    for j in range(7):
        dq = np.zeros(7)
        dq[j] = eps
        X1 = kin.fk(q + dq)
        np.testing.assert_allclose((X1[:3, 3] - X0[:3, 3]) / eps, J[:3, j], atol=1e-5)
        dR = X1[:3, :3] @ X0[:3, :3].T
        w = np.array([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]]) / (2 * eps)
        np.testing.assert_allclose(w, J[3:, j], atol=1e-5)


def test_ik_round_trip_on_random_reachable_poses(kin: Kinematics) -> None:
    rng = np.random.default_rng(7)
    times = []
    for i in range(40):
        q_true = rng.uniform(kin.lower, kin.upper)
        X = kin.fk(q_true)
        seed = HOME if i % 2 else np.clip(q_true + rng.normal(0, 0.3, 7), kin.lower, kin.upper)
        t0 = time.perf_counter()
        q = kin.ik(X, seed)
        times.append(time.perf_counter() - t0)
        dp, da = pose_error(kin.fk(q), X)
        assert dp < POS_TOL and da < ANG_TOL, (i, dp, np.rad2deg(da))
        assert kin.is_within_limits(q)
    print(f"\nIK solve time: median {np.median(times) * 1e3:.2f} ms, max {np.max(times) * 1e3:.1f} ms")
    assert np.median(times) < 0.05  # ~1 ms here; generous for shared CPUs


def test_ik_keeps_other_dofs_at_reference(model: mujoco.MjModel) -> None:
    ref = model.qpos0.copy()
    ref[7:10] = (0.3, -0.4, 0.2)  # the free cube somewhere else
    kin = Kinematics(model, ARM_JOINTS, GRIPPER_SITE, reference_qpos=ref)
    q = kin.ik(gripper_down_pose(0.55, 0.1, 0.25), HOME)
    full = kin.full_qpos(q)
    np.testing.assert_array_equal(full[7:], ref[7:])
    np.testing.assert_array_equal(full[:7], q)


def test_unreachable_pose_raises_with_residual(kin: Kinematics) -> None:
    X = make_pose(p=(2.0, 0.0, 0.5))
    with pytest.raises(UnreachableError, match=r"residual \d+\.\d mm"):
        kin.ik(X, HOME)


def test_ik_with_collision_free_rejects_solution_inside_an_obstacle(
    model: mujoco.MjModel, kin: Kinematics
) -> None:
    checker = CollisionChecker(model, ARM_JOINTS, ["lbr_iiwa_link_0"])
    X_in_wall = gripper_down_pose(0.62, 0.0, 0.25)  # fingers straddle the wall at y = 0
    q = kin.ik(X_in_wall, HOME)  # reachable when collisions are ignored
    assert not checker.is_free(q)
    assert "wall" in checker.describe(q)
    fast = Kinematics(model, ARM_JOINTS, GRIPPER_SITE, config=IKConfig(num_restarts=8))
    with pytest.raises(UnreachableError, match="rejected by the collision check"):
        fast.ik(X_in_wall, HOME, collision_free=checker.is_free)


def test_ik_restarts_find_a_solution_the_predicate_accepts(kin: Kinematics) -> None:
    X = gripper_down_pose(0.5, -0.2, 0.3)
    q_plain = kin.ik(X, HOME)

    def elbow_other_side(q: np.ndarray) -> bool:  # stands in for a collision check
        return bool(np.sign(q[2]) != np.sign(q_plain[2]) and abs(q[2]) > 0.3)

    q = kin.ik(X, HOME, collision_free=elbow_other_side)
    assert elbow_other_side(q)
    dp, da = pose_error(kin.fk(q), X)
    assert dp < POS_TOL and da < ANG_TOL


def test_orientation_free_axis(kin: Kinematics) -> None:
    X = gripper_down_pose(0.5, 0.2, 0.3) @ make_pose(R=rot_x(1.0))  # spin about the approach axis
    q = kin.ik(X, HOME, orientation_free_axis="x")
    Xq = kin.fk(q)
    assert np.linalg.norm(Xq[:3, 3] - X[:3, 3]) < POS_TOL
    assert np.arccos(np.clip(Xq[:3, 0] @ X[:3, 0], -1, 1)) < ANG_TOL


def test_ik_many_chain_is_continuous(kin: Kinematics) -> None:
    targets = [gripper_down_pose(0.5, y, 0.3) for y in np.linspace(-0.2, 0.2, 9)]
    Q = kin.ik_many(targets, HOME)
    assert Q.shape == (9, 7)
    assert np.max(np.abs(np.diff(Q, axis=0))) < 0.3
    for q, X in zip(Q, targets, strict=True):
        assert pose_error(kin.fk(q), X)[0] < POS_TOL
    with pytest.raises(UnreachableError, match="pose 1 of 2"):
        kin.ik_many([targets[0], make_pose(p=(2.0, 0, 0.5))], HOME)

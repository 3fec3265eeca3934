"""Collision checking, planning, Cartesian lines and time parametrisation (robot.motion)."""

from __future__ import annotations

import itertools
import time

import mujoco
import numpy as np
import pytest

from robot.cell import JointTrajectory
from robot.errors import NoPathError, PlanningError
from robot.kinematics import Kinematics
from robot.motion import (
    CollisionChecker,
    HeldObject,
    MotionPlanner,
    MotionPlannerConfig,
    plan_cartesian,
    time_parametrize,
)
from robot.sim.arm import ARM_ACCELERATION_LIMITS, ARM_JOINTS, ARM_VELOCITY_LIMITS
from robot.transforms import make_pose, pose_error
from tests.robot.planning_scene import CUBE_BODY, CUBE_POS, GRIPPER_SITE, build_model, gripper_down_pose

HOME = np.array([0.0, 0.3, 0.0, -1.5, 0.0, 1.3, 0.0])
VMAX = np.array(ARM_VELOCITY_LIMITS)
AMAX = np.array(ARM_ACCELERATION_LIMITS)


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return build_model()


@pytest.fixture(scope="module")
def kin(model: mujoco.MjModel) -> Kinematics:
    return Kinematics(model, ARM_JOINTS, GRIPPER_SITE)


@pytest.fixture(scope="module")
def checker(model: mujoco.MjModel) -> CollisionChecker:
    return CollisionChecker(model, ARM_JOINTS, ["lbr_iiwa_link_0"])


@pytest.fixture(scope="module")
def planner(kin: Kinematics, checker: CollisionChecker) -> MotionPlanner:
    return MotionPlanner(kin, checker, VMAX, AMAX)


@pytest.fixture(scope="module")
def wall_pair(kin: Kinematics, checker: CollisionChecker) -> tuple[np.ndarray, np.ndarray]:
    """Gripper low on either side of the wall (y = +-0.2 m): the straight joint line hits it."""
    qa = kin.ik(gripper_down_pose(0.6, 0.2, 0.12), HOME, collision_free=checker.is_free)
    qb = kin.ik(gripper_down_pose(0.6, -0.2, 0.12), HOME, collision_free=checker.is_free)
    return qa, qb


def _dense(path: np.ndarray, planner: MotionPlanner, step_m: float = 0.003) -> np.ndarray:
    out = [path[:1]]
    for a, b in itertools.pairwise(path):
        n = max(1, int(np.ceil(planner.lever_arms_m @ np.abs(b - a) / step_m)))
        out.append(a + np.linspace(0, 1, n + 1)[1:, None] * (b - a))
    return np.vstack(out)


def _grasp(kin: Kinematics, checker: CollisionChecker) -> tuple[np.ndarray, HeldObject]:
    """Gripper around the cube from above, and the cube as a held object."""
    X_WG = gripper_down_pose(CUBE_POS[0], CUBE_POS[1], CUBE_POS[2] + 0.055)
    q = kin.ik(X_WG, HOME, collision_free=checker.is_free)
    X_GO = np.linalg.inv(kin.fk(q)) @ make_pose(p=CUBE_POS)
    return q, HeldObject(CUBE_BODY, X_GO, GRIPPER_SITE)


# --------------------------------------------------------------------------- collision checking
def test_checker_free_collision_and_self_collision(model: mujoco.MjModel, checker: CollisionChecker) -> None:
    data = mujoco.MjData(model)
    before = data.qpos.copy()
    assert checker.is_free(HOME)
    assert checker.first_collision(HOME) is None
    q_self = np.zeros(7)
    q_self[5] = 2.09  # wrist folded onto link 5
    hit = checker.first_collision(q_self)
    assert hit is not None and {hit[0].split("/")[0], hit[1].split("/")[0]} == {
        "lbr_iiwa_link_5",
        "lbr_iiwa_link_7",
    }
    np.testing.assert_array_equal(data.qpos, before)
    assert model.geom("wall").contype == 1  # the caller's model is not rewritten


def test_checker_sees_objects_where_the_reference_puts_them(model: mujoco.MjModel, kin: Kinematics) -> None:
    checker = CollisionChecker(model, ARM_JOINTS, ["lbr_iiwa_link_0"])
    q = kin.ik(gripper_down_pose(0.5, -0.3, 0.3), HOME)
    assert checker.is_free(q)
    ref = model.qpos0.copy()
    ref[7:10] = kin.fk(q)[:3, 3]  # cube moved into the palm
    checker.set_reference_qpos(ref)
    assert "cube" in checker.describe(q)


def test_checker_margin_and_timing(kin: Kinematics, checker: CollisionChecker) -> None:
    q_near = kin.ik(gripper_down_pose(0.6, -0.3, 0.073), HOME)  # fingertips 3 mm above the table
    assert not checker.is_free(q_near)
    assert "table" in checker.describe(q_near)
    loose = CollisionChecker(
        kin.model, ARM_JOINTS, ["lbr_iiwa_link_0"], allowed_pairs=[("gripper_body", "world")]
    )
    assert loose.is_free(q_near)
    qs = np.random.default_rng(0).uniform(kin.lower, kin.upper, (1000, 7))
    t0 = time.perf_counter()
    for q in qs:
        checker.is_free(q)
    per = (time.perf_counter() - t0) / len(qs)
    print(f"\ncollision check: {per * 1e6:.0f} us per state")
    assert per < 1e-3


def test_held_object_moves_with_gripper_and_is_checked(kin: Kinematics, checker: CollisionChecker) -> None:
    q_grasp, held = _grasp(kin, checker)
    assert checker.is_free(q_grasp)  # the cube at rest is environment, the fingers clear it
    assert not checker.is_free(q_grasp, held)  # held, it touches the table it lies on
    assert checker.is_free(q_grasp, held, allowed=[(CUBE_BODY, "world")])
    # carried over the wall at y = 0 the cube hits it although the gripper does not
    q_over = kin.ik(gripper_down_pose(0.62, 0.0, 0.55), HOME, collision_free=checker.is_free)
    assert checker.is_free(q_over)
    assert "wall" in checker.describe(
        q_over, (CUBE_BODY, make_pose(p=(0.05, 0, 0)) @ held.X_GO, GRIPPER_SITE)
    )


# --------------------------------------------------------------------------- planning
def test_planner_goes_around_the_wall(
    planner: MotionPlanner, wall_pair: tuple[np.ndarray, np.ndarray]
) -> None:
    qa, qb = wall_pair
    assert not planner.segment_free(qa, qb)
    t0 = time.perf_counter()
    path = planner.plan(qa, qb, timeout_s=5.0)
    dt = time.perf_counter() - t0
    print(f"\nwall plan: {dt * 1e3:.0f} ms, {len(path)} waypoints")
    np.testing.assert_allclose(path[0], qa)
    np.testing.assert_allclose(path[-1], qb)
    dense = _dense(path, planner)
    assert all(planner.checker.is_free(q) for q in dense)
    traj = planner.timed(path)
    assert planner.trajectory_free(traj)
    np.testing.assert_allclose(traj.positions_rad[[0, -1]], [qa, qb])


def test_straight_segment_fast_path(planner: MotionPlanner) -> None:
    qa = HOME + np.array([-1.0, 0, 0, 0, 0, 0, 0])  # arm turned away from the wall
    qb = qa + np.array([-0.3, 0.1, 0.0, 0.1, 0.0, -0.1, 0.5])
    assert planner.segment_free(qa, qb)
    path = planner.plan(qa, qb)
    assert path.shape == (2, 7)


def test_start_or_goal_in_collision_is_a_clear_error(
    kin: Kinematics, planner: MotionPlanner, wall_pair: tuple[np.ndarray, np.ndarray]
) -> None:
    q_in_wall = kin.ik(gripper_down_pose(0.62, 0.0, 0.25), HOME)
    with pytest.raises(PlanningError, match=r"start configuration .* in collision: .*wall") as err:
        planner.plan(q_in_wall, wall_pair[1])
    assert not isinstance(err.value, NoPathError)
    with pytest.raises(PlanningError, match=r"goal configuration .* in collision: .*wall"):
        planner.plan(wall_pair[0], q_in_wall)
    with pytest.raises(PlanningError, match="outside the joint limits"):
        planner.plan(HOME, HOME + 4.0)


class _JointSlabChecker(CollisionChecker):
    """Also forbids joint 1 in [-0.1, 0.1] rad: a joint-space wall no path can cross."""

    def is_free(self, q, held=None, allowed=()):  # type: ignore[no-untyped-def]
        return abs(float(q[0])) > 0.1 and super().is_free(q, held, allowed)


def test_no_path_within_budget_raises(model: mujoco.MjModel, kin: Kinematics) -> None:
    planner = MotionPlanner(kin, _JointSlabChecker(model, ARM_JOINTS, ["lbr_iiwa_link_0"]), VMAX, AMAX)
    qa = HOME + np.array([-0.5, 0, 0, 0, 0, 0, 0])
    qb = HOME + np.array([0.5, 0, 0, 0, 0, 0, 0])
    with pytest.raises(NoPathError, match=r"no collision-free path from q_start=\[-0.5"):
        planner.plan(qa, qb, timeout_s=0.2)


def test_plan_to_pose_carrying_the_cube(kin: Kinematics, planner: MotionPlanner) -> None:
    q_grasp, held = _grasp(kin, planner.checker)
    lift = planner.plan_cartesian(
        q_grasp, gripper_down_pose(CUBE_POS[0], CUBE_POS[1], 0.2), held, [(CUBE_BODY, "world")]
    )
    X_goal = gripper_down_pose(0.6, -0.25, 0.2)
    traj = planner.plan_to_pose(lift[-1], X_goal, held=held, timeout_s=5.0)
    assert isinstance(traj, JointTrajectory)
    dp, da = pose_error(kin.fk(traj.positions_rad[-1]), X_goal)
    assert dp < 1e-3 and da < np.deg2rad(0.5)
    assert planner.trajectory_free(traj, held)
    assert np.max(np.diff(traj.times_s)) <= 0.010 + 1e-12


# --------------------------------------------------------------------------- time parametrisation
def _check_limits(traj: JointTrajectory, vmax: np.ndarray, amax: np.ndarray, tol: float = 0.03) -> None:
    t, q = traj.times_s, traj.positions_rad
    v = np.diff(q, axis=0) / np.diff(t)[:, None]
    a = np.diff(v, axis=0) / (0.5 * (t[2:] - t[:-2]))[:, None]
    assert np.all(np.abs(v) <= vmax * (1 + tol)), np.max(np.abs(v) / vmax)
    assert np.all(np.abs(a) <= amax * (1 + tol)), np.max(np.abs(a) / amax)
    assert np.max(np.abs(v[0])) < 0.05 and np.max(np.abs(v[-1])) < 0.05  # starts and ends at rest


@pytest.mark.parametrize("method", ["toppra", "trapezoidal"])
def test_time_parametrize_respects_limits(method: str) -> None:
    rng = np.random.default_rng(3)
    path = np.cumsum(rng.uniform(-0.6, 0.6, (6, 7)), axis=0)
    t0 = time.perf_counter()
    traj = time_parametrize(path, VMAX, AMAX, dt=0.005, method=method)
    print(f"\n{method}: {(time.perf_counter() - t0) * 1e3:.1f} ms for {traj.duration_s:.2f} s of motion")
    np.testing.assert_allclose(traj.positions_rad[0], path[0], atol=1e-9)
    np.testing.assert_allclose(traj.positions_rad[-1], path[-1], atol=1e-9)
    assert traj.times_s[0] == 0.0 and np.max(np.diff(traj.times_s)) <= 0.005 + 1e-9
    _check_limits(traj, VMAX, AMAX)
    if method == "trapezoidal":  # stops at every waypoint, exactly on the polyline
        for w in path:
            assert np.min(np.linalg.norm(traj.positions_rad - w, axis=1)) < 1e-9


def test_time_parametrize_degenerate_inputs() -> None:
    one = time_parametrize(np.array([HOME, HOME]), VMAX, AMAX)
    assert len(one.times_s) == 1
    two = time_parametrize(np.array([HOME, HOME + 0.5]), VMAX, AMAX)
    _check_limits(two, VMAX, AMAX)
    with pytest.raises(ValueError):
        time_parametrize(np.array([HOME, HOME + 0.5]), np.zeros(7), AMAX)


# --------------------------------------------------------------------------- Cartesian lines
def test_cartesian_line_stays_on_the_line(kin: Kinematics, planner: MotionPlanner) -> None:
    X0 = gripper_down_pose(0.5, 0.25, 0.35)
    X1 = gripper_down_pose(0.55, 0.3, 0.12)  # approach: down and sideways
    q0 = kin.ik(X0, HOME)
    path = plan_cartesian(kin, q0, X1, collision_free=planner.checker.is_free)
    assert pose_error(kin.fk(path[-1]), X1)[0] < 1e-3
    p0, p1 = X0[:3, 3], X1[:3, 3]
    u = (p1 - p0) / np.linalg.norm(p1 - p0)
    traj = planner.timed(path)
    for Q in (_dense(path, planner, 0.001), traj.positions_rad):
        off = np.array([kin.fk(q)[:3, 3] for q in Q]) - p0
        dev = np.linalg.norm(off - (off @ u)[:, None] * u, axis=1)
        assert dev.max() < 2e-3, dev.max()


def test_cartesian_line_failures_are_planning_errors(kin: Kinematics, planner: MotionPlanner) -> None:
    q0 = kin.ik(gripper_down_pose(0.5, 0.25, 0.35), HOME)
    with pytest.raises(PlanningError, match=r"Cartesian line .* failed at"):
        plan_cartesian(kin, q0, gripper_down_pose(1.6, 0.25, 0.35))
    with pytest.raises(PlanningError, match=r"in collision: .*table"):
        planner.plan_cartesian(q0, gripper_down_pose(0.5, 0.25, 0.03))
    cfg = MotionPlannerConfig(max_joint_jump_rad=1e-3)
    strict = MotionPlanner(kin, planner.checker, VMAX, AMAX, cfg)
    with pytest.raises(PlanningError, match="configuration flip"):
        strict.plan_cartesian(q0, gripper_down_pose(0.5, 0.25, 0.25))

"""Collision-free joint-space planning, Cartesian lines and time parametrisation.

- :class:`~robot.collision.CollisionChecker` (re-exported here) says whether a
  configuration, optionally carrying an object, is collision-free.
- :class:`MotionPlanner` plans with OMPL (RRTConnect by default) in the box of the
  joint limits, validity from a :class:`~robot.collision.CollisionChecker`, edges
  checked at steps bounded by ``max_ee_step_m`` of travel of any robot point, then
  shortcut by OMPL's path simplifier. The straight segment is tried first.
- :func:`time_parametrize` (from :mod:`robot.time_scaling`) turns a waypoint path
  into a :class:`~robot.cell.JointTrajectory` (toppra, zero end velocities, samples
  ``dt`` apart) with a synchronised trapezoidal fallback that follows the polyline.
- :func:`plan_cartesian` follows a straight line of the end-effector frame (approach,
  retreat, lift) by successive IK seeded with the previous solution.

Units: rad, rad/s, rad/s^2, m, s. Poses ``X_WF`` are 4x4 (frame F in the world W).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from ompl import base as ob
from ompl import geometric as og
from ompl import util as ou
from scipy.spatial.transform import Rotation, Slerp

from robot.cell import JointTrajectory
from robot.collision import CollisionChecker, CollisionConfig, HeldObject, HeldSpec, Pair, as_held
from robot.errors import NoPathError, PlanningError, UnreachableError
from robot.kinematics import Kinematics
from robot.time_scaling import time_parametrize

__all__ = [
    "CollisionChecker",
    "CollisionConfig",
    "HeldObject",
    "MotionPlanner",
    "MotionPlannerConfig",
    "plan_cartesian",
    "time_parametrize",
]

_log = logging.getLogger(__name__)
Array = NDArray[np.float64]


@dataclass(frozen=True)
class MotionPlannerConfig:
    """Settings of :class:`MotionPlanner`."""

    planner: str = "RRTConnect"
    """OMPL geometric planner class name (``RRTConnect``, ``RRT``, ``BKPIECE1``, ``PRM``, ...)."""
    seed: int | None = 1
    """Seed of OMPL's random generator (set once per process, before the first plan), so a run
    repeats exactly; None leaves OMPL's own random seed. OMPL refuses 0."""
    timeout_s: float = 2.0
    """Default planning time budget (s) when ``plan`` gets none."""
    simplify_time_s: float | None = None
    """Time budget (s) of OMPL's path simplification (shortcutting, vertex reduction); None: until
    it stops improving (``simplifyMax``), so that the path, like the seeded planner's, does not
    depend on how busy the machine is (a time budget gave different paths under load)."""
    max_ee_step_m: float = 0.01
    """Edges are checked at steps that move no robot point more than this (m), bound by lever arms."""
    tool_extent_m: float = 0.2
    """Reach of the gripper (and a held object) beyond the end-effector frame origin (m), for the lever arms."""
    range_rad: float = 0.0
    """RRT extension length in joint space (rad); 0 lets OMPL choose."""
    try_direct: bool = True
    """Return the straight joint-space segment when it is collision-free."""
    velocity_scale: float = 1.0
    """Fraction of the velocity limits used by time parametrisation."""
    acceleration_scale: float = 1.0
    """Fraction of the acceleration limits used by time parametrisation."""
    dt_s: float = 0.005
    """Sample spacing (s) of the emitted trajectories."""
    cartesian_step_m: float = 0.005
    """Spacing (m) of IK waypoints along Cartesian lines."""
    cartesian_step_rad: float = 0.05
    """Spacing (rad) of IK waypoints in orientation along Cartesian lines."""
    max_joint_jump_rad: float = 0.25
    """Largest joint change between neighbouring Cartesian waypoints before it counts as a flip (rad)."""


# --------------------------------------------------------------------------- Cartesian lines
def plan_cartesian(
    kinematics: Kinematics,
    q_start: ArrayLike,
    X_WF_goal: ArrayLike,
    steps: int | None = None,
    *,
    collision_free: Callable[[Array], bool] | None = None,
    step_m: float = 0.005,
    step_rad: float = 0.05,
    max_joint_jump_rad: float = 0.25,
    explain: Callable[[Array], str] | None = None,
) -> Array:
    """Joint path (steps + 1, n) rad moving frame F on a straight line to ``X_WF_goal``.

    Positions are interpolated linearly and orientations by slerp between ``fk(q_start)``
    and the goal; each waypoint is solved by IK seeded with the previous one (no
    random restarts). ``steps`` defaults to the count that keeps waypoints within
    ``step_m`` (m) and ``step_rad`` (rad) of each other.

    Raises:
        PlanningError: a waypoint is unreachable, in collision (``collision_free``),
            or its joints jump more than ``max_joint_jump_rad`` from the previous
            waypoint (a configuration flip); the message names the fraction done
            (and, with ``explain(q) -> str``, what collides).
    """
    q = np.asarray(q_start, dtype=np.float64).copy()
    X0 = kinematics.fk(q)
    X1 = np.asarray(X_WF_goal, dtype=np.float64)
    dist = float(np.linalg.norm(X1[:3, 3] - X0[:3, 3]))
    rots = Rotation.from_matrix(np.stack([X0[:3, :3], X1[:3, :3]]))
    angle = float((rots[0].inv() * rots[1]).magnitude())
    n = steps if steps is not None else max(1, int(np.ceil(max(dist / step_m, angle / step_rad))))
    slerp = Slerp([0.0, 1.0], rots)
    out = [q]
    for i in range(1, n + 1):
        s = i / n
        X = np.eye(4)
        X[:3, :3] = slerp([s]).as_matrix()[0]
        X[:3, 3] = (1 - s) * X0[:3, 3] + s * X1[:3, 3]
        where = (
            f"Cartesian line to p_W={np.round(X1[:3, 3], 4).tolist()} failed at {s:.0%} (waypoint {i}/{n})"
        )
        try:
            q_next = kinematics.ik(X, q, restarts=0)
        except UnreachableError:
            try:  # a step that stalls just short of the tolerance: a few nearby restarts
                q_next = kinematics.ik(X, q, restarts=3)
            except UnreachableError as exc:
                raise PlanningError(f"{where}: {exc}") from exc
        jump = float(np.max(np.abs(q_next - q)))
        if jump > max_joint_jump_rad:
            raise PlanningError(f"{where}: joints jump {jump:.2f} rad (configuration flip)")
        if collision_free is not None and not collision_free(q_next):
            why = f": {explain(q_next)}" if explain is not None else ""
            raise PlanningError(f"{where}: waypoint in collision{why}")
        out.append(q_next)
        q = q_next
    return np.array(out)


# --------------------------------------------------------------------------- planner
class _EdgeValidator(ob.MotionValidator):
    """OMPL motion validator: checks states along an edge at steps bounded in robot travel."""

    def __init__(self, si: ob.SpaceInformation, planner: MotionPlanner, held: HeldObject | None) -> None:
        super().__init__(si)
        self._planner = planner
        self._held = held
        self._n = planner.kinematics.n

    def checkMotion(self, s1: ob.State, s2: ob.State) -> bool:  # OMPL override
        a = np.fromiter((s1[i] for i in range(self._n)), float, self._n)
        b = np.fromiter((s2[i] for i in range(self._n)), float, self._n)
        return self._planner.segment_free(a, b, self._held, include_start=False)


class MotionPlanner:
    """Joint-space motion planning for one arm.

    Args:
        kinematics: the arm's :class:`~robot.kinematics.Kinematics` (bounds, FK, IK).
        checker: a :class:`~robot.collision.CollisionChecker` on the same model.
        velocity_limits: (n,) joint speed limits (rad/s).
        acceleration_limits: (n,) joint acceleration limits (rad/s^2).
        config: planner settings.
    """

    def __init__(
        self,
        kinematics: Kinematics,
        checker: CollisionChecker,
        velocity_limits: ArrayLike,
        acceleration_limits: ArrayLike,
        config: MotionPlannerConfig | None = None,
    ) -> None:
        self.kinematics = kinematics
        self.checker = checker
        self.config = config or MotionPlannerConfig()
        self.velocity_limits = np.abs(np.asarray(velocity_limits, dtype=np.float64))
        self.acceleration_limits = np.abs(np.asarray(acceleration_limits, dtype=np.float64))
        q0 = np.clip(np.zeros(kinematics.n), kinematics.lower, kinematics.upper)
        anchors = kinematics.joint_anchors(q0)
        tip = kinematics.fk(q0)[:3, 3]
        links = np.linalg.norm(np.diff(np.vstack([anchors, tip]), axis=0), axis=1)
        self.lever_arms_m: Array = np.cumsum(links[::-1])[::-1] + self.config.tool_extent_m
        """(n,) upper bound (m) of the distance of any distal robot point from each joint."""
        ou.setLogLevel(ou.LOG_WARN)
        _seed_ompl(self.config.seed)

    def set_scene_qpos(self, qpos: ArrayLike) -> None:
        """Tell IK and the checker where the non-arm DOFs are now ((nq,) model qpos: objects, fingers)."""
        self.kinematics.set_reference_qpos(qpos)
        self.checker.set_reference_qpos(qpos)

    def segment_free(
        self,
        a: Array,
        b: Array,
        held: HeldSpec | None = None,
        include_start: bool = True,
        allowed: Iterable[Pair] = (),
    ) -> bool:
        """True when the straight joint segment a -> b (rad) is collision-free at ``max_ee_step_m`` steps."""
        travel = float(self.lever_arms_m @ np.abs(b - a))
        n = max(1, int(np.ceil(travel / self.config.max_ee_step_m)))
        # Check the end first, then a coarse-to-fine (bisection) order: collisions show early.
        order = [n, *_bisection_order(n)]
        if include_start:
            order.insert(0, 0)
        allowed = tuple(allowed)
        return all(self.checker.is_free(a + (k / n) * (b - a), held, allowed) for k in order)

    def _check_endpoint(self, q: Array, what: str, held: HeldObject | None) -> Array:
        k = self.kinematics
        q = np.asarray(q, dtype=np.float64).reshape(k.n)
        if not k.is_within_limits(q, tol=1e-6):
            raise PlanningError(f"{what} configuration {np.round(q, 3).tolist()} is outside the joint limits")
        q = np.clip(q, k.lower, k.upper)
        if not self.checker.is_free(q, held):
            raise PlanningError(
                f"{what} configuration {np.round(q, 3).tolist()} is in collision: {self.checker.describe(q, held)}"
            )
        return q

    def plan(
        self,
        q_start: ArrayLike,
        q_goal: ArrayLike,
        held: HeldSpec | None = None,
        timeout_s: float | None = None,
    ) -> Array:
        """Collision-free joint path (N, n) rad from ``q_start`` to ``q_goal`` (both included).

        Raises:
            PlanningError: the start or goal is outside the limits or in collision (names the bodies).
            NoPathError: no path within ``timeout_s`` (default ``config.timeout_s``).
        """
        h = as_held(held)
        a = self._check_endpoint(np.asarray(q_start, dtype=np.float64), "start", h)
        b = self._check_endpoint(np.asarray(q_goal, dtype=np.float64), "goal", h)
        if self.config.try_direct and self.segment_free(a, b, h, include_start=False):
            return np.stack([a, b])
        k, n = self.kinematics, self.kinematics.n
        space = ob.RealVectorStateSpace(n)
        bounds = ob.RealVectorBounds(n)
        for i in range(n):
            bounds.setLow(i, float(k.lower[i]))
            bounds.setHigh(i, float(k.upper[i]))
        space.setBounds(bounds)
        si = ob.SpaceInformation(space)
        checker = self.checker

        def valid(s: ob.State) -> bool:
            return checker.is_free(np.fromiter((s[i] for i in range(n)), float, n), h)

        si.setStateValidityChecker(valid)
        validator = _EdgeValidator(si, self, h)
        si.setMotionValidator(validator)
        si.setup()
        ss = og.SimpleSetup(si)
        start, goal = space.allocState(), space.allocState()
        for i in range(n):
            start[i], goal[i] = float(a[i]), float(b[i])
        ss.setStartAndGoalStates(start, goal)
        planner = getattr(og, self.config.planner)(si)
        if self.config.range_rad > 0 and hasattr(planner, "setRange"):
            planner.setRange(self.config.range_rad)
        ss.setPlanner(planner)
        budget = self.config.timeout_s if timeout_s is None else float(timeout_s)
        status = ss.solve(budget)
        if not ss.haveExactSolutionPath():
            raise NoPathError(
                f"no collision-free path from q_start={np.round(a, 3).tolist()} to "
                f"q_goal={np.round(b, 3).tolist()} within {budget:.3g} s ({status})"
            )
        path = ss.getSolutionPath()
        t0 = time.perf_counter()
        simplifier = og.PathSimplifier(si)
        if self.config.simplify_time_s is None:
            simplifier.simplifyMax(path)
        else:
            simplifier.simplify(path, self.config.simplify_time_s)
        _log.debug(
            "planned in %.3f s, simplified in %.3f s to %d states",
            ss.getLastPlanComputationTime(),
            time.perf_counter() - t0,
            path.getStateCount(),
        )
        out = np.array([[path.getState(j)[i] for i in range(n)] for j in range(path.getStateCount())])
        out[0], out[-1] = a, b
        return out

    def time_parametrize(
        self, path: ArrayLike, method: str = "toppra", scale: float = 1.0
    ) -> JointTrajectory:
        """:func:`time_parametrize` with this planner's (scaled) limits and ``dt_s``; ``scale``
        slows it further (carrying an object)."""
        c = self.config
        return time_parametrize(
            path,
            self.velocity_limits * c.velocity_scale * scale,
            self.acceleration_limits * c.acceleration_scale * scale,
            c.dt_s,
            method=method,
        )

    def trajectory_free(self, traj: JointTrajectory, held: HeldSpec | None = None) -> bool:
        """True when every sample and the segment between samples is collision-free."""
        P = traj.positions_rad
        return all(self.segment_free(P[i], P[i + 1], held, include_start=i == 0) for i in range(len(P) - 1))

    def timed(self, path: ArrayLike, held: HeldSpec | None = None, scale: float = 1.0) -> JointTrajectory:
        """Time-parametrised ``path`` (toppra) whose samples are re-checked for collisions.

        The spline through the waypoints may cut a corner; when a sample collides the
        exact-polyline trapezoidal profile is used instead. ``scale`` < 1 slows the motion.
        """
        traj = self.time_parametrize(path, scale=scale)
        if not self.trajectory_free(traj, held):
            _log.info("spline trajectory leaves the checked path into a collision; using trapezoidal profile")
            traj = self.time_parametrize(path, method="trapezoidal", scale=scale)
        return traj

    def plan_cartesian(
        self,
        q_start: ArrayLike,
        X_WF_goal: ArrayLike,
        held: HeldSpec | None = None,
        allowed: Iterable[Pair] = (),
        check_collisions: bool = True,
    ) -> Array:
        """:func:`plan_cartesian` with this planner's settings and collision checker.

        ``allowed`` names extra body pairs to ignore (e.g. the held object against the
        table for the first centimetres of a lift).
        """
        c, h, allowed_t = self.config, as_held(held), tuple(allowed)
        free = (lambda q: self.checker.is_free(q, h, allowed_t)) if check_collisions else None
        return plan_cartesian(
            self.kinematics,
            q_start,
            X_WF_goal,
            collision_free=free,
            step_m=c.cartesian_step_m,
            step_rad=c.cartesian_step_rad,
            max_joint_jump_rad=c.max_joint_jump_rad,
            explain=lambda q: self.checker.describe(q, h, allowed_t),
        )

    def plan_to_pose(
        self,
        q_start: ArrayLike,
        X_WF_goal: ArrayLike,
        held: HeldSpec | None = None,
        timeout_s: float | None = None,
    ) -> JointTrajectory:
        """Trajectory from ``q_start`` to a collision-free IK solution of ``X_WF_goal`` (4x4).

        Raises:
            UnreachableError: no collision-free IK solution; NoPathError / PlanningError as :meth:`plan`.
        """
        h = as_held(held)
        q_goal = self.kinematics.ik(X_WF_goal, q_start, collision_free=lambda q: self.checker.is_free(q, h))
        return self.timed(self.plan(q_start, q_goal, h, timeout_s), h)


_OMPL_SEEDED = False


def _seed_ompl(seed: int | None) -> None:
    """OMPL takes its seed once, before it creates its first random generator."""
    global _OMPL_SEEDED
    if seed is None or _OMPL_SEEDED:
        return
    ou.RNG.setSeed(int(seed))
    _OMPL_SEEDED = True


def _bisection_order(n: int) -> list[int]:
    """Indices 1..n-1 in coarse-to-fine order (midpoint first, then quarter points, ...)."""
    out: list[int] = []
    seen = {0, n}
    step = 1 << max(0, (n - 1).bit_length())
    while step >= 1:
        for k in range(step, n, step):
            if k not in seen:
                seen.add(k)
                out.append(k)
        step //= 2
    return out

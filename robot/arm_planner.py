"""One object that plans the cell's arm motions: IK, collision checks, paths, timing.

:class:`ArmPlanner` bundles :class:`~robot.kinematics.Kinematics`,
:class:`~robot.collision.CollisionChecker` and :class:`~robot.motion.MotionPlanner`
for a cell model, and adds the few motions a scan is made of: move to a joint
configuration or a gripper pose, straight lines for approach / lift / retreat, and
the display wrist sweep. Every method returns a :class:`~robot.cell.JointTrajectory`
for :meth:`robot.cell.Cell.execute`.

Units: rad, m, s. Poses are ``X_WG`` of the gripper frame G (docs/conventions.md).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import mujoco
import numpy as np
from numpy.typing import ArrayLike, NDArray

from robot.cell import JointTrajectory
from robot.collision import CollisionChecker, CollisionConfig, HeldObject, Pair
from robot.display import DISPLAY_WRIST_ANGLES_RAD, wrist_sweep
from robot.errors import PlanningError
from robot.kinematics import IKConfig, Kinematics
from robot.motion import MotionPlanner, MotionPlannerConfig, time_parametrize


@dataclass
class ArmPlannerConfig:
    """Settings of :class:`ArmPlanner`."""

    joint_names: tuple[str, ...]
    """Arm joints, base to wrist (the order of q)."""
    velocity_limits: tuple[float, ...]
    """Joint speed limits (rad/s)."""
    acceleration_limits: tuple[float, ...]
    """Joint acceleration limits (rad/s^2)."""
    gripper_site: str = "gripper"
    """Site at the gripper frame G."""
    robot_root_body: str = "lbr_iiwa_link_0"
    """Body whose subtree is the robot (arm and gripper) for collision checks."""
    finger_bodies: tuple[str, ...] = ("gripper_finger_left", "gripper_finger_right")
    """Bodies allowed to touch an object during the approach and the grasp."""
    transit_speed_scale: float = 0.6
    """Fraction of the joint limits used for free-space moves."""
    held_speed_scale: float = 0.35
    """Fraction of the joint limits used for free-space moves carrying an object (less slip)."""
    line_speed_scale: float = 0.25
    """Fraction of the joint limits used for straight approach / lift / retreat lines (0.15 before:
    ~17 lines per object made up ~20 s of the collection time; 0.25 keeps every grasp held)."""
    sweep_speed_rad_s: float = 1.5
    """Peak wrist speed of the display sweep."""
    sweep_angles_rad: tuple[float, ...] = DISPLAY_WRIST_ANGLES_RAD
    """Wrist offsets the sweep passes through (thesis: 0, +165°, -165°, 0)."""
    ik: IKConfig = field(default_factory=IKConfig)
    """IK settings."""
    collision: CollisionConfig = field(default_factory=CollisionConfig)
    """Clearances."""
    motion: MotionPlannerConfig = field(default_factory=MotionPlannerConfig)
    """Path planner settings."""


class ArmPlanner:
    """Plans the arm of a cell model. Call :meth:`sync` whenever objects moved."""

    def __init__(self, model: mujoco.MjModel, qpos: ArrayLike, config: ArmPlannerConfig) -> None:
        self.config = config
        self.model = model
        qpos = np.asarray(qpos, dtype=np.float64)
        self.kinematics = Kinematics(model, config.joint_names, config.gripper_site, "site", config.ik, qpos)
        self.checker = CollisionChecker(
            model, config.joint_names, [config.robot_root_body], config.collision, reference_qpos=qpos
        )
        vmax = np.asarray(config.velocity_limits) * config.transit_speed_scale
        amax = np.asarray(config.acceleration_limits) * config.transit_speed_scale
        self.motion = MotionPlanner(self.kinematics, self.checker, vmax, amax, config.motion)
        adr = [
            model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, j)]
            for j in config.joint_names
        ]
        self._home_q: NDArray[np.float64] = self._clip(qpos[np.asarray(adr, dtype=int)])
        self._line_v = np.asarray(config.velocity_limits) * config.line_speed_scale
        self._line_a = np.asarray(config.acceleration_limits) * config.line_speed_scale

    @property
    def home_q(self) -> NDArray[np.float64]:
        """The arm configuration of the model state the planner was made with (home)."""
        return self._home_q

    def sync(self, qpos: ArrayLike) -> None:
        """Take the current positions of every non-arm DOF (objects, fingers) from ``qpos``."""
        q = np.asarray(qpos, dtype=np.float64)
        self.kinematics.set_reference_qpos(q)
        self.motion.set_scene_qpos(q)

    def fk(self, q: ArrayLike) -> NDArray[np.float64]:
        """``X_WG`` at joint positions ``q``."""
        return self.kinematics.fk(q)

    def finger_pairs(self, body: str) -> list[Pair]:
        """Contacts allowed between the fingers and ``body`` (approach and grasp)."""
        return [(body, f) for f in self.config.finger_bodies]

    def ik(
        self,
        X_WG: ArrayLike,
        q_seed: ArrayLike,
        held: HeldObject | None = None,
        free_axis: str | None = None,
        allowed: Iterable[Pair] = (),
        restarts: int | None = None,
    ) -> NDArray[np.float64]:
        """Collision-free joint positions for ``X_WG`` (``free_axis``: a G axis left free).

        ``restarts`` overrides the IK's random restarts (fewer for quick feasibility checks).
        """
        allowed_t = tuple(allowed)
        return self.kinematics.ik(
            X_WG,
            q_seed,
            collision_free=lambda q: self.checker.is_free(q, held, allowed_t),
            orientation_free_axis=free_axis,
            restarts=restarts,
        )

    def _clip(self, q: ArrayLike) -> NDArray[np.float64]:
        """Clip joint positions into the limits (a measured state can sit a hair outside)."""
        return np.clip(np.asarray(q, dtype=np.float64), self.kinematics.lower, self.kinematics.upper)

    def _within_limits(self, traj: JointTrajectory) -> JointTrajectory:
        """The trajectory with positions clipped into the joint limits (spline overshoot of ~1e-4 rad)."""
        return JointTrajectory(traj.times_s, self._clip(traj.positions_rad))

    def to_q(self, q_start: ArrayLike, q_goal: ArrayLike, held: HeldObject | None = None) -> JointTrajectory:
        """Collision-free timed move between two configurations.

        A start in collision (a failure left the arm grazing something, or itself, within the
        margin) is first left by a short :meth:`recovery` step; the plan starts where it ends.
        """
        q0, q1 = self._clip(q_start), self._clip(q_goal)
        scale = 1.0 if held is None else self.config.held_speed_scale / self.config.transit_speed_scale
        prefix: JointTrajectory | None = None
        if not self.checker.is_free(q0, held):
            q_free = self.recovery(q0, held, toward=(q1, self.home_q))
            if q_free is None:
                raise PlanningError(
                    f"start configuration {np.round(q0, 3).tolist()} is in collision "
                    f"({self.checker.describe(q0, held)}) and no short move leaves it"
                )
            prefix = self._within_limits(
                time_parametrize(np.stack([q0, q_free]), self._line_v, self._line_a, self.config.motion.dt_s)
            )
            q0 = q_free
        traj = self._within_limits(
            self.motion.timed(self.motion.plan(q0, q1, held), held, scale=min(scale, 1.0))
        )
        return traj if prefix is None else concatenate(prefix, traj)

    def recovery(
        self,
        q: ArrayLike,
        held: HeldObject | None = None,
        toward: Iterable[ArrayLike] = (),
        max_step_rad: float = 0.6,
    ) -> NDArray[np.float64] | None:
        """A collision-free configuration a short joint step from ``q`` (which is in collision).

        Tried in order: steps of growing length toward each of ``toward`` (the goal, home),
        then random directions of growing radius. The step itself may keep the contacts that
        ``q`` already has (it moves out of them) but must not make any new one. None if
        nothing within ``max_step_rad`` (inf-norm) works.
        """
        q0 = self._clip(q)
        stuck = self.checker.colliding_pairs(q0, held)
        rng = np.random.default_rng(0)
        cands: list[NDArray[np.float64]] = []
        for target in toward:
            d = self._clip(target) - q0
            n = float(np.max(np.abs(d)))
            if n < 1e-9:
                continue
            for step in (0.02, 0.05, 0.1, 0.2, 0.35, max_step_rad):
                cands.append(q0 + d * min(1.0, step / n))
        for radius in (0.02, 0.05, 0.1, 0.2, 0.35, max_step_rad):
            for _ in range(12):
                cands.append(q0 + rng.uniform(-radius, radius, size=q0.shape))
        k = self.kinematics
        for qc in cands:
            if not k.is_within_limits(qc, tol=1e-9) or not self.checker.is_free(qc, held):
                continue
            if self.motion.segment_free(q0, qc, held, include_start=False, allowed=stuck):
                return qc
        return None

    def to_pose(
        self,
        q_start: ArrayLike,
        X_WG: ArrayLike,
        held: HeldObject | None = None,
        free_axis: str | None = None,
    ) -> tuple[JointTrajectory, NDArray[np.float64]]:
        """Collision-free timed move to ``X_WG``; returns the trajectory and the goal q."""
        q_goal = self.ik(X_WG, q_start, held, free_axis)
        return self.to_q(q_start, q_goal, held), q_goal

    def line(
        self,
        q_start: ArrayLike,
        X_WG_goal: ArrayLike,
        held: HeldObject | None = None,
        allowed: Iterable[Pair] = (),
        check_collisions: bool = True,
    ) -> JointTrajectory:
        """Slow straight-line move of G to ``X_WG_goal`` (approach, lift, retreat).

        ``check_collisions=False`` is for escapes: backing out the way the gripper came in
        when the measured start already grazes something.
        """
        path = self.motion.plan_cartesian(
            self._clip(q_start), X_WG_goal, held=held, allowed=allowed, check_collisions=check_collisions
        )
        return self._within_limits(
            time_parametrize(path, self._line_v, self._line_a, dt=self.config.motion.dt_s)
        )

    def sweep(
        self, q_display: ArrayLike, held: HeldObject | None = None, dt_s: float = 0.005
    ) -> JointTrajectory:
        """The display wrist sweep from ``q_display`` (wrist offsets added to the last joint).

        Raises PlanningError when the sweep leaves the wrist's joint range or collides.
        """
        q0 = np.asarray(q_display, dtype=np.float64)
        times, offsets = wrist_sweep(self.config.sweep_speed_rad_s, dt_s, self.config.sweep_angles_rad)
        positions = np.repeat(q0[None, :], len(times), axis=0)
        positions[:, -1] += offsets
        lo, hi = self.kinematics.lower[-1], self.kinematics.upper[-1]
        if positions[:, -1].min() < lo - 1e-9 or positions[:, -1].max() > hi + 1e-9:
            raise PlanningError(
                f"display sweep needs the wrist in [{positions[:, -1].min():.2f}, {positions[:, -1].max():.2f}] rad, "
                f"outside its range [{lo:.2f}, {hi:.2f}]"
            )
        traj = JointTrajectory(times, positions)
        if not self.motion.trajectory_free(traj, held):
            raise PlanningError(
                "display sweep collides: " + self.checker.describe(positions[len(times) // 2], held)
            )
        return traj

    def centred_wrist(self, q: ArrayLike, target_rad: float = 0.0) -> NDArray[np.float64]:
        """``q`` with the last joint set to ``target_rad``: the same G position, turned about G's x axis.

        Used before a sweep so the ±165° turn fits the wrist's range (G lies on the wrist axis).
        """
        out = np.asarray(q, dtype=np.float64).copy()
        out[-1] = target_rad
        return out


def concatenate(first: JointTrajectory, second: JointTrajectory) -> JointTrajectory:
    """``first`` then ``second`` (which starts where ``first`` ends), as one trajectory."""
    t2, p2 = second.times_s, second.positions_rad
    if len(t2) < 2:
        return first
    t1 = first.times_s
    return JointTrajectory(
        np.concatenate([t1, t1[-1] + (t2[1:] - t2[0])]), np.vstack([first.positions_rad, p2[1:]])
    )

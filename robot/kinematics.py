"""Forward and inverse kinematics of the arm on any MuJoCo model.

:class:`Kinematics` works on any ``MjModel`` that contains the arm joints and a
named end-effector frame F (a site or a body, e.g. the ``"gripper"`` site at frame
G). It owns a private ``MjData`` (through a ``mink.Configuration``) and never
touches the caller's data. Only the listed arm joints move; every other DOF
(fingers, free objects) stays at its value in a reference ``qpos``.

IK is differential: mink's ``FrameTask`` (+ a ``PostureTask`` pulling toward the
seed) under a ``ConfigurationLimit``, solved as a QP (daqp) and iterated to
convergence, from the seed first and then from random seeds within the joint
limits. Units: m, rad; poses ``X_WF`` are 4x4 (frame F in the world W).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import mink
import mujoco
import numpy as np
from numpy.typing import ArrayLike, NDArray

from robot.errors import InvalidInputError, UnreachableError

_AXES = {"x": 0, "y": 1, "z": 2}


@dataclass(frozen=True)
class IKConfig:
    """Tolerances and solver settings of :meth:`Kinematics.ik`."""

    position_tolerance_m: float = 1e-3
    """Largest accepted distance between the reached and the target frame origin (m)."""
    orientation_tolerance_rad: float = np.deg2rad(0.5)
    """Largest accepted rotation between the reached and the target frame (rad)."""
    max_iterations: int = 60
    """Differential-IK iterations per attempt (one QP each)."""
    num_restarts: int = 25
    """Attempts from random seeds (uniform within the joint limits) after the given seed fails."""
    num_solutions: int = 1
    """Stop once this many acceptable solutions are found; the one closest to the seed wins."""
    damping: float = 1e-6
    """Tikhonov damping added to every joint in the QP (dimensionless)."""
    lm_damping: float = 0.1
    """Levenberg-Marquardt damping of the frame task (scaled by the squared error; robust near singularities)."""
    orientation_cost: float = 0.3
    """Weight of 1 rad of orientation error relative to 1 m of position error."""
    posture_cost: float = 1e-2
    """Weight pulling the joints toward the seed (per rad); dropped near convergence so it biases, never offsets."""
    max_step_rad: float = 0.4
    """Largest joint step (inf-norm, rad) of one iteration."""
    limit_margin_rad: float = 0.0
    """Keep solutions this far inside the joint limits (rad)."""
    rng_seed: int = 0
    """Seed of the random-restart generator (IK is deterministic for a given call sequence)."""
    solver: str = "daqp"
    """QP solver name passed to ``mink.solve_ik`` (any installed qpsolvers backend)."""


class Kinematics:
    """FK, Jacobian and IK of the arm joints for one end-effector frame F.

    Args:
        model: any MuJoCo model containing the arm joints (1-DOF hinge or slide each).
        joint_names: arm joint names, base to wrist; q vectors follow this order.
        frame_name: name of the end-effector frame F (site, body or geom).
        frame_type: ``"site"``, ``"body"`` or ``"geom"``.
        config: IK settings.
        reference_qpos: (nq,) values of the DOFs that are not arm joints; default ``model.qpos0``.

    Not thread-safe (one private ``MjData``): give each thread its own instance.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        joint_names: Sequence[str],
        frame_name: str,
        frame_type: str = "site",
        config: IKConfig | None = None,
        reference_qpos: ArrayLike | None = None,
    ) -> None:
        if frame_type not in ("site", "body", "geom"):
            raise InvalidInputError(f"frame_type must be 'site', 'body' or 'geom', not {frame_type!r}")
        self.model = model
        self.joint_names = tuple(joint_names)
        self.frame_name = frame_name
        self.frame_type = frame_type
        self.config = config or IKConfig()
        obj = {"site": mujoco.mjtObj.mjOBJ_SITE, "body": mujoco.mjtObj.mjOBJ_BODY}.get(
            frame_type, mujoco.mjtObj.mjOBJ_GEOM
        )
        self._frame_id = mujoco.mj_name2id(model, obj, frame_name)
        if self._frame_id < 0:
            raise InvalidInputError(f"model has no {frame_type} named {frame_name!r}")
        jids = []
        for name in self.joint_names:
            jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
            if jid < 0:
                raise InvalidInputError(f"model has no joint named {name!r}")
            if int(model.jnt_type[jid]) not in (
                int(mujoco.mjtJoint.mjJNT_HINGE),
                int(mujoco.mjtJoint.mjJNT_SLIDE),
            ):
                raise InvalidInputError(f"arm joint {name!r} is not a hinge or slide joint")
            jids.append(jid)
        self._qadr = model.jnt_qposadr[jids].astype(int)
        self._dadr = model.jnt_dofadr[jids].astype(int)
        rng = model.jnt_range[jids].astype(np.float64)
        unlimited = model.jnt_limited[jids] == 0
        rng[unlimited] = (-np.pi, np.pi)
        self.lower: NDArray[np.float64] = rng[:, 0].copy()
        """(n,) lower joint limits (rad)."""
        self.upper: NDArray[np.float64] = rng[:, 1].copy()
        """(n,) upper joint limits (rad)."""
        self._ref = self._clip_limited(
            np.array(model.qpos0 if reference_qpos is None else reference_qpos, dtype=np.float64)
        )
        self._conf = mink.Configuration(model, self._ref.copy())
        self._rng = np.random.default_rng(self.config.rng_seed)
        c = self.config
        self._frame_task = mink.FrameTask(
            frame_name,
            frame_type,
            position_cost=1.0,
            orientation_cost=c.orientation_cost,
            lm_damping=c.lm_damping,
        )
        posture_cost = np.zeros(model.nv)
        posture_cost[self._dadr] = c.posture_cost
        self._posture_task = mink.PostureTask(model, cost=posture_cost)
        self._limits = [mink.ConfigurationLimit(model, min_distance_from_limits=c.limit_margin_rad)]
        frozen = sorted(set(range(model.nv)) - set(self._dadr.tolist()))
        self._constraints = [mink.DofFreezingTask(model, dof_indices=frozen)] if frozen else None

    @property
    def n(self) -> int:
        """Number of arm joints."""
        return len(self.joint_names)

    def set_reference_qpos(self, qpos: ArrayLike) -> None:
        """Set the (nq,) values held by the non-arm DOFs (e.g. the current scene state)."""
        q = np.asarray(qpos, dtype=np.float64)
        if q.shape != (self.model.nq,):
            raise InvalidInputError(f"reference qpos must have shape ({self.model.nq},), got {q.shape}")
        self._ref = self._clip_limited(q)

    def _clip_limited(self, qpos: NDArray[np.float64]) -> NDArray[np.float64]:
        """Clip the limited hinge/slide DOFs into their ranges.

        A measured state can sit a hair outside a limit (a finger stopped at its end stop);
        mink's limit constraint would then be infeasible for DOFs the IK must hold still.
        """
        q = qpos.copy()
        m = self.model
        for j in np.flatnonzero(m.jnt_limited):
            if int(m.jnt_type[j]) in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)):
                a = int(m.jnt_qposadr[j])
                q[a] = np.clip(q[a], m.jnt_range[j, 0], m.jnt_range[j, 1])
        return q

    def full_qpos(self, q: ArrayLike) -> NDArray[np.float64]:
        """(nq,) model qpos: the reference with the arm joints set to ``q`` (rad)."""
        full = self._ref.copy()
        full[self._qadr] = np.asarray(q, dtype=np.float64)
        return full

    def is_within_limits(self, q: ArrayLike, tol: float = 1e-9) -> bool:
        """True when every joint of ``q`` (rad) lies within its limits (+- ``tol``)."""
        qa = np.asarray(q, dtype=np.float64)
        return bool(np.all(qa >= self.lower - tol) and np.all(qa <= self.upper + tol))

    def _update(self, q: ArrayLike) -> None:
        self._conf.update(self.full_qpos(q))

    def _frame_pose(self) -> NDArray[np.float64]:
        d = self._conf.data
        if self.frame_type == "site":
            p, R = d.site_xpos[self._frame_id], d.site_xmat[self._frame_id]
        elif self.frame_type == "body":
            p, R = d.xpos[self._frame_id], d.xmat[self._frame_id]
        else:
            p, R = d.geom_xpos[self._frame_id], d.geom_xmat[self._frame_id]
        X = np.eye(4)
        X[:3, :3] = R.reshape(3, 3)
        X[:3, 3] = p
        return X

    def fk(self, q: ArrayLike) -> NDArray[np.float64]:
        """Pose ``X_WF`` (4x4, m) of the end-effector frame at joint positions ``q`` (rad)."""
        self._update(q)
        return self._frame_pose()

    def jacobian(self, q: ArrayLike) -> NDArray[np.float64]:
        """(6, n) world-aligned Jacobian of F at its origin: rows [v (m/s); omega (rad/s)] per rad/s."""
        self._update(q)
        m, d = self.model, self._conf.data
        jacp = np.zeros((3, m.nv))
        jacr = np.zeros((3, m.nv))
        if self.frame_type == "site":
            mujoco.mj_jacSite(m, d, jacp, jacr, self._frame_id)
        elif self.frame_type == "body":
            mujoco.mj_jacBody(m, d, jacp, jacr, self._frame_id)
        else:
            mujoco.mj_jacGeom(m, d, jacp, jacr, self._frame_id)
        return np.vstack([jacp[:, self._dadr], jacr[:, self._dadr]])

    def joint_anchors(self, q: ArrayLike) -> NDArray[np.float64]:
        """(n, 3) world positions (m) of the arm joint anchors at ``q`` (rad)."""
        self._update(q)
        jids = self.model.dof_jntid[self._dadr]
        return np.array(self._conf.data.xanchor[jids], dtype=np.float64)

    def _errors(self, X_WT: NDArray[np.float64], free_axis: int | None) -> tuple[float, float]:
        """Position (m) and orientation (rad) error of the current F to the target T."""
        X = self._frame_pose()
        pe = float(np.linalg.norm(X[:3, 3] - X_WT[:3, 3]))
        if free_axis is None:
            R = X[:3, :3].T @ X_WT[:3, :3]
            ae = float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))
        else:
            c = float(X[:3, free_axis] @ X_WT[:3, free_axis])
            ae = float(np.arccos(np.clip(c, -1.0, 1.0)))
        return pe, ae

    def _solve_from(
        self,
        q0: NDArray[np.float64],
        q_posture: NDArray[np.float64],
        X_WT: NDArray[np.float64],
        free_axis: int | None,
    ) -> tuple[NDArray[np.float64], float, float]:
        """One differential-IK descent from ``q0``; returns (q, position error m, angle error rad)."""
        c = self.config
        self._update(np.clip(q0, self.lower, self.upper))
        self._posture_task.set_target(self.full_qpos(q_posture))
        tp, ta = c.position_tolerance_m, c.orientation_tolerance_rad
        best = np.inf
        stall = 0
        pe, ae = self._errors(X_WT, free_axis)
        for _ in range(c.max_iterations):
            if pe < 0.05 * tp and ae < 0.05 * ta:
                break
            near = pe < 20 * tp and ae < 20 * ta
            tasks = [self._frame_task] if near else [self._frame_task, self._posture_task]
            try:
                v = mink.solve_ik(
                    self._conf,
                    tasks,
                    dt=1.0,
                    solver=c.solver,
                    damping=c.damping,
                    limits=self._limits,
                    constraints=self._constraints,
                )
            except mink.NoSolutionFound:
                break
            step = np.max(np.abs(v[self._dadr]))
            if step > c.max_step_rad:
                v *= c.max_step_rad / step
            self._conf.integrate_inplace(v, 1.0)
            pe, ae = self._errors(X_WT, free_axis)
            score = pe / tp + ae / ta
            if score < 0.98 * best:
                best, stall = score, 0
            else:
                stall += 1
                if stall >= 8:
                    break
        q = self._conf.data.qpos[self._qadr].copy()
        return q, pe, ae

    def ik(
        self,
        X_WF_target: ArrayLike,
        q_seed: ArrayLike,
        *,
        collision_free: Callable[[NDArray[np.float64]], bool] | None = None,
        orientation_free_axis: str | None = None,
        restarts: int | None = None,
    ) -> NDArray[np.float64]:
        """Joint positions (n,) in rad placing F at ``X_WF_target`` (4x4, world frame).

        Tries ``q_seed`` first, then up to ``config.num_restarts`` random seeds within the
        joint limits, and returns the converged, within-limits solution accepted by
        ``collision_free`` (when given) that lies closest to ``q_seed`` (Euclidean, rad).
        ``orientation_free_axis`` (``"x"``, ``"y"`` or ``"z"`` of F) leaves the rotation
        about that axis free: only the axis direction and the position must match.
        ``restarts`` overrides ``config.num_restarts`` (0: only descend from the seed,
        as Cartesian paths do to avoid configuration flips).

        Raises:
            UnreachableError: no attempt converged to a collision-free solution; the
                message carries the smallest residual.
        """
        X_WT = np.asarray(X_WF_target, dtype=np.float64)
        if X_WT.shape != (4, 4):
            raise InvalidInputError(f"IK target must be a 4x4 pose, got shape {X_WT.shape}")
        seed = np.clip(np.asarray(q_seed, dtype=np.float64), self.lower, self.upper)
        free_axis = None if orientation_free_axis is None else _AXES[orientation_free_axis]
        c = self.config
        cost = np.full(3, c.orientation_cost)
        if free_axis is not None:
            cost[free_axis] = 0.0
        self._frame_task.set_orientation_cost(cost)
        self._frame_task.set_target(mink.SE3.from_matrix(X_WT))
        solutions: list[NDArray[np.float64]] = []
        best_residual = (np.inf, np.inf)
        rejected = 0
        n_restarts = c.num_restarts if restarts is None else int(restarts)
        for attempt in range(1 + n_restarts):
            q0 = seed if attempt == 0 else self._rng.uniform(self.lower, self.upper)
            q, pe, ae = self._solve_from(q0, seed if attempt == 0 else q0, X_WT, free_axis)
            if pe + ae < sum(best_residual):
                best_residual = (pe, ae)
            if pe > c.position_tolerance_m or ae > c.orientation_tolerance_rad:
                continue
            if not self.is_within_limits(q, tol=1e-6):
                continue
            q = np.clip(q, self.lower, self.upper)
            if collision_free is not None and not collision_free(q):
                rejected += 1
                continue
            solutions.append(q)
            if len(solutions) >= c.num_solutions:
                break
        if not solutions:
            pe, ae = best_residual
            raise UnreachableError(
                f"no IK solution for {self.frame_name} at p_W={np.round(X_WT[:3, 3], 4).tolist()} m after "
                f"{1 + n_restarts} attempts: best residual {pe * 1e3:.1f} mm / {np.rad2deg(ae):.2f} deg"
                + (f"; {rejected} converged solution(s) rejected by the collision check" if rejected else "")
            )
        return min(solutions, key=lambda s: float(np.linalg.norm(s - seed)))

    def ik_many(
        self,
        targets: Sequence[ArrayLike],
        q_seed: ArrayLike,
        *,
        collision_free: Callable[[NDArray[np.float64]], bool] | None = None,
        orientation_free_axis: str | None = None,
    ) -> NDArray[np.float64]:
        """(N, n) joint solutions (rad) for a chain of poses ``X_WF``, each seeded by the previous.

        Raises:
            UnreachableError: naming the index of the first unreachable pose.
        """
        out = []
        q = np.asarray(q_seed, dtype=np.float64)
        for i, X in enumerate(targets):
            try:
                q = self.ik(X, q, collision_free=collision_free, orientation_free_axis=orientation_free_axis)
            except UnreachableError as exc:
                raise UnreachableError(f"pose {i} of {len(targets)}: {exc}") from exc
            out.append(q)
        return np.array(out).reshape(len(out), self.n)

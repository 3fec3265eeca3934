"""The motions a scan is made of: pick, place on the stage, display, place (flipped), output bin.

Used by :class:`robot.procedure.ScanProcedure`; each step emits events and adds its cell
time to a per-phase breakdown. Units: m, rad, s; poses ``X_WG`` in the world W.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from recon.dataset import FrameRecord, ScanDatasetWriter, ScanMeta
from robot.arm_planner import ArmPlanner
from robot.cell import Cell, JointTrajectory, RGBDFrame
from robot.collision import HeldObject, Pair
from robot.coverage_tracking import CoverageTracker
from robot.display import place_flipped_pose
from robot.errors import GraspError, PlanningError, UnreachableError
from robot.events import (
    CandidatesScored,
    EventSink,
    Failure,
    FrameCaptured,
    GraspOutcome,
    GraspsChosen,
    PhaseChanged,
)
from robot.grasping import ScoredGrasps, generate_candidates, select_stable_grasp
from robot.gripper import WSG50
from robot.perception import WorkspaceLayout, support_points
from robot.pointcloud import PointCloud, voxel_downsample
from robot.registration import RegistrationConfig, RegistrationError, register, shift_grasp_if_moved
from robot.transforms import invert, make_pose, rot_z, transform_points
from robot.world_model import WorldModel

if TYPE_CHECKING:
    from robot.procedure import ProcedureConfig

GroundTruthHook = Callable[
    [str, HeldObject | None], tuple[NDArray[np.float64], NDArray[np.uint8], NDArray[np.uint8]] | None
]
"""Simulator only: (camera, held object) -> (true X_WO, object mask, gripper mask) of the held object."""

SUPPORTS = ("stage", "input_bin", "output_bin", "table")
"""Bodies an object rests on; a held object may touch them while it is lifted or put down."""


def _lifted(X: NDArray[np.float64], dz: float) -> NDArray[np.float64]:
    out = X.copy()
    out[2, 3] += dz
    return out


def _key(X: NDArray[np.float64]) -> bytes:
    return np.round(np.asarray(X, dtype=np.float64), 6).tobytes()


def _backed_off(X: NDArray[np.float64], d: float) -> NDArray[np.float64]:
    return X @ make_pose(p=[-d, 0.0, 0.0])


_HALF_TURN_X = make_pose(np.diag([1.0, -1.0, -1.0]))


def half_turned(X_WG: NDArray[np.float64]) -> NDArray[np.float64]:
    """The same parallel-jaw grasp turned half a turn about its approach axis x (fingers swapped):
    another wrist solution for the same contact, used when the first one's lines fail."""
    return X_WG @ _HALF_TURN_X


DROP_YAWS_RAD = (0.0, np.pi / 2, -np.pi / 2, np.pi)
"""Turns of the held object about the vertical through its centre tried for the output-bin drop."""


def drop_poses(
    X_WG: NDArray[np.float64],
    centre_W: NDArray[np.float64],
    target_xy: Sequence[float],
    offsets_xy: Sequence[tuple[float, float]] = ((0.0, 0.0),),
) -> list[NDArray[np.float64]]:
    """Gripper poses that carry an object held at ``X_WG`` with centre ``centre_W`` so the centre is over
    ``target_xy`` (+ each offset), turned by each of :data:`DROP_YAWS_RAD` about the vertical through it.

    Turning about the vertical (not the approach axis) keeps the object's bottom level and its footprint
    over the drop point whatever the grasp; it gives the arm another wrist solution when the first is
    out of reach. Order: offsets outer, turns inner (the grasp's own orientation at the centre first).
    """
    X_WG = np.asarray(X_WG, dtype=np.float64)
    c = np.asarray(centre_W, dtype=np.float64)
    if X_WG.shape != (4, 4) or c.shape != (3,):
        raise ValueError(f"drop_poses: X_WG must be 4x4 and centre_W a 3-vector, got {X_WG.shape}, {c.shape}")
    out: list[NDArray[np.float64]] = []
    for dx, dy in offsets_xy:
        goal = np.array([target_xy[0] + dx, target_xy[1] + dy, c[2]])
        for yaw in DROP_YAWS_RAD:
            out.append(make_pose(p=goal) @ make_pose(rot_z(yaw)) @ make_pose(p=-c) @ X_WG)
    return out


def stage_obstacle_points(
    layout: WorkspaceLayout, raise_m: float, spacing_m: float = 0.008
) -> NDArray[np.float64]:
    """Points of the stage (top and rim) that grasp candidates back off from, raised by ``raise_m``
    (the planner's collision margin less the grasp clearance, plus 1 mm): a candidate backed off
    the true surface by the grasp clearance only would be in collision for the planner (its
    fingertips within the margin of the stage).

    Sampled finer than a finger is thick (12 mm) over the top and the whole rim: a coarser grid
    lets a finger pass between its points and land on the stage."""
    cx, cy = layout.stage_center_xy_m
    sx, sy, _ = layout.stage_size_m
    top = layout.stage_top_z_m
    rim_h, rim_t = layout.stage_rim_m
    hx, hy = sx / 2 + 0.01, sy / 2 + 0.01
    nx, ny = int(np.ceil(2 * hx / spacing_m)) + 1, int(np.ceil(2 * hy / spacing_m)) + 1
    gx, gy = np.meshgrid(np.linspace(-hx, hx, nx), np.linspace(-hy, hy, ny), indexing="ij")
    on = (np.abs(gx) <= sx / 2 + 1e-9) & (np.abs(gy) <= sy / 2 + 1e-9)
    rim = on & ((np.abs(gx) >= sx / 2 - rim_t - 1e-9) | (np.abs(gy) >= sy / 2 - rim_t - 1e-9))
    z = np.where(rim, top + rim_h, top)
    grid = np.stack([gx.ravel() + cx, gy.ravel() + cy, z.ravel()], axis=1)
    return np.vstack([support_points(layout, "stage"), grid]) + np.array([0.0, 0.0, max(raise_m, 0.0)])


class Steps:
    """State and motions of one object's scan."""

    def __init__(
        self,
        cell: Cell,
        planner: ArmPlanner,
        world: WorldModel,
        layout: WorkspaceLayout,
        config: ProcedureConfig,
        sink: EventSink,
        ground_truth: GroundTruthHook | None,
    ) -> None:
        self.cell, self.planner, self.world, self.layout, self.config = cell, planner, world, layout, config
        self.sink, self.ground_truth = sink, ground_truth
        self.geometry = WSG50
        self.home_q = cell.joint_positions()
        self.meta: ScanMeta | None = None
        self.last_scored: ScoredGrasps | None = None
        self.last_cloud: PointCloud | None = None
        """The (grasp-voxel) cloud ``last_scored`` was planned on."""
        self.held: HeldObject | None = None
        self.tracker: CoverageTracker | None = None
        self._pre_q: dict[bytes, tuple[bool, NDArray[np.float64]]] = {}
        self.picked_X: NDArray[np.float64] = np.eye(4)
        """The gripper pose of the last :meth:`pick` as executed (the grasp or its :func:`half_turned` twin)."""
        self.begin_object("")

    # ------------------------------------------------------------------ bookkeeping
    def begin_object(self, name: str) -> None:
        """Reset the counters for a new object."""
        self.name = name
        self.grasps_used = 0
        self.retries = 0
        self.breakdown: dict[str, float] = {}
        self.extra: dict[str, Any] = {}
        self.phase = ""
        self._phase_t0 = self.cell.time_s()
        self.held = None
        self.tracker = None

    def set_phase(self, name: str, phase: str, grasp_index: int = -1) -> None:
        """Enter ``phase``; the time since the last phase change is added to the previous one."""
        now = self.cell.time_s()
        if self.phase:
            self.breakdown[self.phase] = self.breakdown.get(self.phase, 0.0) + now - self._phase_t0
        self.phase, self._phase_t0 = phase, now
        self.sink(PhaseChanged(name, now, phase, grasp_index))

    def _run(self, traj: JointTrajectory, **kw: Any) -> None:
        res = self.cell.execute(traj, **kw)
        if not res.completed:
            raise GraspError("motion aborted (emergency stop)")

    def _check_held(self, during: str) -> None:
        """Raise when the gripper closed to empty: the object fell ``during`` a motion."""
        if self.held is not None and not self.cell.gripper_state().holding:
            self.sink(
                GraspOutcome(
                    self.name, self.cell.time_s(), "transfer", False, f"object dropped during {during}"
                )
            )
            self.held = None
            raise GraspError(f"the object was dropped during {during}")

    def _sync(self) -> None:
        self.planner.sync(self.world.qpos())

    def emit_candidates(self, name: str, purpose: str, scored: ScoredGrasps) -> None:
        """Publish scored candidates (the console colours gripper outlines by cost)."""
        c = scored.candidates
        self.sink(CandidatesScored(name, self.cell.time_s(), purpose, c.X_WG, scored.cost, scored.valid))

    def _object_pairs(self) -> list[Pair]:
        fingers = (*self.planner.config.finger_bodies, "gripper_palm")
        return [(o, f) for o in self.world.object_bodies() for f in fingers]

    def _support_pairs(self, held: HeldObject | None) -> list[Pair]:
        if held is None:
            return []
        others = [o for o in self.world.object_bodies() if o != held.body]
        return [(held.body, s) for s in (*SUPPORTS, *others)]

    # ------------------------------------------------------------------ motions
    def escape(self, distance_m: float = 0.10) -> None:
        """Back the gripper out along its -x without collision checks when the measured state
        grazes something (the way it came in is free)."""
        self._sync()
        q = self.cell.joint_positions()
        if self.planner.checker.is_free(q, self.held):
            return
        X = self.planner.fk(q)
        with contextlib.suppress(PlanningError):  # a self-collision: the planner's recovery step handles it
            self._run(
                self.planner.line(q, _backed_off(X, distance_m), held=self.held, check_collisions=False)
            )

    def go_home(self) -> None:
        """Plan back to the home configuration (carrying nothing)."""
        q = self.cell.joint_positions()
        if float(np.max(np.abs(q - self.home_q))) < 1e-3:
            return
        self.escape()
        self._sync()
        self._run(self.planner.to_q(self.cell.joint_positions(), self.home_q, None))

    def release_if_holding(self) -> None:
        """Open the gripper and back off if it holds something."""
        if self.cell.gripper_state().holding:
            self.cell.gripper_open()
            self._sync()
            X = self.planner.fk(self.cell.joint_positions())
            with contextlib.suppress(PlanningError):
                back = _backed_off(X, self.config.approach_m)
                self._run(self.planner.line(self.cell.joint_positions(), back, check_collisions=False))
        self.held = None

    def _ik_ok(
        self,
        X: NDArray[np.float64],
        seed: NDArray[np.float64],
        held: HeldObject | None = None,
        allowed: Sequence[Pair] = (),
        free_axis: str | None = None,
        restarts: int = 4,
    ) -> NDArray[np.float64] | None:
        try:
            return self.planner.ik(X, seed, held, free_axis, allowed, restarts=restarts)
        except UnreachableError:
            return None

    def feasible_pick(
        self, exclude: Sequence[NDArray[np.float64]] = (), lift_m: float | None = None
    ) -> Callable[[NDArray[np.float64]], bool]:
        """Feasibility of a grasp: collision-free IK for the pre-grasp, the approach line and the
        grasp, and IK along the lift (``lift_m``, default the config's), for the grasp or its
        :func:`half_turned` twin (the wrist solution that works is remembered for :meth:`pick`)."""
        cfg = self.config
        self._sync()
        allowed = self._object_pairs()
        lift = cfg.lift_m if lift_m is None else lift_m

        def one(X: NDArray[np.float64]) -> NDArray[np.float64] | None:
            q_pre = self._ik_ok(_backed_off(X, cfg.approach_m), self.home_q)
            q = q_pre
            # the approach line too (coarsely): fingers must not graze a wall on the way in
            for frac in (0.6, 0.3, 0.0):
                if q is None:
                    return None
                q = self._ik_ok(_backed_off(X, frac * cfg.approach_m), q, allowed=allowed, restarts=0)
            # and the lift (kinematics only): a grasp near a joint limit may not go up
            for frac in (1 / 3, 2 / 3, 1.0) if lift > 0 else ():
                if q is None:
                    return None
                q = self._ik_q(_lifted(X, frac * lift), q)
            return q_pre if q is not None else None

        def ok(X_WG: NDArray[np.float64]) -> bool:
            if any(np.allclose(X_WG, b, atol=1e-6) for b in exclude):
                return False
            for flip in (False, True) if self.config.half_turn_feasibility else (False,):
                q_pre = one(half_turned(X_WG) if flip else X_WG)
                if q_pre is not None:
                    self._pre_q[_key(X_WG)] = (flip, q_pre)  # pick() plans to this very solution
                    return True
            return False

        return ok

    def _ik_q(self, X: NDArray[np.float64], seed: NDArray[np.float64]) -> NDArray[np.float64] | None:
        """IK without collision checks, from ``seed`` only (a path's kinematic feasibility)."""
        try:
            return self.planner.kinematics.ik(X, seed, restarts=0)
        except UnreachableError:
            return None

    def feasible_display(
        self, X_WO: NDArray[np.float64], cloud: PointCloud | None = None
    ) -> Callable[[NDArray[np.float64]], bool]:
        """Feasibility of a display grasp: pre-grasp, grasp and display pose; with ``cloud``, also
        a closing span within :attr:`ProcedureConfig.max_grasp_span_m`."""
        pick_ok = self.feasible_pick()
        pts = None if cloud is None else np.asarray(cloud.points, dtype=np.float64)

        def ok(X_WG: NDArray[np.float64]) -> bool:
            if pts is not None and self.closing_span(pts, X_WG) > self.config.max_grasp_span_m:
                return False
            if not pick_ok(X_WG):
                return False
            held = self.world.held(X_WG, self.geometry)
            X_disp = self.display_pose(X_WG, X_WO)
            return self._ik_ok(X_disp, self.home_q, held, free_axis="x") is not None

        return ok

    def closing_span(self, points: NDArray[np.float64], X_WG: NDArray[np.float64]) -> float:
        """Extent (m) along the closing axis of the cloud points inside the closing region of ``X_WG``:
        how far apart the pads touch the object (0 when the region is empty)."""
        lo, hi = self.geometry.closing_region
        q = (points - X_WG[:3, 3]) @ X_WG[:3, :3]
        inside = np.all((q >= lo) & (q <= hi), axis=1)
        return float(np.ptp(q[inside, 1])) if np.any(inside) else 0.0

    def stage_obstacles(self) -> NDArray[np.float64]:
        """:func:`stage_obstacle_points` raised by this planner's collision margin."""
        margin = self.planner.checker.config.margin_m
        return stage_obstacle_points(self.layout, margin - self.config.grasp.contact_clearance_m + 0.001)

    def bin_lift_m(self) -> float:
        """Lift out of the bin: the object's bottom clears the wall tops by 3 cm."""
        return max(self.config.lift_m, float(self.layout.bin_inner_size_m[2]) + 0.03)

    def pick(self, name: str, X_WG: NDArray[np.float64], purpose: str, lift_m: float | None = None) -> bool:
        """Approach, close, lift (``lift_m``, default the config's). False (gripper opened, backed
        off) when nothing was held, or (nothing moved) when no approach line could be planned."""
        cfg = self.config
        self._sync()
        self.set_phase(name, f"grasp:{purpose}")
        q = self.cell.joint_positions()
        lift_m = cfg.lift_m if lift_m is None else lift_m
        allowed = self._object_pairs()
        try:
            X_WG, q_pre, approach = self._approach_plan(X_WG, q, lift_m)
        except PlanningError as exc:  # nothing moved yet: the caller tries the next grasp
            self.sink(
                Failure(name, self.cell.time_s(), f"no approach for the {purpose} grasp: {exc}", "retry")
            )
            return False
        self.picked_X = X_WG
        self._run(self.planner.to_q(q, q_pre, None))
        self._run(approach)
        state = self.cell.gripper_close(cfg.grasp_force_n)
        self.grasps_used += 1
        if not state.holding:
            self.sink(
                GraspOutcome(
                    name, self.cell.time_s(), purpose, False, "gripper closed on nothing", state.width_m
                )
            )
            self.cell.gripper_open()
            self._sync()
            back = _backed_off(X_WG, cfg.approach_m)  # out the way it came in, even if a finger grazes
            self._run(
                self.planner.line(self.cell.joint_positions(), back, allowed=allowed, check_collisions=False)
            )
            return False
        X_now = self.planner.fk(self.cell.joint_positions())
        self.held = self.world.held(X_now, self.geometry)
        self._sync()
        self._lift(X_now, lift_m, allowed)
        if not self.cell.gripper_state().holding:
            self.sink(
                GraspOutcome(name, self.cell.time_s(), purpose, False, "object slipped out during the lift")
            )
            self.held = None
            self.cell.gripper_open()
            return False
        self.sink(
            GraspOutcome(name, self.cell.time_s(), purpose, True, "", self.cell.gripper_state().width_m)
        )
        return True

    def _approach_plan(
        self, X_WG: NDArray[np.float64], q: NDArray[np.float64], lift_m: float
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], JointTrajectory]:
        """(grasp pose as executed, pre-grasp q, approach line) for ``X_WG`` or its flipped twin.

        The approach line is planned before the arm moves (a transit never ends where the line
        cannot be done), and the lift after it must be kinematically possible from its end; the
        wrist solution :meth:`feasible_pick` found is tried first.
        """
        allowed = self._object_pairs()
        cached = self._pre_q.get(_key(X_WG))
        order = [(cached[0], cached[1]), (not cached[0], q)] if cached else [(False, q), (True, q)]
        last: Exception | None = None
        for flip, seed in order:
            X = half_turned(X_WG) if flip else X_WG

            def lift_ok(q_end: NDArray[np.float64], X: NDArray[np.float64] = X) -> None:
                self.planner.motion.plan_cartesian(q_end, _lifted(X, lift_m), check_collisions=False)

            try:
                q_pre, approach = self._line_from(
                    _backed_off(X, self.config.approach_m), X, seed, None, allowed, then=lift_ok
                )
                return X, q_pre, approach
            except PlanningError as exc:
                last = exc
        raise PlanningError(f"no approach for the grasp in either wrist turn: {last}")

    def _lift(self, X_now: NDArray[np.float64], lift_m: float, allowed: Sequence[Pair]) -> None:
        """Lift the held object straight up; a line that stalls short (a joint limit) is retried lower:
        the transit that follows starts wherever the lift ended."""
        pairs = [*self._support_pairs(self.held), *allowed, *self._finger_support_pairs()]
        last: PlanningError | None = None
        for frac in (1.0, 0.75, 0.5):
            try:
                traj = self.planner.line(
                    self.cell.joint_positions(), _lifted(X_now, frac * lift_m), held=self.held, allowed=pairs
                )
            except PlanningError as exc:
                last = exc
                continue
            self._run(traj)
            return
        raise PlanningError(f"cannot lift the object: {last}")

    def _line_from(
        self,
        X_start: NDArray[np.float64],
        X_end: NDArray[np.float64],
        seed: NDArray[np.float64],
        held: HeldObject | None,
        allowed: Sequence[Pair],
        tries: int = 4,
        then: Callable[[NDArray[np.float64]], Any] | None = None,
    ) -> tuple[NDArray[np.float64], JointTrajectory]:
        """An IK solution at ``X_start`` from which the straight line to ``X_end`` is collision-free.

        Plans the line before the arm moves there, so a transit never ends where the line
        down (or in) cannot be done; tries the solution nearest ``seed`` first, then others.
        ``then(q_end)`` (raising PlanningError) checks what must follow from the line's end.
        """
        last: Exception | None = None
        kin = self.planner.kinematics
        rng = np.random.default_rng(len(self.breakdown))
        seeds = [seed, self.home_q, *(rng.uniform(kin.lower, kin.upper) for _ in range(max(tries - 2, 0)))]
        for start_seed in seeds[:tries]:
            try:
                q0 = self.planner.ik(X_start, start_seed, held, restarts=4)
                line = self.planner.line(q0, X_end, held=held, allowed=allowed)
                if then is not None:
                    then(line.positions_rad[-1])
                return q0, line
            except PlanningError as exc:
                last = exc
        raise PlanningError(
            f"no collision-free straight line from {np.round(X_start[:3, 3], 3).tolist()}: {last}"
        )

    def put_down(self, name: str, X_WG_place: NDArray[np.float64]) -> None:
        """Carry the held object over ``X_WG_place``, lower it, release, back off."""
        cfg = self.config
        self._sync()
        above = _lifted(X_WG_place, cfg.lift_m)
        allowed = [*self._support_pairs(self.held), *self._object_pairs(), *self._finger_support_pairs()]
        q_above, down = self._line_from(
            above, _lifted(X_WG_place, cfg.place_drop_m), self.cell.joint_positions(), self.held, allowed
        )
        self._run(self.planner.to_q(self.cell.joint_positions(), q_above, self.held))
        self._check_held("the transfer")
        self._run(down)
        self.cell.gripper_open()
        self.held = None
        self._sync()
        self._run(self._retreat())

    def _retreat(self) -> JointTrajectory:
        """The open gripper's way back from a place: along -x of G by ``approach_m``, or, near the
        edge of the arm's reach (the line's last waypoint missed IK by 1.4 mm on the soup can's
        stage place), half or a quarter of that; collision-checked (contact with the object and of
        the fingers with the supports allowed) before any unchecked line (out the way it came in):
        an unchecked full line that ran the arm through a self-collision knocked the cracker box
        0.39 m off the stage."""
        X = self.planner.fk(self.cell.joint_positions())
        allowed = [*self._object_pairs(), *self._finger_support_pairs()]
        errors: list[PlanningError] = []
        for check in (True, False):
            for fraction in (1.0, 0.5, 0.25):
                back = _backed_off(X, fraction * self.config.approach_m)
                try:
                    q = self.cell.joint_positions()
                    if check:
                        return self.planner.line(q, back, allowed=allowed)
                    return self.planner.line(q, back, check_collisions=False)
                except PlanningError as exc:
                    errors.append(exc)
        raise errors[-1]

    def _finger_support_pairs(self) -> list[Pair]:
        """Fingers against the supports: allowed where a grasp or a place ends close to them."""
        return [(sup, f) for sup in SUPPORTS for f in self.planner.config.finger_bodies]

    def _turn_centre(
        self, X_WG: NDArray[np.float64], X_WO: NDArray[np.float64]
    ) -> NDArray[np.float64] | None:
        """The vertical Alg. 3 turns about: the grasp centre (None), or the object's centre when the
        grasp holds it far from it (a rim, a handle), so the turned object lands where it stood."""
        off = float(np.linalg.norm(self._held_centre_xy(X_WG) - X_WO[:2, 3]))
        return X_WO[:3, 3].copy() if off > self.config.off_centre_grasp_m else None

    def place_on_stage(
        self,
        name: str,
        X_WG_pick: NDArray[np.float64],
        bottom_z: float,
        centre_xy: NDArray[np.float64] | None = None,
    ) -> None:
        """Put the object picked with ``X_WG_pick`` on the stage centre, as it stood.

        The grasp centre goes to the stage centre, or the object's centre ``centre_xy`` (as seen
        at the pick) when the grasp holds it far from it (a bowl by its rim)."""
        self.set_phase(name, "to_stage")
        drop = X_WG_pick[2, 3] - bottom_z  # G height above the object's bottom at the pick
        place = X_WG_pick.copy()
        held = self._held_centre_xy(X_WG_pick)
        if centre_xy is not None and float(np.linalg.norm(held - centre_xy)) > self.config.off_centre_grasp_m:
            held = np.asarray(centre_xy, dtype=np.float64)
        place[:2, 3] += np.asarray(self.layout.stage_center_xy_m) - held
        place[2, 3] = self.layout.stage_top_z_m + drop
        self.put_down(name, place)

    def _held_centre_xy(self, X_WG: NDArray[np.float64]) -> NDArray[np.float64]:
        return (X_WG @ np.append(self.geometry.grasp_center_G(), 1.0))[:2]

    # ------------------------------------------------------------------ display
    def object_frame(self, cloud: PointCloud) -> NDArray[np.float64]:
        """``X_WO`` of the scan: world-aligned, at the cloud's centroid."""
        return make_pose(np.eye(3), cloud.points.mean(axis=0))

    def display_pose(
        self,
        X_WG: NDArray[np.float64],
        X_WO: NDArray[np.float64],
        approach_W: NDArray[np.float64] | None = None,
    ) -> NDArray[np.float64]:
        """Gripper pose presenting the object held by ``X_WG`` at the display point.

        The approach axis points down for top-ish grasps and across the camera's view
        (±y) otherwise, so the wrist turn rotates the object about an axis perpendicular
        to the optical axis; the turn about G's x is left to IK (``free_axis='x'``).
        ``approach_W`` overrides the approach axis (a regrasp shows a top grasp's object
        upside down, approach up, so that the camera, which looks down, sees its bottom).
        """
        x = self.display_approach(X_WG) if approach_W is None else np.asarray(approach_W, dtype=np.float64)
        x = x / np.linalg.norm(x)
        y = np.cross(np.array([0.0, 0.0, 1.0]) if abs(x[2]) < 0.5 else np.array([1.0, 0.0, 0.0]), x)
        y /= np.linalg.norm(y)
        R = np.stack([x, y, np.cross(x, y)], axis=1)
        p_G_centre = (invert(X_WG) @ X_WO)[:3, 3]
        point = np.asarray(self.display_point(), dtype=np.float64)
        return make_pose(R, point - x * p_G_centre[0])

    def display_approach(
        self, X_WG: NDArray[np.float64], tilt_deg: float | None = None
    ) -> NDArray[np.float64]:
        """The default display approach axis of a grasp: down for top-ish grasps, else ±y of W,
        turned toward the display camera by ``tilt_deg`` (default
        :attr:`ProcedureConfig.side_display_tilt_deg`; the object's far side, which faces along the
        turning axis, is then seen too)."""
        a = X_WG[:3, 0]
        if a[2] < -0.5:
            return np.array([0.0, 0.0, -1.0])
        side = np.array([0.0, 1.0 if a[1] >= 0 else -1.0, 0.0])
        tilt = float(np.deg2rad(self.config.side_display_tilt_deg if tilt_deg is None else tilt_deg))
        z_C = self.cell.cameras()[self.config.display_camera].X_WC[:3, 2]
        toward = -np.array([z_C[0], z_C[1], 0.0])
        toward -= (toward @ side) * side
        n = float(np.linalg.norm(toward))
        if tilt == 0.0 or n < 1e-6:
            return side
        out = np.cos(tilt) * side + np.sin(tilt) * toward / n
        return out / np.linalg.norm(out)

    def display_approach_options(self, X_WG: NDArray[np.float64]) -> list[NDArray[np.float64]]:
        """The ways a pair grasp may be shown, its default display first: a side grasp also tilted
        toward the camera by each of :attr:`ProcedureConfig.pair_side_tilts_deg`, a top grasp also
        turned bottom-up toward it (:meth:`bottom_display_approaches` with the regrasps' tilts)."""
        default = self.display_approach(X_WG)
        out = [default]
        if default[2] < -0.5:
            out += self.bottom_display_approaches(
                tuple(np.deg2rad(self.config.regrasp.bottom_display_tilts_deg))
            )
        else:
            out += [self.display_approach(X_WG, t) for t in self.config.pair_side_tilts_deg]
        keep: list[NDArray[np.float64]] = []
        for a in out:  # a tilt of 0 (or the config's own) repeats the default
            if all(float(a @ b) < 1.0 - 1e-9 for b in keep):
                keep.append(a)
        return keep

    def bottom_display_approaches(self, tilts_rad: tuple[float, ...]) -> list[NDArray[np.float64]]:
        """Display approach axes that turn a top grasp's object bottom (+x of G) toward the display
        camera: pointing at the camera horizontally, tilted down by each of ``tilts_rad`` (the
        camera looks down; the bottom stays visible while it faces less than 90° away from it)."""
        z_C = self.cell.cameras()[self.config.display_camera].X_WC[:3, 2]
        toward = -np.array([z_C[0], z_C[1], 0.0])
        n = float(np.linalg.norm(toward))
        if n < 1e-6:
            return []
        toward /= n
        return [np.cos(t) * toward + np.array([0.0, 0.0, -np.sin(t)]) for t in tilts_rad]

    def display_reachable(
        self, X_WG: NDArray[np.float64], X_WO: NDArray[np.float64], approach_W: NDArray[np.float64]
    ) -> bool:
        """Collision-free IK of the display pose with approach ``approach_W`` for the object held by
        ``X_WG`` (the pick's own feasibility is checked apart)."""
        held = self.world.held(X_WG, self.geometry)
        X_disp = self.display_pose(X_WG, X_WO, approach_W)
        return self._ik_ok(X_disp, self.home_q, held, free_axis="x") is not None

    def display_point(self) -> tuple[float, float, float]:
        cam = self.cell.cameras()[self.config.display_camera]
        d = self.config.display_distance_m
        return tuple(cam.X_WC[:3, 3] + d * cam.X_WC[:3, 2])  # type: ignore[return-value]

    def display_grasp(
        self,
        name: str,
        k: int,
        X_WG: NDArray[np.float64],
        X_WO: NDArray[np.float64],
        cloud: PointCloud,
        writer: ScanDatasetWriter,
        flipped: bool,
        approach_W: NDArray[np.float64] | None = None,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Grasp ``k``: pick, display with capture, place (flipped). Retries with next-best grasps.

        ``approach_W`` is the display approach axis (default :meth:`display_approach`).
        Returns the grasp used and the object's pose after the place.
        """
        cfg = self.config
        tried: list[NDArray[np.float64]] = []
        X = X_WG
        for attempt in range(cfg.max_grasp_attempts):
            if self.pick(name, X, f"display_{k}"):
                X = self.picked_X  # the grasp as executed (maybe its half-turned twin)
                X_GO = invert(X) @ X_WO
                n_before = writer.n_frames
                try:
                    self._display(name, k, X, X_GO, writer, approach_W if attempt == 0 else None)
                except GraspError:
                    if writer.n_frames > n_before:  # its frames are in the dataset: say what they show
                        writer.meta.grasps.append(
                            {
                                "index": k,
                                "X_WG": X.tolist(),
                                "X_GO_estimate": self._measured_offset(k, X_GO).tolist(),
                                "attempts": attempt + 1,
                                "completed": False,
                            }
                        )
                    raise
                X_GO_kinematic = X_GO
                X_GO = self._measured_offset(k, X_GO)
                X_WO = X @ X_GO
                X_place = place_flipped_pose(X, self.geometry, self._turn_centre(X, X_WO)) if flipped else X
                entry = {
                    "index": k,
                    "X_WG": X.tolist(),
                    "X_GO_estimate": X_GO.tolist(),
                    # X_WG^-1 X_WO of the stage estimate, before the display's in-hand correction
                    "X_GO_kinematic": X_GO_kinematic.tolist(),
                    "attempts": attempt + 1,
                }
                self.set_phase(name, "place_flipped" if flipped else "place", k)
                try:
                    try:
                        self.put_down(name, X_place)
                    except PlanningError:
                        if not flipped:
                            raise
                        X_place = X
                        self.put_down(name, X_place)
                except (GraspError, PlanningError):
                    # the display's frames are in the dataset: its grasp is recorded, without a place
                    writer.meta.grasps.append({**entry, "placed": False})
                    raise
                writer.meta.grasps.append({**entry, "X_WG_place": X_place.tolist()})
                return X, X_place @ invert(X) @ X_WO
            tried.append(X)
            self.retries += 1
            X = self._alternative(name, X, tried, X_WO)
        raise GraspError(f"display grasp {k} failed {cfg.max_grasp_attempts} times")

    def _measured_offset(self, k: int, X_GO: NDArray[np.float64]) -> NDArray[np.float64]:
        """Grasp ``k``'s ``X_GO`` as the display measured it (the map's in-hand correction from the
        first frames, when it was accepted), else the kinematic estimate."""
        if self.tracker is None:
            return X_GO
        res = self.tracker.finish_grasp(k)
        if res is not None:
            self.extra.setdefault("inhand_alignment", []).append(
                {
                    "grasp": k,
                    "accepted": res.accepted,
                    "translation_mm": round(res.translation_m * 1e3, 2),
                    "rotation_deg": round(float(np.degrees(res.rotation_rad)), 2),
                    "fitness": [round(res.fitness_before, 3), round(res.fitness_after, 3)],
                    "reason": res.reason,
                }
            )
        return self.tracker.grasp_offset(k, X_GO)

    def _alternative(
        self,
        name: str,
        X_failed: NDArray[np.float64],
        tried: list[NDArray[np.float64]],
        X_WO: NDArray[np.float64],
    ) -> NDArray[np.float64]:
        """The next-best feasible candidate with a similar approach axis to the failed one."""
        if self.last_scored is None:
            raise GraspError("no alternative grasp candidates")
        ok = self.feasible_display(X_WO, self.last_cloud)
        X_all = self.last_scored.candidates.X_WG
        for i in self.last_scored.order()[:200]:
            Xi = X_all[i]
            if abs(float(Xi[:3, 0] @ X_failed[:3, 0])) < 0.8 or any(
                np.allclose(Xi, t, atol=1e-6) for t in tried
            ):
                continue
            if ok(Xi):
                self.sink(
                    GraspsChosen(name, self.cell.time_s(), "retry", [Xi], [float(self.last_scored.cost[i])])
                )
                return Xi
        raise GraspError("no feasible alternative grasp")

    def _display(
        self,
        name: str,
        k: int,
        X_WG: NDArray[np.float64],
        X_GO: NDArray[np.float64],
        writer: ScanDatasetWriter,
        approach_W: NDArray[np.float64] | None = None,
    ) -> None:
        cfg = self.config
        self.set_phase(name, "to_display", k)
        X_disp = self.display_pose(X_WG, X_WG @ X_GO, approach_W)
        self._sync()
        q_disp = self.planner.centred_wrist(
            self.planner.ik(X_disp, self.cell.joint_positions(), self.held, free_axis="x")
        )
        self._run(self.planner.to_q(self.cell.joint_positions(), q_disp, self.held))
        self._check_held("the move to the display pose")
        sweep = self.planner.sweep(self.cell.joint_positions(), self.held)
        self.set_phase(name, "display", k)

        def on_frame(frame: RGBDFrame, q: NDArray[np.float64]) -> None:
            rec = FrameRecord(
                0,
                frame.time_s,
                q.tolist(),
                self.planner.fk(q).tolist(),
                self.cell.gripper_state().width_m,
                k,
                "display",
            )
            gt = self.ground_truth(frame.camera, self.held) if self.ground_truth else None
            if gt is not None:
                writer.add_frame(
                    frame.rgb, frame.depth_m, rec, gt_X_WO=gt[0], gt_object_mask=gt[1], gt_gripper_mask=gt[2]
                )
            else:
                writer.add_frame(frame.rgb, frame.depth_m, rec)
            if self.tracker is not None:
                self.tracker.update(
                    frame.depth_m, frame.time_s, np.asarray(rec.X_WG), X_GO, rec.gripper_width_m, k
                )
            imgs = (frame.rgb, frame.depth_m) if cfg.write_frames_to_events else (None, None)
            self.sink(FrameCaptured(name, frame.time_s, writer.n_frames - 1, k, *imgs))

        self._run(sweep, capture_camera=cfg.display_camera, capture_hz=cfg.capture_hz, on_frame=on_frame)
        if not self.cell.gripper_state().holding:
            raise GraspError(f"the object fell during display {k}")

    # ------------------------------------------------------------------ re-registration, output
    def reregister(
        self, name: str, cloud0: PointCloud, cloud1: PointCloud, X_WG_next: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], bool]:
        """Register the first stage cloud to the new one (4.3.2): the object's motion, the next grasp
        moved with it when the object moved beyond the thresholds, and whether it did."""
        self.set_phase(name, "reregister")
        res = register(cloud0, cloud1, X_prior=np.eye(4))
        X_next, moved = shift_grasp_if_moved(
            X_WG_next, res.X_motion, self.config.moved_translation_m, self.config.moved_rotation_rad
        )
        self.extra["reregister_fitness"] = float(res.fitness)
        self.extra["reregister_method"] = res.method
        self.extra["moved"] = bool(moved)
        self.extra["reregister_motion"] = np.asarray(res.X_motion).tolist()
        return res.X_motion, X_next, moved

    def register_to(
        self, name: str, cloud_prev: PointCloud, cloud: PointCloud, X_prior: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """The object's motion from ``cloud_prev`` to ``cloud`` (``X_prior``: the motion the robot expects)."""
        self.set_phase(name, "reregister")
        res = register(cloud_prev, cloud, X_prior=X_prior)
        self.extra.setdefault("regrasp_registration_fitness", []).append(float(res.fitness))
        return res.X_motion

    def locate(
        self,
        name: str,
        cloud: PointCloud,
        X_WO_expected: NDArray[np.float64],
        cloud_prev: PointCloud,
        X_WO_prev: NDArray[np.float64],
    ) -> NDArray[np.float64]:
        """``X_WO`` of the object re-observed as ``cloud`` before a regrasp.

        The object model the displays built (:meth:`CoverageTracker.model_points`: every side, in
        O at the measured grasp offsets) is placed at ``X_WO_expected`` (the place the robot just
        made) and registered to ``cloud``: after Alg. 3's flip the stage cameras see faces the
        previous stage cloud does not hold, the model holds them. When that is rejected (or there
        is no model), ``cloud_prev`` (at ``X_WO_prev``) is registered with the expected motion as
        prior, as before."""
        self.set_phase(name, "reregister")
        if self.tracker is not None:
            model = PointCloud(transform_points(X_WO_expected, self.tracker.model_points()))
            try:
                res = register(model, cloud, X_prior=np.eye(4))
            except RegistrationError as exc:
                self.extra.setdefault("regrasp_registration", []).append({"model": str(exc)})
            else:
                # a flipped object may not rest flat (leaning on the stage's edge): 6-DoF from there
                free_cfg = RegistrationConfig(planar=False, raise_on_reject=False)
                free = register(model, cloud, free_cfg, X_prior=res.X_motion)
                if free.reliable and free.target_fitness > res.target_fitness:
                    res = free
                self.extra.setdefault("regrasp_registration", []).append(
                    {"model": True, "fitness": round(float(res.target_fitness), 3), "method": res.method}
                )
                return res.X_motion @ X_WO_expected
        X_motion = self.register_to(name, cloud_prev, cloud, X_WO_expected @ invert(X_WO_prev))
        return X_motion @ X_WO_prev

    def to_output_bin(self, name: str, cloud: PointCloud) -> None:
        """Stable grasp (4.5.1) from the stage, carry to the output bin, release."""
        self.set_phase(name, "to_output_bin")
        cloud = voxel_downsample(cloud, self.config.grasp_voxel_m)
        obstacles = self.stage_obstacles()
        cands = generate_candidates(cloud, self.config.grasp, self.geometry, obstacles=obstacles)
        sel = select_stable_grasp(
            cloud,
            self.config.grasp,
            self.geometry,
            feasible=self.feasible_pick(),
            candidates=cands,
            obstacles=obstacles,
        )
        self.sink(GraspsChosen(name, self.cell.time_s(), "stable", [sel.grasp.X_WG], [sel.grasp.cost]))
        if not self.pick(name, sel.grasp.X_WG, "stable"):
            raise GraspError("could not pick the object for the output bin")
        self.drop_into_output_bin(name, self.picked_X, cloud)

    def drop_into_output_bin(self, name: str, X_WG_pick: NDArray[np.float64], cloud: PointCloud) -> None:
        """Carry the held object over the output bin and let go a little above the rim."""
        cfg = self.config
        centre = cloud.points.mean(axis=0)
        rim_z = self.layout.bin_floor_z_m + float(self.layout.bin_inner_size_m[2])
        dz = rim_z - float(cloud.points[:, 2].min())  # the object's bottom at the rim ...
        # the grasp's own orientation over the bin centre first; then the object turned about the
        # vertical (another wrist solution); then drop points a quarter of the bin off its centre
        ix, iy = (float(v) / 4 for v in self.layout.bin_inner_size_m[:2])
        offsets = ((0.0, 0.0), (-ix, 0.0), (ix, 0.0), (0.0, -iy), (0.0, iy))
        self._sync()
        last: PlanningError | None = None
        traj: JointTrajectory | None = None
        for i, X in enumerate(drop_poses(X_WG_pick, centre, self.layout.output_bin_center_xy_m, offsets)):
            for clearance in (0.03, 0.07, 0.12):  # ... and this much above it
                try:
                    traj, _ = self.planner.to_pose(
                        self.cell.joint_positions(), _lifted(X, dz + clearance), self.held
                    )
                    self.extra["output_bin_drop_pose"] = i
                    break
                except PlanningError as exc:
                    last = exc
            if traj is not None:
                break
        if traj is None:
            raise PlanningError(f"cannot reach over the output bin (any turn or drop point): {last}")
        self._run(traj)
        self._check_held("the transfer to the output bin")
        self.cell.gripper_open()
        self.held = None
        self._sync()
        X_now = self.planner.fk(self.cell.joint_positions())
        self._run(
            self.planner.line(self.cell.joint_positions(), _lifted(X_now, cfg.lift_m), check_collisions=False)
        )

"""The per-object scan procedure and the bin-to-bin loop (thesis 4.2-4.5, Method 2).

For each object until the input bin is empty::

    bin pick -> stage -> observe -> pair grasps -> grasp 1 -> display -> place
             -> observe, shift -> grasp 2 -> display -> place flipped -> pick -> output bin

Grasps come from the cameras' clouds (:mod:`robot.perception`, :mod:`robot.grasping`);
every grasp is checked for kinematic feasibility (collision-free IK for the pre-grasp,
the grasp and the display pose) before it is chosen. A failed grasp (the gripper
closes on nothing, the object falls) is detected from the gripper's measured width
and retried with the next-best feasible grasp; an object that cannot be handled is
marked failed with a reason and the loop goes on with the next one.

The procedure emits :mod:`robot.events` and writes one ScanDataset per object with
the frames of all displays (``grasp_index`` 0, 1, ...). Units: m, rad, s; poses
``X_WG`` of the gripper frame G in the world W. The object frame O of a scan is the
world-aligned frame at the centroid of the object's first stage cloud; later object
poses come from registering clouds (``X_WO_k = X_motion @ X_WO_k-1``).

Sub-steps (motions, display, placing) are in :mod:`robot.procedure_steps`.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from recon.dataset import ScanDatasetWriter, ScanMeta
from robot.arm_planner import ArmPlanner
from robot.cell import Cell
from robot.coverage_predict import DisplayModel
from robot.coverage_tracking import CoverageTracker, RegraspConfig
from robot.display_choice import choose_display, plan_pair_displays
from robot.errors import GraspError, PlanningError, ScancellError
from robot.events import CloudObserved, EventSink, Failure, GraspsChosen, ObjectFinished
from robot.grasping import (
    CandidateSet,
    FeasibleFn,
    GraspConfig,
    GraspPair,
    NoGraspError,
    ScoredGrasps,
    closing_region_mask,
    generate_candidates,
    select_bin_pick_grasp,
    select_grasp_pair,
)
from robot.grasping.config import DisplayMethod
from robot.grasping.selection import score_individual, select_sequential_grasp, verticality
from robot.perception import CloudConfig, WorkspaceLayout, observe_bin, observe_stage, support_points
from robot.pointcloud import PointCloud, voxel_downsample
from robot.procedure_steps import GroundTruthHook, Steps
from robot.registration import RegistrationError
from robot.transforms import invert
from robot.world_model import WorldModel


@dataclass
class ProcedureConfig:
    """Settings of the scan loop."""

    grasp: GraspConfig = field(default_factory=GraspConfig)
    """Candidate sampling, costs, filters and the display-grasp method (``pair`` or ``sequential``)."""
    cloud: CloudConfig = field(default_factory=CloudConfig)
    """How planning clouds are made."""
    stage_cameras: tuple[str, ...] = ("scan", "stage_left", "stage_right")
    """Cameras that observe the object on the stage."""
    bin_camera: str = "bin"
    """Camera over the input bin."""
    display_camera: str = "scan"
    """Camera that records the displays."""
    display_distance_m: float = 0.57
    """The object is shown this far along the display camera's optical axis (m)."""
    capture_hz: float = 30.0
    """Capture rate during a display (Hz of cell time)."""
    grasp_force_n: float = 40.0
    """Grip force (N)."""
    approach_m: float = 0.10
    """Distance of the pre-grasp behind a grasp, along -x of G."""
    lift_m: float = 0.12
    """Height of the lift after a grasp."""
    place_drop_m: float = 0.006
    """Gap left under an object when it is put down (m)."""
    max_grasp_attempts: int = 3
    """Tries per grasp (the next-best feasible grasp after a failure)."""
    max_bin_attempts: int = 3
    """Tries to pick one object from the bin."""
    bin_top_band_m: float = 0.02
    """Bin picks are planned on the points within this distance of a cluster's top."""
    moved_translation_m: float = 0.01
    """Re-registration: the second grasp follows the object when it moved more than this ..."""
    moved_rotation_rad: float = float(np.deg2rad(10.0))
    """... or turned more than this."""
    place_flipped: bool = True
    """Place after the second display turned 180° about the vertical (Alg. 3)."""
    grasp_voxel_m: float = 0.006
    """Voxel size of the cloud grasp candidates are evaluated against (coarser than the observed
    cloud, which the confidence map and registration use at full resolution)."""
    max_grasp_span_m: float = 0.096
    """Display grasps whose pads would touch the cloud farther apart than this (m) are not used: near
    the 110 mm stroke the pads meet only the object's edges and it turns in the fingers (the l_block
    held across its 100 mm length turned during the display and fell in the next one). 0.092 once
    changed the box's (90 mm) display pair enough that the box + can loop regressed."""
    off_centre_grasp_m: float = 0.02
    """A grasp whose centre lies farther than this (m, horizontally) from the object's centre holds
    it off-centre (a rim, a handle): the stage place and Alg. 3's turn use the object's centre."""
    half_turn_feasibility: bool = True
    """Count a candidate feasible when only its half-turned twin (about x) is: more candidates, but
    different pairs than the public code's. Off: the twin is only tried when a chosen grasp's
    approach line or lift fails (:meth:`Steps.pick`)."""
    max_feasibility_checks: int = 250
    """Display-grasp candidates checked for feasibility, best first."""
    feasible_pool: int = 80
    """Feasible candidates collected before the pair is chosen among them."""
    pair_max_abs_dot: float = 0.2
    """When the pool's pair has |x_1 . x_2| above this, pairs within it are searched among all
    filtered candidates (lazy feasibility in pair-cost order) and the best feasible one is used."""
    pair_relaxed_abs_dots: tuple[float, ...] = (0.4, 0.6)
    """When no feasible pair lies within ``pair_max_abs_dot``, these looser bounds are tried in turn
    (only those below the pool pair's own |x_1 . x_2|)."""
    tilted_y_rotations_deg: tuple[float, ...] = (-40.0, -20.0, 20.0, 40.0)
    """When no pair within any bound is found, candidates are generated again with these rotations
    about y (the approach tilted across the pads, deg; the thesis' grid uses none) and searched
    the same way (empty: off). Low, flat objects (the l_block, 40 mm) have no feasible side grasp."""
    perpendicular_checks: int = 150
    """Most extra feasibility checks that search may make."""
    perpendicular_candidates: int = 1500
    """That search pairs the best-ranked this many filtered candidates (more than Method 2's
    ``max_pair_candidates``: the perpendicular feasible ones may rank low individually)."""
    side_display_tilt_deg: float = 0.0
    """Side grasps are displayed with the approach axis turned this far from ±y of W toward the
    display camera (deg), so that the object's far side, which faces along the turning axis and is
    otherwise seen edge-on only, shows too (0: across the camera's view, as in the thesis)."""
    pair_display_choice: bool = True
    """Choose each pair display's approach among :meth:`Steps.display_approach_options` by the
    coverage predicted after the pair (:mod:`robot.display_choice`); off: the default display."""
    pair_side_tilts_deg: tuple[float, ...] = (30.0, -30.0)
    """Tilts toward the camera (deg; negative: away from it) a side grasp's display may use besides
    its default: toward shows the far (fingertip) side, away the side next to the palm."""
    second_grasp_min_dot: float = 0.9
    """The second grasp may be re-chosen after the first display among candidates whose approach
    axis is within this cosine of the planned one's (:meth:`ScanProcedure._second_grasp`)."""
    second_grasp_candidates: int = 300
    """Best-ranked such candidates predicted."""
    second_grasp_checks: int = 20
    """Most feasibility checks spent on replacing the planned second grasp."""
    pair_display_min_gain: float = 0.005
    """A non-default display is used only when predicted to beat the default by this fraction."""
    regrasp: RegraspConfig = field(default_factory=RegraspConfig)
    """Uncertainty-based regrasps (Method 2.5) and the confidence map."""
    write_frames_to_events: bool = False
    """Attach images to FrameCaptured events (the console's live view)."""


def _abs_dot(X_a: NDArray[np.float64], X_b: NDArray[np.float64]) -> float:
    """|x_a . x_b| of two grasps' approach axes."""
    return float(abs(X_a[:3, 0] @ X_b[:3, 0]))


def centred_on_top(X_WG: NDArray[np.float64], top: PointCloud) -> NDArray[np.float64]:
    """A top-down bin-pick grasp moved horizontally onto the centroid of the cluster's top band,
    so the fingers close across the middle of the object, not on a chord (vertical grasps only)."""
    if float(-X_WG[2, 0]) < 0.9 or len(top) == 0:
        return X_WG
    out = X_WG.copy()
    out[:2, 3] = top.points[:, :2].mean(axis=0)
    return out


def _holds_fewer(X_new: NDArray[np.float64], X_old: NDArray[np.float64], points: NDArray[np.float64]) -> bool:
    """Whether ``X_new`` has fewer than half the points of ``X_old`` in its closing region."""
    n_old = int(closing_region_mask(X_old, points).sum())
    return int(closing_region_mask(X_new, points).sum()) < 0.5 * n_old


def approach_bucket(X_WG: NDArray[np.float64]) -> int:
    """Which of six directions (+-x, +-y, +-z of W) a grasp's approach axis is closest to."""
    a = X_WG[:3, 0]
    k = int(np.argmax(np.abs(a)))
    return 2 * k + int(a[k] < 0)


def reaches_around(X_WG: NDArray[np.float64], base_xy: tuple[float, float] = (0.0, 0.0)) -> bool:
    """True for a grasp approaching the object from its far side, toward the arm's base: the arm
    would have to reach around the object (cheap rejection before IK)."""
    a = X_WG[:2, 0]
    to_base = np.asarray(base_xy) - X_WG[:2, 3]
    n = float(np.linalg.norm(to_base))
    return n > 1e-6 and float(a @ to_base) / n > 0.7


@dataclass
class ObjectReport:
    """The outcome of one object."""

    name: str
    outcome: str
    """``scanned`` or ``failed``."""
    grasps_used: int
    retries: int
    sim_s: float
    dataset_dir: Path | None
    reason: str = ""
    breakdown_s: dict[str, float] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)


class ScanProcedure:
    """Runs the loop on a cell. ``world`` feeds the planner's collision model; ``ground_truth``
    (simulator only) adds true poses and masks under each dataset's ``ground_truth/``."""

    def __init__(
        self,
        cell: Cell,
        planner: ArmPlanner,
        world: WorldModel,
        layout: WorkspaceLayout,
        out_dir: Path | str,
        config: ProcedureConfig | None = None,
        sink: EventSink | None = None,
        ground_truth: GroundTruthHook | None = None,
    ) -> None:
        self.cell = cell
        self.config = config or ProcedureConfig()
        self.layout = layout
        self.out_dir = Path(out_dir)
        self.sink: EventSink = sink or (lambda e: None)
        self.steps = Steps(cell, planner, world, layout, self.config, self.sink, ground_truth)
        self.home_q = cell.joint_positions()
        self.reports: list[ObjectReport] = []
        self._skipped_xy: list[NDArray[np.float64]] = []

    # ------------------------------------------------------------------------- the loop
    def run(self, max_objects: int | None = None) -> list[ObjectReport]:
        """Scan objects from the input bin until it is empty (or ``max_objects`` were handled)."""
        cfg = self.config
        while max_objects is None or len(self.reports) < max_objects:
            clusters, bin_cloud = observe_bin(self.cell, self.layout, cfg.bin_camera, cfg.cloud)
            clusters = [c for c in clusters if not self._was_skipped(c)]
            self.sink(CloudObserved("", self.cell.time_s(), "bin", bin_cloud.points, bin_cloud.colors))
            if not clusters:
                break
            target = max(clusters, key=lambda c: float(c.points[:, 2].max()))  # the top of the pile first
            name = f"object_{len(self.reports):03d}"
            report = self.scan_one(name, target, bin_cloud)
            self.reports.append(report)
            if report.outcome == "failed" and report.extra.get("left_in_bin"):
                self._skipped_xy.append(target.points[:, :2].mean(axis=0))
        return self.reports

    def _was_skipped(self, cluster: PointCloud) -> bool:
        c = cluster.points[:, :2].mean(axis=0)
        return any(float(np.linalg.norm(c - s)) < 0.03 for s in self._skipped_xy)

    # ------------------------------------------------------------------------- one object
    def scan_one(self, name: str, cluster: PointCloud, bin_cloud: PointCloud) -> ObjectReport:
        """Bin pick, two displays, output bin. Never raises for a bad object: returns a failed report."""
        st = self.steps
        st.begin_object(name)
        t0 = self.cell.time_s()
        writer: ScanDatasetWriter | None = None
        dataset: Path | None = None
        try:
            self._bin_to_stage(name, cluster, bin_cloud)
            cloud0 = self._observe(name)
            X_WO = st.object_frame(cloud0)
            cam = self.cell.cameras()[self.config.display_camera]
            st.tracker = CoverageTracker(cloud0, X_WO, cam, self.config.regrasp, self.sink, name, st.geometry)
            X_WG_first, X_WG_second = self._pair(name, cloud0, X_WO)
            writer = self._open_dataset(name)
            self._initial_observation(writer, cloud0, X_WO)
            X_WO0 = X_WO
            approach = self._pair_display(name, 0, X_WG_first, X_WO, X_WG_second)
            st.display_grasp(name, 0, X_WG_first, X_WO, cloud0, writer, flipped=False, approach_W=approach)
            cloud1 = self._observe(name)
            X_WG_planned = X_WG_second
            X_motion, X_WG_second, _ = st.reregister(name, cloud0, cloud1, X_WG_second)
            X_WO = X_motion @ X_WO0  # the motion is cloud0's (the in-hand push of grasp 0 included)
            X_WO_before = X_WO
            X_WG_second = self._second_grasp(
                name, X_WG_second, X_WG_second @ invert(X_WG_planned), X_WG_first, X_WO, cloud1
            )
            approach = self._pair_display(name, 1, X_WG_second, X_WO)
            _, X_WO = st.display_grasp(
                name,
                1,
                X_WG_second,
                X_WO,
                cloud1,
                writer,
                flipped=self.config.place_flipped,
                approach_W=approach,
            )
            st.tracker.observed_after_pair = st.tracker.observed
            st.tracker.save(writer.stage, "coverage_after_pair.npz")
            self._regrasps(name, writer, cloud1, X_WO_before, X_WO)
            writer.meta.extra["coverage"] = st.tracker.summary()
            st.tracker.save(writer.stage)
            st.extra.update(
                observed_after_pair=st.tracker.observed_after_pair,
                observed_final=st.tracker.observed,
                display_grasps=len(writer.meta.grasps),
            )
            writer.meta.timings = dict(st.breakdown)
            dataset = writer.close()
            self._to_output_bin(name)
            report = ObjectReport(
                name,
                "scanned",
                st.grasps_used,
                st.retries,
                self.cell.time_s() - t0,
                dataset,
                breakdown_s=dict(st.breakdown),
                extra=dict(st.extra),
            )
        except (ScancellError, ValueError) as exc:
            if writer is not None and dataset is None:
                writer.abort()
            left_in_bin = st.phase in ("bin_pick",)
            self.sink(Failure(name, self.cell.time_s(), f"{type(exc).__name__}: {exc}", "skip"))
            recovered = left_in_bin or self._clear_stage(name)
            report = ObjectReport(
                name,
                # the displays were recorded: the scan counts even if the object missed the output bin
                "scanned" if dataset is not None else "failed",
                st.grasps_used,
                st.retries,
                self.cell.time_s() - t0,
                dataset,
                reason=str(exc),
                breakdown_s=dict(st.breakdown),
                extra={**st.extra, "left_in_bin": left_in_bin, "stage_cleared": recovered},
            )
        self.sink(
            ObjectFinished(
                name,
                self.cell.time_s(),
                report.outcome,
                report.grasps_used,
                report.retries,
                report.sim_s,
                str(report.dataset_dir) if report.dataset_dir else None,
                report.reason,
                report.breakdown_s,
                report.extra,
            )
        )
        try:
            st.go_home()
        except (ScancellError, ValueError) as exc:
            self.sink(Failure(name, self.cell.time_s(), f"could not return home: {exc}", "continue"))
        return report

    def _observe(self, name: str) -> PointCloud:
        st = self.steps
        st.set_phase(name, "observe")
        st.go_home()
        cloud = observe_stage(self.cell, self.layout, self.config.stage_cameras, self.config.cloud)
        self.sink(CloudObserved(name, self.cell.time_s(), "stage", cloud.points, cloud.colors))
        if len(cloud) < 50:
            raise GraspError(f"only {len(cloud)} points of the object were seen on the stage")
        return cloud

    def _bin_to_stage(self, name: str, cluster: PointCloud, bin_cloud: PointCloud) -> None:
        st, cfg = self.steps, self.config
        st.set_phase(name, "bin_pick")
        ext = np.ptp(cluster.points[:, :2], axis=0)
        # wider than the stroke everywhere: only a rim or a handle can be grasped (bowls, mugs)
        too_wide = float(ext.min()) > st.geometry.max_opening_m - 0.005
        walls = support_points(self.layout, "input")
        if len(bin_cloud):
            near = np.linalg.norm(bin_cloud.points[:, None, :2] - cluster.points[None, ::20, :2], axis=2).min(
                axis=1
            )
            others = np.vstack([bin_cloud.points[near > 0.02], walls])
        else:
            others = walls
        bad: list[NDArray[np.float64]] = []
        for attempt in range(cfg.max_bin_attempts):
            # The bin camera sees the top and one side: the side would pull the flattened cloud's
            # centre toward the camera, so candidates come from the top band only (4.5.1's
            # flattening of it) and the whole cluster is an obstacle the fingers must clear.
            top = cluster.select(cluster.points[:, 2] > cluster.points[:, 2].max() - cfg.bin_top_band_m)
            try:
                sel = select_bin_pick_grasp(
                    top,
                    cfg.grasp,
                    st.geometry,
                    obstacles=np.vstack([others, cluster.points]),
                    feasible=st.feasible_pick(exclude=bad, lift_m=st.bin_lift_m()),
                )
            except NoGraspError as exc:
                if too_wide:
                    raise GraspError(
                        f"object is {ext.min() * 1e3:.0f} mm across its narrowest side, the gripper opens "
                        f"{st.geometry.max_opening_m * 1e3:.0f} mm, and no rim or handle grasp was found"
                    ) from exc
                raise
            X_pick = centred_on_top(sel.grasp.X_WG, top)
            if _holds_fewer(X_pick, sel.grasp.X_WG, top.points):
                X_pick = (
                    sel.grasp.X_WG
                )  # a rim grasp stays on the rim: centred on a hollow object it closes on nothing
            if not np.allclose(X_pick, sel.grasp.X_WG) and not st.feasible_pick(
                exclude=bad, lift_m=st.bin_lift_m()
            )(X_pick):
                X_pick = sel.grasp.X_WG
            self.sink(GraspsChosen(name, self.cell.time_s(), "bin_pick", [X_pick], [sel.grasp.cost]))
            # the bin's walls hide the lower part of a cluster: objects are taken to rest on the floor
            bottom_z = self.layout.bin_floor_z_m
            if st.pick(name, X_pick, "bin_pick", lift_m=st.bin_lift_m()):
                lo, hi = cluster.points[:, :2].min(axis=0), cluster.points[:, :2].max(axis=0)
                st.place_on_stage(name, st.picked_X, bottom_z, centre_xy=(lo + hi) / 2)
                return
            bad.extend([X_pick, sel.grasp.X_WG])
            st.retries += 1
            self.sink(
                Failure(
                    name,
                    self.cell.time_s(),
                    "bin pick failed",
                    "retry" if attempt + 1 < cfg.max_bin_attempts else "skip",
                )
            )
            clusters, bin_cloud = observe_bin(self.cell, self.layout, cfg.bin_camera, cfg.cloud)
            if not clusters:
                raise GraspError("the bin looks empty after a failed pick")
            # the failed grasp may have pushed the object: go on with the cluster nearest to it
            c0 = cluster.points.mean(axis=0)[:2]
            cluster = min(clusters, key=lambda c: float(np.linalg.norm(c.points.mean(axis=0)[:2] - c0)))
        raise GraspError(f"bin pick failed {cfg.max_bin_attempts} times")

    def _pair(
        self, name: str, cloud: PointCloud, X_WO: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Method 2 over the feasible candidates.

        Feasibility (collision-free IK of pre-grasp, approach, grasp and display pose) is
        evaluated in cost order on the best candidates first; pairs are then chosen among the
        feasible ones, so one unreachable side of the object cannot exhaust the search.
        """
        st, cfg = self.steps, self.config
        st.set_phase(name, "plan_pair")
        t = time.perf_counter()
        cloud = voxel_downsample(cloud, cfg.grasp_voxel_m)
        cands = generate_candidates(cloud, cfg.grasp, st.geometry, obstacles=st.stage_obstacles())
        scored = score_individual(cands, cloud, cfg.grasp)
        t_plan = time.perf_counter() - t
        ok = st.feasible_display(X_WO, cloud)
        if DisplayMethod(cfg.grasp.method) is DisplayMethod.SEQUENTIAL:
            one = select_sequential_grasp(cloud, 0, cfg.grasp, st.geometry, feasible=ok, candidates=cands)
            two = select_sequential_grasp(cloud, 1, cfg.grasp, st.geometry, feasible=ok, candidates=cands)
            first, second = one.grasp.X_WG, two.grasp.X_WG
            if verticality(first) > verticality(second):  # the more vertical grasp goes second (4.5.2)
                first, second = second, first
            st.extra["pair_plan_ms"] = (time.perf_counter() - t) * 1e3
            st.extra["pair_abs_dot"] = float(abs(first[:3, 0] @ second[:3, 0]))
            st.last_scored, st.last_cloud = one.scored, cloud
            self.sink(
                GraspsChosen(
                    name,
                    self.cell.time_s(),
                    "display_pair",
                    [first, second],
                    [one.grasp.cost, two.grasp.cost],
                )
            )
            return first, second
        feasible, known = self._pool(cands, scored, ok)
        checked = sum(1 for i in known if not reaches_around(cands.X_WG[i]))
        st.extra["feasibility_checks"] = checked
        st.extra["feasible_candidates"] = len(feasible)
        if len(feasible) < 2:
            raise NoGraspError(f"only {len(feasible)} feasible display grasp(s) among {checked} checked")
        t = time.perf_counter()
        pair = select_grasp_pair(cloud, cfg.grasp, st.geometry, candidates=cands.subset(np.array(feasible)))
        st.extra["pair_plan_ms"] = (t_plan + time.perf_counter() - t) * 1e3
        st.extra["candidates_evaluated"] = int(cands.n_generated)
        st.extra["pool_abs_dot"] = _abs_dot(pair.first.X_WG, pair.second.X_WG)
        if st.extra["pool_abs_dot"] > cfg.pair_max_abs_dot:
            found = self._perpendicular_pair(cloud, cands, known, ok, st.extra["pool_abs_dot"])
            if found is None and cfg.tilted_y_rotations_deg:
                # a low object has no feasible side grasp (the palm meets the stage): approaches
                # tilted down across the pads keep the palm clear and are far from vertical
                grid = dataclasses.replace(
                    cfg.grasp,
                    y_rotations_rad=tuple(float(np.deg2rad(a)) for a in cfg.tilted_y_rotations_deg),
                )
                tilted = generate_candidates(cloud, grid, st.geometry, obstacles=st.stage_obstacles())
                found = self._perpendicular_pair(
                    cloud, tilted, {}, ok, st.extra["pool_abs_dot"], grid, "perpendicular_search_tilted"
                )
                if found is not None and found.scored is not None:
                    scored = found.scored
            pair = found or pair
        st.extra["pair_abs_dot"] = _abs_dot(pair.first.X_WG, pair.second.X_WG)
        st.last_scored, st.last_cloud = scored, cloud
        st.emit_candidates(name, "display_pair", scored)
        self.sink(
            GraspsChosen(
                name,
                self.cell.time_s(),
                "display_pair",
                [pair.first.X_WG, pair.second.X_WG],
                [pair.first.cost, pair.second.cost],
                pair.terms,
            )
        )
        return pair.first.X_WG, pair.second.X_WG

    def _second_grasp(
        self,
        name: str,
        X_WG: NDArray[np.float64],
        X_shift: NDArray[np.float64],
        X_WG_first: NDArray[np.float64],
        X_WO: NDArray[np.float64],
        cloud: PointCloud,
    ) -> NDArray[np.float64]:
        """The pair's second grasp, re-chosen on the map the first display left (eq. 4.19).

        Candidates of the pair's plan (moved by ``X_shift`` with the planned grasp) that approach
        like the planned one (``second_grasp_min_dot``) and stay as perpendicular to the first
        are predicted (Alg. 2) with their default display; the planned grasp is kept unless one
        is predicted to add ``pair_display_min_gain`` more, and a replacement must be feasible.
        The turn about the approach axis matters: the fingers cover what the first display saw
        only edge-on when the closing axis lies along its turning axis."""
        st, cfg = self.steps, self.config
        sc = st.last_scored
        if not cfg.pair_display_choice or st.tracker is None or sc is None:
            return X_WG
        X_all = np.einsum("ij,njk->nik", X_shift, sc.candidates.X_WG)
        x = X_all[:, :3, 0]
        bound = max(cfg.pair_max_abs_dot, _abs_dot(X_WG_first, X_WG))
        near = (
            np.isfinite(sc.cost)
            & (x @ X_WG[:3, 0] >= cfg.second_grasp_min_dot)
            & (np.abs(x @ X_WG_first[:3, 0]) <= bound)
        )
        idx = np.flatnonzero(near)
        idx = idx[np.argsort(sc.cost[idx], kind="stable")][: cfg.second_grasp_candidates]
        if len(idx) == 0:
            return X_WG
        X = np.concatenate([X_WG[None], X_all[idx]])
        same = np.flatnonzero(np.all(np.isclose(X_all[idx], X_WG[None], atol=1e-9), axis=(1, 2)))
        planned_cost = float(sc.cost[idx[same[0]]]) if len(same) else float(np.median(sc.cost[idx]))
        cost = np.concatenate([[planned_cost], sc.cost[idx]])
        approach = np.stack([st.display_approach(Xi) for Xi in X])
        point = np.asarray(st.display_point(), dtype=np.float64)
        pred = st.tracker.predict(X, X_WO, cost, approach, point)
        better = pred.delta_observed >= pred.delta_observed[0] + cfg.pair_display_min_gain
        order = [int(j) for j in np.argsort(pred.additional_cost, kind="stable") if better[j]]
        ok = st.feasible_display(X_WO, cloud)
        for j in order[: cfg.second_grasp_checks]:
            if ok(X[j]):
                st.extra["second_grasp"] = {
                    "replanned": True,
                    "predicted_gain": round(float(pred.delta_observed[j]), 4),
                    "planned_gain": round(float(pred.delta_observed[0]), 4),
                    "candidates": len(X),
                }
                self.sink(
                    GraspsChosen(
                        name,
                        self.cell.time_s(),
                        "display_second",
                        [X[j]],
                        [float(pred.additional_cost[j])],
                        {"predicted_gain": float(pred.delta_observed[j])},
                    )
                )
                return X[j]
        st.extra["second_grasp"] = {
            "replanned": False,
            "planned_gain": round(float(pred.delta_observed[0]), 4),
            "better": len(order),
            "candidates": len(X),
        }
        return X_WG

    def _pair_display(
        self,
        name: str,
        k: int,
        X_WG: NDArray[np.float64],
        X_WO: NDArray[np.float64],
        X_WG_next: NDArray[np.float64] | None = None,
    ) -> NDArray[np.float64] | None:
        """The display approach of pair grasp ``k`` (None: its default), chosen by predicted coverage
        (:mod:`robot.display_choice`): after the whole pair when the pair's next grasp
        ``X_WG_next`` is given, else after this display on the map as it is. Options are tried best
        first until one's display pose is reachable (the default is, by the pair's feasibility)."""
        st, cfg = self.steps, self.config
        if not cfg.pair_display_choice or st.tracker is None:
            return None
        tr = st.tracker
        options = st.display_approach_options(X_WG)
        if len(options) < 2 and X_WG_next is None:
            return None
        point = np.asarray(st.display_point(), dtype=np.float64)
        X_OW = invert(X_WO)

        def model(a: NDArray[np.float64]) -> DisplayModel:
            return tr.display_model(a, point)

        if X_WG_next is None:
            ranked = choose_display(tr.map, X_OW @ X_WG, options, model, cfg.pair_display_min_gain)
        else:
            nxt = st.display_approach_options(X_WG_next)
            ranked = plan_pair_displays(
                tr.map, X_OW @ X_WG, X_OW @ X_WG_next, options, nxt, model, cfg.pair_display_min_gain
            )
        for opt in ranked:
            if opt.index == 0 or st.display_reachable(X_WG, X_WO, opt.approach_W):
                st.extra.setdefault("pair_display", []).append(
                    {
                        "grasp": k,
                        "option": opt.index,
                        "approach_W": [round(float(v), 4) for v in opt.approach_W],
                        "predicted_observed": round(opt.predicted_observed, 4),
                        "predicted_default": round(
                            next(o.predicted_observed for o in ranked if o.index == 0), 4
                        ),
                    }
                )
                return None if opt.index == 0 else opt.approach_W
        return None

    def _regrasps(
        self,
        name: str,
        writer: ScanDatasetWriter,
        cloud_prev: PointCloud,
        X_WO_prev: NDArray[np.float64],
        X_WO_expected: NDArray[np.float64],
    ) -> None:
        """Method 2.5: while eq. 4.17 fails and the grasp budget allows, display the grasp that adds most.

        Each round re-observes the object and locates it (:meth:`Steps.locate`: the displays'
        object model at the pose the last place left it, registered to the new cloud; the previous
        cloud with the expected motion as fallback), predicts the gain of the candidates that can
        be picked (Alg. 2) and executes the one of lowest eq. 4.19 cost whose display is reachable.
        A regrasp whose pick fails (nothing recorded) is put back and replanned without that grasp
        (``RegraspConfig.max_failed_regrasps`` times); any other failure ends the regrasps and the
        scan of the displays before it stands.
        """
        st, rc = self.steps, self.config.regrasp
        assert st.tracker is not None
        k = len(writer.meta.grasps)
        failed_OG: list[NDArray[np.float64]] = []  # regrasps that did not hold, in the object frame
        while rc.enabled and not st.tracker.fully_seen() and k < rc.max_display_grasps:
            try:  # the pair's scan is complete: a regrasp that cannot start ends the regrasps, not the scan
                cloud = self._observe(name)
                X_WO = st.locate(name, cloud, X_WO_expected, cloud_prev, X_WO_prev)
            except (GraspError, RegistrationError) as exc:
                self.sink(Failure(name, self.cell.time_s(), f"no regrasp: {exc}", "continue"))
                return
            st.extra.setdefault("regrasp_X_WO", []).append(X_WO.tolist())
            try:
                X, approach = self._best_regrasp(name, cloud, X_WO, [X_WO @ x for x in failed_OG])
            except NoGraspError as exc:
                self.sink(Failure(name, self.cell.time_s(), f"no useful regrasp: {exc}", "continue"))
                return
            n_frames = writer.n_frames
            try:
                _, X_WO_after = st.display_grasp(
                    name, k, X, X_WO, cloud, writer, flipped=False, approach_W=approach
                )
            except (GraspError, PlanningError) as exc:  # the pair's scan stands; the object is put back
                self._put_back(name)
                retry = writer.n_frames == n_frames and len(failed_OG) < rc.max_failed_regrasps
                self.sink(
                    Failure(
                        name, self.cell.time_s(), f"regrasp failed: {exc}", "retry" if retry else "continue"
                    )
                )
                if not retry:  # frames of it were recorded, or too many failed: the scan ends here
                    return
                failed_OG.append(invert(X_WO) @ X)
                cloud_prev, X_WO_prev, X_WO_expected = cloud, X_WO, X_WO  # the object stays (or is re-found)
                continue
            cloud_prev, X_WO_prev, X_WO_expected = cloud, X_WO, X_WO_after
            k = len(writer.meta.grasps)

    def _put_back(self, name: str) -> None:
        """After a failed regrasp: a held object goes back where it was picked (or is let go)."""
        st = self.steps
        if not self.cell.gripper_state().holding:
            st.held = None
            return
        try:
            st.put_down(name, st.picked_X)
        except (ScancellError, ValueError) as exc:
            self.sink(Failure(name, self.cell.time_s(), f"could not put the object back: {exc}", "continue"))
            st.release_if_holding()

    def _best_regrasp(
        self,
        name: str,
        cloud: PointCloud,
        X_WO: NDArray[np.float64],
        exclude: list[NDArray[np.float64]] | None = None,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(grasp, display approach) of lowest eq. 4.19 cost with a worthwhile predicted gain.

        Candidates that can be picked are predicted (Alg. 2) with their default display and, for
        top grasps, also with displays that turn the object's bottom toward the camera
        (:meth:`Steps.bottom_display_approaches`: the camera looks down, so a top grasp's default
        display, approach down, never shows the bottom); the display pose's IK is then checked in
        cost order (a quota per display approach), so the pool is not limited to what the default
        display reaches."""
        st, rc = self.steps, self.config.regrasp
        assert st.tracker is not None
        st.set_phase(name, "plan_regrasp")
        cfg = self.config
        small = voxel_downsample(cloud, cfg.grasp_voxel_m)
        cands = generate_candidates(small, cfg.grasp, st.geometry, obstacles=st.stage_obstacles())
        scored = score_individual(cands, small, cfg.grasp)
        pick_ok = st.feasible_pick()
        pts = np.asarray(small.points, dtype=np.float64)

        def near_failed(X_WG: NDArray[np.float64]) -> bool:  # within 15 mm and 25 deg of one that failed
            return any(
                float(np.linalg.norm(X_WG[:3, 3] - b[:3, 3])) < 0.015 and float(X_WG[:3, 0] @ b[:3, 0]) > 0.9
                for b in exclude or ()
            )

        def ok(X_WG: NDArray[np.float64]) -> bool:
            return (
                not near_failed(X_WG) and st.closing_span(pts, X_WG) <= cfg.max_grasp_span_m and pick_ok(X_WG)
            )

        feasible, _ = self._pool(cands, scored, ok)
        if not feasible:
            raise NoGraspError("no grasp can be picked")
        st.last_scored, st.last_cloud = scored, small  # a failed pick retries among these
        rows: list[tuple[int, NDArray[np.float64]]] = []
        extra = st.bottom_display_approaches(tuple(np.deg2rad(rc.bottom_display_tilts_deg)))
        for i in feasible:
            a = st.display_approach(cands.X_WG[i])
            rows.append((i, a))
            if a[2] < -0.5:  # a top grasp: also shown bottom to the camera
                rows.extend((i, b) for b in extra)
        idx = np.array([i for i, _ in rows])
        X = cands.X_WG[idx]
        approach = np.stack([a for _, a in rows])
        point = np.asarray(st.display_point(), dtype=np.float64)
        pred = st.tracker.predict(X, X_WO, scored.cost[idx], approach, point)
        useful = pred.delta_observed >= rc.min_predicted_gain
        if not np.any(useful):
            raise NoGraspError(
                f"no candidate is predicted to add {rc.min_predicted_gain:.1%} "
                f"(best {float(pred.delta_observed.max()):.2%} of {len(rows)} displays)"
            )
        order = np.argsort(np.where(useful, pred.additional_cost, np.inf), kind="stable")
        checked = 0
        per_approach: dict[tuple[float, ...], int] = {}  # one unreachable display must not use up the checks
        quota = max(rc.max_display_checks // 4, 1)
        for j in order[: int(np.count_nonzero(useful))]:
            if checked >= rc.max_display_checks:
                break
            key = tuple(np.round(approach[j], 2))
            if per_approach.get(key, 0) >= quota:
                continue
            per_approach[key] = per_approach.get(key, 0) + 1
            checked += 1
            if not st.display_reachable(X[j], X_WO, approach[j]):
                continue
            gain = float(pred.delta_observed[j])
            st.extra.setdefault("regrasp_predicted_gain", []).append(gain)
            st.extra.setdefault("regrasp_display_approach", []).append(approach[j].tolist())
            self.sink(
                GraspsChosen(
                    name,
                    self.cell.time_s(),
                    "regrasp",
                    [X[j]],
                    [float(pred.additional_cost[j])],
                    {"predicted_gain": gain},
                )
            )
            return X[j], approach[j]
        raise NoGraspError(
            f"none of the {checked} best regrasps (predicted gain up to "
            f"{float(pred.delta_observed[useful].max()):.1%}) reaches its display pose"
        )

    def _perpendicular_pair(
        self,
        cloud: PointCloud,
        cands: CandidateSet,
        known: dict[int, bool],
        ok: FeasibleFn,
        pool_dot: float,
        grid: GraspConfig | None = None,
        key: str = "perpendicular_search",
    ) -> GraspPair | None:
        """The feasible pair of lowest (4.16) cost with |x_1 . x_2| <= ``pair_max_abs_dot`` among all
        filtered candidates (feasibility checked lazily, the pool's results reused); when there is
        none, the same within each of ``pair_relaxed_abs_dots`` below ``pool_dot`` in turn (a flat
        object has no feasible side grasp, but tilted ones beat a pair of near-parallel ones); None
        if none. Each bound has its own budget of ``perpendicular_checks``; results are shared."""
        st, cfg = self.steps, self.config
        t = time.perf_counter()
        calls = 0
        memo: dict[bytes, bool] = {}

        def reachable(X: NDArray[np.float64]) -> bool:
            nonlocal calls
            key = X.tobytes()
            if key not in memo:
                calls += 1
                memo[key] = not reaches_around(X) and ok(X)
            return memo[key]

        pair = None
        bounds = [
            cfg.pair_max_abs_dot,
            *(b for b in cfg.pair_relaxed_abs_dots if cfg.pair_max_abs_dot < b < pool_dot),
        ]
        for bound in bounds:
            try:
                pair = select_grasp_pair(
                    cloud,
                    dataclasses.replace(grid or cfg.grasp, max_pair_candidates=cfg.perpendicular_candidates),
                    st.geometry,
                    feasible=reachable,
                    candidates=cands,
                    max_abs_dot=bound,
                    known=known,
                    max_checks=cfg.perpendicular_checks,
                )
            except NoGraspError as exc:
                st.extra[key] = f"none: {exc}"
                continue
            st.extra[key] = "found" if bound == cfg.pair_max_abs_dot else f"found within {bound:g}"
            break
        st.extra[key.replace("search", "checks")] = calls
        st.extra[key.replace("search", "ms")] = (time.perf_counter() - t) * 1e3
        return pair

    def _pool(
        self, cands: CandidateSet, scored: ScoredGrasps, ok: FeasibleFn
    ) -> tuple[list[int], dict[int, bool]]:
        """Feasible candidates in cost order, at most a quarter of the pool per approach direction,
        and the feasibility of every candidate checked (by index)."""
        cfg = self.config
        feasible: list[int] = []
        known: dict[int, bool] = {}
        per_direction: dict[int, int] = {}
        quota = max(cfg.feasible_pool // 4, 2)
        checked = 0
        for i in scored.order():
            if checked >= cfg.max_feasibility_checks or len(feasible) >= cfg.feasible_pool:
                break
            X = cands.X_WG[i]
            if reaches_around(X):
                known[int(i)] = False
                continue
            d = approach_bucket(X)
            if per_direction.get(d, 0) >= quota:  # enough of this approach direction: diversify
                continue
            checked += 1
            known[int(i)] = bool(ok(X))
            if known[int(i)]:
                feasible.append(int(i))
                per_direction[d] = per_direction.get(d, 0) + 1
        return feasible, known

    def _open_dataset(self, name: str) -> ScanDatasetWriter:
        cam = self.cell.cameras()[self.config.display_camera]
        meta = ScanMeta(
            object_name=name,
            camera_name=cam.name,
            K=cam.K.tolist(),
            X_WC=cam.X_WC.tolist(),
            width=cam.width,
            height=cam.height,
            capture_hz=self.config.capture_hz,
            simulated=self.steps.ground_truth is not None,
            extra={"source": "scan_procedure"},
        )
        self.steps.meta = meta
        return ScanDatasetWriter(self.out_dir / name, meta, overwrite=True)

    @staticmethod
    def _initial_observation(writer: ScanDatasetWriter, cloud: PointCloud, X_WO: NDArray[np.float64]) -> None:
        """Store the unoccluded stage cloud grasp 0's ``X_GO`` estimate came from and the ``X_WO``
        estimate of then (recon corrects grasp 0's offset against it); grey without colours."""
        colors = cloud.colors if cloud.colors is not None else np.full((len(cloud), 3), 128, np.uint8)
        writer.set_initial_observation(cloud.points, colors, X_WO)

    def _to_output_bin(self, name: str) -> None:
        st = self.steps
        cloud = self._observe(name)
        st.to_output_bin(name, cloud)
        st.set_phase(name, "finished")  # closes the output-bin phases' time in the breakdown

    def _clear_stage(self, name: str) -> bool:
        """After a failure, try to move whatever is on the stage to the output bin."""
        st = self.steps
        try:
            st.release_if_holding()
            st.go_home()
            cloud = observe_stage(self.cell, self.layout, self.config.stage_cameras, self.config.cloud)
            if len(cloud) < 50:
                return True
            st.to_output_bin(name, cloud)
            return True
        except (ScancellError, ValueError, PlanningError) as exc:
            self.sink(Failure(name, self.cell.time_s(), f"could not clear the stage: {exc}", "skip"))
            return False

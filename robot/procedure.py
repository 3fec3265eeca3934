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

Sub-steps (motions, display, placing) are in :mod:`robot.procedure_steps`, the pair and how it is
shown in :mod:`robot.pair_planning`, the regrasps (Method 2.5) in :mod:`robot.regrasp`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from recon.dataset import ScanDatasetWriter, ScanMeta
from robot.arm_planner import ArmPlanner
from robot.cell import Cell
from robot.coverage_tracking import CoverageTracker, RegraspConfig
from robot.errors import GraspError, PlanningError, ScancellError
from robot.events import CloudObserved, EventSink, Failure, GraspsChosen, ObjectFinished
from robot.grasping import (
    GraspConfig,
    NoGraspError,
    closing_region_mask,
    select_bin_pick_grasp,
)
from robot.pair_planning import PairPlanner, approach_bucket, reaches_around
from robot.perception import CloudConfig, WorkspaceLayout, observe_bin, observe_stage, support_points
from robot.pointcloud import PointCloud
from robot.procedure_steps import GroundTruthHook, Steps
from robot.regrasp import RegraspLoop
from robot.transforms import invert
from robot.world_model import WorldModel

__all__ = ["ObjectReport", "ProcedureConfig", "ScanProcedure", "approach_bucket", "reaches_around"]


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
    tilted_checks: int = 400
    """Feasibility checks per bound of that tilted search: most tilted candidates are out of reach
    (close to the base, pointing down and away, the elbow would pass its limit), so it needs more
    than ``perpendicular_checks`` (the l_block's perpendicular pair came at the 344th check, ~9 s)."""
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
    pair_side_tilts_deg: tuple[float, ...] = (15.0, 30.0, 45.0, -15.0, -30.0)
    """Tilts toward the camera (deg; negative: away from it) a side grasp's display may use besides
    its default: toward shows the far (fingertip) side, away the side next to the palm. With (30, -30)
    only, the can's pair saw 94.9 % (one voxel short: a third grasp); 15° gives it 98.0 %."""
    second_grasp_min_dot: float = 0.9
    """The second grasp may be re-chosen after the first display among candidates whose approach
    axis is within this cosine of the planned one's (:meth:`robot.pair_planning.PairPlanner.second_grasp`)."""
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
        self.pairs = PairPlanner(self.steps, self.config, self.sink, cell)
        self.regrasp = RegraspLoop(self.steps, self.config, self.sink, cell, self.pairs, self._observe)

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
            X_WG_first, X_WG_second = self.pairs.plan(name, cloud0, X_WO)
            writer = self._open_dataset(name)
            self._initial_observation(writer, cloud0, X_WO)
            X_WO0 = X_WO
            approach = self.pairs.display_approach(name, 0, X_WG_first, X_WO, X_WG_second)
            st.display_grasp(name, 0, X_WG_first, X_WO, cloud0, writer, flipped=False, approach_W=approach)
            cloud1 = self._observe(name)
            X_WG_planned = X_WG_second
            X_motion, X_WG_second, _ = st.reregister(name, cloud0, cloud1, X_WG_second)
            X_WO = X_motion @ X_WO0  # the motion is cloud0's (the in-hand push of grasp 0 included)
            X_WO_before = X_WO
            X_WG_second = self.pairs.second_grasp(
                name, X_WG_second, X_WG_second @ invert(X_WG_planned), X_WG_first, X_WO, cloud1
            )
            approach = self.pairs.display_approach(name, 1, X_WG_second, X_WO)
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
            self.regrasp.run(name, writer, cloud1, X_WO_before, X_WO)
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

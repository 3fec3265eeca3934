"""Uncertainty-based regrasps (thesis 4.3.3, Method 2.5) in the scan loop.

After the pair, :class:`RegraspLoop` re-observes and locates the object, predicts (Alg. 2) the
gain of every grasp that can be picked, with its default display and, for top grasps, displays
that turn the bottom toward the camera, and displays the one of lowest eq. 4.19 cost, until
eq. 4.17 holds or the grasp budget is spent. Units: m, rad; poses in the world W.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from recon.dataset import ScanDatasetWriter
from robot.cell import Cell
from robot.errors import GraspError, PlanningError, ScancellError
from robot.events import EventSink, Failure, GraspsChosen
from robot.grasping import NoGraspError, generate_candidates
from robot.grasping.selection import score_individual
from robot.pair_planning import PairPlanner
from robot.pointcloud import PointCloud, voxel_downsample
from robot.procedure_steps import Steps
from robot.registration import RegistrationError
from robot.transforms import invert

if TYPE_CHECKING:
    from robot.procedure import ProcedureConfig


class RegraspLoop:
    """Method 2.5 for one cell: extra display grasps while the map says surface is unseen."""

    def __init__(
        self,
        steps: Steps,
        config: ProcedureConfig,
        sink: EventSink,
        cell: Cell,
        pairs: PairPlanner,
        observe: Callable[[str], PointCloud],
    ) -> None:
        self.steps, self.config, self.sink, self.cell = steps, config, sink, cell
        self.pairs, self.observe = pairs, observe

    def run(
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
                cloud = self.observe(name)
                X_WO = st.locate(name, cloud, X_WO_expected, cloud_prev, X_WO_prev)
            except (GraspError, RegistrationError) as exc:
                self.sink(Failure(name, self.cell.time_s(), f"no regrasp: {exc}", "continue"))
                return
            st.extra.setdefault("regrasp_X_WO", []).append(X_WO.tolist())
            try:
                X, approach = self.best(name, cloud, X_WO, [X_WO @ x for x in failed_OG])
            except NoGraspError as exc:
                self.sink(Failure(name, self.cell.time_s(), f"no useful regrasp: {exc}", "continue"))
                return
            n_frames = writer.n_frames
            try:
                _, X_WO_after = st.display_grasp(
                    name, k, X, X_WO, cloud, writer, flipped=False, approach_W=approach
                )
            except (GraspError, PlanningError) as exc:  # the pair's scan stands; the object is put back
                self.put_back(name)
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

    def put_back(self, name: str) -> None:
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

    def best(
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

        feasible, _ = self.pairs.pool(cands, scored, ok)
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

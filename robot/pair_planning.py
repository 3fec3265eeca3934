"""The display-grasp pair (thesis 4.3.2, Method 2) and how its two grasps are shown.

:class:`PairPlanner` collects feasible display grasps in cost order (a pool diversified over
approach directions), chooses the pair of lowest (4.16) cost among them, searches again within
|x_1 . x_2| bounds when that pair is far from perpendicular, re-chooses the second grasp on the
map the first display left and picks each display's approach by predicted coverage
(:mod:`robot.display_choice`). Units: m, rad; poses ``X_WG`` in the world W.
"""

from __future__ import annotations

import dataclasses
import time
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from robot.cell import Cell
from robot.coverage_predict import DisplayModel
from robot.display_choice import choose_display, plan_pair_displays
from robot.events import EventSink, GraspsChosen
from robot.grasping import (
    CandidateSet,
    FeasibleFn,
    GraspConfig,
    GraspPair,
    NoGraspError,
    ScoredGrasps,
    generate_candidates,
    select_grasp_pair,
)
from robot.grasping.config import DisplayMethod
from robot.grasping.selection import score_individual, select_sequential_grasp, verticality
from robot.pointcloud import PointCloud, voxel_downsample
from robot.procedure_steps import Steps
from robot.transforms import invert

if TYPE_CHECKING:
    from robot.procedure import ProcedureConfig


def abs_dot(X_a: NDArray[np.float64], X_b: NDArray[np.float64]) -> float:
    """|x_a . x_b| of two grasps' approach axes."""
    return float(abs(X_a[:3, 0] @ X_b[:3, 0]))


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


class PairPlanner:
    """Chooses an object's display pair and how each of its grasps is shown."""

    def __init__(self, steps: Steps, config: ProcedureConfig, sink: EventSink, cell: Cell) -> None:
        self.steps, self.config, self.sink, self.cell = steps, config, sink, cell

    def plan(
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
        feasible, known = self.pool(cands, scored, ok)
        checked = sum(1 for i in known if not reaches_around(cands.X_WG[i]))
        st.extra["feasibility_checks"] = checked
        st.extra["feasible_candidates"] = len(feasible)
        if len(feasible) < 2:
            raise NoGraspError(f"only {len(feasible)} feasible display grasp(s) among {checked} checked")
        t = time.perf_counter()
        pair = select_grasp_pair(cloud, cfg.grasp, st.geometry, candidates=cands.subset(np.array(feasible)))
        st.extra["pair_plan_ms"] = (t_plan + time.perf_counter() - t) * 1e3
        st.extra["candidates_evaluated"] = int(cands.n_generated)
        st.extra["pool_abs_dot"] = abs_dot(pair.first.X_WG, pair.second.X_WG)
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
                    cloud,
                    tilted,
                    {},
                    ok,
                    st.extra["pool_abs_dot"],
                    grid,
                    "perpendicular_search_tilted",
                    cfg.tilted_checks,
                )
                if found is not None and found.scored is not None:
                    scored = found.scored
            pair = found or pair
        st.extra["pair_abs_dot"] = abs_dot(pair.first.X_WG, pair.second.X_WG)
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

    def second_grasp(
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
        bound = max(cfg.pair_max_abs_dot, abs_dot(X_WG_first, X_WG))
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

    def display_approach(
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

    def _perpendicular_pair(
        self,
        cloud: PointCloud,
        cands: CandidateSet,
        known: dict[int, bool],
        ok: FeasibleFn,
        pool_dot: float,
        grid: GraspConfig | None = None,
        key: str = "perpendicular_search",
        max_checks: int | None = None,
    ) -> GraspPair | None:
        """The feasible pair of lowest (4.16) cost with |x_1 . x_2| <= ``pair_max_abs_dot`` among all
        filtered candidates (feasibility checked lazily, the pool's results reused); when there is
        none, the same within each of ``pair_relaxed_abs_dots`` below ``pool_dot`` in turn (a flat
        object has no feasible side grasp, but tilted ones beat a pair of near-parallel ones); None
        if none. Each bound has its own budget of ``max_checks`` (default ``perpendicular_checks``);
        feasibility results are shared between bounds."""
        st, cfg = self.steps, self.config
        t = time.perf_counter()
        calls = 0
        memo: dict[bytes, bool] = {}

        def reachable(X: NDArray[np.float64]) -> bool:
            nonlocal calls
            k = X.tobytes()
            if k not in memo:
                calls += 1
                memo[k] = not reaches_around(X) and ok(X)
            return memo[k]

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
                    max_checks=cfg.perpendicular_checks if max_checks is None else max_checks,
                )
            except NoGraspError as exc:
                st.extra[key] = f"none: {exc}"
                continue
            st.extra[key] = "found" if bound == cfg.pair_max_abs_dot else f"found within {bound:g}"
            break
        st.extra[key.replace("search", "checks")] = calls
        st.extra[key.replace("search", "ms")] = (time.perf_counter() - t) * 1e3
        return pair

    def pool(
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

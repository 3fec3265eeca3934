"""Grasp planning and the scan loop, per object.

    python -m bench.grasping [--objects DIR] --json bench/results/grasping.json

Per object:
- ``candidates_evaluated``: grid poses evaluated against the stage cloud;
- ``plan_ms``: sampling + scoring + pair selection on that cloud, median of 5 (no IK);
- ``pair_select_ms``: the pair costs (4.14-4.16) over 500 candidates and the best pair, median of 5;
- ``pair_abs_dot``: |x_1 . x_2| of the pair the loop chose (with kinematic feasibility);
- ``grasp_success``: displays held through the whole turn / display grasps attempted;
- ``collection_sim_s``: pick from the input bin to release in the output bin, with its breakdown.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

from bench.objects import DEFAULT_DENSITY_KG_M3, object_mass, object_sources
from bench.report import write_results
from robot.collision import CollisionConfig
from robot.events import Event, GraspOutcome, PhaseChanged
from robot.grasping import GraspConfig, NoGraspError, generate_candidates, select_grasp_pair
from robot.grasping.selection import pair_costs, score_individual
from robot.perception import observe_stage
from robot.pointcloud import voxel_downsample
from robot.procedure_steps import stage_obstacle_points
from robot.sim.cell import SimCell
from robot.sim.demo_objects import demo_object_names
from robot.sim.objects import prepare_object
from robot.sim.scan_run import SimRunConfig, layout_of, run_sim
from robot.sim.scene import stage_pose


def _prepare(name: str, source: str) -> Any:
    mass = object_mass(name)
    density = None if mass is not None or source in demo_object_names() else DEFAULT_DENSITY_KG_M3
    return prepare_object(source, mass_kg=mass, density_kg_m3=density)


def planning_figures(name: str, source: str, cfg: GraspConfig, repeats: int = 5) -> dict[str, Any]:
    """Planning timings on the object's stage cloud (D415-like noise on)."""
    asset = _prepare(name, source)
    cell = SimCell()
    try:
        cell.add_object(asset, stage_pose(cell.config.scene, asset))
        cell.settle(0.3)
        layout = layout_of(cell.config.scene)
        cloud = observe_stage(cell, layout, ("scan", "stage_left", "stage_right"))
    finally:
        cell.close()
    # as the loop plans: the stage raised by the planner's margin (Steps.stage_obstacles)
    obstacles = stage_obstacle_points(layout, CollisionConfig().margin_m - cfg.contact_clearance_m + 0.001)
    cloud = voxel_downsample(cloud, 0.006)  # as the loop plans on it (ProcedureConfig.grasp_voxel_m)
    plan, pair_ms = [], []
    n_eval = 0
    n_valid = 0
    many = None
    pair_error = ""
    for _ in range(repeats):
        t = time.perf_counter()
        cands = generate_candidates(cloud, cfg, obstacles=obstacles)
        try:
            select_grasp_pair(cloud, cfg, candidates=cands)
        except NoGraspError as exc:  # reported, not fatal: the loop figures say what happened next
            pair_error = str(exc)
        plan.append((time.perf_counter() - t) * 1e3)
        n_eval = cands.n_generated
        if many is None:  # the pair-selection figure needs >= 500 valid candidates: use every origin
            many = generate_candidates(cloud, dataclasses.replace(cfg, num_origins=None), obstacles=obstacles)
        scored = score_individual(many, cloud, cfg)
        index = scored.order()[:500]
        n_valid = len(index)
        if n_valid < 2:
            continue
        t = time.perf_counter()
        mats = pair_costs(scored, index, cloud.points, cfg)
        total = np.where(np.tri(len(index), dtype=bool), np.inf, mats["total"])
        np.unravel_index(int(np.argmin(total)), total.shape)
        pair_ms.append((time.perf_counter() - t) * 1e3)
    return {
        "cloud_points": len(cloud),
        "candidates_evaluated": int(n_eval),
        "plan_ms": statistics.median(plan),
        "pair_candidates": int(n_valid),
        "pair_select_ms": statistics.median(pair_ms) if pair_ms else float("nan"),
        "planning_error": pair_error,
    }


def loop_figures(name: str, source: str, out: Path, seed: int) -> dict[str, Any]:
    """One object through the whole loop."""
    events: list[Event] = []
    t = time.perf_counter()
    cfg = SimRunConfig(
        objects=(source,), seed=seed, masses_kg=(object_mass(name),), density_kg_m3=DEFAULT_DENSITY_KG_M3
    )
    res = run_sim(cfg, out / name, events.append)
    wall = time.perf_counter() - t
    # a display grasp succeeded when the object was still held at the end of the turn (the place follows)
    attempted = sum(1 for e in events if isinstance(e, GraspOutcome) and e.purpose.startswith("display"))
    held = sum(1 for e in events if isinstance(e, PhaseChanged) and e.phase in ("place", "place_flipped"))
    scanned = [r for r in res.reports if r.outcome == "scanned"]
    r = scanned[0] if scanned else (res.reports[0] if res.reports else None)
    return {
        "outcome": r.outcome if r else "none",
        "reason": r.reason if r else "",
        "final_location": next(iter(res.final_location.values()), ""),
        "pair_abs_dot": float(r.extra.get("pair_abs_dot", float("nan"))) if r else float("nan"),
        # the pool's own pair, and what the perpendicular search (when it ran) found
        "pool_abs_dot": float(r.extra.get("pool_abs_dot", float("nan"))) if r else float("nan"),
        "perpendicular_search": str(r.extra.get("perpendicular_search", "not needed")) if r else "",
        "perpendicular_search_tilted": str(r.extra.get("perpendicular_search_tilted", "not needed"))
        if r
        else "",
        # how each pair display was shown (robot.display_choice) and the coverage after the pair
        "pair_display": r.extra.get("pair_display", []) if r else [],
        "second_grasp": r.extra.get("second_grasp", {}) if r else {},
        "observed_after_pair": float(r.extra.get("observed_after_pair", float("nan"))) if r else float("nan"),
        "display_grasps": int(r.extra.get("display_grasps", 0)) if r else 0,
        "display_attempts": attempted,
        "displays_held": held,
        "grasp_success": held / attempted if attempted else 0.0,
        "grasps_used": r.grasps_used if r else 0,
        "retries": r.retries if r else 0,
        "collection_sim_s": r.sim_s if r else float("nan"),
        "breakdown_s": {k: round(v, 2) for k, v in (r.breakdown_s.items() if r else [])},
        "loop_wall_s": wall,
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--objects", type=Path, default=None, help="one sub-folder per object with a textured mesh (m)"
    )
    ap.add_argument("--json", type=Path, default=Path("bench/results/grasping.json"))
    ap.add_argument("--out", type=Path, default=Path("bench/results/grasping_scans"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-loop", action="store_true", help="planning timings only")
    ap.add_argument("--only", default="", help="comma-separated object names (default: all)")
    args = ap.parse_args(argv)
    cfg = GraspConfig()
    rows: list[dict[str, Any]] = []
    sources = object_sources(args.objects)
    only = [s for s in args.only.split(",") if s]
    unknown = sorted(set(only) - {n for n, _ in sources})
    if unknown:
        ap.error(f"unknown object(s) {unknown}; known: {[n for n, _ in sources]}")
    for name, source in sources:
        if only and name not in only:
            continue
        row: dict[str, Any] = {"object": name, **planning_figures(name, source, cfg)}
        if not args.no_loop:
            row.update(loop_figures(name, source, args.out, args.seed))
        rows.append(row)
        print({k: v for k, v in row.items() if k != "breakdown_s"}, flush=True)
    total: dict[str, Any] = {"object": "TOTAL"}
    for key in ("candidates_evaluated", "plan_ms", "pair_select_ms", "pair_abs_dot", "collection_sim_s"):
        vals = [float(r[key]) for r in rows if key in r and np.isfinite(float(r[key]))]
        if vals:
            total[key] = float(np.mean(vals)) if key != "plan_ms" else float(np.median(vals))
    if not args.no_loop:
        att = sum(r["display_attempts"] for r in rows)
        total["grasp_success"] = sum(r["displays_held"] for r in rows) / att if att else 0.0
        total["scanned"] = sum(r["outcome"] == "scanned" for r in rows)
    results = {
        "objects": rows,
        "total": total,
        "targets": {
            "plan_ms": 300,
            "pair_select_ms": 20,
            "pair_abs_dot": 0.2,
            "grasp_success": 0.95,
            "collection_sim_s": 90,
        },
    }
    write_results(args.json, "bench.grasping", results, [*rows, total])


if __name__ == "__main__":
    main()

"""The voxel confidence map: update and prediction speed, and coverage reached in the loop.

    python -m bench.coverage [--objects DIR] --json bench/results/coverage.json [--no-loop]

- ``update_ms``: Alg. 1 for one 640x480 frame on a 5 mm map of a 20 cm object (median of 30);
- ``predict_ms``: Alg. 2, 8 display views of one candidate, every voxel still unseen (median of 10);
- per object, from the scan loop: ``observed_after_pair``, ``observed_final``, ``grasps_used``
  (display grasps) and a before/after picture of the map around the first regrasp;
- per display grasp (simulator ground truth), ``X_GO_error``: the error (mm, deg) of the loop's
  ``X_GO_estimate`` (measured in the hand) and of ``X_GO_kinematic`` (the stage estimate before the
  display) against the true grasp offset at the display's first frame; the object frame O is tied
  to the body by the true pose at the first stage observation (``initial_observation.npz``'s
  ``X_WO_estimate``). Rotations about a round object's axis count in full.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import open3d as o3d

from bench.objects import DEFAULT_DENSITY_KG_M3, object_mass, object_sources
from bench.plots import plot_confidence_maps
from bench.report import write_results
from recon.dataset import ScanDataset, read_initial_observation
from robot import procedure
from robot.coverage import ConfidenceMap
from robot.coverage_predict import DisplayModel
from robot.registration import motion_magnitude
from robot.sim.ground_truth import object_pose
from robot.sim.scan_run import SimRunConfig, run_sim
from robot.transforms import invert, look_at, make_pose, rot_z, transform_points

K = np.array([[616.0, 0.0, 319.5], [0.0, 616.0, 239.5], [0.0, 0.0, 1.0]])


def _median_ms(fn: Callable[[], object], n: int) -> float:
    out = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t) * 1e3)
    return statistics.median(out)


def _depth(mesh: o3d.geometry.TriangleMesh, X_WO: np.ndarray, X_WC: np.ndarray) -> np.ndarray:
    scene = o3d.t.geometry.RaycastingScene()
    m = o3d.geometry.TriangleMesh(mesh)
    m.transform(X_WO)
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
    tensor: Any = o3d.core.Tensor
    rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
        tensor(K), tensor(np.linalg.inv(X_WC)), 640, 480
    )
    hit = scene.cast_rays(rays)["t_hit"].numpy()
    dirs = rays.numpy()[..., 3:]
    z_C = dirs @ X_WC[:3, 2]
    depth = np.where(np.isfinite(hit), hit * z_C, 0.0)
    return depth.astype(np.float32)


def timing_figures() -> dict[str, Any]:
    """update_ms and predict_ms on a 20 cm cube."""
    mesh = o3d.geometry.TriangleMesh.create_box(0.2, 0.2, 0.2)
    mesh.translate([-0.1, -0.1, -0.1])
    pts_O = np.asarray(mesh.sample_points_uniformly(60000).points)
    X_WO = make_pose(rot_z(0.3), [0.5, 0.0, 0.1])
    cmap = ConfidenceMap.from_cloud(transform_points(X_WO, pts_O), None, X_WO)
    X_WC = look_at([0.05, 0.1, 0.35], [0.5, 0.0, 0.1])
    depth = _depth(mesh, X_WO, X_WC)
    cmap.update(depth, K, X_WC, X_WO)
    update_ms = _median_ms(lambda: cmap.update(depth, K, X_WC, X_WO), 30)
    disp = DisplayModel.in_front_of_camera(X_WC, K)
    fresh = cmap.copy()
    fresh.confidence[:] = 0.0
    cand = make_pose(np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]).T, [0.0, -0.05, 0.0])[
        None
    ]
    fresh.predict_gain(cand, disp)
    predict_ms = _median_ms(lambda: fresh.predict_gain(cand, disp), 10)
    return {"voxels": int(cmap.n_voxels), "update_ms": update_ms, "predict_ms": predict_ms}


def dataset_figures(name: str, dataset: Path, out: Path) -> dict[str, Any]:
    """Coverage figures stored with a scan (meta.json ``extra.coverage``) and its picture."""
    meta = json.loads((dataset / "meta.json").read_text(encoding="utf-8"))
    cov = meta.get("extra", {}).get("coverage", {})
    picture = None
    if (dataset / "coverage_after_pair.npz").is_file() and (dataset / "coverage.npz").is_file():
        picture = plot_confidence_maps(
            [("after the pair", dataset / "coverage_after_pair.npz"), ("final", dataset / "coverage.npz")],
            out / f"coverage_{name}.png",
        )
    return {
        "outcome": "scanned",
        "observed_after_pair": cov.get("observed_after_pair"),
        "observed_final": cov.get("observed_final"),
        "grasps_used": len(meta.get("grasps", [])),
        "picture": str(picture) if picture else None,
        "dataset": str(dataset),
    }


class StageTruth:
    """While active, records the true pose of the object on the stage at each of the loop's stage
    observations (simulator only: wraps :meth:`ScanProcedure._observe`)."""

    def __init__(self) -> None:
        self.poses: list[np.ndarray] = []
        self._orig = procedure.ScanProcedure._observe

    def __enter__(self) -> StageTruth:
        orig, poses = self._orig, self.poses

        def observe(proc: procedure.ScanProcedure, name: str) -> Any:
            cloud = orig(proc, name)
            centre = np.asarray(proc.layout.stage_center_xy_m)
            cell: Any = proc.cell
            bodies = {o: object_pose(cell, o) for o in cell.object_names()}
            poses.append(min(bodies.values(), key=lambda X: float(np.linalg.norm(X[:2, 3] - centre))))
            return cloud

        procedure.ScanProcedure._observe = observe  # type: ignore[method-assign, assignment]
        return self

    def __exit__(self, *exc: object) -> None:
        procedure.ScanProcedure._observe = self._orig  # type: ignore[method-assign]


def grasp_errors(dataset: Path, truth_X_WB0: np.ndarray) -> list[dict[str, Any]]:
    """Per display grasp: error (mm, deg) of ``X_GO_estimate`` and ``X_GO_kinematic`` against the truth."""
    init = read_initial_observation(dataset)
    if init is None:
        return []
    ds = ScanDataset(dataset)
    if not ds.has_ground_truth():
        return []
    X_OB = invert(init[2]) @ truth_X_WB0  # the body in O, as O was defined on the stage
    rows = []
    for k, g in enumerate(ds.meta.grasps):
        idx = [i for i, r in enumerate(ds.records) if r.grasp_index == k]
        if not idx:
            continue
        X_WG = np.asarray(ds.records[idx[0]].X_WG, dtype=np.float64)
        X_GO_true = invert(X_WG) @ ds.gt_X_WO(idx[0]) @ invert(X_OB)
        row: dict[str, Any] = {"grasp": k}
        for key in ("X_GO_estimate", "X_GO_kinematic"):
            if key in g:
                # translation of the object's centre (O's origin), rotation angle
                D = invert(X_GO_true) @ np.asarray(g[key], dtype=np.float64)
                row[key] = [
                    round(float(np.linalg.norm(D[:3, 3])) * 1e3, 2),
                    round(float(np.degrees(motion_magnitude(D)[1])), 2),
                ]
        rows.append(row)
    return rows


def loop_figures(name: str, source: str, out: Path, seed: int) -> dict[str, Any]:
    """Coverage reached for one object by the scan loop (pair + regrasps)."""
    cfg = SimRunConfig(
        objects=(source,), seed=seed, masses_kg=(object_mass(name),), density_kg_m3=DEFAULT_DENSITY_KG_M3
    )
    with StageTruth() as truth:
        res = run_sim(cfg, out / name)
    done = [r.dataset_dir for r in res.reports if r.outcome == "scanned" and r.dataset_dir is not None]
    if not done or done[0] is None:
        reason = res.reports[0].reason if res.reports else "no report"
        return {"outcome": "failed", "reason": reason}
    row = dataset_figures(name, done[0], out)
    row["X_GO_error_mm_deg"] = grasp_errors(done[0], truth.poses[0]) if truth.poses else []
    row["reason"] = res.reports[0].reason  # e.g. a failure after the scan (the output bin)
    return row


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--objects", type=Path, default=None)
    ap.add_argument("--json", type=Path, default=Path("bench/results/coverage.json"))
    ap.add_argument("--out", type=Path, default=Path("bench/results/coverage_scans"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-loop", action="store_true")
    ap.add_argument(
        "--from-scans", type=Path, default=None, help="read a bench.grasping run's scans (its --out)"
    )
    ap.add_argument("--only", default="", help="comma-separated object names (default: all)")
    args = ap.parse_args(argv)
    only = {n for n in args.only.split(",") if n}
    timing = timing_figures()
    print(timing, flush=True)
    rows: list[dict[str, Any]] = []
    if args.from_scans is not None:
        for sub in sorted(p for p in args.from_scans.iterdir() if p.is_dir()):
            metas = sorted(sub.glob("*/meta.json"))
            found = dataset_figures(sub.name, metas[0].parent, args.out) if metas else {"outcome": "failed"}
            rows.append({"object": sub.name, **found})
            print(rows[-1], flush=True)
    elif not args.no_loop:
        for name, source in object_sources(args.objects):
            if only and name not in only:
                continue
            row = {"object": name, **loop_figures(name, source, args.out, args.seed)}
            rows.append(row)
            print(row, flush=True)
    done = [r for r in rows if r.get("outcome") == "scanned"]
    total = {
        "object": "TOTAL",
        "reached_0.95": sum(1 for r in done if (r["observed_final"] or 0) >= 0.95),
        "max_grasps": max((r["grasps_used"] for r in done), default=0),
        "mean_grasps": float(np.mean([r["grasps_used"] for r in done])) if done else float("nan"),
    }
    results = {
        **timing,
        "objects": rows,
        "total": total,
        "targets": {
            "update_ms": 10,
            "predict_ms": 20,
            "observed_final": 0.95,
            "max_grasps": 3,
            "mean_grasps": 2.3,
        },
    }
    write_results(args.json, "bench.coverage", results, [{"object": "timing", **timing}, *rows, total])


if __name__ == "__main__":
    main()

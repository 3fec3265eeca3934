"""Reconstruction quality and speed: scan each object in the sim, reconstruct it, score it against its own mesh.

    python -m bench.recon [--objects DIR] [--quick | --only NAME[,NAME]] --json bench/results/recon.json
    python -m bench.recon --dataset /tmp/loopbox/object_000=box --json bench/results/recon_loop.json

``--objects DIR``: one sub-folder per object holding a textured mesh in metres (OBJ/GLB/PLY);
without it the generated demo objects are used (``--quick``: two of them). Each object is
captured by the scripted scan (30 Hz, D415-like noise on), reconstructed with the default
configuration (tsdf backend) and scored. ``--dataset DIR=REFERENCE`` (repeatable) scores a
ScanDataset already recorded with ground truth (e.g. by the autonomous loop, ``scancell sim
run``, several grasps) against REFERENCE (a mesh file or a demo object name) instead of
capturing. Per object:

- ``chamfer_mm`` (target <= 1.0), ``fscore_1mm`` (>= 0.8), ``fscore_2mm``, ``normal_consistency``,
  ``volume_iou``: the whole closed mesh after global registration + ICP (metrics.evaluate,
  1,000,000 samples); ``seen_chamfer_mm`` / ``seen_fscore_1mm``: the same where the surface
  was observed (the rest is closed-up unseen space, e.g. the bottom);
- ``track_trans_mm`` / ``track_rot_deg`` (<= 1.0 / 0.5): mean pose error after removing the
  best constant offset of the object frame (a reconstruction's frame is defined up to one);
  ``track_raw_trans_mm`` / ``track_raw_rot_deg`` (the same targets; the acceptance figure):
  against the true X_CO as they are;
- ``mask_iou_object`` (>= 0.95), ``mask_iou_gripper`` (>= 0.97): mean over all frames;
- ``texture_rgb_error``: mean |RGB| difference (0-255) of the baked texture to the reference
  albedo; ``reference_vs_images_rgb_error`` the same of the albedo to the rendered frames
  (shading and noise: the floor a texture baked from images can reach);
- ``watertight``; ``self_intersecting`` (triangles crossing beyond slivers, as the asset stage
  refuses them: recon.inertia.self_intersection_area; ``self_intersection_pairs`` /
  ``_area_fraction``); ``recon_wall_s`` (target <= 60 s) and ``wall_<stage>_s``;
- ``initial_points`` / ``initial_alignment``: the stage observation the scripted capture
  recorded before the pick (``--no-initial``: none) and the correction it gave grasp 0's
  ``X_GO`` estimate; ``grasp_kind``: the scripted top grasp, or the rim grasp that held it;
- ``render``: ``<renders>/<object>.png``, the textured reconstruction below its reference
  (``--renders DIR``, default ``recon_renders/`` beside ``--json``), and a contact sheet of
  all of them, ``contact_sheet_<json stem>.png``;
- ``grasps``; with several, ``track_grasp_<k>_trans_mm`` / ``_rot_deg`` per grasp (same
  single offset for the whole scan) and the tracker's per-grasp frame alignment.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import trimesh
from PIL import Image

from bench.objects import object_sources
from bench.report import write_results
from recon.dataset import ScanDataset, read_initial_observation, read_matrix
from recon.inertia import MINOR_INTERSECTION_AREA, self_intersection_area
from recon.mesh import load_mesh
from recon.metrics import MetricsConfig, evaluate
from recon.pipeline import reconstruct
from robot.transforms import invert, pose_error, transform_points


def _mean_offset(X: list[np.ndarray], gt: list[np.ndarray]) -> np.ndarray:
    """Best constant ``T`` with ``gt_i ~ X_i T`` (chordal mean of the per-frame offsets)."""
    D = np.stack([invert(a) @ b for a, b in zip(X, gt, strict=True)])
    U, _, Vt = np.linalg.svd(D[:, :3, :3].sum(axis=0))
    T = np.eye(4)
    T[:3, :3] = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
    T[:3, 3] = D[:, :3, 3].mean(axis=0)
    return T


def tracking_errors(ds: ScanDataset, out: Path) -> tuple[dict[str, float], np.ndarray]:
    """Mean translation (mm) / rotation (deg) errors of the tracked X_CO, offset-aligned and raw,
    and the offset ``T`` (true X_CO ~ tracked X_CO T)."""
    X = [read_matrix(out / "tracking/ob_in_cam" / f"{i:06d}.txt", (4, 4)) for i in range(len(ds))]
    gt = [invert(ds.X_WC) @ ds.gt_X_WO(i) for i in range(len(ds))]
    T = _mean_offset(X, gt)
    rel = np.array([pose_error(a @ T, b) for a, b in zip(X, gt, strict=True)])
    raw = np.array([pose_error(a, b) for a, b in zip(X, gt, strict=True)])
    return {
        "track_trans_mm": float(rel[:, 0].mean() * 1e3),
        "track_trans_p95_mm": float(np.percentile(rel[:, 0], 95) * 1e3),
        "track_rot_deg": float(np.degrees(rel[:, 1].mean())),
        "track_raw_trans_mm": float(raw[:, 0].mean() * 1e3),
        "track_raw_rot_deg": float(np.degrees(raw[:, 1].mean())),
    }, T


def texture_error(ds: ScanDataset, out: Path, reference: trimesh.Trimesh, T: np.ndarray) -> dict[str, float]:
    """Mean absolute RGB difference (0-255) of the baked texture to the reference's albedo, the
    reconstruction placed by the true poses (geometry alone cannot fix a can's turn), and
    the same for the reference against the camera images (the shading floor)."""
    import json

    from scipy.spatial import cKDTree

    vis = sorted((out / "texture").glob("*.obj"))
    if not vis or not isinstance(getattr(reference, "visual", None), trimesh.visual.TextureVisuals):
        return {}
    rec = trimesh.load(vis[0], force="mesh")
    X_OOc = np.asarray(json.loads((out / "mesh/mesh.json").read_text())["X_OOc"])
    rec.apply_transform(invert(T) @ X_OOc)
    pr, _, cr = trimesh.sample.sample_surface(rec, 30000, sample_color=True, seed=0)
    pg, _, cg = trimesh.sample.sample_surface(reference, 60000, sample_color=True, seed=1)
    _, idx = cKDTree(pg).query(pr)
    err = float(np.abs(cr[:, :3].astype(float) - cg[idx, :3].astype(float)).mean())
    floor = []
    for i in np.linspace(0, len(ds) - 1, 6).round().astype(int):
        pc = transform_points(invert(ds.X_WC) @ ds.gt_X_WO(int(i)), pg)
        u = np.rint(pc[:, 0] / pc[:, 2] * ds.K[0, 0] + ds.K[0, 2]).astype(int)
        v = np.rint(pc[:, 1] / pc[:, 2] * ds.K[1, 1] + ds.K[1, 2]).astype(int)
        ok = (u >= 0) & (u < ds.width) & (v >= 0) & (v < ds.height)
        d = ds.depth(int(i))
        ok[ok] = np.abs(d[v[ok], u[ok]] - pc[ok, 2]) < 0.002
        img = ds.rgb(int(i))[v[ok], u[ok]].astype(float)
        floor.append(float(np.abs(img - cg[ok, :3].astype(float)).mean()))
    return {"texture_rgb_error": err, "reference_vs_images_rgb_error": float(np.mean(floor))}


def mask_ious(ds: ScanDataset, out: Path) -> dict[str, float]:
    """Mean IoU of the object and gripper masks against the simulator's."""
    res: dict[str, list[float]] = {"object": [], "gripper": []}
    for i in range(len(ds)):
        for kind, ours, gt in (
            ("object", "masks", "ground_truth/masks"),
            ("gripper", "gripper_masks", "ground_truth/gripper_masks"),
        ):
            a = np.asarray(Image.open(out / "segmentation" / ours / f"{i:06d}.png")) > 0
            b = ds.mask(i, gt) > 0
            res[kind].append(float((a & b).sum() / max((a | b).sum(), 1)))
    return {
        "mask_iou_object": float(np.mean(res["object"])),
        "mask_iou_gripper": float(np.mean(res["gripper"])),
    }


def _reference(source: str) -> trimesh.Trimesh:
    if Path(source).exists():
        return load_mesh(source)
    from robot.sim.demo_objects import demo_mesh

    return demo_mesh(source)


def per_grasp_errors(ds: ScanDataset, out: Path, T: np.ndarray) -> dict[str, float]:
    """Mean translation (mm) / rotation (deg) error per grasp, with the scan's single offset ``T``."""
    grasps = sorted({r.grasp_index for r in ds.records})
    row: dict[str, float] = {"grasps": len(grasps)}
    if len(grasps) < 2:
        return row
    for g in grasps:
        idx = [i for i, r in enumerate(ds.records) if r.grasp_index == g]
        e = np.array(
            [
                pose_error(
                    read_matrix(out / "tracking/ob_in_cam" / f"{i:06d}.txt", (4, 4)) @ T,
                    invert(ds.X_WC) @ ds.gt_X_WO(i),
                )
                for i in idx
            ]
        )
        row[f"track_grasp_{g}_trans_mm"] = float(e[:, 0].mean() * 1e3)
        row[f"track_grasp_{g}_rot_deg"] = float(np.degrees(e[:, 1].mean()))
    return row


def _mass(label: str, source: str) -> float | None:
    """A mesh object's mass: the YCB table, else ``mass_kg.txt`` beside the mesh (demo objects: None)."""
    from bench.objects import YCB_MASSES_KG

    if label in YCB_MASSES_KG:
        return float(YCB_MASSES_KG[label])
    for folder in Path(source).parents if Path(source).exists() else ():
        if (folder / "mass_kg.txt").is_file():
            return float((folder / "mass_kg.txt").read_text().strip())
    return None


def capture_object(
    label: str, source: str, dataset_dir: Path, capture_hz: float = 30.0, initial: bool = True
) -> tuple[Any, str, list[str]]:
    """Scan one object with the scripted capture (D415-like noise on) into ``dataset_dir``:
    ``(capture result, grasp kind, failures)``. A mesh of unknown mass gets
    bench.objects.DEFAULT_DENSITY_KG_M3; the stage observation before the pick is recorded
    (``initial_observation.npz``) unless ``initial`` is false; a grasp that fails (GraspError /
    PlanningError) is retried with the next of :func:`robot.sim.scripted_grasps.scripted_grasp_plans`,
    side grasps first for an object whose opening a top grasp's display would not see into
    (:func:`grasp_plans`)."""
    from bench.objects import DEFAULT_DENSITY_KG_M3
    from robot.errors import GraspError, PlanningError
    from robot.sim.scripted_capture import ScriptedCaptureConfig, run_scripted_capture

    mass = _mass(label, source)
    density = DEFAULT_DENSITY_KG_M3 if mass is None and Path(source).exists() else None
    cfg = ScriptedCaptureConfig(
        object_source=source,
        depth_noise=True,
        capture_hz=capture_hz,
        mass_kg=mass,
        density_kg_m3=density,
        initial_observation=initial,
    )
    failures: list[str] = []
    for kind, yaw, grasp in grasp_plans(source, cfg):
        try:
            cfg_k = dataclasses.replace(cfg, stage_yaw_deg=yaw)
            return run_scripted_capture(cfg_k, dataset_dir, overwrite=True, grasp=grasp), kind, failures
        except (GraspError, PlanningError) as exc:
            failures.append(f"{kind}: {exc}")
    raise GraspError(f"no scripted grasp could scan {label} ({'; '.join(failures)})")


def capture_by_loop(label: str, source: str, dataset_dir: Path, seed: int = 0) -> Any:
    """Scan one object with the autonomous scan loop (:func:`robot.sim.scan_run.run_sim`: the bin
    pick, the two near-perpendicular display grasps, regrasps while the confidence map says surface
    is unseen) into ``dataset_dir``; returns the loop's :class:`~robot.procedure.ObjectReport`.
    A scan that fails raises :class:`~robot.errors.GraspError` with the loop's reason."""
    import shutil
    import tempfile

    from bench.objects import DEFAULT_DENSITY_KG_M3
    from robot.errors import GraspError
    from robot.sim.scan_run import SimRunConfig, run_sim

    cfg = SimRunConfig(
        objects=(source,), masses_kg=(_mass(label, source),), density_kg_m3=DEFAULT_DENSITY_KG_M3, seed=seed
    )
    with tempfile.TemporaryDirectory(prefix="scancell-loop-") as tmp:
        res = run_sim(cfg, tmp)
        done = [r for r in res.reports if r.outcome == "scanned" and r.dataset_dir is not None]
        if not done:
            reasons = (
                "; ".join(f"{r.name}: {r.outcome} ({r.reason})" for r in res.reports) or "no object picked"
            )
            raise GraspError(f"the scan loop could not scan {label}: {reasons}")
        if dataset_dir.exists():
            shutil.rmtree(dataset_dir)
        shutil.move(str(done[0].dataset_dir), dataset_dir)
        return done[0]


def grasp_plans(source: str, cfg: Any) -> list[tuple[str, float, Any]]:
    """(kind, stage yaw deg, grasp function) the scripted scan of ``source`` tries in turn: the top
    grasp, then rim grasps (:func:`robot.sim.scripted_grasps.scripted_grasp_plans`); an object whose
    top is open deeper than the scan camera, looking down at the display point, sees into it during
    a top grasp's turn (:func:`robot.sim.scripted_grasps.opening_hidden_from_top_display`: the
    mug) tries the side grasps its mesh allows first (:func:`robot.sim.scripted_grasps.side_grasp_plans`)."""
    from robot.sim.objects import prepare_object
    from robot.sim.scene import stage_pose
    from robot.sim.scripted_grasps import (
        opening_hidden_from_top_display,
        scripted_grasp_plans,
        side_grasp_plans,
    )

    plans = [(kind, 0.0, fn) for kind, fn in scripted_grasp_plans()]
    cam = cfg.cell.scene.scan_camera
    d = np.asarray(cam.target_W, dtype=np.float64) - np.asarray(cam.pos_W, dtype=np.float64)
    look_down = float(np.arctan2(-d[2], np.linalg.norm(d[:2])))
    asset = prepare_object(source, mass_kg=cfg.mass_kg, density_kg_m3=cfg.density_kg_m3, seed=cfg.seed)
    X_WO = stage_pose(cfg.cell.scene, asset)
    if opening_hidden_from_top_display(asset, X_WO, look_down):
        plans = side_grasp_plans(asset, X_WO, cfg.cell.scene.gripper) + plans
    return plans


def run_object(
    label: str,
    source: str,
    work: Path,
    samples: int,
    capture_hz: float,
    initial: bool = True,
    renders: Path | None = None,
) -> dict[str, Any]:
    """Capture (:func:`capture_object`), reconstruct and score one object."""
    cap, kind, failures = capture_object(label, source, work / f"scan_{label}", capture_hz, initial)
    row = score_dataset(label, cap.dataset_dir, source, work, samples, renders)
    row["capture_wall_s"] = float(cap.wall_s)
    row["grasp_kind"] = kind
    if failures:
        row["grasp_failures"] = failures
    init = read_initial_observation(cap.dataset_dir)
    row["initial_points"] = 0 if init is None else len(init[0])
    return row


def render_comparison(
    label: str, out: Path, reference: trimesh.Trimesh, X_ref_recon: Any, row: dict[str, Any], renders: Path
) -> Path:
    """``renders/<label>.png``: the textured reconstruction (placed by the metrics' alignment) below its reference."""
    from recon.preview import mesh_comparison

    vis = sorted((out / "texture").glob("*.obj"))
    rec = trimesh.load(vis[0], force="mesh") if vis else load_mesh(out / "mesh/mesh.ply")
    rec.apply_transform(np.asarray(X_ref_recon))
    title = (
        f"{label}: Chamfer {row['chamfer_mm']:.2f} mm, F1@1mm {row['fscore_1mm']:.3f}, "
        f"volume IoU {row['volume_iou'] or float('nan'):.3f}"
    )
    return mesh_comparison(reference, rec, renders / f"{label}.png", title)


def score_dataset(
    label: str, dataset: Path, source: str, work: Path, samples: int, renders: Path | None = None
) -> dict[str, Any]:
    """Reconstruct a recorded ScanDataset (with ground truth) and score it against ``source``
    (and, with ``renders``, picture it beside the reference: :func:`render_comparison`)."""
    ds = ScanDataset(dataset)
    if not ds.has_ground_truth():
        raise ValueError(f"{dataset}: no ground truth (ground_truth/ob_in_world) to score tracking against")
    res = reconstruct(ds, work / f"recon_{label}")
    out = res.out_dir
    mesh = load_mesh(out / "mesh/mesh.ply")
    observed = np.load(out / "mesh/observed.npy")
    ref = _reference(source)
    scores = evaluate(
        mesh,
        ref,
        MetricsConfig(n_samples=samples),
        face_observed=observed[mesh.faces].all(axis=1),
    )
    row: dict[str, Any] = {"object": label, "frames": len(ds)}
    keys = (
        "chamfer_mm",
        "fscore_1mm",
        "fscore_2mm",
        "normal_consistency",
        "volume_iou",
        "seen_chamfer_mm",
        "seen_fscore_1mm",
        "seen_area_fraction",
    )
    row.update({k: scores.get(k) for k in keys})
    track, T = tracking_errors(ds, out)
    row.update(track)
    row.update(per_grasp_errors(ds, out, T))
    init = res.report["stages"]["tracking"].get("initial_alignment") or {}
    if init:
        row["initial_alignment"] = init
    align = res.report["stages"]["tracking"].get("grasp_alignment") or {}
    if align:
        row["grasp_alignment"] = align
    row.update(texture_error(ds, out, ref, T))
    row.update(mask_ious(ds, out))
    if renders is not None:
        row["render"] = str(render_comparison(label, out, ref, scores["X_ref_recon"], row, renders))
    row["watertight"] = bool(res.report["watertight"])
    # the asset stage refuses a mesh that crosses itself beyond slivers (recon.inertia): the
    # watertight check alone let the surface snap's crossings through (session 5)
    pairs, share = self_intersection_area(load_mesh(out / "mesh/mesh.ply"))
    row["self_intersection_pairs"] = int(pairs)
    row["self_intersection_area_fraction"] = float(share)
    row["self_intersecting"] = bool(share >= MINOR_INTERSECTION_AREA)
    row["recon_wall_s"] = float(res.report["recon_wall_s"])
    row.update({f"wall_{k}_s": float(v) for k, v in res.report["stage_wall_s"].items()})
    return row


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--objects", type=Path, default=None, help="folder with one sub-folder per object mesh")
    ap.add_argument("--json", type=Path, default=Path("bench/results/recon.json"))
    ap.add_argument("--quick", action="store_true", help="two objects only")
    ap.add_argument(
        "--only", default=None, metavar="NAME[,NAME]", help="only these objects (comma-separated labels)"
    )
    ap.add_argument(
        "--dataset",
        action="append",
        default=[],
        metavar="DIR=REFERENCE",
        help="score a recorded ScanDataset against REFERENCE (mesh path or demo name) instead of capturing",
    )
    ap.add_argument(
        "--no-initial",
        action="store_true",
        help="do not record the object's initial (stage) observation: tracking keeps the grasp's X_GO estimate",
    )
    ap.add_argument("--samples", type=int, default=1_000_000, help="surface samples per mesh")
    ap.add_argument("--capture-hz", type=float, default=30.0)
    ap.add_argument("--work", type=Path, default=None, help="keep scans and runs here (default: a temp dir)")
    ap.add_argument(
        "--renders",
        type=Path,
        default=None,
        help="folder for <object>.png (reconstruction beside its reference) and contact_sheet_<json stem>.png "
        "(default: recon_renders/ beside --json)",
    )
    ap.add_argument("--no-renders", action="store_true", help="no pictures")
    args = ap.parse_args(argv)
    datasets = []
    for spec in args.dataset:
        d, sep, ref = spec.rpartition("=")
        if not sep or not d:
            ap.error(f"--dataset {spec!r}: expected DIR=REFERENCE")
        datasets.append((f"{Path(d).parent.name}_{Path(d).name}", Path(d), ref))
    objs = [] if datasets else object_sources(args.objects)
    if args.quick:
        objs = objs[:2]
    if args.only:
        keep = {n.strip() for n in args.only.split(",") if n.strip()}
        missing = keep - {label for label, _ in objs}
        if missing:
            ap.error(f"--only: no object named {', '.join(sorted(missing))}")
        objs = [(label, src) for label, src in objs if label in keep]
    renders = None if args.no_renders else (args.renders or args.json.parent / "recon_renders")
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_recon_") as tmp:
        work = args.work or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        for label, source in objs:
            print(f"== {label}", flush=True)
            try:
                rows.append(
                    run_object(
                        label, source, work, args.samples, args.capture_hz, not args.no_initial, renders
                    )
                )
            except Exception as exc:
                rows.append({"object": label, "error": f"{type(exc).__name__}: {exc}"})
            print(rows[-1], flush=True)
        for label, d, ref in datasets:
            print(f"== {label} ({d})", flush=True)
            try:
                rows.append(score_dataset(label, d, ref, work, args.samples, renders))
            except Exception as exc:
                rows.append({"object": label, "error": f"{type(exc).__name__}: {exc}"})
            print(rows[-1], flush=True)
    targets = {
        "chamfer_mm": 1.0,
        "fscore_1mm": 0.8,
        "track_trans_mm": 1.0,
        "track_rot_deg": 0.5,
        "track_raw_trans_mm": 1.0,
        "track_raw_rot_deg": 0.5,
        "mask_iou_object": 0.95,
        "mask_iou_gripper": 0.97,
        "recon_wall_s": 60.0,
    }
    pictures = [Path(r["render"]) for r in rows if r.get("render")]
    if renders is not None and pictures:
        from recon.preview import image_grid

        sheet = image_grid(pictures, renders / f"contact_sheet_{args.json.stem}.png")
        print(f"renders: {renders}/<object>.png, {sheet}", flush=True)
    write_results(args.json, "recon", {"objects": rows, "targets": targets}, rows)


if __name__ == "__main__":
    main()

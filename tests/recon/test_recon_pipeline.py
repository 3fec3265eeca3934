"""The pipeline on a simulated scan: tracking, masks, mesh, texture, resume, bad input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image
from scipy.spatial.transform import Rotation

from recon.backends import BACKENDS
from recon.dataset import ScanDataset, read_matrix
from recon.mesh import load_mesh
from recon.metrics import MetricsConfig, evaluate
from recon.pipeline import STAGES, ReconResult, reconstruct
from recon.prompts import Prompt, segment_with_prompts
from robot.errors import DatasetError
from robot.sim.demo_objects import demo_mesh
from robot.transforms import invert, pose_error
from tests.recon.conftest import fast_config


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def test_backend_registered() -> None:
    assert "tsdf" in BACKENDS.names() and BACKENDS.entry("tsdf").available


def test_tracking_error_within_targets(scan_dir: Path, recon_run: ReconResult) -> None:
    ds = ScanDataset(scan_dir)
    X = [
        read_matrix(recon_run.out_dir / "tracking/ob_in_cam" / f"{i:06d}.txt", (4, 4)) for i in range(len(ds))
    ]
    gt = [invert(ds.X_WC) @ ds.gt_X_WO(i) for i in range(len(ds))]
    raw = np.array([pose_error(a, b) for a, b in zip(X, gt, strict=True)])
    T = invert(X[0]) @ gt[0]  # the object frame of a reconstruction is defined up to a constant offset
    rel = np.array([pose_error(a @ T, b) for a, b in zip(X, gt, strict=True)])
    assert rel[:, 0].mean() < 1.0e-3 and np.degrees(rel[:, 1].mean()) < 0.5
    assert raw[:, 0].mean() < 1.0e-3 and np.degrees(raw[:, 1].mean()) < 0.5, (
        raw[:, 0].mean(),
        raw[:, 1].mean(),
    )


def test_masks_match_ground_truth(scan_dir: Path, recon_run: ReconResult) -> None:
    ds = ScanDataset(scan_dir)
    out = recon_run.out_dir / "segmentation"
    io, ig = [], []
    for i in range(0, len(ds), 4):
        o = np.asarray(Image.open(out / "masks" / f"{i:06d}.png")) > 0
        g = np.asarray(Image.open(out / "gripper_masks" / f"{i:06d}.png")) > 0
        io.append(_iou(o, ds.mask(i, "ground_truth/masks") > 0))
        ig.append(_iou(g, ds.mask(i, "ground_truth/gripper_masks") > 0))
    assert np.mean(io) >= 0.95, io
    assert np.mean(ig) >= 0.97, ig


def test_mesh_is_closed_textured_and_accurate(recon_run: ReconResult) -> None:
    rep = json.loads((recon_run.out_dir / "report.json").read_text())
    assert rep["watertight"] is True
    assert set(rep["stage_wall_s"]) == set(STAGES)
    mesh = load_mesh(recon_run.out_dir / "mesh/mesh.ply")
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    assert len(mesh.faces) <= 8000 * 1.1
    np.testing.assert_allclose(mesh.center_mass, 0.0, atol=1e-4)  # canonical frame: centroid origin
    for rel in rep["visual"].values():
        assert (recon_run.out_dir / rel).is_file()
    obj = trimesh.load(recon_run.out_dir / rep["visual"]["obj"], process=False)
    assert isinstance(getattr(obj, "visual", None), trimesh.visual.TextureVisuals)
    scores = evaluate(mesh, demo_mesh("can"), MetricsConfig(n_samples=40000))
    assert scores["chamfer_mm"] < 1.5 and scores["fscore_2mm"] > 0.85, scores
    assert (scores["volume_iou"] or 0) > 0.9
    assert (recon_run.out_dir / "config.json").is_file()


def test_prompted_mask_from_two_clicks(scan_dir: Path, recon_run: ReconResult) -> None:
    ds = ScanDataset(scan_dir)
    gt0 = ds.mask(0, "ground_truth/masks") > 0
    vs, us = np.nonzero(gt0)
    order = np.argsort(vs)
    clicks = [(float(us[order[len(order) // 3]]), float(vs[order[len(order) // 3]]))]
    clicks.append((float(us[order[2 * len(order) // 3]]), float(vs[order[2 * len(order) // 3]])))
    X = [
        read_matrix(recon_run.out_dir / "tracking/ob_in_cam" / f"{i:06d}.txt", (4, 4)) for i in range(len(ds))
    ]
    frames = [0, 20, 45]
    masks = segment_with_prompts(ds, [Prompt(0, clicks, [])], X_CO=X, frames=frames)
    for m, i in zip(masks, frames, strict=True):
        assert _iou(m > 0, ds.mask(i, "ground_truth/masks") > 0) > 0.9, i


def test_killed_run_resumes_without_redoing_finished_stages(recon_run: ReconResult, tmp_path: Path) -> None:
    out = tmp_path / "run"
    shutil.copytree(recon_run.out_dir, out)
    for s in ("fusion", "mesh", "texture"):
        shutil.rmtree(out / s)
        (out / "stages" / f"{s}.json").unlink()
    ds = recon_run.report["dataset"]

    def killer(fraction: float, message: str) -> None:
        if message.startswith("fusion: fusing frame 5"):
            raise KeyboardInterrupt("killed")

    with pytest.raises(KeyboardInterrupt):
        reconstruct(ds, out, fast_config(), progress=killer)
    assert not (out / "fusion").exists() and (out / "tracking").is_dir()
    res = reconstruct(ds, out, fast_config())
    assert res.ran == ["fusion", "mesh", "texture"]
    assert res.report["watertight"]
    cfg = fast_config()
    cfg.mesh.target_faces = 6000  # a config change redoes only the stages it reaches
    assert reconstruct(ds, out, cfg).ran == ["mesh", "texture"]


def _small_copy(scan_dir: Path, dst: Path, n: int = 6) -> Path:
    shutil.copytree(scan_dir, dst, ignore=shutil.ignore_patterns("rgb", "depth", "ground_truth"))
    for sub in ("rgb", "depth"):
        (dst / sub).mkdir()
        for i in range(n):
            shutil.copyfile(scan_dir / sub / f"{i * 10:06d}.png", dst / sub / f"{i:06d}.png")
    lines = (scan_dir / "frames.jsonl").read_text().splitlines()[::10][:n]
    recs = [json.loads(line) | {"index": i} for i, line in enumerate(lines)]
    (dst / "frames.jsonl").write_text("\n".join(json.dumps(r) for r in recs) + "\n")
    return dst


def test_bad_input_names_the_frame_and_resumes_after_fix(scan_dir: Path, tmp_path: Path) -> None:
    ds_dir = _small_copy(scan_dir, tmp_path / "small")
    good = (ds_dir / "depth/000003.png").read_bytes()
    Image.fromarray(np.zeros((480, 640), np.uint16)).save(ds_dir / "depth/000003.png")
    out = tmp_path / "run"
    with pytest.raises(DatasetError, match=r"000003\.png: frame 3 has no valid depth"):
        reconstruct(ds_dir, out, fast_config())
    (ds_dir / "depth/000003.png").write_bytes(good)
    res = reconstruct(ds_dir, out, fast_config())
    assert res.report["watertight"]
    (ds_dir / "depth/000004.png").write_bytes(b"garbage")
    with pytest.raises(DatasetError, match=r"000004\.png: frame 4 is corrupt"):
        reconstruct(ds_dir, out, fast_config())
    assert (out / "mesh/mesh.ply").is_file()  # earlier outputs stay intact
    (ds_dir / "rgb/000005.png").unlink()
    with pytest.raises(DatasetError, match="5 rgb frames, 6 depth frames"):
        reconstruct(ds_dir, out, fast_config())
    (ds_dir / "cam_K.txt").write_text("1 0\n0 1\n")
    with pytest.raises(DatasetError, match="3x3"):
        reconstruct(ds_dir, out, fast_config())


def _linked_copy(scan_dir: Path, dst: Path, skip: tuple[str, ...] = ()) -> Path:
    dst.mkdir()
    for p in scan_dir.iterdir():
        if p.name not in skip:
            (dst / p.name).symlink_to(p.resolve())
    return dst


def test_scripted_capture_records_the_stage_observation(scan_dir: Path, recon_run: ReconResult) -> None:
    """The capture's own initial observation: object points above the stage, each with the
    centre of the camera that saw it, near the true object; tracking registered grasp 0 to it."""
    from recon.dataset import read_initial_observation, read_initial_rays
    from robot.sim.demo_objects import demo_mesh
    from robot.transforms import transform_points

    init, rays = read_initial_observation(scan_dir), read_initial_rays(scan_dir)
    assert init is not None and rays is not None and len(init[0]) > 1000
    p_O = transform_points(invert(init[2]), init[0])  # in O by the pose the capture placed it at
    dist = np.abs(trimesh.proximity.signed_distance(demo_mesh("can"), p_O[::20]))
    assert np.median(dist) < 2e-3, np.median(dist)
    assert len({tuple(o) for o in rays[1].round(3)}) >= 2  # stage cameras and the scan camera
    assert recon_run.report["stages"]["tracking"]["initial_alignment"]["applied"]


def test_initial_observation_re_estimates_the_grasp_offset(
    scan_dir: Path, recon_run: ReconResult, tmp_path: Path
) -> None:
    """An initial observation in the true object frame brings the shifted X_GO estimate back."""
    from recon.dataset import INITIAL_OBSERVATION, write_initial_observation
    from recon.initial_alignment import align_to_initial
    from recon.registration import _masked_points, grasp_offsets
    from recon.tracking import TrackerConfig
    from robot.transforms import transform_points

    src = ScanDataset(scan_dir)
    masks = [
        np.asarray(Image.open(recon_run.out_dir / "segmentation/masks" / f"{i:06d}.png"))
        for i in range(len(src))
    ]
    X_GO_est = grasp_offsets(src)[0]
    X_WG = np.asarray(src.meta.grasps[0]["X_WG"])
    # the "stage" cloud: masked points of a few frames in the true object frame, placed in W
    # by the pose the estimate gives the object (so in O_est they sit where O_true has them)
    P, C = [], []
    for i in range(0, len(src), max(1, len(src) // 12)):
        p_C, rgb = _masked_points(src, masks, i)
        P.append(transform_points(invert(src.gt_X_WO(i)) @ src.X_WC, p_C))
        C.append(rgb)
    X_WO_est = X_WG @ X_GO_est
    true = [invert(r.X_WG_array) @ src.gt_X_WO(i) for i, r in enumerate(src.records)]
    stage = (transform_points(X_WO_est, np.concatenate(P)), np.concatenate(C), X_WO_est)
    # closing the fingers pushed the object: the estimate is 3 mm off along the closing axis and
    # turned 1 degree about the approach; the stage cloud (made from the estimate's X_WO, i.e. in
    # the frame the object really had) brings it back
    S = np.eye(4)
    S[:3, :3] = Rotation.from_euler("x", 1.0, degrees=True).as_matrix()
    S[:3, 3] = (0.0, 0.003, 0.0)
    X_GO_push = S @ X_GO_est
    root = _linked_copy(scan_dir, tmp_path / "scan", skip=(INITIAL_OBSERVATION, "meta.json"))
    meta = json.loads((scan_dir / "meta.json").read_text())
    meta["grasps"][0]["X_GO_estimate"] = X_GO_push.tolist()
    (root / "meta.json").write_text(json.dumps(meta))
    ds = ScanDataset(root)
    assert align_to_initial(ds, masks, TrackerConfig()) == (None, {})
    before = np.mean([pose_error(X_GO_push, t)[0] for t in true])
    assert before > 2.5e-3
    write_initial_observation(ds.root, *stage)
    C0, info = align_to_initial(ds, masks, TrackerConfig())
    assert C0 is not None and info["applied"] and info["fitness"] > info["fitness_uncorrected"] + 0.1
    err = np.array([pose_error(X_GO_push @ C0, t) for t in true])
    assert err[:, 0].mean() < 0.5e-3 and np.degrees(err[:, 1].mean()) < 0.3
    (ds.root / INITIAL_OBSERVATION).write_bytes(b"not an npz")
    with pytest.raises(DatasetError, match=INITIAL_OBSERVATION):
        align_to_initial(ds, masks, TrackerConfig())

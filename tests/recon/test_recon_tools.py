"""Metrics, the BundleSDF import with model-free tracking, and the recon CLI commands."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh
import typer
from typer.testing import CliRunner

from recon.bundlesdf import import_bundlesdf
from recon.dataset import ScanDataset
from recon.metrics import MetricsConfig, evaluate
from recon.tracking import Tracker, TrackerConfig, has_kinematics
from robot.errors import DatasetError
from robot.transforms import invert, make_pose, pose_error, rot_z, transform_points
from server.commands.recon import register


def test_metrics_of_a_moved_copy_are_perfect() -> None:
    ref = trimesh.creation.box((0.08, 0.05, 0.03))
    moved = ref.copy()
    moved.apply_transform(make_pose(rot_z(0.4), [0.1, -0.02, 0.05]))
    s = evaluate(moved, ref, MetricsConfig(n_samples=20000))
    assert s["chamfer_mm"] < 0.6 and s["fscore_2mm"] > 0.99  # 20k samples: ~0.4 mm sampling floor
    assert s["normal_consistency"] > 0.98 and s["volume_iou"] > 0.97
    bigger = trimesh.creation.box((0.084, 0.05, 0.03))
    assert evaluate(bigger, ref, MetricsConfig(n_samples=20000))["volume_iou"] < 0.97


def _bundlesdf(scan_dir: Path, dst: Path, frames: list[int], poses: bool) -> Path:
    ds = ScanDataset(scan_dir)
    for sub in ("rgb", "depth", "masks", "ob_in_cam"):
        (dst / sub).mkdir(parents=True)
    for j, i in enumerate(frames):
        shutil.copyfile(scan_dir / "rgb" / f"{i:06d}.png", dst / "rgb" / f"{j:06d}.png")
        shutil.copyfile(scan_dir / "depth" / f"{i:06d}.png", dst / "depth" / f"{j:06d}.png")
        shutil.copyfile(scan_dir / "ground_truth/masks" / f"{i:06d}.png", dst / "masks" / f"{j:06d}.png")
        np.savetxt(dst / "ob_in_cam" / f"{j:06d}.txt", invert(ds.X_WC) @ ds.gt_X_WO(i))
    if not poses:
        shutil.rmtree(dst / "ob_in_cam")
    np.savetxt(dst / "cam_K.txt", ds.K)
    return dst


def test_import_and_model_free_tracking(scan_dir: Path, tmp_path: Path) -> None:
    src = _bundlesdf(scan_dir, tmp_path / "bsdf", list(range(0, 12)), poses=False)
    ds = ScanDataset(import_bundlesdf(src, tmp_path / "scan"))
    assert len(ds) == 12 and not has_kinematics(ds)
    masks = [ds.mask(i) for i in range(len(ds))]
    res = Tracker(TrackerConfig()).track(ds, masks)
    full = ScanDataset(scan_dir)
    truth = [invert(full.X_WC) @ full.gt_X_WO(i) for i in range(12)]
    T = invert(res.X_CO[0]) @ truth[0]
    err = np.array([pose_error(a @ T, b) for a, b in zip(res.X_CO, truth, strict=True)])
    assert err[:, 0].mean() < 3e-3 and np.degrees(err[:, 1].mean()) < 2.0, err


def test_import_rejects_mismatched_counts_and_bad_K(scan_dir: Path, tmp_path: Path) -> None:
    src = _bundlesdf(scan_dir, tmp_path / "bsdf", [0, 1, 2], poses=True)
    (src / "ob_in_cam" / "000002.txt").unlink()
    with pytest.raises(DatasetError, match="2 files for 3 frames"):
        import_bundlesdf(src, tmp_path / "scan")
    np.savetxt(src / "cam_K.txt", np.eye(4))
    with pytest.raises(DatasetError, match="3x3"):
        import_bundlesdf(src, tmp_path / "scan")


def test_cli_eval_and_import(scan_dir: Path, tmp_path: Path) -> None:
    app = typer.Typer()
    register(app)

    @app.callback()
    def _root() -> None:
        """Root so sub-commands keep their names."""

    runner = CliRunner()
    a, b = tmp_path / "a.ply", tmp_path / "b.ply"
    trimesh.creation.box((0.05, 0.05, 0.05)).export(a)
    trimesh.creation.box((0.05, 0.05, 0.052)).export(b)
    r = runner.invoke(app, ["eval", "--reference", str(a), "--mesh", str(b), "--samples", "20000"])
    assert r.exit_code == 0, r.output
    assert "chamfer_mm" in r.output and "volume_iou" in r.output
    r = runner.invoke(app, ["eval", "--reference", str(a), "--mesh", str(tmp_path / "nope.obj")])
    assert r.exit_code == 2
    r = runner.invoke(app, ["reconstruct", str(tmp_path / "missing"), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2
    for bad in ("resolution", "no_such_field=1"):  # not FIELD=VALUE / not a NeuralConfig field: named
        r = runner.invoke(app, ["reconstruct", str(scan_dir), "--out", str(tmp_path / "o"), "--neural", bad])
        assert r.exit_code == 2 and bad.split("=")[0] in r.output, r.output
    assert not (tmp_path / "o").exists()  # refused before anything ran
    src = _bundlesdf(scan_dir, tmp_path / "bsdf", [0, 1], poses=True)
    r = runner.invoke(app, ["import", str(src), "--out", str(tmp_path / "imp")])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "imp" / "meta.json").is_file() and len(ScanDataset(tmp_path / "imp")) == 2


def test_carve_rays_stops_short_of_the_surface_point() -> None:
    """Rays carve the voxels between their camera and the last ``gap`` before the point, nothing behind."""
    from recon.backends.tsdf import carve_rays

    vox, shape, origin = 0.001, (50, 20, 20), np.zeros(3)
    # two rays along +x at y = z = 10 mm: points at x = 30 mm, cameras far along -x
    pts = np.array([[0.030, 0.010, 0.010], [0.030, 0.012, 0.010]])
    cams = np.array([[-1.0, 0.010, 0.010], [-1.0, 0.012, 0.010]])
    hit = carve_rays(pts, cams, origin, vox, shape, gap_m=0.003, chunk=1)
    i, j, k = np.unravel_index(hit, shape)
    assert set(j.tolist()) == {10, 12} and set(k.tolist()) == {10}
    assert i.min() == 0 and i.max() == 27  # up to 3 mm before x = 30 mm, none behind
    assert len(hit) == 2 * 28


def test_mesh_closes_a_hole_larger_than_a_quad() -> None:
    """A sphere with the fan of one vertex removed (a pentagon hole: too big for fill_holes) comes out closed."""
    import trimesh

    from recon.mesh import build_mesh

    s = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    keep = ~np.any(s.faces == 0, axis=1)
    assert (~keep).sum() == 5
    res = build_mesh(np.asarray(s.vertices), np.asarray(s.faces)[keep], np.ones(len(s.vertices), bool))
    assert res.checks["watertight"] and res.checks["manifold"]
    assert abs(res.mesh.volume - s.volume) / s.volume < 0.01


def test_coincident_vertices_are_separated_so_a_position_merge_stays_closed() -> None:
    """Two closed boxes meeting along one edge (distinct vertices, same positions) are refused by the
    checks (an OBJ reader merging by position would get an edge of four faces) until separated."""
    from recon.mesh import _separate_coincident, mesh_checks
    from robot.sim.objects import merged_geometry

    a = trimesh.creation.box((0.02, 0.02, 0.02))
    b = trimesh.creation.box((0.02, 0.02, 0.02))
    b.apply_translation((0.02, 0.02, 0.0))  # a's edge at x = y = +0.01 is b's at x = y = -0.01
    pinched = trimesh.Trimesh(
        np.vstack([a.vertices, b.vertices]), np.vstack([a.faces, b.faces + len(a.vertices)]), process=False
    )
    before = mesh_checks(pinched)
    assert before["watertight"] and not before["positions_unique"] and not before["ok"]
    assert not merged_geometry(pinched).is_watertight
    fixed = _separate_coincident(pinched)
    after = mesh_checks(fixed)
    assert after["positions_unique"] and after["watertight"]
    assert merged_geometry(fixed).is_watertight
    assert np.abs(fixed.vertices - pinched.vertices).max() < 1e-5


def test_gripper_volume_test_equals_the_part_by_part_test_everywhere() -> None:
    """The gripper volume's box pre-filter in O keeps exactly the points the part tests accept
    (random poses, a margin, points all around and inside the gripper)."""
    from scipy.spatial.transform import Rotation

    from recon.segmentation import _inside_parts, gripper_volume_O
    from robot.gripper import WSG50

    rng = np.random.default_rng(0)
    for k in range(4):
        X = np.eye(4)
        X[:3, :3] = Rotation.random(random_state=k).as_matrix()
        X[:3, 3] = rng.uniform(-0.05, 0.05, 3)
        p = rng.uniform(-0.15, 0.15, (200_000, 3))
        got = gripper_volume_O(X, 0.04, margin_m=0.002)(p)
        want = _inside_parts(transform_points(invert(X), p), WSG50, 0.04, 0.002)
        assert want.sum() > 1000
        np.testing.assert_array_equal(got, want)

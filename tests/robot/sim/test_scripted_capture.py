"""The scripted capture end to end: pick, full wrist turn, place, dataset written and consistent."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from recon.dataset import ScanDataset
from robot.errors import GraspError, MeshError, UnknownNameError
from robot.pointcloud import depth_to_points
from robot.sim.demo_objects import demo_mesh
from robot.sim.scripted_capture import CaptureResult, ScriptedCaptureConfig, run_scripted_capture
from robot.transforms import invert, transform_points

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(scope="module", autouse=True)
def _isolated_cache(cache_dir: Path) -> object:
    mp = pytest.MonkeyPatch()
    mp.setenv("SCANCELL_CACHE_DIR", str(cache_dir))
    yield
    mp.undo()


@pytest.fixture(scope="module")
def captures(tmp_path_factory: pytest.TempPathFactory) -> dict[str, CaptureResult]:
    root = tmp_path_factory.mktemp("scans")
    out = {}
    for name in ("box", "bottle"):
        cfg = ScriptedCaptureConfig(object_source=name, depth_noise=False)
        out[name] = run_scripted_capture(cfg, root / name)
    return out


@pytest.mark.parametrize("name", ["box", "bottle"])
def test_object_follows_the_gripper_through_the_full_turn(
    captures: dict[str, CaptureResult], name: str
) -> None:
    r = captures[name]
    ds = ScanDataset(r.dataset_dir)
    wrist = np.array([rec.q[6] for rec in ds.records])
    assert wrist.max() > np.deg2rad(160) and wrist.min() < np.deg2rad(-160), "the wrist made the full turn"
    # ~30 Hz of sim time over the whole turn
    times = np.array([rec.time_s for rec in ds.records])
    assert np.median(np.diff(times)) == pytest.approx(1 / 30, abs=2e-3)
    assert r.follow_error_mm < 5.0
    # independent check from the written ground truth: X_GO stays put within 5 mm at the object's extremities
    mesh = demo_mesh(name)
    corners = trimesh.bounds.corners(mesh.bounds)
    X_GO0 = invert(ds.records[0].X_WG_array) @ ds.gt_X_WO(0)
    worst = 0.0
    for i in range(0, len(ds), 10):
        X_GO = invert(ds.records[i].X_WG_array) @ ds.gt_X_WO(i)
        worst = max(
            worst,
            float(
                np.max(
                    np.linalg.norm(transform_points(X_GO, corners) - transform_points(X_GO0, corners), axis=1)
                )
            ),
        )
    assert worst < 5e-3
    assert all(rec.gripper_width_m > 0.005 for rec in ds.records), "the object stayed between the fingers"


def test_depth_and_pose_are_consistent(captures: dict[str, CaptureResult]) -> None:
    """Object pixels back-projected from depth land within 3 mm of the true mesh at the true pose (noise off)."""
    r = captures["box"]
    ds = ScanDataset(r.dataset_dir)
    mesh = demo_mesh("box")
    query = trimesh.proximity.ProximityQuery(mesh)
    for i in (0, len(ds) // 3, 2 * len(ds) // 3, len(ds) - 1):
        mask = ds.mask(i, "ground_truth/masks") > 0
        mask &= ds.depth(i) > 0
        assert mask.sum() > 500, f"frame {i}: the object is visible"
        cloud = depth_to_points(ds.depth(i), ds.K, ds.X_WC, mask=mask)
        p_O = transform_points(invert(ds.gt_X_WO(i)), cloud.points)
        p_O = p_O[np.random.default_rng(i).choice(len(p_O), size=min(len(p_O), 3000), replace=False)]
        _, dist, _ = query.on_surface(p_O)
        assert np.percentile(dist, 99) < 3e-3, (
            f"frame {i}: 99th percentile {np.percentile(dist, 99) * 1e3:.2f} mm"
        )
        assert np.median(dist) < 1e-3


def test_contact_sheet_and_meta(captures: dict[str, CaptureResult]) -> None:
    r = captures["box"]
    assert r.contact_sheet.is_file() and r.contact_sheet.stat().st_size > 10_000
    ds = ScanDataset(r.dataset_dir)
    assert ds.meta.complete and ds.meta.simulated and ds.meta.object_name == "box"
    assert ds.meta.grasps and "X_GO_estimate" in ds.meta.grasps[0]
    assert ds.has_ground_truth()


def test_bad_object_inputs_leave_nothing_behind(tmp_path: Path) -> None:
    with pytest.raises(UnknownNameError, match="box"):
        run_scripted_capture(ScriptedCaptureConfig(object_source="no_such_object"), tmp_path / "a")
    with pytest.raises(MeshError, match=r"nope\.obj.*not found"):
        run_scripted_capture(ScriptedCaptureConfig(object_source=str(tmp_path / "nope.obj")), tmp_path / "b")
    big = trimesh.creation.box((150.0, 90.0, 60.0))  # millimetres, not metres
    big.export(tmp_path / "mm.obj")
    with pytest.raises(MeshError, match=r"metres|millimetres"):
        run_scripted_capture(ScriptedCaptureConfig(object_source=str(tmp_path / "mm.obj")), tmp_path / "c")
    wide = trimesh.creation.box((0.13, 0.13, 0.05))  # wider than the 110 mm stroke on both sides
    wide.export(tmp_path / "wide.obj")
    with pytest.raises(GraspError, match=r"130 mm across.*opens 110 mm"):
        run_scripted_capture(
            ScriptedCaptureConfig(object_source=str(tmp_path / "wide.obj"), mass_kg=0.2), tmp_path / "d"
        )
    assert not any(p.name in ("a", "b", "c", "d") for p in tmp_path.iterdir())

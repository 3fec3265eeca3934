"""The full bin-to-bin loop on two generated objects (slow: about two minutes)."""

from __future__ import annotations

import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from recon.dataset import ScanDataset
from robot.events import Event, GraspsChosen, ObjectFinished
from robot.procedure import ProcedureConfig, approach_bucket, reaches_around
from robot.sim.scan_run import SimRunConfig, SimRunResult, run_sim
from robot.transforms import make_pose, rot_y

pytestmark = pytest.mark.slow


def _run_loop(out: Path) -> tuple[SimRunResult, list[Event]]:
    events: list[Event] = []
    return run_sim(SimRunConfig(objects=("box", "can"), seed=0), out, events.append), events


def test_loop_scans_two_objects_into_the_output_bin(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SCANCELL_CACHE_DIR", str(tmp_path / "cache"))
    # a fresh process: OMPL takes its seed only before its first random generator, so in a process
    # where other tests planned already the run would not be the seed's run
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        result, events = pool.submit(_run_loop, tmp_path / "scans").result()
    outcomes = [(r.name, r.outcome, r.reason, r.retries) for r in result.reports]
    assert result.final_location == {"box": "output_bin", "can": "output_bin"}, outcomes
    scanned = [r for r in result.reports if r.outcome == "scanned"]
    assert len(scanned) == 2
    assert sorted(r.extra["sim_object"] for r in scanned) == ["box", "can"]
    for r in scanned:
        assert r.dataset_dir is not None
        ds = ScanDataset(r.dataset_dir)
        grasps = {rec.grasp_index for rec in ds.records}
        assert {0, 1} <= grasps, "frames of both displays of the pair"
        assert grasps == set(range(len(ds.meta.grasps))), "and of every regrasp"
        assert 2 <= len(ds.meta.grasps) <= 4 and all("X_GO_estimate" in g for g in ds.meta.grasps)
        assert ds.has_ground_truth()
        assert r.extra["pair_abs_dot"] <= 0.3, "near-perpendicular display grasps"
        # the more vertical grasp of the pair goes second (4.5.2)
        X1, X2 = (np.asarray(g["X_WG"]) for g in ds.meta.grasps[:2])
        assert -X2[2, 0] >= -X1[2, 0] - 1e-9
        # the confidence map is stored with the scan; regrasps stop once eq. 4.17 holds or the budget is spent
        cov = ds.meta.extra["coverage"]
        assert (r.dataset_dir / "coverage.npz").is_file()
        assert cov["observed_final"] >= cov["observed_after_pair"]
        assert cov["observed_final"] >= 0.95 or len(ds.meta.grasps) == 4
    kinds = {e.kind for e in events}
    assert {
        "phase_changed",
        "cloud_observed",
        "candidates_scored",
        "grasps_chosen",
        "frame_captured",
    } <= kinds
    finished = [e for e in events if isinstance(e, ObjectFinished)]
    assert len(finished) == len(result.reports)
    assert any(isinstance(e, GraspsChosen) and e.purpose == "display_pair" for e in events)


def _run_box_default_displays(out: Path) -> tuple[SimRunResult, list[Event]]:
    events: list[Event] = []
    cfg = SimRunConfig(objects=("box",), seed=0, procedure=ProcedureConfig(pair_display_choice=False))
    return run_sim(cfg, out, events.append), events


def test_loop_regrasps_what_the_pair_left_unseen(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """With the thesis' default displays (no display choice) the box's pair leaves the second grasp's
    finger patches seen only edge-on: the loop's regrasp (Method 2.5) is predicted to add coverage,
    its display is recorded and the map ends above eq. 4.17's threshold."""
    monkeypatch.setenv("SCANCELL_CACHE_DIR", str(tmp_path / "cache"))
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        result, events = pool.submit(_run_box_default_displays, tmp_path / "scans").result()
    (r,) = result.reports
    assert r.outcome == "scanned" and result.final_location == {"box": "output_bin"}, r.reason
    assert r.dataset_dir is not None
    ds = ScanDataset(r.dataset_dir)
    cov = ds.meta.extra["coverage"]
    assert cov["observed_after_pair"] < 0.95 <= cov["observed_final"]
    assert len(ds.meta.grasps) >= 3
    assert 2 in {rec.grasp_index for rec in ds.records}, "the regrasp's display was recorded"
    gains = r.extra["regrasp_predicted_gain"]
    assert gains and gains[0] > 0
    regrasps = [e for e in events if isinstance(e, GraspsChosen) and e.purpose == "regrasp"]
    assert regrasps and regrasps[0].terms["predicted_gain"] == pytest.approx(gains[0])
    assert "pair_display" not in r.extra


def test_grasp_direction_helpers() -> None:
    down = make_pose(rot_y(np.pi / 2), [0.5, 0.0, 0.3])  # G's x along -z of W
    assert approach_bucket(down) == 5
    toward_base = make_pose(rot_y(0.0) @ np.diag([-1.0, -1.0, 1.0]), [0.5, 0.0, 0.3])  # x along -x of W
    assert reaches_around(toward_base)
    assert not reaches_around(down)


def test_drop_poses_keep_the_object_over_the_drop_point() -> None:
    from robot.procedure_steps import DROP_YAWS_RAD, drop_poses
    from robot.transforms import invert, rot_x, transform_points

    X_WG = make_pose(rot_x(0.4) @ rot_y(1.2), [0.42, -0.2, 0.31])  # a tilted side grasp
    c = np.array([0.45, -0.18, 0.28])
    pts_W = c + np.array([[0.03, 0.0, -0.04], [-0.02, 0.05, 0.0], [0.0, -0.01, 0.06]])
    pts_G = transform_points(invert(X_WG), pts_W)  # held rigidly
    target = (0.1, 0.55)
    offsets = ((0.0, 0.0), (0.04, -0.03))
    poses = drop_poses(X_WG, c, target, offsets)
    assert len(poses) == len(offsets) * len(DROP_YAWS_RAD)
    np.testing.assert_allclose(poses[0][:3, :3], X_WG[:3, :3], atol=1e-12)  # own orientation first
    yaws = []
    for k, X in enumerate(poses):
        moved = transform_points(X, pts_G)
        dx, dy = offsets[k // len(DROP_YAWS_RAD)]
        c_new = transform_points(X, transform_points(invert(X_WG), c[None]))[0]
        np.testing.assert_allclose(c_new, [target[0] + dx, target[1] + dy, c[2]], atol=1e-12)
        np.testing.assert_allclose(moved[:, 2], pts_W[:, 2], atol=1e-12)  # turned about the vertical only
        R = X[:3, :3] @ X_WG[:3, :3].T
        yaws.append(np.arctan2(R[1, 0], R[0, 0]))
    np.testing.assert_allclose(np.cos(yaws[:4]), np.cos(DROP_YAWS_RAD), atol=1e-12)
    np.testing.assert_allclose(np.sin(yaws[:4]), np.sin(DROP_YAWS_RAD), atol=1e-12)
    with pytest.raises(ValueError, match="centre_W"):
        drop_poses(X_WG, c[:2], target)


def test_a_turned_drop_pose_reaches_where_the_grasps_own_does_not() -> None:
    """Over the output bin, a tilted grasp held 6 cm from the object's centre (a handle) is out of the
    arm's reach in its own orientation; the object turned a quarter turn about the vertical is not."""
    from robot.arm_planner import ArmPlanner, ArmPlannerConfig
    from robot.errors import PlanningError
    from robot.procedure_steps import drop_poses
    from robot.sim import scan_run as sr
    from robot.sim.cell import SimCell
    from robot.transforms import rot_z

    cell = SimCell(sr.SimRunConfig(objects=("mug",), seed=0).cell)
    planner = ArmPlanner(
        cell.model,
        cell.data.qpos,
        ArmPlannerConfig(sr.ARM_JOINTS, sr.ARM_VELOCITY_LIMITS, sr.ARM_ACCELERATION_LIMITS),
    )
    bc = np.asarray(sr.layout_of(cell.config.scene).output_bin_center_xy_m)
    q0 = cell.joint_positions()

    def reachable(X: np.ndarray) -> bool:
        try:
            planner.ik(X, q0, restarts=4)
            return True
        except PlanningError:
            return False

    z = 0.3274
    c = np.array([bc[0], bc[1], z - 0.05])
    X = make_pose(rot_z(np.deg2rad(225)) @ rot_y(np.pi / 4), [c[0] + 0.06, c[1], z])
    poses = drop_poses(X, c, (float(bc[0]), float(bc[1])))
    assert not reachable(poses[0])
    assert reachable(poses[1])

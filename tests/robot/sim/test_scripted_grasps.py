"""The scripted capture's grasps: openings seen from above, side grasps, the plan order."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from robot.errors import GraspError
from robot.gripper import WSG50
from robot.sim.objects import prepare_object
from robot.sim.scripted_grasps import (
    SIDE_APPROACHES_W,
    closes_on_material,
    fingers_clear,
    open_top_depth_m,
    opening_hidden_from_top_display,
    scripted_grasp_plans,
    side_grasp,
    side_grasp_plans,
    surface_points_W,
)


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SCANCELL_CACHE_DIR", str(tmp_path / "cache"))


def _on_stage(name: str) -> tuple[object, np.ndarray]:
    asset = prepare_object(name)
    X_WO = np.eye(4)
    X_WO[:3, 3] = (0.55, 0.0, 0.12 - float(asset.mesh.bounds[0][2]))
    return asset, X_WO


def test_open_top_depth_is_the_mugs_cavity_and_zero_for_closed_tops() -> None:
    mug, X_mug = _on_stage("mug")
    # the generated mug: 95 mm tall, 6 mm floor -> an 89 mm deep cavity
    assert open_top_depth_m(mug, X_mug) == pytest.approx(0.089, abs=0.002)
    box, X_box = _on_stage("box")
    assert open_top_depth_m(box, X_box) < 1e-3
    bottle, X_bottle = _on_stage("bottle")
    assert open_top_depth_m(bottle, X_bottle) < 1e-3  # its shoulders lie below the neck, not enclosed
    bowl, X_bowl = _on_stage("bowl")
    assert 0.02 < open_top_depth_m(bowl, X_bowl) < 0.05
    look_down = np.radians(32.0)
    assert opening_hidden_from_top_display(mug, X_mug, look_down)
    assert not opening_hidden_from_top_display(bowl, X_bowl, look_down)
    assert not opening_hidden_from_top_display(box, X_box, look_down)


def test_side_grasp_holds_the_mug_level_above_the_stage() -> None:
    mug, X_WO = _on_stage("mug")
    X_WG = side_grasp(
        mug, X_WO, WSG50, (1.0, 0.0, 0.0)
    )  # along the handle (+x of O): from the side opposite it
    R = X_WG[:3, :3]
    np.testing.assert_allclose(R[:, 0], [1.0, 0.0, 0.0], atol=1e-12)  # approach
    np.testing.assert_allclose(R[:, 2], [0.0, 0.0, 1.0], atol=1e-12)  # pads level
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    p_W = surface_points_W(mug, X_WO)
    assert closes_on_material(X_WG, p_W, WSG50)
    assert fingers_clear(X_WG, p_W, WSG50, margin_m=0.001)
    stage_top = float(p_W[:, 2].min())
    assert X_WG[2, 3] - WSG50.palm_width_m / 2 > stage_top + 0.005  # the palm clears the stage
    # the pads close across the body's diameter (80 mm), centred on it, and the fingers reach past its axis
    assert abs(X_WG[1, 3]) < 1e-3
    assert X_WG[0, 3] + WSG50.finger_length_m > X_WO[0, 3] + 0.02


def test_side_grasp_refuses_what_the_stroke_cannot_span() -> None:
    bowl, X_WO = _on_stage("bowl")  # 150 mm across every horizontal direction
    with pytest.raises(GraspError, match="across"):
        side_grasp(bowl, X_WO, WSG50, (1.0, 0.0, 0.0))
    with pytest.raises(GraspError, match="horizontal"):
        side_grasp(bowl, X_WO, WSG50, (0.0, 0.0, -1.0))


def test_side_grasp_plans_turn_the_mug_so_its_handle_is_out_of_reach_of_the_pads() -> None:
    assert [k for k, _ in scripted_grasp_plans()][:2] == ["top", "rim_180"]
    mug, X_WO = _on_stage("mug")
    plans = side_grasp_plans(mug, X_WO, WSG50)
    assert plans, "the mug must have a side grasp at some stage yaw"
    name, yaw, _ = plans[0]
    X = X_WO.copy()
    t = np.deg2rad(yaw)
    X[:3, :3] = np.array([[np.cos(t), -np.sin(t), 0.0], [np.sin(t), np.cos(t), 0.0], [0.0, 0.0, 1.0]])
    X_WG = side_grasp(mug, X, WSG50, SIDE_APPROACHES_W[1 if "left" in name else 0])
    # the pads hold the body across its axis, and no point of the handle lies between them
    axis_W = X[:3, 3]
    reach = float((axis_W - X_WG[:3, 3]) @ X_WG[:3, 0])
    assert 0.02 < reach < WSG50.finger_length_m - 0.01, name
    assert abs(float((axis_W - X_WG[:3, 3]) @ X_WG[:3, 1])) < 2e-3, name
    p_O = np.asarray(mug.mesh.vertices)
    handle_W = p_O[p_O[:, 0] > 0.042] @ X[:3, :3].T + X[:3, 3]
    assert not closes_on_material(X_WG, handle_W, WSG50), name
    bowl, X_bowl = _on_stage("bowl")
    assert side_grasp_plans(bowl, X_bowl, WSG50) == []


@pytest.mark.slow
def test_a_side_grasp_display_looks_into_the_mugs_cavity(tmp_path: Path) -> None:
    from recon.dataset import ScanDataset
    from robot.sim.scripted_capture import ScriptedCaptureConfig, run_scripted_capture
    from robot.transforms import invert, transform_points

    mug, X_WO = _on_stage("mug")
    _, yaw, grasp = side_grasp_plans(mug, X_WO, WSG50)[0]
    cfg = ScriptedCaptureConfig(
        object_source="mug", depth_noise=False, stage_yaw_deg=yaw, initial_observation=False, capture_hz=10.0
    )
    res = run_scripted_capture(cfg, tmp_path / "scan", grasp=grasp)
    ds = ScanDataset(res.dataset_dir)
    assert ds.meta.grasps[0]["kind"] == "side"
    a = np.array([r.X_WG_array[:3, 0] for r in ds.records])
    assert np.abs(a[:, 2]).max() < 0.05, "the approach stays level through the turn"
    # the cavity floor's centre (O: on the axis, 1 mm above the 6 mm floor) is seen in some frames:
    # its projection's measured depth is its own depth (nothing in front of it)
    K, X_CW = np.asarray(ds.meta.K), invert(np.asarray(ds.meta.X_WC))
    seen = 0
    for i in range(len(ds)):
        p_C = transform_points(X_CW @ ds.gt_X_WO(i), np.array([[0.0, 0.0, 0.007]]))[0]
        u, v = (K[:2, :2] @ (p_C[:2] / p_C[2]) + K[:2, 2]).round().astype(int)
        if 0 <= v < ds.height and 0 <= u < ds.width:
            d = float(ds.depth(i)[v, u])
            seen += bool(abs(d - p_C[2]) < 0.004)
    assert seen >= 3, f"the cavity floor was seen in {seen} of {len(ds)} frames"
    # put back on the stage, upright
    assert res.phase_sim_s["place"] > 0

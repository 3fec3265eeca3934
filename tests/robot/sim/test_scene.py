"""The simulated cell: scene contents, cameras, gripper, arm tracking, a simple friction grasp."""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import pytest
import trimesh
from PIL import Image

from robot.cell import JointTrajectory
from robot.errors import EmergencyStop
from robot.sim.cell import SimCell
from robot.sim.ground_truth import ground_truth_frame, object_pose, true_masks
from robot.sim.object_asset import ObjectAsset
from robot.sim.rendering import Renderer, camera_info
from robot.sim.scene import SceneConfig, bin_pose, build_spec, stage_pose
from robot.transforms import invert, make_pose, transform_points

# ----------------------------------------------------------------------------- helpers


def make_box_asset(
    folder: Path, name: str = "box", size_m: float = 0.05, mass_kg: float = 0.1
) -> ObjectAsset:
    """A textured cube (checker PNG, one UV square per face) whose collision piece is the cube."""
    folder.mkdir(parents=True, exist_ok=True)
    yy, xx = np.mgrid[:64, :64]
    tex = np.where(((yy // 8 + xx // 8) % 2)[..., None] == 0, [220, 60, 40], [40, 90, 200]).astype(np.uint8)
    png = folder / f"{name}.png"
    Image.fromarray(tex).save(png)
    h = size_m / 2
    lines = []
    for ax in range(3):
        for sgn in (-1.0, 1.0):
            u_ax, v_ax = (a for a in range(3) if a != ax)
            quad = []
            for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                p = np.zeros(3)
                p[ax], p[u_ax], p[v_ax] = sgn * h, a * h, b * h
                quad.append(p)
            if np.cross(quad[1] - quad[0], quad[2] - quad[0])[ax] * sgn < 0:
                quad = quad[::-1]
            lines += [f"v {p[0]:.6f} {p[1]:.6f} {p[2]:.6f}" for p in quad]
    lines += ["vt 0 0", "vt 1 0", "vt 1 1", "vt 0 1"]
    for k in range(6):
        o = 4 * k
        lines += [f"f {o + 1}/1 {o + 2}/2 {o + 3}/3", f"f {o + 1}/1 {o + 3}/3 {o + 4}/4"]
    obj = folder / f"{name}.obj"
    obj.write_text("\n".join(lines) + "\n")
    mesh = trimesh.creation.box((size_m, size_m, size_m))
    piece = (np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64))
    return ObjectAsset(name, mesh, obj, png, [piece], mass_kg, content_hash="test-box")


def solve_ik(cell: SimCell, X_WG: np.ndarray, q0: np.ndarray, iters: int = 300) -> np.ndarray:
    """Damped least squares on the ``gripper`` site with ``mj_jacSite`` (test helper only)."""
    m = cell.model
    d = mujoco.MjData(m)
    d.qpos[:] = cell.data.qpos
    qadr = [m.jnt_qposadr[m.joint(f"lbr_iiwa_joint_{i}").id] for i in range(1, 8)]
    dadr = [m.jnt_dofadr[m.joint(f"lbr_iiwa_joint_{i}").id] for i in range(1, 8)]
    sid = m.site("gripper").id
    lo, hi = cell.joint_limits()
    q = np.array(q0, dtype=np.float64)
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    err = np.inf
    for _ in range(iters):
        d.qpos[qadr] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        R = d.site_xmat[sid].reshape(3, 3)
        e = np.concatenate(
            [X_WG[:3, 3] - d.site_xpos[sid], 0.5 * sum(np.cross(R[:, i], X_WG[:3, i]) for i in range(3))]
        )
        err = float(np.linalg.norm(e))
        if err < 1e-7:
            break
        mujoco.mj_jacSite(m, d, jp, jr, sid)
        J = np.vstack([jp, jr])[:, dadr]
        q = np.clip(q + J.T @ np.linalg.solve(J @ J.T + 1e-6 * np.eye(6), e), lo, hi)
    assert err < 1e-5, f"IK did not converge ({err})"
    return q


def smooth_trajectory(q0: np.ndarray, q1: np.ndarray, duration_s: float, dt: float = 0.01) -> JointTrajectory:
    """Cosine-blended joint-space move from q0 to q1 (zero velocity at both ends)."""
    t = np.arange(0.0, duration_s + 1e-9, dt)
    s = 0.5 - 0.5 * np.cos(np.pi * t / duration_s)
    return JointTrajectory(t, q0[None] + s[:, None] * (q1 - q0)[None])


DOWN_R_WG = np.column_stack([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
"""Gripper pointing straight down (G's x = -z of W), closing along world y."""


@pytest.fixture(scope="module")
def cell() -> Iterator[SimCell]:
    c = SimCell()
    yield c
    c.close()


# ----------------------------------------------------------------------------- scene


def test_scene_compiles_with_named_parts(cell: SimCell) -> None:
    m = cell.model
    for cam in ("scan", "bin"):
        assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, cam) >= 0
    for body in ("table", "input_bin", "output_bin", "stage", "gripper_palm", "gripper_finger_left"):
        assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, body) >= 0
    assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "gripper") >= 0
    assert m.nu == 15 and m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC and m.opt.impratio == pytest.approx(10)
    assert np.all(m.body_gravcomp[[m.body(f"lbr_iiwa_link_{i}").id for i in range(1, 8)]] == 1.0)
    # G sits flange_to_G (75 mm) beyond the flange face, with G's x along the flange z.
    X_WF = np.eye(4)
    X_WF[:3, :3] = cell.data.xmat[m.body("lbr_iiwa_link_7").id].reshape(3, 3)
    X_WF[:3, 3] = cell.data.xpos[m.body("lbr_iiwa_link_7").id]
    X_FG = invert(X_WF) @ cell.flange_pose()
    np.testing.assert_allclose(X_FG[:3, 3], [0, 0, 0.045 + 0.075], atol=1e-9)
    np.testing.assert_allclose(X_FG[:3, 0], [0, 0, 1], atol=1e-9)


@pytest.mark.parametrize("camera", ["scan", "bin"])
def test_camera_projects_known_point(camera: str) -> None:
    cfg = SceneConfig()
    spec = build_spec(cfg)
    cam = cfg.scan_camera if camera == "scan" else cfg.bin_camera
    # A probe sphere off the optical axis, 0.5 m along it.
    axis = np.subtract(cam.target_W, cam.pos_W)
    axis /= np.linalg.norm(axis)
    side = np.cross(axis, [0.0, 0.0, 1.0])
    p_W = np.asarray(cam.pos_W) + 0.5 * axis + 0.06 * side / np.linalg.norm(side) + [0.0, 0.0, 0.03]
    r = 0.01
    probe = spec.worldbody.add_body(name="probe", pos=p_W.tolist())
    probe.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[r, 0, 0], contype=0, conaffinity=0)
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    info = camera_info(model, data, camera)
    assert info.K[0, 0] == pytest.approx(cam.f_px, rel=1e-6) and (info.width, info.height) == (640, 480)
    p_C = transform_points(invert(info.X_WC), p_W[None])[0]
    uvw = info.K @ p_C
    u, v = uvw[:2] / uvw[2]
    with Renderer(model) as renderer:
        out = renderer.render(data, camera)
    assert out.body_ids is not None and out.depth_m is not None
    ys, xs = np.nonzero(out.body_ids == model.body("probe").id)
    assert len(xs) > 50
    assert abs(xs.mean() - u) < 2.0 and abs(ys.mean() - v) < 2.0
    z_expected = (
        (np.linalg.norm(p_C) - r) * p_C[2] / np.linalg.norm(p_C)
    )  # front of the sphere on the centre ray
    assert abs(out.depth_m[round(v), round(u)] - z_expected) < 0.002


def test_cameras_see_their_targets(cell: SimCell) -> None:
    cams = cell.cameras()
    scan, bin_ = cams["scan"], cams["bin"]
    p = transform_points(invert(scan.X_WC), np.array([cell.config.scene.display_point_W]))[0]
    u, v = (scan.K @ p)[:2] / p[2]
    assert abs(u - 319.5) < 5 and abs(v - 239.5) < 5 and 0.5 <= p[2] <= 0.6
    ids = cell.render("bin").body_ids
    assert ids is not None
    assert np.mean(ids == cell.model.body("input_bin").id) > 0.1
    c = cell.config.scene.input_bin_center_xy_m
    q = transform_points(invert(bin_.X_WC), np.array([[c[0], c[1], 0.0]]))[0]
    u, v = (bin_.K @ q)[:2] / q[2]
    assert 100 < u < 540 and 100 < v < 380
    frame = cell.capture("scan")
    assert frame.rgb.shape == (480, 640, 3) and frame.depth_m.dtype == np.float32
    assert 0.3 < np.mean(frame.depth_m > 0) < 1.0  # sky is invalid, noise drops a few pixels


# ----------------------------------------------------------------------------- gripper and arm


def test_gripper_opens_to_stroke_and_closes(cell: SimCell) -> None:
    closed = cell.gripper_close(40.0)
    assert closed.width_m < 0.002 and not closed.holding
    opened = cell.gripper_open()
    assert abs(opened.width_m - 0.110) < 0.001 and opened.force_n == 0.0
    half = cell.gripper_open(0.05)
    assert abs(half.width_m - 0.05) < 0.001
    cell.gripper_open()


def test_arm_tracks_trajectory(cell: SimCell) -> None:
    q0 = cell.joint_positions()
    q1 = q0 + np.array([0.3, -0.2, 0.25, 0.3, -0.3, 0.3, 0.8])
    traj = smooth_trajectory(q0, q1, 1.0)
    errors: list[float] = []
    t_start = cell.time_s()

    def check(frame, q):  # type: ignore[no-untyped-def]
        errors.append(float(np.max(np.abs(q - traj.sample(frame.time_s - t_start)))))

    result = cell.execute(traj, capture_camera="scan", capture_hz=20.0, on_frame=check)
    assert result.completed and len(errors) == 20
    assert max(errors) < 0.01, f"tracking error {max(errors):.4f} rad"
    assert np.max(np.abs(cell.joint_positions() - q1)) < 0.002
    cell.execute(smooth_trajectory(cell.joint_positions(), q0, 1.0))


def test_emergency_stop_aborts_and_blocks(cell: SimCell) -> None:
    q0 = cell.joint_positions()
    traj = smooth_trajectory(q0, q0 + 0.2, 1.0)
    result = cell.execute(
        traj, capture_camera="scan", capture_hz=10.0, on_frame=lambda f, q: cell.emergency_stop()
    )
    assert not result.completed and result.duration_s < 0.2
    with pytest.raises(EmergencyStop):
        cell.execute(traj)
    with pytest.raises(EmergencyStop):
        cell.gripper_close()
    cell.reset_estop()
    cell.set_joint_positions(q0)


# ----------------------------------------------------------------------------- grasp


def test_simple_grasp_lifts_box_from_stage(tmp_path: Path) -> None:
    cell = SimCell()
    box = make_box_asset(tmp_path / "box")
    cell.add_object(box, stage_pose(cell.config.scene, box))
    cell.settle(0.3)
    X_WO = object_pose(cell, "box")
    assert abs(X_WO[2, 3] - (0.12 + 0.025)) < 0.003  # resting on the stage top

    obj_mask, grip_mask = true_masks(cell, "scan", "box")
    assert obj_mask.dtype == np.uint8 and set(np.unique(obj_mask)) <= {0, 255} and (obj_mask > 0).sum() > 200

    # Above the box, pointing down, box centre 55 mm along the fingers (tips 1 cm above the stage).
    X_WG = make_pose(DOWN_R_WG, X_WO[:3, 3] + [0.0, 0.0, 0.055])
    q_grasp = solve_ik(cell, X_WG, cell.joint_positions())
    cell.set_joint_positions(q_grasp)
    state = cell.gripper_close(40.0)
    assert (
        state.holding and abs(state.width_m - 0.05) < 0.002 and state.force_n == pytest.approx(40.0, abs=1.0)
    )
    _, grip_mask = true_masks(cell, "scan", "box")
    assert (grip_mask > 0).sum() > 200

    X_WG_lift = X_WG.copy()
    X_WG_lift[2, 3] += 0.10
    q_lift = solve_ik(cell, X_WG_lift, q_grasp)
    X_WO0, X_WG0 = object_pose(cell, "box"), cell.flange_pose()
    assert cell.execute(smooth_trajectory(q_grasp, q_lift, 1.0)).completed
    cell.settle(0.2)
    X_WO1, X_WG1 = object_pose(cell, "box"), cell.flange_pose()
    assert X_WG1[2, 3] - X_WG0[2, 3] == pytest.approx(0.10, abs=0.002)
    # The object followed the gripper: its pose in G is unchanged within 5 mm.
    X_GO0, X_GO1 = invert(X_WG0) @ X_WO0, invert(X_WG1) @ X_WO1
    assert np.linalg.norm(X_GO1[:3, 3] - X_GO0[:3, 3]) < 0.005
    assert cell.gripper_state().holding

    gt = ground_truth_frame(cell, "scan", "box")
    np.testing.assert_allclose(cell.cameras()["scan"].X_WC @ gt.X_CO, X_WO1, atol=1e-9)

    # Objects can be removed again without losing the arm's state.
    q = cell.joint_positions()
    cell.remove_object("box")
    assert cell.object_names() == [] and np.allclose(cell.joint_positions(), q)
    cell.close()


def test_weak_grip_on_heavy_box_slips(tmp_path: Path) -> None:
    """Friction only, no attachment: 2 x 1.2 x 5 N cannot carry 1.5 kg (14.7 N)."""
    cell = SimCell()
    box = make_box_asset(tmp_path / "heavy", mass_kg=1.5)
    cell.add_object(box, stage_pose(cell.config.scene, box))
    cell.settle(0.2)
    X_WG = make_pose(DOWN_R_WG, object_pose(cell, "box")[:3, 3] + [0.0, 0.0, 0.055])
    q = solve_ik(cell, X_WG, cell.joint_positions())
    cell.set_joint_positions(q)
    assert cell.gripper_close(5.0).holding
    z0 = object_pose(cell, "box")[2, 3]
    X_WG[2, 3] += 0.10
    cell.execute(smooth_trajectory(q, solve_ik(cell, X_WG, q), 1.0))
    assert object_pose(cell, "box")[2, 3] - z0 < 0.05  # the gripper rose 10 cm, the box did not follow
    cell.close()


def test_objects_dropped_into_the_input_bin(tmp_path: Path) -> None:
    cell = SimCell()
    rng = np.random.default_rng(0)
    for k in range(2):
        box = make_box_asset(tmp_path / f"b{k}", name=f"box{k}", size_m=0.04 + 0.01 * k)
        cell.add_object(box, bin_pose(cell.config.scene, box, rng, "input", layer=k))
    cell.settle(1.0)
    cx, cy = cell.config.scene.input_bin_center_xy_m
    for name in cell.object_names():
        p = object_pose(cell, name)[:3, 3]
        assert abs(p[0] - cx) < 0.15 and abs(p[1] - cy) < 0.15 and 0.01 < p[2] < 0.12
    obj_mask, _ = true_masks(cell, "bin")
    assert (obj_mask > 0).sum() > 500
    cell.close()


@pytest.mark.slow
def test_wrist_turn_with_object_runs_faster_than_realtime(tmp_path: Path) -> None:
    cell = SimCell()
    box = make_box_asset(tmp_path / "box")
    cell.add_object(box, stage_pose(cell.config.scene, box))
    cell.settle(0.2)
    X_WG = make_pose(DOWN_R_WG, object_pose(cell, "box")[:3, 3] + [0.0, 0.0, 0.055])
    q = solve_ik(cell, X_WG, cell.joint_positions())
    cell.set_joint_positions(q)
    cell.gripper_close(40.0)
    X_WG[2, 3] += 0.15
    q_up = solve_ik(cell, X_WG, q)
    cell.execute(smooth_trajectory(q, q_up, 1.0))
    # Wrist sweep at 1.5 rad/s peak over 2 rad each way.
    q_turn = q_up.copy()
    q_turn[6] = np.clip(q_up[6] - 2.0, -2.9, 2.9)
    X_GO0 = invert(cell.flange_pose()) @ object_pose(cell, "box")
    t0 = time.perf_counter()
    res = cell.execute(smooth_trajectory(q_up, q_turn, np.pi * 2.0 / (2 * 1.5)))  # peak 1.5 rad/s
    rtf = res.duration_s / (time.perf_counter() - t0)
    X_GO1 = invert(cell.flange_pose()) @ object_pose(cell, "box")
    assert np.linalg.norm(X_GO1[:3, 3] - X_GO0[:3, 3]) < 0.005
    assert rtf > 5.0, f"realtime factor {rtf:.1f}"
    cell.close()

"""A scripted scan in the digital twin: pick from the stage, turn in front of the camera, place back.

This is the fixed script that predates the autonomous loop: the object is placed on
the scanning stage by the script itself, so its pose is known by construction (the pose
it came to rest at: the stage is the script's fixture); it is
picked with a top grasp across its narrower horizontal side (or another of
:mod:`robot.sim.scripted_grasps`: at a rim, from the side), carried to the display
pose in front of the scanning camera (the object's centre at the camera's target; a top
grasp's gripper pointing down, a side grasp's turned about the vertical so its approach
lies across the camera's view), turned 0 -> +165° -> -165° -> 0 about the wrist while
frames are captured at ``capture_hz`` of sim time, and put back where it was.

The frames go into a ScanDataset (:mod:`recon.dataset`) with the robot's knowledge
per frame (joints, X_WG by kinematics, gripper width) and, apart under
``ground_truth/``, the simulator's true object pose and masks.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from recon.dataset import FrameRecord, ScanDataset, ScanDatasetWriter, ScanMeta
from recon.preview import contact_sheet
from robot.arm_planner import ArmPlanner, ArmPlannerConfig
from robot.cell import JointTrajectory, RGBDFrame
from robot.collision import HeldObject
from robot.errors import GraspError, PlanningError
from robot.sim.arm import ARM_ACCELERATION_LIMITS, ARM_JOINTS, ARM_VELOCITY_LIMITS
from robot.sim.cell import SimCell, SimCellConfig
from robot.sim.ground_truth import object_pose, true_masks
from robot.sim.object_asset import ObjectAsset
from robot.sim.objects import prepare_object
from robot.sim.scene import stage_pose
from robot.sim.scripted_grasps import top_grasp
from robot.transforms import invert, make_pose, transform_points

Progress = Callable[[float, str], None]
GraspFn = Callable[
    [ObjectAsset, NDArray[np.float64], "ScriptedCaptureConfig", float, float], NDArray[np.float64]
]
"""``(asset, X_WO, cfg, max_opening_m, finger_length_m) -> X_WG``: how the script grasps (see :func:`top_grasp`)."""


@dataclass
class ScriptedCaptureConfig:
    """Settings of :func:`run_scripted_capture`."""

    object_source: str = "box"
    """Demo object name or path of a textured mesh (metres)."""
    mass_kg: float | None = None
    """Object mass; default the demo object's, else from ``density_kg_m3``."""
    density_kg_m3: float | None = None
    """Density used when no mass is known."""
    depth_noise: bool = True
    """Apply the D415-like depth noise to the scanning camera."""
    capture_hz: float = 30.0
    """Capture rate in sim time (Hz)."""
    grasp_force_n: float = 40.0
    """Grip force (N)."""
    grasp_depth_m: float = 0.045
    """How far the fingertips reach below the object's top (capped by the finger length and object height)."""
    approach_height_m: float = 0.10
    """Height of the pre-grasp above a top-down grasp, and of the lift."""
    side_approach_m: float = 0.04
    """Back-off of the pre-grasp along a horizontal approach (the open fingers straddle the object
    on the way in; the arm behind them must stay clear of the bins beside the stage)."""
    sweep_speed_rad_s: float = 1.5
    """Peak wrist speed during the display turn."""
    camera: str = "scan"
    """Camera that records the scan."""
    stage_yaw_deg: float = 0.0
    """Turn (deg, about the vertical) of the object as the script places it upright on the stage
    (a mug's handle out of a side grasp's way)."""
    seed: int = 0
    """Seed of the depth noise and of a demo object's texture."""
    cell: SimCellConfig = field(default_factory=SimCellConfig)
    """The simulated cell."""
    contact_sheet_frames: int = 8
    """Frames shown on the contact sheet."""
    initial_observation: bool = True
    """Record the object on the stage before the pick (stage cameras and the scan camera) into the
    dataset's ``initial_observation.npz`` (recon.dataset.write_initial_observation)."""


@dataclass
class CaptureResult:
    """What a scripted capture produced and measured."""

    dataset_dir: Path
    contact_sheet: Path
    n_frames: int
    sim_s: float
    """Sim time from the first motion to the end of the place (s)."""
    wall_s: float
    """Wall time of the whole capture (s)."""
    display_sim_s: float
    """Sim time of the wrist turn (s)."""
    display_wall_s: float
    """Wall time of the wrist turn, rendering and writing included (s)."""
    follow_error_mm: float
    """Largest displacement (mm) of any object point in the gripper frame during the turn (ground truth)."""
    phase_sim_s: dict[str, float]
    """Sim seconds per phase."""


class ScriptedCapture:
    """The scripted scan in steps (:meth:`pick`, :meth:`to_display`, :meth:`display`, :meth:`place`).

    :func:`run_scripted_capture` runs them in order; benchmarks call them one by one.
    """

    def __init__(
        self, cfg: ScriptedCaptureConfig, progress: Progress | None = None, grasp: GraspFn | None = None
    ) -> None:
        """``grasp``: how to grasp the object on the stage (default :func:`top_grasp`)."""
        self.cfg = cfg
        self.report: Progress = progress or (lambda f, s: None)
        self.report(0.0, "preparing object")
        self.asset = prepare_object(
            cfg.object_source, mass_kg=cfg.mass_kg, density_kg_m3=cfg.density_kg_m3, seed=cfg.seed
        )
        cell_cfg = cfg.cell
        cell_cfg.seed = cfg.seed
        if cfg.camera in cell_cfg.depth_noise:
            cell_cfg.depth_noise[cfg.camera].enabled = cfg.depth_noise
        yaw = np.deg2rad(cfg.stage_yaw_deg)
        R_yaw = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
        self.X_WO_placed = stage_pose(cell_cfg.scene, self.asset, R_WO=R_yaw)
        self.geometry = cell_cfg.scene.gripper
        self.cell = SimCell(cell_cfg, objects=[(self.asset, self.X_WO_placed)])
        self.cell.settle(0.3)
        # The script's placement is its fixture: it takes the pose the object came to rest at
        # (placed 1 mm above the stage, it drops 1 mm; a box as wide as the stage settles on
        # its rim, 8 mm and 3 degrees from where it was put). A cell without a simulator
        # estimates this pose from the stage observation (the loop's registration).
        self.X_WO_placed = object_pose(self.cell, self.asset.name)
        try:
            self.X_WG_grasp = (grasp or top_grasp)(
                self.asset, self.X_WO_placed, cfg, self.geometry.max_opening_m, self.geometry.finger_length_m
            )
        except BaseException:
            self.cell.close()
            raise
        # pre-grasp backed off along the approach (G's x); the lift straight up (the same pose
        # for a top grasp)
        a = self.X_WG_grasp[:3, 0]
        self.X_WG_pre = self.X_WG_grasp.copy()
        self.X_WG_pre[:3, 3] -= (cfg.approach_height_m if a[2] < -0.7 else cfg.side_approach_m) * a
        self.X_WG_lift = self.X_WG_grasp.copy()
        self.X_WG_lift[2, 3] += cfg.approach_height_m
        self.planner = ArmPlanner(
            self.cell.model,
            self.cell.data.qpos,
            ArmPlannerConfig(
                ARM_JOINTS,
                ARM_VELOCITY_LIMITS,
                ARM_ACCELERATION_LIMITS,
                sweep_speed_rad_s=cfg.sweep_speed_rad_s,
            ),
        )
        self.phases: dict[str, float] = {}
        self.t_start = self.cell.time_s()
        self.held: HeldObject | None = None
        self.X_GO: NDArray[np.float64] | None = None
        self.grasp_kind = "top" if grasp is None else getattr(grasp, "kind", "custom")
        self.initial: tuple[NDArray[np.float32], NDArray[np.uint8], NDArray[np.float32]] | None = (
            self.observe_stage() if cfg.initial_observation else None
        )

    def observe_stage(self) -> tuple[NDArray[np.float32], NDArray[np.uint8], NDArray[np.float32]]:
        """The object on the stage now, as the stage cameras and the scan camera see it: points in
        W (back-projected depth above the stage top, inside its footprint less the rim; no
        ground-truth segmentation), their colours and the centre of the camera that saw each."""
        scene = self.cell.config.scene
        cams = self.cell.cameras()
        cx, cy = scene.stage_center_xy_m
        sx, sy, top = scene.stage_size_m
        margin = scene.stage_rim_m[1] + 0.002
        pts, cols, origins = [], [], []
        for name in dict.fromkeys([c.name for c in scene.stage_cameras] + [self.cfg.camera]):
            f = self.cell.capture(name)
            K, X_WC = np.asarray(cams[name].K), np.asarray(cams[name].X_WC)
            vs, us = np.nonzero(f.depth_m > 0)
            z = f.depth_m[vs, us].astype(np.float64)
            p = transform_points(
                X_WC, np.stack([(us - K[0, 2]) * z / K[0, 0], (vs - K[1, 2]) * z / K[1, 1], z], 1)
            )
            ok = (
                (np.abs(p[:, 0] - cx) < sx / 2 - margin)
                & (np.abs(p[:, 1] - cy) < sy / 2 - margin)
                & (p[:, 2] > top + 0.003)
            )
            pts.append(p[ok])
            cols.append(f.rgb[vs[ok], us[ok]])
            origins.append(np.broadcast_to(X_WC[:3, 3], (int(ok.sum()), 3)))
        return (
            np.concatenate(pts).astype(np.float32),
            np.concatenate(cols).astype(np.uint8),
            np.concatenate(origins).astype(np.float32),
        )

    def close(self) -> None:
        """Free the simulator and its renderer."""
        self.cell.close()

    def _run(self, phase: str, traj: JointTrajectory, **kw: Any) -> None:
        t0 = self.cell.time_s()
        res = self.cell.execute(traj, **kw)
        if not res.completed:
            raise GraspError(f"{phase} was aborted")
        self.phases[phase] = self.phases.get(phase, 0.0) + self.cell.time_s() - t0

    def pick(self) -> None:
        """Approach along the grasp's approach axis, close the gripper, lift straight up."""
        cell, planner, name = self.cell, self.planner, self.asset.name
        self.report(0.02, "planning the pick")
        traj, _ = planner.to_pose(cell.joint_positions(), self.X_WG_pre)
        self._run("approach", traj)
        allowed = planner.finger_pairs(name)
        self._run("approach", planner.line(cell.joint_positions(), self.X_WG_grasp, allowed=allowed))
        self.report(0.10, "grasping")
        state = cell.gripper_close(self.cfg.grasp_force_n)
        if not state.holding:
            raise GraspError(f"gripper closed to {state.width_m * 1e3:.1f} mm without holding {name}")
        q_grasp = cell.joint_positions()
        # known by construction: the script placed the object (a real cell estimates it from its cloud)
        self.X_GO = invert(planner.fk(q_grasp)) @ self.X_WO_placed
        self.held = HeldObject(name, self.X_GO)
        planner.sync(cell.data.qpos)
        self._run("lift", planner.line(q_grasp, self.X_WG_lift, held=self.held, allowed=[(name, "stage")]))

    def to_display(self) -> JointTrajectory:
        """Carry the object to the display pose; returns the planned wrist sweep from there."""
        assert self.X_GO is not None, "pick() first"
        cell, planner = self.cell, self.planner
        self.report(0.15, "moving to the display pose")
        display_point = np.asarray(cell.config.scene.display_point_W, dtype=np.float64)
        centre_O = (np.asarray(self.asset.mesh.bounds[0]) + np.asarray(self.asset.mesh.bounds[1])) / 2
        p_G_centre = transform_points(self.X_GO, centre_O[None])[0]
        q_display = None
        failure: PlanningError | None = None
        for R_display in self.display_orientations():
            X_WG_display = make_pose(R_display, display_point - R_display @ p_G_centre)
            try:
                q_display = planner.ik(X_WG_display, cell.joint_positions(), self.held, free_axis="x")
                break
            except PlanningError as exc:
                failure = exc
        if q_display is None:
            assert failure is not None
            raise failure
        q_display = planner.centred_wrist(q_display)
        self._run("to_display", planner.to_q(cell.joint_positions(), q_display, self.held))
        return planner.sweep(cell.joint_positions(), self.held)

    def display_orientations(self) -> list[NDArray[np.float64]]:
        """``R_WG`` candidates of the display pose, in order: the grasp's own orientation when its
        approach is steep (a top grasp: the turn about the vertical); for a horizontal approach the
        gripper turned about the vertical so the approach lies across the camera's view, either way
        (the turn about it then shows the object's top and bottom)."""
        R = self.X_WG_grasp[:3, :3]
        a = R[:, 0]
        if abs(float(a[2])) > 0.7:
            return [R]
        z_C = self.cell.cameras()[self.cfg.camera].X_WC[:3, 2]
        across = np.cross([0.0, 0.0, 1.0], z_C)
        across /= np.linalg.norm(across)
        out = []
        for target in (across, -across):
            ang = np.arctan2(a[0] * target[1] - a[1] * target[0], a[0] * target[0] + a[1] * target[1])
            c, s = np.cos(ang), np.sin(ang)
            out.append(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ R)
        return out

    def sweep_without_capture(self, sweep: JointTrajectory) -> float:
        """Run the wrist sweep with no camera (physics only); returns its wall time (s)."""
        t = time.perf_counter()
        self._run("dry_sweep", sweep)
        return time.perf_counter() - t

    def display(
        self, sweep: JointTrajectory, out: Path, overwrite: bool = False
    ) -> tuple[ScanDatasetWriter, float, float]:
        """The captured wrist turn into a ScanDatasetWriter at ``out``; returns (writer, wall s, follow error m)."""
        assert self.X_GO is not None, "pick() first"
        cfg, cell, asset = self.cfg, self.cell, self.asset
        cam = cell.cameras()[cfg.camera]
        meta = ScanMeta(
            object_name=asset.name,
            camera_name=cfg.camera,
            K=cam.K.tolist(),
            X_WC=cam.X_WC.tolist(),
            width=cam.width,
            height=cam.height,
            capture_hz=cfg.capture_hz,
            simulated=True,
            grasps=[
                {
                    "index": 0,
                    "X_WG": self.X_WG_grasp.tolist(),
                    "X_GO_estimate": self.X_GO.tolist(),
                    "kind": self.grasp_kind,
                }
            ],
            extra={
                "source": "scripted_capture",
                "object_mass_kg": asset.mass_kg,
                "object_metadata": {
                    k: v for k, v in asset.metadata.items() if isinstance(v, str | int | float | bool)
                },
                "depth_noise": cfg.depth_noise,
                "config": {k: v for k, v in asdict(cfg).items() if k != "cell"},
            },
        )
        writer = ScanDatasetWriter(out, meta, overwrite=overwrite)
        if self.initial is not None:
            # the X_GO estimate above stands for this pose (the script placed the object there)
            P, C, Og = self.initial
            writer.set_initial_observation(P, C, self.X_WO_placed, origins_W=Og)
        verts = np.asarray(asset.mesh.vertices)
        sample = verts[np.linspace(0, len(verts) - 1, num=min(len(verts), 400)).astype(int)]
        ref_G: list[NDArray[np.float64]] = []
        follow = [0.0]
        n_total = max(int(sweep.duration_s * cfg.capture_hz), 1)

        def on_frame(frame: RGBDFrame, q_now: NDArray[np.float64]) -> None:
            X_WG = cell.flange_pose(q_now)
            X_WO = object_pose(cell, asset.name)
            obj_mask, grip_mask = true_masks(cell, cfg.camera, asset.name)
            rec = FrameRecord(
                index=0,
                time_s=frame.time_s,
                q=q_now.tolist(),
                X_WG=X_WG.tolist(),
                gripper_width_m=cell.gripper_state().width_m,
                grasp_index=0,
                phase="display",
            )
            writer.add_frame(
                frame.rgb,
                frame.depth_m,
                rec,
                gt_X_WO=X_WO,
                gt_object_mask=obj_mask,
                gt_gripper_mask=grip_mask,
            )
            p_G = transform_points(invert(X_WG) @ X_WO, sample)
            if not ref_G:
                ref_G.append(p_G)
            follow[0] = max(follow[0], float(np.max(np.linalg.norm(p_G - ref_G[0], axis=1))))
            self.report(0.2 + 0.6 * writer.n_frames / n_total, f"display frame {writer.n_frames}/{n_total}")

        self.report(0.2, "display turn")
        t = time.perf_counter()
        try:
            self._run(
                "display", sweep, capture_camera=cfg.camera, capture_hz=cfg.capture_hz, on_frame=on_frame
            )
        except BaseException:
            writer.abort()
            raise
        if cell.gripper_state().width_m < cell.config.holding_min_width_m:
            writer.abort()
            raise GraspError(f"{asset.name} fell out of the gripper during the display")
        return writer, time.perf_counter() - t, follow[0]

    def place(self) -> None:
        """Put the object back where it was picked (down from above) and retreat along the approach."""
        cell, planner, name = self.cell, self.planner, self.asset.name
        self.report(0.82, "placing back")
        planner.sync(cell.data.qpos)
        q_lift = planner.ik(self.X_WG_lift, cell.joint_positions(), self.held)
        self._run("place", planner.to_q(cell.joint_positions(), q_lift, self.held))
        self._run(
            "place",
            planner.line(cell.joint_positions(), self.X_WG_grasp, held=self.held, allowed=[(name, "stage")]),
        )
        cell.gripper_open()
        planner.sync(cell.data.qpos)
        self._run(
            "retreat", planner.line(cell.joint_positions(), self.X_WG_pre, allowed=planner.finger_pairs(name))
        )


def run_scripted_capture(
    cfg: ScriptedCaptureConfig,
    out_dir: Path | str,
    progress: Progress | None = None,
    overwrite: bool = False,
    grasp: GraspFn | None = None,
) -> CaptureResult:
    """Run the scripted scan and write a ScanDataset at ``out_dir`` (plus ``contact_sheet.png`` inside);
    ``grasp`` as in :class:`ScriptedCapture`."""
    wall0 = time.perf_counter()
    out = Path(out_dir)
    cap = ScriptedCapture(cfg, progress, grasp=grasp)
    try:
        cap.pick()
        sweep = cap.to_display()
        writer, display_wall, follow = cap.display(sweep, out, overwrite=overwrite)
        try:
            cap.place()
            writer.meta.timings = {**cap.phases, "total_sim_s": cap.cell.time_s() - cap.t_start}
            root = writer.close()
        except BaseException:
            writer.abort()
            raise
        cap.report(0.95, "contact sheet")
        sheet = contact_sheet(ScanDataset(root), root / "contact_sheet.png", n=cfg.contact_sheet_frames)
        cap.report(1.0, "done")
        return CaptureResult(
            dataset_dir=root,
            contact_sheet=sheet,
            n_frames=writer.n_frames,
            sim_s=cap.cell.time_s() - cap.t_start,
            wall_s=time.perf_counter() - wall0,
            display_sim_s=cap.phases["display"],
            display_wall_s=display_wall,
            follow_error_mm=follow * 1e3,
            phase_sim_s=cap.phases,
        )
    finally:
        cap.close()

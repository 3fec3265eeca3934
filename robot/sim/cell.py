"""``SimCell``: the MuJoCo digital twin of the scanning cell, behind the :class:`robot.cell.Cell` interface.

The arm is position controlled: each physics step the 7 position actuators get the
trajectory sample at the end of the step and the velocity actuators its slope (a
velocity feed-forward), so the joints track tightly. The gripper is one force-limited
actuator (see :mod:`robot.sim.gripper`); a held object is held by contact friction
only and can slip. Frames are rendered from the named cameras at the requested rate
of *sim* time, with stereo depth noise (:mod:`robot.sim.depth_noise`) when enabled.

Units: rad, m, s, N. Poses ``X_WB`` are 4x4 in the world frame W of
:mod:`robot.sim.scene`. Ground truth lives in :mod:`robot.sim.ground_truth`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np
from numpy.typing import NDArray

from robot.cell import (
    CameraInfo,
    Cell,
    ExecutionResult,
    FrameCallback,
    GripperState,
    JointTrajectory,
    RGBDFrame,
)
from robot.errors import CellError, EmergencyStop, InvalidInputError, UnknownNameError
from robot.sim.arm import ARM_JOINTS
from robot.sim.depth_noise import DepthNoiseConfig, apply_depth_noise
from robot.sim.gripper import GRIPPER_ACTUATOR, GRIPPER_SITE, GRIPPER_TENDON
from robot.sim.object_asset import ObjectAsset
from robot.sim.rendering import Renderer, RenderOutput, camera_info, camera_intrinsics
from robot.sim.scene import (
    ARM_POS_ACTUATORS,
    ARM_VEL_ACTUATORS,
    SceneConfig,
    add_object_to_spec,
    build_scene,
    remove_object_from_spec,
)

HOME_Q: tuple[float, ...] = (0.0, 0.0, 0.0, -1.64, 0.0, 1.50, 0.0)
"""Ready pose (rad): G pointing straight down at about (0.40, 0, 0.55) m in W, closing axis along W's y."""


@dataclass
class SimCellConfig:
    """Configuration of the simulated cell."""

    scene: SceneConfig = field(default_factory=SceneConfig)
    """Layout and physics of the scene."""
    depth_noise: dict[str, DepthNoiseConfig] = field(
        default_factory=lambda: {
            "scan": DepthNoiseConfig(baseline_m=0.055),
            "bin": DepthNoiseConfig(baseline_m=0.050),
            "stage_left": DepthNoiseConfig(baseline_m=0.055),
            "stage_right": DepthNoiseConfig(baseline_m=0.055),
        }
    )
    """Depth noise per camera (D415 scan and stage cameras, D435 bin); cameras not listed get clean depth."""
    seed: int = 0
    """Seed of the depth-noise random generator."""
    home_q: tuple[float, ...] = HOME_Q
    """Arm joint positions (rad) at start."""
    gripper_speed_m_s: float = 0.2
    """Rate at which the opening target is ramped when opening/closing (m/s of opening)."""
    gripper_timeout_s: float = 3.0
    """Longest a gripper command may take (s of sim time)."""
    gripper_stop_speed_m_s: float = 0.002
    """Opening speed under which the fingers count as stopped (m/s)."""
    gripper_stop_time_s: float = 0.06
    """How long the fingers must stay stopped (s)."""
    holding_min_width_m: float = 0.002
    """Closed fingers wider than this hold something."""
    start_tolerance_rad: float = 0.05
    """Largest allowed gap between the current joints and a trajectory's first sample."""


class SimCell(Cell):
    """The MuJoCo scanning cell. ``model``/``data``/``spec`` are public for setup and ground truth."""

    def __init__(
        self,
        config: SimCellConfig | None = None,
        objects: list[tuple[ObjectAsset, NDArray[np.float64]]] | None = None,
    ) -> None:
        """Build the scene with ``objects`` (asset, ``X_WO``) and put the arm at ``config.home_q``, gripper open."""
        self.config = config or SimCellConfig()
        self.spec, self.model = build_scene(self.config.scene, objects)
        self.data = mujoco.MjData(self.model)
        self._objects: dict[str, ObjectAsset] = {a.name: a for a, _ in objects or []}
        self._renderer: Renderer | None = None
        self._rng = np.random.default_rng(self.config.seed)
        self._estop = False
        self._closing = False
        self._grip_force = self.config.scene.gripper.max_force_n
        self._refresh_ids()
        self.set_joint_positions(np.asarray(self.config.home_q))
        self.set_gripper_width(self.config.scene.gripper.max_opening_m)

    # ----------------------------------------------------------------- model bookkeeping
    def _refresh_ids(self) -> None:
        m = self.model
        self._qadr = np.array([m.jnt_qposadr[m.joint(j).id] for j in ARM_JOINTS])
        self._dadr = np.array([m.jnt_dofadr[m.joint(j).id] for j in ARM_JOINTS])
        self._pos_act = np.array([m.actuator(a).id for a in ARM_POS_ACTUATORS])
        self._vel_act = np.array([m.actuator(a).id for a in ARM_VEL_ACTUATORS])
        self._grip_act = m.actuator(GRIPPER_ACTUATOR).id
        self._grip_ten = m.tendon(GRIPPER_TENDON).id
        self._site = m.site(GRIPPER_SITE).id
        self._fk_data = mujoco.MjData(m)
        self._K = {
            m.camera(i).name: camera_intrinsics(m, m.camera(i).name, *self._resolution(i))
            for i in range(m.ncam)
        }
        m.actuator_forcerange[self._grip_act] = [-self._grip_force, self._grip_force]
        if self._renderer is not None:
            self._renderer.set_model(m)

    def _resolution(self, cam_id: int) -> tuple[int, int]:
        res = self.model.cam_resolution[cam_id]
        return (int(res[0]), int(res[1])) if res[0] > 1 and res[1] > 1 else (640, 480)

    def _recompile(self) -> None:
        self.model, self.data = self.spec.recompile(self.model, self.data)
        self._refresh_ids()
        mujoco.mj_forward(self.model, self.data)

    def add_object(self, asset: ObjectAsset, X_WO: NDArray[np.float64]) -> None:
        """Spawn ``asset`` at ``X_WO`` (4x4, W) at rest; the rest of the state is kept."""
        if asset.name in self._objects:
            raise InvalidInputError(f"an object named {asset.name!r} is already in the cell")
        add_object_to_spec(self.spec, asset, np.asarray(X_WO, dtype=np.float64), self.config.scene)
        self._objects[asset.name] = asset
        self._recompile()

    def remove_object(self, name: str) -> None:
        """Delete the object ``name`` from the scene; the rest of the state is kept."""
        if name not in self._objects:
            raise UnknownNameError(f"no object named {name!r} in the cell")
        remove_object_from_spec(self.spec, name)
        del self._objects[name]
        self._recompile()

    def object_names(self) -> list[str]:
        """Names of the spawned objects."""
        return list(self._objects)

    def object_asset(self, name: str) -> ObjectAsset:
        """The asset an object was spawned from."""
        if name not in self._objects:
            raise UnknownNameError(f"no object named {name!r} in the cell")
        return self._objects[name]

    # ----------------------------------------------------------------- stepping
    def _hold_arm(self, q: NDArray[np.float64]) -> None:
        self.data.ctrl[self._pos_act] = q
        self.data.ctrl[self._vel_act] = 0.0

    def _check_estop(self) -> None:
        if self._estop:
            raise EmergencyStop("the cell is emergency-stopped; call reset_estop() first")

    def set_joint_positions(self, q: NDArray[np.float64]) -> None:
        """Teleport the arm to ``q`` (rad, (7,)) at rest and hold it there (setup only)."""
        q = np.asarray(q, dtype=np.float64).reshape(7)
        self.data.qpos[self._qadr] = q
        self.data.qvel[self._dadr] = 0.0
        self._hold_arm(q)
        mujoco.mj_forward(self.model, self.data)

    def set_gripper_width(self, width_m: float) -> None:
        """Teleport the fingers to an opening (m) and hold it (setup only)."""
        w = float(np.clip(width_m, 0.0, self.config.scene.gripper.max_opening_m))
        for j in ("gripper_finger_left_joint", "gripper_finger_right_joint"):
            jid = self.model.joint(j).id
            self.data.qpos[self.model.jnt_qposadr[jid]] = w / 2
            self.data.qvel[self.model.jnt_dofadr[jid]] = 0.0
        self.data.ctrl[self._grip_act] = w
        self._closing = False
        mujoco.mj_forward(self.model, self.data)

    def settle(self, seconds: float) -> None:
        """Step physics for ``seconds`` of sim time with the arm and gripper holding their targets."""
        n = max(round(seconds / self.model.opt.timestep), 0)
        if n:
            mujoco.mj_step(self.model, self.data, nstep=n)

    # ----------------------------------------------------------------- Cell interface
    def joint_positions(self) -> NDArray[np.float64]:
        """Measured arm joint positions (rad), (7,)."""
        return self.data.qpos[self._qadr].copy()

    def joint_velocities(self) -> NDArray[np.float64]:
        """Measured arm joint velocities (rad/s), (7,)."""
        return self.data.qvel[self._dadr].copy()

    def joint_limits(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Lower and upper arm joint limits (rad), each (7,)."""
        r = np.array([self.model.jnt_range[self.model.joint(j).id] for j in ARM_JOINTS])
        return r[:, 0].copy(), r[:, 1].copy()

    def execute(
        self,
        trajectory: JointTrajectory,
        capture_camera: str | None = None,
        capture_hz: float = 30.0,
        on_frame: FrameCallback | None = None,
    ) -> ExecutionResult:
        """Track ``trajectory`` step by step; capture from ``capture_camera`` at ``capture_hz`` of sim time.

        Captured frames go to ``on_frame(frame, q)``; they are also returned in the result
        when no callback is given. Raises :class:`EmergencyStop` while stopped; an
        emergency stop during the motion holds the arm where it is and returns
        ``completed=False``.
        """
        self._check_estop()
        traj = trajectory
        if traj.positions_rad.shape[1] != 7:
            raise InvalidInputError(f"trajectory has {traj.positions_rad.shape[1]} joints, the arm has 7")
        lo, hi = self.joint_limits()
        if np.any(traj.positions_rad < lo - 1e-6) or np.any(traj.positions_rad > hi + 1e-6):
            raise InvalidInputError("trajectory leaves the joint limits")
        gap = float(np.max(np.abs(traj.positions_rad[0] - self.joint_positions())))
        if gap > self.config.start_tolerance_rad:
            raise CellError(f"trajectory starts {gap:.3f} rad away from the current joint positions")
        if capture_camera is not None:
            self.cameras_check(capture_camera)
        m, d = self.model, self.data
        dt = m.opt.timestep
        n = max(math.ceil(traj.duration_s / dt - 1e-9), 1)
        rel = traj.times_s - traj.times_s[0]
        t_end = (np.arange(1, n + 1) * dt).clip(max=rel[-1])
        q_ref = np.stack([np.interp(t_end, rel, traj.positions_rad[:, j]) for j in range(7)], axis=1)
        q_prev = np.vstack([traj.positions_rad[:1], q_ref[:-1]])
        qd_ref = (q_ref - q_prev) / dt
        frames: list[RGBDFrame] = []
        period = 1.0 / capture_hz if capture_camera is not None and capture_hz > 0 else math.inf
        next_capture = 0.0
        t0 = d.time
        pos_ctrl, vel_ctrl = (
            d.ctrl[self._pos_act[0] : self._pos_act[0] + 7],
            d.ctrl[self._vel_act[0] : self._vel_act[0] + 7],
        )
        contiguous = bool(np.all(np.diff(self._pos_act) == 1) and np.all(np.diff(self._vel_act) == 1))
        for k in range(n):
            if k * dt >= next_capture - 1e-9 and capture_camera is not None:
                frame = self.capture(capture_camera)
                if on_frame is not None:
                    on_frame(frame, self.joint_positions())
                else:
                    frames.append(frame)
                next_capture += period
            if self._estop:
                self._hold_arm(self.joint_positions())
                return ExecutionResult(completed=False, duration_s=d.time - t0, frames=frames)
            if contiguous:
                pos_ctrl[:] = q_ref[k]
                vel_ctrl[:] = qd_ref[k]
            else:
                d.ctrl[self._pos_act] = q_ref[k]
                d.ctrl[self._vel_act] = qd_ref[k]
            mujoco.mj_step(m, d)
        d.ctrl[self._vel_act] = 0.0
        return ExecutionResult(completed=True, duration_s=d.time - t0, frames=frames)

    def gripper_state(self) -> GripperState:
        """Opening between the pads (m), squeeze force (N, 0 unless closed) and whether it holds something."""
        width = float(self.data.ten_length[self._grip_ten])
        force = abs(float(self.data.actuator_force[self._grip_act])) if self._closing else 0.0
        holding = self._closing and width > self.config.holding_min_width_m
        return GripperState(width_m=width, force_n=force, holding=holding)

    def _run_gripper(self, target_m: float, force_n: float) -> GripperState:
        self._check_estop()
        m, d, cfg = self.model, self.data, self.config
        self._grip_force = float(force_n)
        m.actuator_forcerange[self._grip_act] = [-self._grip_force, self._grip_force]
        dt = m.opt.timestep
        ctrl = float(d.ten_length[self._grip_ten])
        step = cfg.gripper_speed_m_s * dt
        still, still_needed = 0, max(int(cfg.gripper_stop_time_s / dt), 1)
        for _ in range(int(cfg.gripper_timeout_s / dt)):
            if self._estop:
                break
            ctrl += float(np.clip(target_m - ctrl, -step, step))
            d.ctrl[self._grip_act] = ctrl
            mujoco.mj_step(m, d)
            moving = abs(float(d.ten_velocity[self._grip_ten])) > cfg.gripper_stop_speed_m_s
            still = 0 if moving or ctrl != target_m else still + 1
            if still >= still_needed:
                break
        return self.gripper_state()

    def gripper_open(self, width_m: float | None = None) -> GripperState:
        """Open to ``width_m`` (default: fully, 110 mm) and wait until the fingers stop."""
        g = self.config.scene.gripper
        target = g.max_opening_m if width_m is None else float(np.clip(width_m, 0.0, g.max_opening_m))
        self._closing = False
        return self._run_gripper(target, g.max_force_n)

    def gripper_close(self, force_n: float = 40.0) -> GripperState:
        """Close with the squeeze force limited to ``force_n`` (N, at most ``max_force_n``) until the fingers stop."""
        g = self.config.scene.gripper
        if not force_n > 0:
            raise InvalidInputError(f"grip force must be positive, got {force_n}")
        self._closing = True
        return self._run_gripper(0.0, min(float(force_n), g.max_force_n))

    def cameras_check(self, camera: str) -> None:
        """Raise :class:`UnknownNameError` unless ``camera`` is a camera of the cell."""
        if mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, camera) < 0:
            raise UnknownNameError(f"no camera named {camera!r}")

    def cameras(self) -> dict[str, CameraInfo]:
        """The cell's cameras (``scan``, ``bin``) with intrinsics and ``X_WC``."""
        out = {}
        for i in range(self.model.ncam):
            name = self.model.camera(i).name
            noise = self.config.depth_noise.get(name)
            lo, hi = (noise.min_depth_m, noise.max_depth_m) if noise is not None else (0.16, 3.0)
            out[name] = camera_info(self.model, self.data, name, lo, hi)
        return out

    def render(
        self, camera: str, rgb: bool = True, depth: bool = True, segmentation: bool = True
    ) -> RenderOutput:
        """Noise-free render of ``camera`` in the current state (body-id segmentation included)."""
        self.cameras_check(camera)
        if self._renderer is None:
            w, h = self.model.vis.global_.offwidth, self.model.vis.global_.offheight
            self._renderer = Renderer(self.model, w, h)
        mujoco.mj_kinematics(self.model, self.data)  # mj_step leaves poses one step behind qpos
        mujoco.mj_camlight(self.model, self.data)
        return self._renderer.render(self.data, camera, rgb=rgb, depth=depth, segmentation=segmentation)

    def capture(self, camera: str) -> RGBDFrame:
        """One RGBD frame from ``camera`` (depth noise applied when configured for it)."""
        out = self.render(camera, segmentation=False)
        assert out.rgb is not None and out.depth_m is not None
        depth = out.depth_m
        noise = self.config.depth_noise.get(camera)
        if noise is not None and noise.enabled:
            depth = apply_depth_noise(depth, self._K[camera], self._rng, noise)
        return RGBDFrame(rgb=out.rgb, depth_m=depth, time_s=float(self.data.time), camera=camera)

    def flange_pose(self, q: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        """``X_WG`` of the ``gripper`` site by forward kinematics at ``q`` (rad; default: measured)."""
        d = self._fk_data
        d.qpos[:] = self.data.qpos
        if q is not None:
            d.qpos[self._qadr] = np.asarray(q, dtype=np.float64).reshape(7)
        mujoco.mj_kinematics(self.model, d)
        X = np.eye(4)
        X[:3, :3] = d.site_xmat[self._site].reshape(3, 3)
        X[:3, 3] = d.site_xpos[self._site]
        return X

    def time_s(self) -> float:
        """Sim time (s)."""
        return float(self.data.time)

    def emergency_stop(self) -> None:
        """Abort the running motion; later motions raise :class:`EmergencyStop` until :meth:`reset_estop`."""
        self._estop = True

    def reset_estop(self) -> None:
        """Clear the emergency stop."""
        self._estop = False

    def close(self) -> None:
        """Free the renderer's GL resources."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

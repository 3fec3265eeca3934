"""The simulated scanning cell as an ``MjSpec``: table, iiwa + gripper, bins, stage, cameras, objects.

World frame W: origin at the iiwa base on the table top, +z up, +x forward (towards
the scan camera), +y to the robot's left. The table top is the plane z = 0, the floor
is at ``z = -table_height_m``. The input bin is on the robot's right (-y), the output
bin on its left (+y), the scanning stage in front (+x) below the display point.

Names: arm joints/bodies as in :mod:`robot.sim.arm`, gripper as in
:mod:`robot.sim.gripper`; actuators ``arm_pos_1..7`` (position) and ``arm_vel_1..7``
(velocity feed-forward); static bodies ``table``, ``input_bin``, ``output_bin``,
``stage``; cameras ``scan`` and ``bin``. Each object is a free body named after the
object, with geoms ``<name>_visual`` (textured, group 2, no collision) and
``<name>_col_000...`` (convex pieces, group 3, hidden from rendering).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np
import trimesh
from numpy.typing import NDArray

from robot.errors import UnknownNameError
from robot.gripper import WSG50, GripperGeometry
from robot.sim.arm import ARM_BASE_BODY, ARM_FLANGE_BODY, ARM_JOINTS, load_arm_spec
from robot.sim.gripper import GripperConfig, add_gripper
from robot.sim.object_asset import ObjectAsset
from robot.transforms import look_at, make_pose, rot_z, transform_points

ARM_POS_ACTUATORS = tuple(f"arm_pos_{i}" for i in range(1, 8))
"""Position actuators of the arm joints (ctrl: joint target in rad)."""
ARM_VEL_ACTUATORS = tuple(f"arm_vel_{i}" for i in range(1, 8))
"""Velocity actuators of the arm joints (ctrl: joint velocity feed-forward in rad/s)."""
COLLISION_GROUP = 3
"""Geom group of collision-only geoms (hidden from rendering)."""
VISUAL_GROUP = 2
"""Geom group of object visual meshes."""


@dataclass
class CameraConfig:
    """A fixed pinhole camera (square pixels, principal point at the image centre)."""

    name: str
    """Camera name in the model."""
    pos_W: tuple[float, float, float]
    """Optical centre in W (m)."""
    target_W: tuple[float, float, float]
    """Point in W the optical axis passes through (m)."""
    width: int = 640
    """Image width (px)."""
    height: int = 480
    """Image height (px)."""
    f_px: float = 616.0
    """Focal length fx = fy (px)."""

    @property
    def fovy_deg(self) -> float:
        """Vertical field of view (degrees) giving ``f_px`` at ``height``."""
        return float(np.degrees(2 * np.arctan(self.height / 2 / self.f_px)))


@dataclass
class SceneConfig:
    """Layout and physics options of the simulated cell (metres, seconds, world frame W)."""

    timestep_s: float = 0.002
    """Physics time step."""
    solver_iterations: int = 100
    """Maximum Newton iterations per step."""
    ls_iterations: int = 50
    """Maximum line-search iterations per solver iteration."""
    impratio: float = 10.0
    """Frictional-to-normal impedance ratio (elliptic cones); high values prevent slip creep."""
    table_size_m: tuple[float, float] = (1.7, 1.8)
    """Table top size along x and y."""
    table_center_xy_m: tuple[float, float] = (0.45, 0.0)
    """Centre of the table top in W."""
    table_height_m: float = 0.75
    """Height of the table top above the floor."""
    bin_inner_size_m: tuple[float, float, float] = (0.30, 0.30, 0.12)
    """Inner size (x, y) and wall height of both bins."""
    bin_wall_m: float = 0.01
    """Thickness of bin walls and floor."""
    input_bin_center_xy_m: tuple[float, float] = (0.40, -0.45)
    """Centre of the input bin on the table (robot's right)."""
    output_bin_center_xy_m: tuple[float, float] = (0.40, 0.45)
    """Centre of the output bin on the table (robot's left)."""
    stage_center_xy_m: tuple[float, float] = (0.55, 0.0)
    """Centre of the scanning stage (regrasp platform)."""
    stage_size_m: tuple[float, float, float] = (0.16, 0.16, 0.12)
    """Stage size x, y and height (its top is at z = height)."""
    stage_rim_m: tuple[float, float] = (0.008, 0.006)
    """Height and thickness of the lip around the stage top (0 height: none)."""
    display_point_W: tuple[float, float, float] = (0.62, 0.0, 0.42)
    """Point in free space where the arm presents the object to the scan camera."""
    scan_camera: CameraConfig = field(
        default_factory=lambda: CameraConfig("scan", (1.10, 0.0, 0.72), (0.62, 0.0, 0.42), f_px=616.0)
    )
    """RealSense-D415-like scan camera on a post, looking down at the display point from 0.57 m."""
    bin_camera: CameraConfig = field(
        default_factory=lambda: CameraConfig("bin", (0.40, -0.80, 0.90), (0.40, -0.45, 0.04), f_px=615.0)
    )
    """RealSense-D435-like camera above and outside the input bin, looking down into it."""
    stage_cameras: tuple[CameraConfig, ...] = field(
        default_factory=lambda: (
            CameraConfig("stage_left", (0.62, 0.50, 0.58), (0.55, 0.0, 0.17), f_px=616.0),
            CameraConfig("stage_right", (0.62, -0.50, 0.58), (0.55, 0.0, 0.17), f_px=616.0),
        )
    )
    """Workspace cameras (D415-like, the thesis' three static ones) that, with the scan camera, observe
    the object on the stage from the front and both sides before a grasp."""
    arm_kp: tuple[float, ...] = (8000.0, 8000.0, 5000.0, 5000.0, 2000.0, 1500.0, 1000.0)
    """Position gains of the arm joints (N m/rad)."""
    arm_kv: tuple[float, ...] = (400.0, 400.0, 200.0, 200.0, 60.0, 40.0, 20.0)
    """Velocity gains of the arm joints (N m s/rad); they act on the velocity error."""
    arm_torque_limits: tuple[float, ...] = (320.0, 320.0, 176.0, 176.0, 110.0, 40.0, 40.0)
    """Joint torque limits of the iiwa 14 (N m)."""
    arm_armature: tuple[float, ...] = (0.4, 0.4, 0.3, 0.3, 0.1, 0.08, 0.05)
    """Reflected rotor inertia per joint (kg m^2)."""
    arm_damping: float = 1.0
    """Passive joint damping (N m s/rad)."""
    gripper: GripperGeometry = WSG50
    """Gripper dimensions (shared with planning)."""
    gripper_config: GripperConfig = field(default_factory=GripperConfig)
    """Simulated gripper parameters."""
    object_solref: tuple[float, float] = (0.005, 1.0)
    """Contact time constant (s) and damping ratio of object collision geoms."""
    object_torsional_friction_m: float = 0.01
    """Torsional friction of object geoms (m); needs condim 4."""


def _quat(R: NDArray[np.float64]) -> list[float]:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=np.float64).ravel())
    return [float(v) for v in q]


def _box(body: mujoco.MjsBody, name: str, center: tuple[float, ...], half: tuple[float, ...], rgba) -> None:
    body.add_geom(
        name=name, type=mujoco.mjtGeom.mjGEOM_BOX, pos=list(center), size=list(half), rgba=list(rgba)
    )


def _add_bin(spec: mujoco.MjSpec, name: str, cfg: SceneConfig, center_xy: tuple[float, float]) -> None:
    ix, iy, h = cfg.bin_inner_size_m
    t = cfg.bin_wall_m
    body = spec.worldbody.add_body(name=name, pos=[center_xy[0], center_xy[1], 0.0])
    rgba = (0.2, 0.35, 0.6, 1.0)
    _box(body, f"{name}_floor", (0, 0, t / 2), (ix / 2 + t, iy / 2 + t, t / 2), rgba)
    for k, (cx, cy, hx, hy) in enumerate(
        [
            ((ix + t) / 2, 0.0, t / 2, iy / 2 + t),
            (-(ix + t) / 2, 0.0, t / 2, iy / 2 + t),
            (0.0, (iy + t) / 2, ix / 2, t / 2),
            (0.0, -(iy + t) / 2, ix / 2, t / 2),
        ]
    ):
        _box(body, f"{name}_wall_{k}", (cx, cy, t + h / 2), (hx, hy, h / 2), rgba)


def _add_camera(spec: mujoco.MjSpec, cam: CameraConfig, post_to_z: float | None) -> None:
    X_WC = look_at(cam.pos_W, cam.target_W)
    R_mj = X_WC[:3, :3] @ np.diag([1.0, -1.0, -1.0])  # MuJoCo cameras look along -z with y up
    spec.worldbody.add_camera(
        name=cam.name,
        pos=list(cam.pos_W),
        quat=_quat(R_mj),
        fovy=cam.fovy_deg,
        resolution=[cam.width, cam.height],
    )
    dark = [0.15, 0.15, 0.15, 1.0]
    back = np.asarray(cam.pos_W) - 0.03 * X_WC[:3, 2]  # housing sits just behind the optical centre
    spec.worldbody.add_geom(
        name=f"{cam.name}_camera_housing",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        pos=back.tolist(),
        quat=_quat(X_WC[:3, :3]),
        size=[0.05, 0.013, 0.02],
        rgba=dark,
        contype=0,
        conaffinity=0,
    )
    if post_to_z is not None:
        x, y, z = back
        spec.worldbody.add_geom(
            name=f"{cam.name}_camera_post",
            type=mujoco.mjtGeom.mjGEOM_CYLINDER,
            fromto=[x, y, post_to_z, x, y, z - 0.02],
            size=[0.015, 0, 0],
            rgba=dark,
        )


def build_spec(config: SceneConfig | None = None) -> mujoco.MjSpec:
    """The cell without objects, as an ``MjSpec`` (the iiwa base at the W origin)."""
    cfg = config or SceneConfig()
    spec = load_arm_spec()
    spec.modelname = "scancell"
    opt = spec.option
    opt.timestep = cfg.timestep_s
    opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    opt.impratio = cfg.impratio
    opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    opt.solver = mujoco.mjtSolver.mjSOL_NEWTON
    opt.iterations = cfg.solver_iterations
    opt.ls_iterations = cfg.ls_iterations
    vis = spec.visual
    vis.global_.offwidth = max(cfg.scan_camera.width, cfg.bin_camera.width, 640)
    vis.global_.offheight = max(cfg.scan_camera.height, cfg.bin_camera.height, 480)
    vis.quality.offsamples = 0
    vis.quality.shadowsize = 0
    vis.headlight.ambient = [0.35, 0.35, 0.35]
    vis.headlight.diffuse = [0.3, 0.3, 0.3]
    spec.stat.extent = 2.0  # fixes the clip planes: near 0.02 m, far 20 m
    vis.map.znear = 0.01
    vis.map.zfar = 10.0

    # Arm: gravity compensation, hidden collision meshes, stiff joints, actuators.
    for body in spec.bodies:
        if body.name.startswith("lbr_iiwa_link_") and body.name != ARM_BASE_BODY:
            body.gravcomp = 1.0
    for geom in spec.geoms:
        if geom.contype != 0:
            geom.group = COLLISION_GROUP
    for i, jname in enumerate(ARM_JOINTS):
        joint = spec.joint(jname)
        joint.armature = cfg.arm_armature[i]
        joint.damping = [cfg.arm_damping, 0.0, 0.0]
        joint.actfrclimited = mujoco.mjtLimited.mjLIMITED_TRUE
        joint.actfrcrange = [-cfg.arm_torque_limits[i], cfg.arm_torque_limits[i]]
    # Actuator order (ctrl layout): 7 position, 7 velocity, then the gripper.
    for i, jname in enumerate(ARM_JOINTS):
        pos = spec.add_actuator(name=ARM_POS_ACTUATORS[i], target=jname)
        pos.trntype = mujoco.mjtTrn.mjTRN_JOINT
        pos.set_to_position(kp=cfg.arm_kp[i])
        pos.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE
    for i, jname in enumerate(ARM_JOINTS):
        vel = spec.add_actuator(name=ARM_VEL_ACTUATORS[i], target=jname)
        vel.trntype = mujoco.mjtTrn.mjTRN_JOINT
        vel.set_to_velocity(kv=cfg.arm_kv[i])
    # The base is welded to the world, which MuJoCo's parent/child contact filter exempts.
    spec.add_exclude(bodyname1=ARM_BASE_BODY, bodyname2="lbr_iiwa_link_1")
    add_gripper(spec, spec.body(ARM_FLANGE_BODY), cfg.gripper, cfg.gripper_config)

    # Room, table, bins, stage.
    wb = spec.worldbody
    checker = spec.add_texture(name="floor_tex", type=mujoco.mjtTexture.mjTEXTURE_2D, width=256, height=256)
    checker.builtin = mujoco.mjtBuiltin.mjBUILTIN_CHECKER
    checker.rgb1, checker.rgb2 = [0.55, 0.55, 0.55], [0.45, 0.45, 0.45]
    floor_mat = spec.add_material(name="floor_mat", texrepeat=[4, 4])
    floor_mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = checker.name
    floor = wb.add_geom(
        name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[4, 4, 0.1], material="floor_mat"
    )
    floor.pos = [0, 0, -cfg.table_height_m]
    (tx, ty), (cx, cy) = cfg.table_size_m, cfg.table_center_xy_m
    table = wb.add_body(name="table", pos=[cx, cy, 0.0])
    _box(table, "table_top", (0, 0, -0.025), (tx / 2, ty / 2, 0.025), (0.72, 0.62, 0.48, 1.0))
    leg_half = (0.03, 0.03, cfg.table_height_m / 2 - 0.025)
    for sx, sy in ((-1, -1), (-1, 1), (1, -1), (1, 1)):
        leg_pos = (sx * (tx / 2 - 0.05), sy * (ty / 2 - 0.05), -cfg.table_height_m / 2 - 0.025)
        _box(table, f"table_leg_{sx}_{sy}", leg_pos, leg_half, (0.4, 0.4, 0.4, 1.0))
    _add_bin(spec, "input_bin", cfg, cfg.input_bin_center_xy_m)
    _add_bin(spec, "output_bin", cfg, cfg.output_bin_center_xy_m)
    sx_, sy_, sh = cfg.stage_size_m
    stage = wb.add_body(name="stage", pos=[*cfg.stage_center_xy_m, 0.0])
    _box(stage, "stage_top", (0, 0, sh / 2), (sx_ / 2, sy_ / 2, sh / 2), (0.85, 0.85, 0.82, 1.0))
    rim_h, rim_t = cfg.stage_rim_m
    if rim_h > 0:  # a low lip so round objects put down on their side do not roll off
        rim_rgba = (0.7, 0.7, 0.68, 1.0)
        for i, (cx_, cy_, hx, hy) in enumerate(
            (
                (sx_ / 2 - rim_t / 2, 0.0, rim_t / 2, sy_ / 2),
                (-sx_ / 2 + rim_t / 2, 0.0, rim_t / 2, sy_ / 2),
                (0.0, sy_ / 2 - rim_t / 2, sx_ / 2, rim_t / 2),
                (0.0, -sy_ / 2 + rim_t / 2, sx_ / 2, rim_t / 2),
            )
        ):
            _box(stage, f"stage_rim_{i}", (cx_, cy_, sh + rim_h / 2), (hx, hy, rim_h / 2), rim_rgba)
    for name, pos, d in (
        ("key", (1.0, -1.0, 2.5), (-0.4, 0.4, -1.0)),
        ("fill", (-0.5, 1.0, 2.0), (0.3, -0.4, -1.0)),
    ):
        light = wb.add_light(name=f"light_{name}", pos=list(pos), dir=list(d), castshadow=False)
        light.type = mujoco.mjtLightType.mjLIGHT_DIRECTIONAL
        light.diffuse, light.specular = [0.45, 0.45, 0.45], [0.1, 0.1, 0.1]
    _add_camera(spec, cfg.scan_camera, post_to_z=0.0)
    _add_camera(spec, cfg.bin_camera, post_to_z=None)
    for cam in cfg.stage_cameras:
        _add_camera(spec, cam, post_to_z=None)
    return spec


def _mass_properties(asset: ObjectAsset) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Centre of mass (3,) and inertia about it (3x3) in O, for the asset's mass (kg, m)."""
    mesh = asset.mesh
    if not (mesh.is_watertight and mesh.volume > 1e-9):
        pieces = [trimesh.Trimesh(v, f).convex_hull for v, f in asset.collision_pieces]
        mesh = trimesh.util.concatenate(pieces) if pieces else mesh.convex_hull  # type: ignore[assignment]
    props = mesh.mass_properties  # density 1
    scale = asset.mass_kg / float(props["mass"])
    return np.asarray(props["center_mass"], dtype=np.float64), np.asarray(props["inertia"]) * scale


def add_object_to_spec(
    spec: mujoco.MjSpec, asset: ObjectAsset, X_WO: NDArray[np.float64], config: SceneConfig | None = None
) -> mujoco.MjsBody:
    """Add ``asset`` as a free body named ``asset.name`` at ``X_WO`` (4x4, W) to ``spec``."""
    cfg = config or SceneConfig()
    name = asset.name
    if spec.body(name) is not None:
        raise ValueError(f"an object named {name!r} is already in the scene")
    body = spec.worldbody.add_body(name=name, pos=X_WO[:3, 3].tolist(), quat=_quat(X_WO[:3, :3]))
    body.add_freejoint(name=f"{name}_free")
    com, inertia = _mass_properties(asset)
    evals, evecs = np.linalg.eigh(0.5 * (inertia + inertia.T))
    if np.linalg.det(evecs) < 0:
        evecs[:, 0] *= -1
    body.explicitinertial = True
    body.mass = asset.mass_kg
    body.ipos = com.tolist()
    body.iquat = _quat(evecs)
    body.inertia = np.maximum(evals, 1e-8).tolist()

    mesh = spec.add_mesh(name=f"{name}_visual_mesh", file=str(asset.visual_obj_path))
    mesh.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL
    material = spec.add_material(name=f"{name}_mat", rgba=[1, 1, 1, 1])
    if asset.texture_png_path is not None:
        tex = spec.add_texture(
            name=f"{name}_tex", type=mujoco.mjtTexture.mjTEXTURE_2D, file=str(asset.texture_png_path)
        )
        material.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = tex.name
    body.add_geom(
        name=f"{name}_visual",
        type=mujoco.mjtGeom.mjGEOM_MESH,
        meshname=mesh.name,
        material=material.name,
        contype=0,
        conaffinity=0,
        group=VISUAL_GROUP,
        mass=0.0,
    )
    solref = list(cfg.object_solref)
    for i, (verts, _faces) in enumerate(asset.collision_pieces):  # MuJoCo collides with the hull
        piece = spec.add_mesh(
            name=f"{name}_col_{i:03d}", uservert=np.asarray(verts, dtype=np.float32).ravel().tolist()
        )
        piece.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_CONVEX
        body.add_geom(
            name=f"{name}_col_{i:03d}",
            type=mujoco.mjtGeom.mjGEOM_MESH,
            meshname=piece.name,
            group=COLLISION_GROUP,
            condim=4,
            friction=[asset.friction, cfg.object_torsional_friction_m, 1e-4],
            solref=solref,
            mass=0.0,
            rgba=[0.8, 0.3, 0.3, 1.0],
        )
    return body


def remove_object_from_spec(spec: mujoco.MjSpec, name: str) -> None:
    """Delete the object body ``name`` and its meshes, texture and material from ``spec``."""
    body = spec.body(name)
    if body is None or spec.joint(f"{name}_free") is None:  # only spawned objects have this free joint
        raise UnknownNameError(f"no object named {name!r} in the scene")
    meshes = [m for m in spec.meshes if m.name == f"{name}_visual_mesh" or m.name.startswith(f"{name}_col_")]
    spec.delete(body)
    for m in meshes:
        spec.delete(m)
    for el in (spec.material(f"{name}_mat"), spec.texture(f"{name}_tex")):
        if el is not None:
            spec.delete(el)


def build_scene(
    config: SceneConfig | None = None, objects: list[tuple[ObjectAsset, NDArray[np.float64]]] | None = None
) -> tuple[mujoco.MjSpec, mujoco.MjModel]:
    """Build the cell with ``objects`` (asset, ``X_WO``) and compile it; returns (spec, model)."""
    spec = build_spec(config)
    for asset, X_WO in objects or []:
        add_object_to_spec(spec, asset, np.asarray(X_WO, dtype=np.float64), config)
    return spec, spec.compile()


def _resting_pose(
    asset: ObjectAsset, R_WO: NDArray[np.float64], xy: NDArray[np.float64], z_top: float
) -> NDArray[np.float64]:
    p = transform_points(make_pose(R_WO), np.asarray(asset.mesh.vertices))
    lo, hi = p.min(axis=0), p.max(axis=0)
    t = np.array([xy[0] - (lo[0] + hi[0]) / 2, xy[1] - (lo[1] + hi[1]) / 2, z_top - lo[2]])
    return make_pose(R_WO, t)


def stage_pose(
    config: SceneConfig,
    asset: ObjectAsset,
    R_WO: NDArray[np.float64] | None = None,
    clearance_m: float = 0.001,
) -> NDArray[np.float64]:
    """``X_WO`` that rests ``asset`` (rotated by ``R_WO``, default upright) centred on the stage top."""
    R = np.eye(3) if R_WO is None else np.asarray(R_WO, dtype=np.float64)
    z = config.stage_size_m[2] + clearance_m
    return _resting_pose(asset, R, np.asarray(config.stage_center_xy_m), z)


def bin_pose(
    config: SceneConfig, asset: ObjectAsset, rng: np.random.Generator, which: str = "input", layer: int = 0
) -> NDArray[np.float64]:
    """A random upright ``X_WO`` inside a bin (``"input"`` or ``"output"``), random yaw, dropped from ``layer``.

    Objects of ``layer`` k start ``0.12 m * k`` above the bin floor, so several objects
    spawned with increasing layers fall into the bin without overlapping; let them
    settle (:meth:`robot.sim.cell.SimCell.settle`) before use.
    """
    if which not in ("input", "output"):
        raise UnknownNameError(f"no bin named {which!r} (use 'input' or 'output')")
    center = np.asarray(config.input_bin_center_xy_m if which == "input" else config.output_bin_center_xy_m)
    R = rot_z(float(rng.uniform(-np.pi, np.pi)))
    ext = np.ptp(transform_points(make_pose(R), np.asarray(asset.mesh.vertices)), axis=0)
    room = np.maximum(np.asarray(config.bin_inner_size_m[:2]) - ext[:2], 0.0) / 2
    xy = center + rng.uniform(-room, room)
    return _resting_pose(asset, R, xy, config.bin_wall_m + 0.002 + 0.12 * layer)

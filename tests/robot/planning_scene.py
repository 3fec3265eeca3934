"""A small self-contained planning scene for the kinematics and motion tests.

The full cell scene (``robot.sim.scene``) is built elsewhere; these tests only need
the iiwa, a gripper-like block with a site ``"gripper"`` (frame G: +x along the
flange +z, 0.075 m out) and a few static boxes: a table, a wall and a bin. A free
cube lies on the table for the held-object tests.

World layout (m): arm base at the origin; table top at z = 0 spanning
x in [0.35, 0.95], y in [-0.5, 0.5]; a thin wall at y = 0 over x in [0.45, 0.80]
up to z = 0.45; an open bin (floor + 4 walls) centred at (0.0, 0.6, 0).
"""

from __future__ import annotations

import mujoco
import numpy as np

from robot.sim.arm import ARM_FLANGE_BODY, load_arm_spec

GRIPPER_SITE = "gripper"
GRIPPER_BODY = "gripper_body"
CUBE_BODY = "cube"
CUBE_HALF_M = 0.025
CUBE_POS = (0.65, 0.30, CUBE_HALF_M)
WALL_Y_HALF_M = 0.01

# rot_y(-90 deg): G's +x is the flange +z.
_Q_FLANGE_G = (np.sqrt(0.5), 0.0, -np.sqrt(0.5), 0.0)
_BOX = mujoco.mjtGeom.mjGEOM_BOX


def build_model(with_wall: bool = True, with_cube: bool = True) -> mujoco.MjModel:
    """Compile the test scene (see the module docstring)."""
    spec = load_arm_spec()
    flange = spec.body(ARM_FLANGE_BODY)
    grip = flange.add_body(name=GRIPPER_BODY, pos=[0, 0, 0])
    # Palm block spanning flange z in [0.01, 0.075]; two fingers beyond the site.
    grip.add_geom(name="palm", type=_BOX, size=[0.025, 0.06, 0.0325], pos=[0, 0, 0.0425])
    for side, y in (("left", -0.045), ("right", 0.045)):
        grip.add_geom(name=f"finger_{side}", type=_BOX, size=[0.012, 0.006, 0.035], pos=[0, y, 0.11])
    grip.add_site(name=GRIPPER_SITE, pos=[0, 0, 0.075], quat=list(_Q_FLANGE_G))

    world = spec.worldbody
    world.add_geom(name="table", type=_BOX, size=[0.30, 0.50, 0.025], pos=[0.65, 0.0, -0.025])
    if with_wall:
        world.add_geom(name="wall", type=_BOX, size=[0.175, WALL_Y_HALF_M, 0.225], pos=[0.625, 0.0, 0.225])
    # Open bin: floor and four walls, 0.3 x 0.3 x 0.15 m.
    cx, cy = 0.0, 0.6
    world.add_geom(name="bin_floor", type=_BOX, size=[0.15, 0.15, 0.01], pos=[cx, cy, 0.01])
    world.add_geom(name="bin_wall_px", type=_BOX, size=[0.01, 0.15, 0.075], pos=[cx + 0.15, cy, 0.075])
    world.add_geom(name="bin_wall_nx", type=_BOX, size=[0.01, 0.15, 0.075], pos=[cx - 0.15, cy, 0.075])
    world.add_geom(name="bin_wall_py", type=_BOX, size=[0.15, 0.01, 0.075], pos=[cx, cy + 0.15, 0.075])
    world.add_geom(name="bin_wall_ny", type=_BOX, size=[0.15, 0.01, 0.075], pos=[cx, cy - 0.15, 0.075])
    if with_cube:
        cube = world.add_body(name=CUBE_BODY, pos=list(CUBE_POS))
        cube.add_freejoint(name="cube_free")
        cube.add_geom(name="cube_geom", type=_BOX, size=[CUBE_HALF_M] * 3, mass=0.1)
    return spec.compile()


def robot_bodies(model: mujoco.MjModel) -> list[str]:
    """Names of the arm links and the gripper body."""
    names = [f"lbr_iiwa_link_{i}" for i in range(8)]
    return [*names, GRIPPER_BODY]


def gripper_down_pose(x: float, y: float, z: float, yaw_rad: float = 0.0) -> np.ndarray:
    """X_WG with the approach axis (G's +x) pointing straight down, at (x, y, z) m."""
    X = np.eye(4)
    # x_G = -z_W; y_G = (cos yaw, sin yaw, 0); z_G = x_G cross y_G.
    xg = np.array([0.0, 0.0, -1.0])
    yg = np.array([np.cos(yaw_rad), np.sin(yaw_rad), 0.0])
    X[:3, :3] = np.stack([xg, yg, np.cross(xg, yg)], axis=1)
    X[:3, 3] = (x, y, z)
    return X

"""The 7-DOF arm of the digital twin: KUKA LBR iiwa 14 from ``pybullet_data``.

``pybullet_data`` ships the iiwa URDF and meshes offline (the thesis used an iiwa
7 with a WSG-50). MuJoCo compiles the URDF directly; we keep visual meshes and
every body so the flange frame stays addressable.

Frames: the arm base sits at the spec's origin; ``ARM_FLANGE_BODY`` is the last
link (``lbr_iiwa_link_7``) whose +z axis is the flange normal.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import mujoco

ARM_JOINTS: tuple[str, ...] = tuple(f"lbr_iiwa_joint_{i}" for i in range(1, 8))
"""Names of the arm joints, base to wrist."""
ARM_FLANGE_BODY = "lbr_iiwa_link_7"
"""Body the gripper is mounted on."""
ARM_BASE_BODY = "lbr_iiwa_link_0"
"""Fixed base link."""

# Velocity limits (rad/s) of the iiwa 14 R820 datasheet, slightly derated.
ARM_VELOCITY_LIMITS: tuple[float, ...] = (1.48, 1.48, 1.74, 1.30, 2.26, 2.35, 2.35)
"""Per-joint speed limits in rad/s."""
ARM_ACCELERATION_LIMITS: tuple[float, ...] = (3.0, 3.0, 3.5, 3.5, 5.0, 6.0, 6.0)
"""Per-joint acceleration limits in rad/s^2 used by time parametrisation."""


def iiwa_urdf_path() -> str:
    """Path of the iiwa URDF inside the installed ``pybullet_data`` package."""
    import pybullet_data

    path = os.path.join(pybullet_data.getDataPath(), "kuka_iiwa", "model.urdf")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"pybullet_data does not ship {path}; reinstall pybullet")
    return path


def load_arm_spec() -> mujoco.MjSpec:
    """The iiwa as an ``MjSpec`` (meshes resolved, visuals kept, static bodies not fused)."""
    path = iiwa_urdf_path()
    text = Path(path).read_text(encoding="utf-8")
    compiler = (
        '<mujoco><compiler discardvisual="false" fusestatic="false" strippath="false" '
        f'meshdir="{os.path.dirname(path)}"/></mujoco>'
    )
    text, n = re.subn(r"(<robot\b[^>]*>)", r"\1" + compiler, text, count=1)
    if n != 1:
        raise RuntimeError(f"unexpected iiwa URDF layout in {path}")
    spec = mujoco.MjSpec.from_string(text)
    return spec

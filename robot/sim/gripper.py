"""A WSG-50-like parallel-jaw gripper authored with ``MjSpec`` from :class:`GripperGeometry`.

Bodies (all with gravity compensation):

- ``gripper_palm``: its body frame *is* the gripper frame G of :mod:`robot.gripper`
  (origin at the centre of the palm face, +x along the fingers, +y the closing axis,
  +z across the pads). It carries the adapter plate, the palm box and the site
  ``"gripper"`` (identity in G).
- ``gripper_finger_left`` / ``gripper_finger_right``: one box finger each on a slide
  joint (``gripper_finger_left_joint`` moves along -y, ``..._right_joint`` along +y);
  each joint value is the distance of that pad from the centre plane, 0..max_opening/2,
  so the opening is the sum of the two.

Actuation, like the real WSG-50's single motor: the two slides are coupled by a joint
equality (right = left) and driven by one force-limited position actuator
(``gripper``) on the fixed tendon ``gripper_opening`` = left + right (m). Its force
(N) is the squeeze force each pad applies; the cell sets its force range at run time
to the commanded grip force and ramps its target, so closing is force-limited and an
object is held by friction only.

Mounting: G sits ``FLANGE_FACE_Z_M + geometry.flange_to_G_m`` along the flange body's
+z (the iiwa's ``lbr_iiwa_link_7`` frame lies 45 mm behind the flange face), with G's
+x = flange +z, G's +y = flange +y and G's +z = flange -x (a -90° turn about flange y).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from numpy.typing import NDArray

from robot.gripper import WSG50, GripperGeometry
from robot.transforms import make_pose

GRIPPER_SITE = "gripper"
"""Site at the gripper frame G."""
PALM_BODY = "gripper_palm"
"""Body whose frame is G."""
FINGER_BODIES: tuple[str, str] = ("gripper_finger_left", "gripper_finger_right")
"""Finger bodies: left at -y, right at +y in G."""
FINGER_JOINTS: tuple[str, str] = ("gripper_finger_left_joint", "gripper_finger_right_joint")
"""Slide joints of the fingers (m, distance of each pad from the centre plane)."""
GRIPPER_TENDON = "gripper_opening"
"""Fixed tendon whose length is the opening between the pads (m)."""
GRIPPER_ACTUATOR = "gripper"
"""Force-limited position actuator on the opening tendon (ctrl: target opening in m)."""
GRIPPER_BODIES: tuple[str, ...] = (PALM_BODY, *FINGER_BODIES)
"""Every body of the gripper (used for gripper masks)."""
FLANGE_FACE_Z_M = 0.045
"""Distance of the iiwa flange face from the ``lbr_iiwa_link_7`` body origin along its +z (m)."""

R_FG: NDArray[np.float64] = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
"""Rotation of G in the flange body frame: columns are G's x, y, z in flange coordinates."""


@dataclass
class GripperConfig:
    """Physical parameters of the simulated gripper beyond :class:`GripperGeometry`."""

    palm_mass_kg: float = 1.0
    """Mass of palm plus adapter plate."""
    finger_mass_kg: float = 0.05
    """Mass of one finger."""
    pad_friction: tuple[float, float, float] = (1.2, 0.01, 0.0001)
    """Sliding, torsional (m) and rolling (m) friction of the finger pads."""
    pad_solref: tuple[float, float] = (0.005, 1.0)
    """Contact time constant (s) and damping ratio of the pads: stiff enough to hold."""
    pad_solimp: tuple[float, float, float, float, float] = (0.95, 0.99, 0.001, 0.5, 2.0)
    """Contact impedance of the pads (dmin, dmax, width m, midpoint, power)."""
    actuator_kp: float = 4000.0
    """Position gain of the opening actuator (N/m); large so that closing saturates at the force limit."""
    actuator_kv: float = 60.0
    """Damping gain of the opening actuator (N s/m)."""
    finger_damping: float = 10.0
    """Passive damping of each slide joint (N s/m)."""
    finger_armature: float = 0.05
    """Reflected motor inertia of each slide joint (kg)."""
    coupling_solref: tuple[float, float] = (0.005, 1.0)
    """Time constant (s) and damping ratio of the finger coupling equality."""
    rgba: tuple[float, float, float, float] = (0.25, 0.25, 0.28, 1.0)
    """Colour of the palm."""
    finger_rgba: tuple[float, float, float, float] = (0.55, 0.55, 0.6, 1.0)
    """Colour of the fingers."""


def X_FG(geometry: GripperGeometry = WSG50) -> NDArray[np.float64]:
    """Pose of the gripper frame G in the flange body frame (``lbr_iiwa_link_7``), 4x4, metres."""
    return make_pose(R_FG, [0.0, 0.0, FLANGE_FACE_Z_M + geometry.flange_to_G_m])


def _quat_wxyz(R: NDArray[np.float64]) -> list[float]:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=np.float64).ravel())
    return [float(v) for v in q]


def add_gripper(
    spec: mujoco.MjSpec,
    parent: mujoco.MjsBody,
    geometry: GripperGeometry = WSG50,
    config: GripperConfig | None = None,
) -> mujoco.MjsBody:
    """Author the gripper into ``spec`` under ``parent`` (the flange body); return the palm body.

    Adds the bodies, joints, coupling equality, opening tendon and actuator named in this
    module. The palm body frame is G, placed at :func:`X_FG` in ``parent``.
    """
    cfg = config or GripperConfig()
    g = geometry
    X = X_FG(g)
    palm = parent.add_body(name=PALM_BODY, pos=X[:3, 3].tolist(), quat=_quat_wxyz(X[:3, :3]))
    palm.gravcomp = 1.0
    palm.explicitinertial = True
    palm.mass = cfg.palm_mass_kg
    palm.ipos = [-g.palm_depth_m / 2, 0.0, 0.0]
    sx, sy, sz = g.palm_depth_m, g.palm_length_m, g.palm_width_m
    palm.inertia = [
        cfg.palm_mass_kg * (sy**2 + sz**2) / 12,
        cfg.palm_mass_kg * (sx**2 + sz**2) / 12,
        cfg.palm_mass_kg * (sx**2 + sy**2) / 12,
    ]
    # Adapter plate between the flange face and the back of the palm (a cylinder along x).
    palm.add_geom(
        name="gripper_adapter",
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        fromto=[-g.flange_to_G_m, 0, 0, -g.palm_depth_m, 0, 0],
        size=[0.035, 0, 0],
        rgba=list(cfg.rgba),
        group=1,
    )
    palm.add_geom(
        name="gripper_palm_box",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        pos=[-g.palm_depth_m / 2, 0.0, 0.0],
        size=[g.palm_depth_m / 2, g.palm_length_m / 2, g.palm_width_m / 2],
        rgba=list(cfg.rgba),
        group=1,
    )
    palm.add_site(name=GRIPPER_SITE, pos=[0, 0, 0], size=[0.005, 0, 0], group=4)

    half = g.max_opening_m / 2
    for body_name, joint_name, side in zip(FINGER_BODIES, FINGER_JOINTS, (-1.0, 1.0), strict=True):
        finger = palm.add_body(name=body_name, pos=[0, 0, 0])
        finger.gravcomp = 1.0
        finger.add_joint(
            name=joint_name,
            type=mujoco.mjtJoint.mjJNT_SLIDE,
            axis=[0.0, side, 0.0],
            range=[0.0, half],
            limited=mujoco.mjtLimited.mjLIMITED_TRUE,
            damping=[cfg.finger_damping, 0.0, 0.0],
            armature=cfg.finger_armature,
        )
        finger.add_geom(
            name=f"{body_name}_pad",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            pos=[g.finger_length_m / 2, side * g.finger_thickness_m / 2, 0.0],
            size=[g.finger_length_m / 2, g.finger_thickness_m / 2, g.finger_width_m / 2],
            mass=cfg.finger_mass_kg,
            condim=4,
            friction=list(cfg.pad_friction),
            solref=list(cfg.pad_solref),
            solimp=list(cfg.pad_solimp),
            priority=1,
            rgba=list(cfg.finger_rgba),
            group=1,
        )
    spec.add_exclude(bodyname1=FINGER_BODIES[0], bodyname2=FINGER_BODIES[1])
    spec.add_equality(
        name="gripper_coupling",
        type=mujoco.mjtEq.mjEQ_JOINT,
        name1=FINGER_JOINTS[1],
        name2=FINGER_JOINTS[0],
        data=[0.0, 1.0] + [0.0] * 10,
        solref=list(cfg.coupling_solref),
    )
    tendon = spec.add_tendon(name=GRIPPER_TENDON)
    for joint_name in FINGER_JOINTS:
        tendon.wrap_joint(joint_name, 1.0)
    act = spec.add_actuator(name=GRIPPER_ACTUATOR, target=GRIPPER_TENDON)
    act.trntype = mujoco.mjtTrn.mjTRN_TENDON
    act.set_to_position(kp=cfg.actuator_kp, kv=cfg.actuator_kv)
    act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
    act.ctrlrange = [0.0, g.max_opening_m]
    act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
    act.forcerange = [-g.max_force_n, g.max_force_n]
    return palm

"""URDF export: one floating link with a textured visual, convex collision pieces, inertial and contact.

The link frame is the object frame O (metres). ``<inertial>`` sits at the centre of mass
with O's axes (the full tensor, so no principal-axes rotation is needed). Collision is
one ``<collision>`` per convex OBJ piece, or native box/cylinder/sphere shapes (a capsule
becomes a cylinder and two spheres: URDF has no capsule). PyBullet reads ``<contact>``
(friction, restitution); MuJoCo reads the ``<mujoco><compiler/>`` hint that keeps the
visual and the paths. Load it in PyBullet with ``URDF_USE_INERTIA_FROM_FILE``.
"""

from __future__ import annotations

from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from recon.export import ExportModel, fmt, rpy
from recon.primitives import Primitive


def _origin(X: np.ndarray) -> str:
    return f'<origin xyz="{fmt(X[:3, 3])}" rpy="{fmt(rpy(X[:3, :3]))}"/>'


def _primitive_shapes(p: Primitive) -> list[tuple[np.ndarray, str]]:
    """(X_OP, geometry element) pairs of a primitive in URDF terms."""
    if p.kind == "box":
        return [(p.X_OP, f'<box size="{fmt(p.size_m)}"/>')]
    if p.kind == "sphere":
        return [(p.X_OP, f'<sphere radius="{p.radius_m:.9g}"/>')]
    shapes = [(p.X_OP, f'<cylinder radius="{p.radius_m:.9g}" length="{p.length_m:.9g}"/>')]
    if p.kind == "capsule":
        for s in (-1.0, 1.0):
            X = p.X_OP.copy()
            X[:3, 3] = p.X_OP[:3, 3] + s * p.length_m / 2 * p.X_OP[:3, 2]
            shapes.append((X, f'<sphere radius="{p.radius_m:.9g}"/>'))
    return shapes


def urdf_text(model: ExportModel) -> str:
    """The URDF document of ``model``."""
    n, c, inr = model.name, model.contact, model.inertial
    I = np.asarray(inr.inertia_com_kgm2)
    lines = [
        '<?xml version="1.0"?>',
        f"<robot name={quoteattr(n)}>",
        "  <mujoco>",
        '    <compiler discardvisual="false" strippath="false" fusestatic="false" balanceinertia="false"/>',
        "  </mujoco>",
        f"  <link name={quoteattr(n)}>",
        "    <contact>",
        f'      <lateral_friction value="{c.friction:.9g}"/>',
        f'      <spinning_friction value="{c.spinning_friction_m:.9g}"/>',
        f'      <rolling_friction value="{c.rolling_friction_m:.9g}"/>',
        f'      <restitution value="{c.restitution:.9g}"/>',
        "    </contact>",
        "    <inertial>",
        f'      <origin xyz="{fmt(inr.com_O_m)}" rpy="0 0 0"/>',
        f'      <mass value="{inr.mass_kg:.9g}"/>',
        f'      <inertia ixx="{I[0, 0]:.9g}" ixy="{I[0, 1]:.9g}" ixz="{I[0, 2]:.9g}" '
        f'iyy="{I[1, 1]:.9g}" iyz="{I[1, 2]:.9g}" izz="{I[2, 2]:.9g}"/>',
        "    </inertial>",
        f"    <visual name={quoteattr(n + '_visual')}>",
        '      <origin xyz="0 0 0" rpy="0 0 0"/>',
        f"      <geometry><mesh filename={quoteattr(model.visual_obj)}/></geometry>",
        f"      <material name={quoteattr(n + '_mat')}>",
        '        <color rgba="1 1 1 1"/>',
    ]
    if model.texture_png:
        lines.append(f"        <texture filename={quoteattr(model.texture_png)}/>")
    lines += ["      </material>", "    </visual>"]
    shapes: list[tuple[np.ndarray, str]] = []
    if model.primitives:
        for p in model.primitives:
            shapes += _primitive_shapes(p)
    else:
        shapes = [(np.eye(4), f"<mesh filename={quoteattr(obj)}/>") for obj in model.collision_objs]
    for i, (X, geom) in enumerate(shapes):
        lines += [
            f"    <collision name={quoteattr(f'{n}_col_{i:03d}')}>",
            f"      {_origin(X)}",
            f"      <geometry>{geom}</geometry>",
            "    </collision>",
        ]
    lines += ["  </link>", "</robot>", ""]
    return "\n".join(lines)


def write_urdf(model: ExportModel, folder: Path) -> Path:
    """Write ``<folder>/<name>.urdf``; returns its path."""
    path = Path(folder) / f"{model.name}.urdf"
    path.write_text(urdf_text(model), encoding="utf-8")
    return path

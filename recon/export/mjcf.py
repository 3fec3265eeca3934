"""MJCF export for MuJoCo: textured visual mesh, convex collision meshes or primitives, free joint.

One body named after the object whose frame is the object frame O (metres), with an
explicit ``<inertial>`` (``fullinertia`` about the centre of mass, O's axes) and, by
default, a ``<freejoint/>``; drop the joint to attach the body to a gripper or a world
body. The visual geom (group 2) does not collide; collision geoms (group 3) use condim 6
(sliding, torsional and rolling friction) and the contact ``solref``.
"""

from __future__ import annotations

from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np
import trimesh

from recon.export import ExportModel, fmt
from recon.primitives import Primitive


def _quat(R: np.ndarray) -> str:
    M = np.eye(4)
    M[:3, :3] = R
    q = trimesh.transformations.quaternion_from_matrix(M)  # wxyz
    return fmt(q if q[0] >= 0 else -q)


def _primitive_geom(p: Primitive, name: str) -> str:
    pos, quat = fmt(p.X_OP[:3, 3]), _quat(p.X_OP[:3, :3])
    if p.kind == "box":
        size = fmt(np.asarray(p.size_m) / 2)
    elif p.kind == "sphere":
        size = f"{p.radius_m:.9g}"
    else:
        size = f"{p.radius_m:.9g} {p.length_m / 2:.9g}"
    return f'<geom name="{name}" class="collision" type="{p.kind}" pos="{pos}" quat="{quat}" size="{size}"/>'


def mjcf_text(model: ExportModel, free_joint: bool = True) -> str:
    """The MJCF document of ``model`` (paths relative to the asset folder)."""
    n, c, inr = model.name, model.contact, model.inertial
    I = np.asarray(inr.inertia_com_kgm2)
    full = fmt([I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]])
    lines = [
        f"<mujoco model={quoteattr(n)}>",
        '  <compiler angle="radian" meshdir="." texturedir="."/>',
        "  <default>",
        f'    <default class="collision"><geom group="3" condim="6" friction="{c.friction:.9g} '
        f'{c.spinning_friction_m:.9g} {c.rolling_friction_m:.9g}" solref="{fmt(c.mujoco_solref)}" mass="0"/></default>',
        "  </default>",
        "  <asset>",
    ]
    material = ""
    if model.texture_png:
        lines += [
            f'    <texture name="{n}_tex" type="2d" file={quoteattr(model.texture_png)}/>',
            f'    <material name="{n}_mat" texture="{n}_tex"/>',
        ]
        material = f' material="{n}_mat"'
    lines.append(f'    <mesh name="{n}_visual" file={quoteattr(model.visual_obj)}/>')
    if not model.primitives:
        lines += [
            f'    <mesh name="{n}_col_{i:03d}" file={quoteattr(o)}/>'
            for i, o in enumerate(model.collision_objs)
        ]
    lines += ["  </asset>", "  <worldbody>", f"    <body name={quoteattr(n)}>"]
    if free_joint:
        lines.append(f'      <freejoint name="{n}_free"/>')
    lines += [
        f'      <inertial pos="{fmt(inr.com_O_m)}" mass="{inr.mass_kg:.9g}" fullinertia="{full}"/>',
        f'      <geom name="{n}_visual" type="mesh" mesh="{n}_visual"{material} contype="0" conaffinity="0" '
        'group="2" mass="0"/>',
    ]
    if model.primitives:
        lines += [f"      {_primitive_geom(p, f'{n}_col_{i:03d}')}" for i, p in enumerate(model.primitives)]
    else:
        lines += [
            f'      <geom name="{n}_col_{i:03d}" class="collision" type="mesh" mesh="{n}_col_{i:03d}"/>'
            for i in range(len(model.collision_objs))
        ]
    lines += ["    </body>", "  </worldbody>", "</mujoco>", ""]
    return "\n".join(lines)


def write_mjcf(model: ExportModel, folder: Path, free_joint: bool = True) -> Path:
    """Write ``<folder>/<name>.xml``; returns its path."""
    path = Path(folder) / f"{model.name}.xml"
    path.write_text(mjcf_text(model, free_joint), encoding="utf-8")
    return path

"""Validation of an Asset folder in real simulators: drop tests in MuJoCo, PyBullet and (optionally) Drake.

Each test drops the object from ``drop_height_m`` (its lowest collision point that far
above a plane z = 0 of world W) in several orientations and lets it settle for
``settle_s``. It passes when nothing becomes NaN, no speed exceeds ``max_speed_m_s``
(no explosion), the object comes to rest (fastest point under ``rest_speed_m_s``), the
deepest penetration is under ``max_penetration_m`` and the lowest point of the visual
mesh rests within ``height_tolerance_m`` of the plane (collision consistent with the
visual). The URDF is also parsed with yourdfpy. Drake runs only when ``pydrake`` imports; it
loads the SDFormat file (hydroelastic contact, see :func:`validate_drake`) and parses the URDF.
"""

from __future__ import annotations

import importlib.util
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import trimesh
from numpy.typing import NDArray

F64 = NDArray[np.float64]


@dataclass
class ValidationConfig:
    """Drop-test settings (SI units, world W with the plane at z = 0)."""

    drop_height_m: float = 0.05
    """Gap between the lowest collision point and the plane at release."""
    settle_s: float = 10.0
    """Simulated time after release."""
    orientations_rpy: tuple[tuple[float, float, float], ...] = (
        (0.0, 0.0, 0.0),
        (np.pi / 2, 0.0, 0.0),
        (0.0, np.pi / 2, 0.0),
        (np.pi, 0.0, 0.0),
        (0.4, 0.3, 0.7),
    )
    """Initial orientations (roll, pitch, yaw in rad, R = Rz Ry Rx) of the object frame O in W."""
    max_speed_m_s: float = 3.0
    """Largest allowed point speed at any time (a 5 cm drop reaches about 1 m/s)."""
    rest_speed_m_s: float = 1e-3
    """The fastest point of the object must be slower than this at the end: in MuJoCo its mean
    speed over the last ``rest_window_s`` (how far it got, per second), since a body resting on
    several convex pieces chatters in place at ~1 mm/s of instantaneous speed while going nowhere
    (a reconstructed box: 1.5 mm/s instantaneous, 0.016 mm/s net, over 40 s)."""
    rest_window_s: float = 1.0
    """The window (s, at the end of ``settle_s``) over which MuJoCo's rest speed is measured."""
    max_penetration_m: float = 2e-3
    """Largest allowed penetration into the plane at the end."""
    height_tolerance_m: float = 3e-3
    """Largest allowed gap between the visual mesh's lowest point and the plane at rest."""
    mujoco_timestep_s: float = 0.002
    """MuJoCo time step."""
    pybullet_timestep_s: float = 1.0 / 240.0
    """PyBullet time step."""
    drake_timestep_s: float = 1e-3
    """Drake discrete plant time step."""
    drake_contact_approximation: str = "sap"
    """Drake discrete contact approximation (``sap``, ``similar``, ``lagged``, ``tamsi``; with
    ``lagged``, ``tamsi`` or ``similar`` a generated L-block standing on one end kept oscillating
    at 5-15 mm/s after 10 s; ``sap`` brings it to rest)."""
    drake_ground_slab_m: float = 0.05
    """Thickness of the compliant ground slab in Drake (under rigid-hydroelastic objects)."""
    drake_ground_modulus_pa: float = 5.0e6
    """Hydroelastic modulus of the compliant ground in Drake (Pa)."""
    drake_rest_hold_s: float | None = 1.0
    """A Drake run stops once the object has stayed still (under a tenth of ``rest_speed_m_s``)
    this long; None always simulates ``settle_s`` (Drake is about 10x slower than MuJoCo here)."""
    simulators: tuple[str, ...] = ("mujoco", "pybullet", "drake")
    """Simulators to run (Drake is skipped when not installed)."""
    check_every: int = 10
    """Steps between NaN/speed checks."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Free-form settings recorded in the report."""


def _R(rpy: tuple[float, float, float]) -> F64:
    return trimesh.transformations.euler_matrix(*rpy, "sxyz")[:3, :3]


def _verdict(cfg: ValidationConfig, runs: list[dict[str, Any]]) -> dict[str, Any]:
    for r in runs:
        r["ok"] = bool(
            r["finite"]
            and r["max_speed_m_s"] <= cfg.max_speed_m_s
            and r["final_speed_m_s"] < cfg.rest_speed_m_s
            and r["penetration_m"] < cfg.max_penetration_m
            and abs(r["visual_height_m"]) <= cfg.height_tolerance_m
        )
    return {"valid": all(r["ok"] for r in runs), "runs": runs}


def _asset_paths(asset_dir: Path) -> tuple[str, Path]:
    urdfs = sorted(Path(asset_dir).glob("*.urdf"))
    if not urdfs:
        raise FileNotFoundError(f"{asset_dir}: no .urdf file (not an asset folder?)")
    return urdfs[0].stem, urdfs[0]


def _visual_vertices(asset_dir: Path, name: str) -> F64:
    return _obj_vertices(Path(asset_dir) / "visual" / f"{name}.obj")


def _point_speed(v: F64, w: F64, r: float) -> float:
    return float(np.linalg.norm(v) + np.linalg.norm(w) * r)


# ---------------------------------------------------------------- MuJoCo


def mujoco_spec(asset_dir: Path, which: str = "urdf") -> tuple[mujoco.MjSpec, str]:
    """The asset (its URDF, or its MJCF) as a free body above a plane, in an ``MjSpec``."""
    name, urdf = _asset_paths(asset_dir)
    if which == "urdf":
        spec = mujoco.MjSpec.from_file(str(urdf))
        friction = urdf_friction(urdf)
        body = spec.body(name)
        body.add_freejoint(name=f"{name}_free")
        for g in spec.geoms:
            if g.meshname == name or g.name == f"{name}_visual":  # the visual mesh never collides
                g.contype, g.conaffinity, g.group = 0, 0, 2
            else:
                g.condim = 6
                g.friction = friction
                g.solref = [0.005, 1.0]
    else:
        spec = mujoco.MjSpec.from_file(str(Path(asset_dir) / f"{name}.xml"))
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.worldbody.add_geom(name="plane", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[2, 2, 0.1], condim=6)
    return spec, name


def urdf_friction(urdf: Path) -> list[float]:
    """[sliding, torsional (m), rolling (m)] friction from the URDF's PyBullet ``<contact>`` block."""
    import xml.etree.ElementTree as ET

    out = [0.8, 0.005, 0.001]
    contact = ET.parse(urdf).getroot().find("link/contact")
    if contact is not None:
        for i, tag in enumerate(("lateral_friction", "spinning_friction", "rolling_friction")):
            el = contact.find(tag)
            if el is not None:
                out[i] = float(el.get("value", out[i]))
    return out


def validate_mujoco(
    asset_dir: Path, cfg: ValidationConfig | None = None, which: str = "urdf"
) -> dict[str, Any]:
    """Drop tests of the asset's URDF (or MJCF, ``which="mjcf"``) in MuJoCo."""
    cfg = cfg or ValidationConfig()
    spec, name = mujoco_spec(Path(asset_dir), which)
    spec.option.timestep = cfg.mujoco_timestep_s
    model = spec.compile()
    data = mujoco.MjData(model)
    bid = model.body(name).id
    col = [g for g in range(model.ngeom) if model.geom_bodyid[g] == bid and model.geom_contype[g] != 0]
    vis = _visual_vertices(Path(asset_dir), name)
    r_max = float(np.linalg.norm(vis - vis.mean(axis=0), axis=1).max())
    qadr = model.jnt_qposadr[model.body_jntadr[bid]]
    runs = []
    for rpy in cfg.orientations_rpy:
        mujoco.mj_resetData(model, data)
        R = _R(rpy)
        mujoco.mju_mat2Quat(data.qpos[qadr + 3 : qadr + 7], R.ravel())
        mujoco.mj_kinematics(model, data)
        z_low = min(_geom_min_z(model, data, g) for g in col)
        data.qpos[qadr + 2] += cfg.drop_height_m - z_low
        n = round(cfg.settle_s / cfg.mujoco_timestep_s)
        n_window = max(1, min(n, round(cfg.rest_window_s / cfg.mujoco_timestep_s)))
        finite, vmax, X_start = True, 0.0, None
        for k in range(0, n, cfg.check_every):
            if X_start is None and k >= n - n_window:
                X_start = _pose(data, bid)
                t_start = k * cfg.mujoco_timestep_s
            mujoco.mj_step(model, data, nstep=min(cfg.check_every, n - k))
            qv = data.qvel[model.jnt_dofadr[model.body_jntadr[bid]] :][:6]
            if not (np.all(np.isfinite(data.qpos)) and np.all(np.isfinite(qv))):
                finite = False
                break
            vmax = max(vmax, _point_speed(qv[:3], qv[3:], r_max))
        mujoco.mj_forward(model, data)
        qv = data.qvel[model.jnt_dofadr[model.body_jntadr[bid]] :][:6]
        X = np.eye(4)
        X[:3, :3], X[:3, 3] = data.xmat[bid].reshape(3, 3), data.xpos[bid]
        dists = [c.dist for c in data.contact[: data.ncon]]
        low = min(_geom_min_z(model, data, g) for g in col) if finite else np.nan
        runs.append(
            {
                "rpy": list(rpy),
                "finite": finite,
                "max_speed_m_s": vmax,
                "final_speed_m_s": _window_speed(X_start, X, vis, cfg.settle_s - t_start)
                if finite and X_start is not None
                else np.inf,
                "final_instant_speed_m_s": _point_speed(qv[:3], qv[3:], r_max) if finite else np.inf,
                "penetration_m": max(0.0, -min(dists, default=0.0), -low) if finite else np.inf,
                "visual_height_m": float(trimesh.transform_points(vis, X)[:, 2].min()) if finite else np.inf,
                "contacts": int(data.ncon),
            }
        )
    return _verdict(cfg, runs)


def _pose(data: mujoco.MjData, bid: int) -> F64:
    X = np.eye(4)
    X[:3, :3], X[:3, 3] = data.xmat[bid].reshape(3, 3), data.xpos[bid]
    return X


def _window_speed(X_a: F64, X_b: F64, points_O: F64, dt: float) -> float:
    """Largest displacement of the object's points between poses ``X_a`` and ``X_b``, per second."""
    d = trimesh.transform_points(points_O, X_b) - trimesh.transform_points(points_O, X_a)
    return float(np.linalg.norm(d, axis=1).max() / max(dt, 1e-9))


def _geom_min_z(model: mujoco.MjModel, data: mujoco.MjData, g: int) -> float:
    """Lowest world z (m) of a geom's (mesh or primitive) surface."""
    pos, R = data.geom_xpos[g], data.geom_xmat[g].reshape(3, 3)
    if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
        m = model.geom_dataid[g]
        v = model.mesh_vert[model.mesh_vertadr[m] : model.mesh_vertadr[m] + model.mesh_vertnum[m]]
        return float((v @ R.T + pos)[:, 2].min())
    s, t = model.geom_size[g], model.geom_type[g]
    if t == mujoco.mjtGeom.mjGEOM_SPHERE:
        return float(pos[2] - s[0])
    if t == mujoco.mjtGeom.mjGEOM_BOX:
        return float(pos[2] - np.abs(R[2]) @ s)
    if t == mujoco.mjtGeom.mjGEOM_CAPSULE:
        return float(pos[2] - abs(R[2, 2]) * s[1] - s[0])
    return float(pos[2] - abs(R[2, 2]) * s[1] - s[0] * np.sqrt(max(0.0, 1 - R[2, 2] ** 2)))  # cylinder


# ---------------------------------------------------------------- PyBullet


def validate_pybullet(asset_dir: Path, cfg: ValidationConfig | None = None) -> dict[str, Any]:
    """Drop tests of the asset's URDF in PyBullet (``URDF_USE_INERTIA_FROM_FILE``, DIRECT mode)."""
    import pybullet as pb

    cfg = cfg or ValidationConfig()
    name, urdf = _asset_paths(Path(asset_dir))
    vis = _visual_vertices(Path(asset_dir), name)
    r_max = float(np.linalg.norm(vis - vis.mean(axis=0), axis=1).max())
    runs = []
    for rpy in cfg.orientations_rpy:
        cid = pb.connect(pb.DIRECT)
        try:
            pb.setGravity(0, 0, -9.81, physicsClientId=cid)
            pb.setTimeStep(cfg.pybullet_timestep_s, physicsClientId=cid)
            plane = pb.createMultiBody(
                0, pb.createCollisionShape(pb.GEOM_PLANE, physicsClientId=cid), physicsClientId=cid
            )
            q_xyzw = pb.getQuaternionFromEuler(rpy)
            body = pb.loadURDF(
                str(urdf), [0, 0, 1.0], q_xyzw, flags=pb.URDF_USE_INERTIA_FROM_FILE, physicsClientId=cid
            )
            lo, _ = pb.getAABB(body, -1, physicsClientId=cid)
            pb.resetBasePositionAndOrientation(
                body, [0, 0, 1.0 + cfg.drop_height_m - lo[2]], q_xyzw, physicsClientId=cid
            )
            n = round(cfg.settle_s / cfg.pybullet_timestep_s)
            finite, vmax = True, 0.0
            for k in range(n):
                pb.stepSimulation(physicsClientId=cid)
                if k % cfg.check_every == 0:
                    v, w = pb.getBaseVelocity(body, physicsClientId=cid)
                    if not np.all(np.isfinite([*v, *w])):
                        finite = False
                        break
                    vmax = max(vmax, _point_speed(np.asarray(v), np.asarray(w), r_max))
            v, w = pb.getBaseVelocity(body, physicsClientId=cid)
            pos, quat = pb.getBasePositionAndOrientation(body, physicsClientId=cid)  # the inertial frame
            dyn = pb.getDynamicsInfo(body, -1, physicsClientId=cid)
            R = np.asarray(pb.getMatrixFromQuaternion(quat)).reshape(3, 3)
            R_li = np.asarray(pb.getMatrixFromQuaternion(dyn[4])).reshape(3, 3)
            R_WO = R @ R_li.T
            p_WO = np.asarray(pos) - R_WO @ np.asarray(dyn[3])
            contacts = pb.getContactPoints(body, plane, physicsClientId=cid)
            pen = max([0.0] + [-c[8] for c in contacts])
            X = np.eye(4)
            X[:3, :3], X[:3, 3] = R_WO, p_WO
            runs.append(
                {
                    "rpy": list(rpy),
                    "finite": finite and bool(np.all(np.isfinite(pos))),
                    "max_speed_m_s": vmax,
                    "final_speed_m_s": _point_speed(np.asarray(v), np.asarray(w), r_max),
                    "penetration_m": float(pen),
                    "visual_height_m": float(trimesh.transform_points(vis, X)[:, 2].min()),
                    "contacts": len(contacts),
                }
            )
        finally:
            pb.disconnect(physicsClientId=cid)
    return _verdict(cfg, runs)


# ---------------------------------------------------------------- Drake


def drake_available() -> bool:
    """Whether ``pydrake`` can be imported (the ``drake`` extra)."""
    return importlib.util.find_spec("pydrake") is not None


def _sdf_contact(sdf: Path) -> tuple[float, str]:
    """(friction, ``compliant``, ``rigid`` or ``point``) of the collisions of an SDFormat file."""
    text = sdf.read_text()
    mu = 0.8
    if "<drake:mu_dynamic>" in text:
        mu = float(text.split("<drake:mu_dynamic>", 1)[1].split("<", 1)[0])
    if "<drake:compliant_hydroelastic/>" in text:
        return mu, "compliant"
    return mu, "rigid" if "<drake:rigid_hydroelastic/>" in text else "point"


def _drake_plant(sdf: Path, cfg: ValidationConfig) -> tuple[Any, Any, Any]:
    """(diagram, plant, simulator) of the SDFormat model above a ground half space z <= 0.

    The ground is rigid-hydroelastic under a compliant object, else compliant (a slab of
    ``drake_ground_slab_m`` with modulus ``drake_ground_modulus_pa``): Drake needs one
    compliant side of a pair for hydroelastic contact.
    """
    from pydrake.geometry import (
        AddCompliantHydroelasticPropertiesForHalfSpace,
        AddContactMaterial,
        AddRigidHydroelasticProperties,
        HalfSpace,
        ProximityProperties,
    )
    from pydrake.math import RigidTransform
    from pydrake.multibody.parsing import Parser
    from pydrake.multibody.plant import AddMultibodyPlant, CoulombFriction, MultibodyPlantConfig
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder

    mu, kind = _sdf_contact(sdf)
    builder = DiagramBuilder()
    plant_cfg = MultibodyPlantConfig(
        time_step=cfg.drake_timestep_s,
        contact_model="hydroelastic_with_fallback",
        discrete_contact_approximation=cfg.drake_contact_approximation,
    )
    plant, _scene = AddMultibodyPlant(plant_cfg, builder)
    Parser(plant).AddModels(Path(sdf))
    ground = ProximityProperties()
    # The plane's friction equals the object's: Drake combines them as 2 mu1 mu2 / (mu1 + mu2).
    AddContactMaterial(dissipation=1.25, friction=CoulombFriction(mu, mu), properties=ground)
    if kind == "compliant":
        AddRigidHydroelasticProperties(ground)
    else:
        AddCompliantHydroelasticPropertiesForHalfSpace(
            cfg.drake_ground_slab_m, cfg.drake_ground_modulus_pa, ground
        )
    plant.RegisterCollisionGeometry(plant.world_body(), RigidTransform(), HalfSpace(), "ground", ground)
    plant.Finalize()
    diagram = builder.Build()
    return diagram, plant, Simulator(diagram)


def _sdf_collision_points(sdf: Path) -> F64:
    """Points (N, 3) in O on the collision geometry of an SDFormat file as Drake loads it: mesh
    vertices, box corners, and vertices of fine sphere, cylinder and capsule meshes."""
    import xml.etree.ElementTree as ET

    pts = []
    for col in ET.parse(sdf).getroot().iter("collision"):
        X = np.eye(4)
        pose = col.findtext("pose")
        if pose:
            v = [float(x) for x in pose.split()]
            X = trimesh.transformations.euler_matrix(v[3], v[4], v[5], "sxyz")
            X[:3, 3] = v[:3]
        g = col.find("geometry")
        if g is None:
            continue
        if (m := g.find("mesh")) is not None:
            local = _obj_vertices(sdf.parent / str(m.findtext("uri")))
        elif (b := g.find("box")) is not None:
            local = trimesh.creation.box([float(x) for x in str(b.findtext("size")).split()]).vertices
        elif (sp := g.find("sphere")) is not None:
            local = trimesh.creation.icosphere(3, float(str(sp.findtext("radius")))).vertices
        elif (c := g.find("cylinder")) is not None or (c := g.find("capsule")) is not None:
            r, h = float(str(c.findtext("radius"))), float(str(c.findtext("length")))
            if c.tag == "cylinder":
                local = trimesh.creation.cylinder(radius=r, height=h, sections=64).vertices
            else:
                local = trimesh.creation.capsule(height=h, radius=r, count=[32, 32]).vertices
        else:
            continue
        pts.append(trimesh.transform_points(np.asarray(local, dtype=np.float64), X))
    if not pts:
        raise ValueError(f"{sdf}: no collision geometry")
    return np.vstack(pts)


def _drake_parse_urdf(urdf: Path) -> dict[str, Any]:
    """Whether Drake's URDF parser loads the URDF as one floating body."""
    from pydrake.multibody.parsing import Parser
    from pydrake.multibody.plant import MultibodyPlant

    plant = MultibodyPlant(time_step=0.0)
    Parser(plant).AddModels(Path(urdf))
    plant.Finalize()
    return {"valid": plant.num_positions() == 7, "bodies": plant.num_bodies() - 1}


def validate_drake(asset_dir: Path, cfg: ValidationConfig | None = None) -> dict[str, Any]:
    """Drop tests of the asset's SDFormat file in Drake (discrete plant, hydroelastic with fallback).

    Hydroelastic contact between the object and a ground half space (see :func:`_drake_plant`);
    an SDFormat file without hydroelastic properties gets point contact (``contact_model`` in the
    result says which). A run stops early once every point of the object has stayed under a
    tenth of ``rest_speed_m_s`` for ``drake_rest_hold_s`` (``settled_s`` records when). The URDF is also loaded by Drake's parser
    (``urdf_parse``). Penetration is the depth of the lowest collision vertex under the plane.
    """
    import logging

    cfg = cfg or ValidationConfig()
    name, urdf = _asset_paths(Path(asset_dir))
    sdf = Path(asset_dir) / f"{name}.sdf"
    vis = _visual_vertices(Path(asset_dir), name)
    col = _sdf_collision_points(sdf)
    r_max = float(np.linalg.norm(vis - vis.mean(axis=0), axis=1).max())
    drake_log = logging.getLogger("drake")
    level = drake_log.level
    drake_log.setLevel(logging.ERROR)  # "half spaces are not supported for deformable contact": none here
    try:
        runs = [_drake_drop(sdf, name, cfg, rpy, vis, col, r_max) for rpy in cfg.orientations_rpy]
        urdf_parse = _drake_parse_urdf(urdf)
    finally:
        drake_log.setLevel(level)
    out = _verdict(cfg, runs)
    out["contact_model"] = {
        "compliant": "hydroelastic (compliant object, rigid ground)",
        "rigid": "hydroelastic (rigid object, compliant ground)",
        "point": "point",
    }[_sdf_contact(sdf)[1]]
    out["urdf_parse"] = urdf_parse
    out["valid"] = bool(out["valid"] and urdf_parse["valid"])
    return out


def _drake_drop(
    sdf: Path,
    name: str,
    cfg: ValidationConfig,
    rpy: tuple[float, float, float],
    vis: F64,
    col: F64,
    r_max: float,
) -> dict[str, Any]:
    from pydrake.math import RigidTransform, RotationMatrix

    _diagram, plant, sim = _drake_plant(sdf, cfg)
    ctx = plant.GetMyMutableContextFromRoot(sim.get_mutable_context())
    R = _R(rpy)
    z0 = cfg.drop_height_m - float((col @ R.T)[:, 2].min())
    body = plant.GetBodyByName(name)
    plant.SetFreeBodyPose(ctx, body, RigidTransform(RotationMatrix(R), np.array([0.0, 0.0, z0])))  # type: ignore[arg-type]  # pydrake stubs
    sim.Initialize()
    dt = cfg.drake_timestep_s * cfg.check_every
    finite, vmax, still_since, t = True, 0.0, None, 0.0
    for k in range(1, round(cfg.settle_s / dt) + 1):
        t = k * dt
        sim.AdvanceTo(t)
        V = plant.EvalBodySpatialVelocityInWorld(ctx, body)
        w, v = V.rotational(), V.translational()
        if not (np.all(np.isfinite(w)) and np.all(np.isfinite(v))):
            finite = False
            break
        speed = _point_speed(v, w, r_max)
        vmax = max(vmax, speed)
        still_since = (
            (still_since if still_since is not None else t) if speed < cfg.rest_speed_m_s / 10 else None
        )
        if (
            cfg.drake_rest_hold_s is not None
            and still_since is not None
            and t - still_since >= cfg.drake_rest_hold_s
        ):
            break
    if not finite:
        return {
            "rpy": list(rpy),
            "finite": False,
            "max_speed_m_s": vmax,
            "final_speed_m_s": np.inf,
            "penetration_m": np.inf,
            "visual_height_m": np.inf,
        }
    X = plant.EvalBodyPoseInWorld(ctx, body).GetAsMatrix4()
    V = plant.EvalBodySpatialVelocityInWorld(ctx, body)
    low = float(trimesh.transform_points(col, X)[:, 2].min())
    return {
        "rpy": list(rpy),
        "finite": bool(np.all(np.isfinite(X))),
        "max_speed_m_s": vmax,
        "final_speed_m_s": _point_speed(V.translational(), V.rotational(), r_max),
        "penetration_m": max(0.0, -low),
        "visual_height_m": float(trimesh.transform_points(vis, X)[:, 2].min()),
        "settled_s": round(t, 3),
    }


def _obj_vertices(path: Path) -> F64:
    rows = [ln.split()[1:4] for ln in Path(path).read_text().splitlines() if ln.startswith("v ")]
    return np.asarray(rows, dtype=np.float64)


# ---------------------------------------------------------------- all


def parse_urdf(asset_dir: Path) -> dict[str, Any]:
    """Parse the URDF with yourdfpy: link, mass and collision count, and whether every file exists."""
    import yourdfpy

    name, urdf = _asset_paths(Path(asset_dir))
    robot = yourdfpy.URDF.load(str(urdf), build_scene_graph=False, load_meshes=False)
    link = robot.link_map[name]
    return {
        "valid": bool(robot.validate()) and link.inertial is not None,
        "links": len(robot.link_map),
        "mass_kg": float(link.inertial.mass) if link.inertial is not None else None,
        "collisions": len(link.collisions),
        "files_exist": bool(robot.validate_filenames()),
    }


def validate_asset(asset_dir: Path, cfg: ValidationConfig | None = None) -> dict[str, Any]:
    """Every check on an asset folder; returns ``{"valid_mujoco": ..., "valid_pybullet": ..., ...}``.

    ``valid_drake`` is None when Drake is not installed (``pip install scancell[drake]``).
    """
    cfg = cfg or ValidationConfig()
    out: dict[str, Any] = {"config": {k: v for k, v in cfg.__dict__.items()}}
    t0 = time.perf_counter()
    checks: dict[str, Any] = {"urdf_parse": lambda: parse_urdf(asset_dir)}
    if "mujoco" in cfg.simulators:
        checks["mujoco"] = lambda: validate_mujoco(asset_dir, cfg, "urdf")
        checks["mujoco_mjcf"] = lambda: validate_mujoco(asset_dir, cfg, "mjcf")
    if "pybullet" in cfg.simulators:
        checks["pybullet"] = lambda: validate_pybullet(asset_dir, cfg)
    if "drake" in cfg.simulators and drake_available():
        checks["drake"] = lambda: validate_drake(asset_dir, cfg)
    for key, fn in checks.items():
        t = time.perf_counter()
        try:
            out[key] = fn()
        except Exception as exc:  # a loader rejecting the file is a validation result, not a crash
            out[key] = {"valid": False, "error": f"{type(exc).__name__}: {exc}"}
        out[key]["time_s"] = round(time.perf_counter() - t, 3)
    if "drake" not in out:
        out["drake"] = {"valid": None, "skipped": "pydrake not installed (pip install 'scancell[drake]')"}
    out["valid_mujoco"] = bool(out.get("mujoco", {}).get("valid")) and bool(
        out.get("mujoco_mjcf", {}).get("valid")
    )
    out["valid_pybullet"] = bool(out.get("pybullet", {}).get("valid"))
    out["valid_drake"] = out["drake"]["valid"]
    out["valid_urdf_parse"] = bool(out["urdf_parse"].get("valid"))
    out["time_s"] = round(time.perf_counter() - t0, 3)
    return out

"""The simulatable asset: mesh -> solid -> collision -> inertia -> export -> validation -> report.json.

:func:`build_asset` turns a textured mesh (metres, object frame O) into an Asset folder
(layout in :mod:`recon.export`): visual OBJ/PNG/GLB, convex collision pieces (or
primitives), URDF, SDFormat (Drake), MJCF, ``report.json`` and a zip bundle. Inertia is
computed from the watertight mesh and a mass (a), and, when asked, identified from the
robot in the simulator (b, :mod:`recon.identification`); ``AssetConfig.inertia_source``
chooses which one the exports use, and both go into the report.
"""

from __future__ import annotations

import os
import platform
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from PIL import Image

from recon.collision import CollisionConfig, build_collision, default_cache_dir
from recon.export import ContactConfig, ExportModel, write_collision, write_visual
from recon.export.bundle import write_bundle, write_glb, write_report
from recon.export.mjcf import write_mjcf
from recon.export.sdformat import write_sdformat
from recon.export.urdf import write_urdf
from recon.inertia import InertialProperties, check_mass, kept_faces, mesh_inertia, watertight_solid
from recon.validate import ValidationConfig, validate_asset
from robot.errors import InvalidInputError
from robot.sim.objects import load_mesh, merge_positions, prepare_visual

Progress = Callable[[float, str], None]
INERTIA_SOURCES = ("mesh", "identified")


@dataclass
class AssetConfig:
    """Settings of :func:`build_asset`."""

    name: str | None = None
    """Asset name (letters, digits, '_' and '-'); default: the mesh file's stem."""
    mass_kg: float | None = None
    """Object mass, measured by the robot or given by the user (kg)."""
    mass_source: str = "given"
    """Label of ``mass_kg`` in the report: ``measured`` or ``given``."""
    density_kg_m3: float | None = None
    """Density used when no mass is known (kg/m^3)."""
    inertia_source: str = "mesh"
    """Inertia the exports use: ``mesh`` (a) or ``identified`` (b, needs ``identified``)."""
    identified: InertialProperties | None = None
    """Inertia identified from the robot (b), in O; reported beside the mesh one."""
    identified_rotational_inertia: bool = False
    """With ``inertia_source="identified"``, also take the identified 3x3 tensor; by default the
    identified mass and centre of mass are used with the mesh's tensor scaled to that mass (the
    slow excitation that keeps the grasp from slipping barely excites the rotational inertia)."""
    collision: CollisionConfig = field(default_factory=CollisionConfig)
    """Collision geometry settings."""
    contact: ContactConfig = field(default_factory=ContactConfig)
    """Friction and contact parameters of the exports."""
    validate: bool = True
    """Run the drop tests (MuJoCo, PyBullet, Drake when installed) and record them."""
    validation: ValidationConfig = field(default_factory=ValidationConfig)
    """Drop-test settings."""
    check_self_intersection: bool = True
    """Refuse (or repair by a union of components) a self-intersecting mesh (about 2 s per 16k faces)."""
    allow_convex_hull: bool = False
    """Accept a mesh that cannot be made watertight by using its convex hull as the solid."""
    bundle: bool = True
    """Write ``<out>/<name>.zip`` with the whole folder."""
    cache_dir: Path | None = None
    """Decomposition and visual cache (default $SCANCELL_CACHE_DIR or ~/.cache/scancell)."""
    provenance: dict[str, Any] = field(default_factory=dict)
    """Free-form provenance (scan id, pipeline config) copied into the report."""


@dataclass
class AssetResult:
    """An Asset folder and its report."""

    folder: Path
    urdf: Path
    sdf: Path
    mjcf: Path
    report: dict[str, Any]
    bundle: Path | None


def _versions() -> dict[str, str]:
    import importlib.metadata as md

    out = {"python": platform.python_version()}
    for pkg in ("scancell", "mujoco", "pybullet", "coacd", "vhacdx", "trimesh", "drake"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            continue
    return out


def _name(config: AssetConfig, source: str | os.PathLike[str] | trimesh.Trimesh) -> str:
    if config.name is not None:
        name = config.name
    elif isinstance(source, trimesh.Trimesh):
        name = "object"
    else:
        p = Path(source)
        name = (
            p.stem
            if p.stem.lower() not in {"mesh", "model", "textured", "scene"}
            else p.resolve().parent.name
        )
        name = "".join(c if c.isascii() and (c.isalnum() or c in "_-") else "_" for c in name).strip("_")
    if not name or not all(c.isascii() and (c.isalnum() or c in "_-") for c in name):
        raise InvalidInputError(f"asset name {name!r} may hold only letters, digits, '_' and '-'")
    return name


def _textured_parts(
    mesh: trimesh.Trimesh, cache: Path
) -> tuple[
    np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None, Image.Image | None, dict[str, object]
]:
    """(positions, faces, uvs, uv faces, texture, info) of the mesh's MuJoCo-ready visual."""
    obj, png, info = prepare_visual(mesh, cache / "visual")
    textured = load_mesh(obj)
    pos, pos_faces, _ = merge_positions(textured.vertices, textured.faces)
    uv = getattr(textured.visual, "uv", None)
    image = Image.open(png).convert("RGB") if png is not None else None
    uv_faces = np.asarray(textured.faces, dtype=np.int64) if uv is not None and image is not None else None
    return pos, pos_faces, (np.asarray(uv) if uv_faces is not None else None), uv_faces, image, info


def build_asset(
    source: str | os.PathLike[str] | trimesh.Trimesh,
    out_dir: str | os.PathLike[str],
    config: AssetConfig | None = None,
    progress: Progress | None = None,
) -> AssetResult:
    """Build the Asset folder ``out_dir`` from a textured mesh file (or Trimesh) in metres.

    Raises InvalidInputError (MeshError) for a bad mesh (not watertight after repair,
    self-intersecting, not in metres), a mass <= 0, or no mass and no density. A
    decomposition that times out falls back to the convex hull (``collision.timed_out``).
    """
    cfg = config or AssetConfig()
    report_progress = progress or (lambda f, s: None)
    if cfg.inertia_source not in INERTIA_SOURCES:
        raise InvalidInputError(
            f"inertia_source must be one of {INERTIA_SOURCES}, got {cfg.inertia_source!r}"
        )
    if cfg.inertia_source == "identified" and cfg.identified is None:
        raise InvalidInputError("inertia_source 'identified' needs identified inertial properties")
    check_mass(cfg.mass_kg, cfg.density_kg_m3)
    name = _name(cfg, source)
    folder = Path(out_dir)
    folder.mkdir(parents=True, exist_ok=True)
    cache = Path(cfg.cache_dir) if cfg.cache_dir is not None else default_cache_dir()
    timings: dict[str, float] = {}
    t = time.perf_counter()
    report_progress(0.02, "loading the mesh")
    mesh = source if isinstance(source, trimesh.Trimesh) else load_mesh(source)
    pos, pos_faces, uvs, uv_faces, image, visual_info = _textured_parts(mesh, cache)
    keep = kept_faces(pos_faces)
    solid, repair = watertight_solid(
        trimesh.Trimesh(pos, pos_faces[keep], process=False),
        cfg.check_self_intersection,
        cfg.allow_convex_hull,
    )
    timings["load_repair_s"] = time.perf_counter() - t

    t = time.perf_counter()
    report_progress(0.15, f"collision ({cfg.collision.method})")
    collision = build_collision(solid, cfg.collision, cache)
    timings["collision_s"] = time.perf_counter() - t

    report_progress(0.45, "inertia")
    from_mesh = mesh_inertia(solid, cfg.mass_kg, cfg.density_kg_m3, cfg.mass_source)
    inertial = from_mesh
    if cfg.inertia_source == "identified" and cfg.identified is not None:
        ident = cfg.identified
        tensor = ident.inertia_com_kgm2
        if not cfg.identified_rotational_inertia:
            tensor = from_mesh.inertia_com_kgm2 * (ident.mass_kg / from_mesh.mass_kg)
        inertial = InertialProperties(
            ident.mass_kg, ident.com_O_m, tensor, "identified", "identified", from_mesh.volume_m3
        )

    t = time.perf_counter()
    report_progress(0.5, "export")
    visual_obj, texture_png = write_visual(
        folder, name, pos, pos_faces[keep], uvs, uv_faces[keep] if uv_faces is not None else None, image
    )
    glb = folder / "visual" / f"{name}.glb"
    if uvs is not None and uv_faces is not None:
        write_glb(glb, *_split(pos, pos_faces[keep], uvs, uv_faces[keep]), texture=image)
    else:
        write_glb(glb, pos, pos_faces[keep])
    objs = [] if collision.primitives else write_collision(folder, name, collision.pieces)
    model = ExportModel(name, visual_obj, texture_png, objs, collision.primitives, inertial, cfg.contact)
    urdf, sdf, mjcf = write_urdf(model, folder), write_sdformat(model, folder), write_mjcf(model, folder)
    timings["export_s"] = time.perf_counter() - t

    report: dict[str, Any] = {
        "name": name,
        "source": "in-memory mesh" if isinstance(source, trimesh.Trimesh) else str(Path(source).resolve()),
        "provenance": cfg.provenance,
        "versions": _versions(),
        "config": {k: v for k, v in asdict(cfg).items() if k not in ("identified", "provenance")},
        "repair": repair,
        "visual": {**visual_info, "faces": int(keep.sum()), "textured": texture_png is not None},
        "collision": {
            **collision.info,
            **collision.metrics,
            "primitives": [p.to_json() for p in collision.primitives],
        },
        "inertia": {
            "used": cfg.inertia_source,
            "mesh": from_mesh.to_json(),
            "identified": cfg.identified.to_json() if cfg.identified is not None else None,
        },
        "files": {
            "urdf": urdf.name,
            "sdf": sdf.name,
            "mjcf": mjcf.name,
            "visual": visual_obj,
            "collision": objs,
        },
    }
    if cfg.validate:
        t = time.perf_counter()
        report_progress(0.6, "validation (drop tests)")
        report["validation"] = validate_asset(folder, cfg.validation)
        timings["validate_s"] = time.perf_counter() - t
    report["timings_s"] = {k: round(v, 3) for k, v in timings.items()}
    write_report(folder, report)
    bundle = write_bundle(folder, folder / f"{name}.zip") if cfg.bundle else None
    report_progress(1.0, "done")
    return AssetResult(folder=folder, urdf=urdf, sdf=sdf, mjcf=mjcf, report=report, bundle=bundle)


def _split(
    pos: np.ndarray, pos_faces: np.ndarray, uvs: np.ndarray, uv_faces: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices split at UV seams (one per UV), faces into them, and the UVs (for glTF)."""
    vertices = np.zeros((len(uvs), 3))
    vertices[uv_faces.ravel()] = pos[pos_faces.ravel()]
    return vertices, uv_faces, uvs


def revalidate(folder: str | os.PathLike[str], config: ValidationConfig | None = None) -> dict[str, Any]:
    """Run the validation of an existing Asset folder again and store it in its report.json."""
    from recon.export.bundle import read_report

    folder = Path(folder)
    report = read_report(folder)
    report["validation"] = validate_asset(folder, config)
    write_report(folder, report)
    name = next(iter(sorted(folder.glob("*.urdf")))).stem
    if (folder / f"{name}.zip").is_file():
        write_bundle(folder, folder / f"{name}.zip")
    return report["validation"]

"""Load any textured mesh and prepare it for the simulator (:class:`ObjectAsset`).

All geometry stays in the mesh's own frame O, in metres: the ground truth compares
against the mesh as given. :func:`prepare_object` writes a MuJoCo-ready visual (one
OBJ with ``vt`` + one PNG), computes the mass and a convex decomposition, and caches
both by content hash under a cache folder, written atomically. The decomposition is
:mod:`recon.collision` (the single implementation; :func:`decompose` here applies the
simulator's settings) and the texture helpers (UV unwrap, texel rasterisation, OBJ
writer) are :mod:`recon.uv_bake`; both stay importable from here.
"""

from __future__ import annotations

import hashlib
import os
import time
from pathlib import Path

import numpy as np
import trimesh
from numpy.typing import NDArray
from PIL import Image

from recon import collision as _collision
from recon.collision import (
    SIM_COLLISION,
    CollisionConfig,
    Piece,
    content_hash,
    convex_piece,
    decomposition_params,
    default_cache_dir,
    is_closed_oriented,
)
from recon.collision import run_coacd as _run_coacd
from recon.uv_bake import (
    BAKE_TEXTURE_PX,
    bake_texture,
    rasterize_uv,
    unwrap_uv,
    write_textured_obj,
)
from recon.uv_bake import atomic_dir as _atomic_dir
from robot.errors import InvalidInputError, MeshError, UnknownNameError
from robot.sim.object_asset import ObjectAsset

__all__ = [
    "BAKE_TEXTURE_PX",
    "CollisionConfig",
    "Piece",
    "bake_texture",
    "check_mesh",
    "closed_colour_mesh",
    "content_hash",
    "convex_piece",
    "decompose",
    "decomposition_params",
    "default_cache_dir",
    "is_closed_oriented",
    "load_mesh",
    "merge_positions",
    "merged_geometry",
    "prepare_object",
    "prepare_visual",
    "rasterize_uv",
    "unwrap_uv",
    "write_textured_obj",
]

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

SUPPORTED_SUFFIXES = (".obj", ".glb", ".gltf", ".ply", ".stl", ".off")
MAX_SIDE_M = 2.0
MIN_SIDE_M = 0.005
MAX_TEXTURE_PX = 2048
DECIMATE_FACES = SIM_COLLISION.decimate_faces
MAX_PIECE_VERTICES = SIM_COLLISION.max_hull_vertices
MIN_DECOMPOSE_SIDE_M = SIM_COLLISION.min_decompose_side_m
CONVEX_VOLUME_RATIO = SIM_COLLISION.convex_volume_ratio
COACD_TIMEOUT_S = SIM_COLLISION.timeout_s
_CACHE_VERSION = "scancell-objects-v1"
_GENERIC_STEMS = {"mesh", "model", "textured", "scene", "untitled", "object"}


def load_mesh(path: str | os.PathLike[str]) -> trimesh.Trimesh:
    """Load OBJ (+MTL/texture), GLB/GLTF, PLY, STL or OFF as one Trimesh in metres.

    Scene geometry is concatenated with its node transforms applied; texture or colour
    visuals are kept where trimesh can keep them. Raises MeshError naming the file
    when it is missing, unreadable, has no faces, or is clearly not in metres
    (longest side over 2 m or under 5 mm).
    """
    p = Path(path)
    if not p.is_file():
        raise MeshError(f"{p}: mesh file not found")
    if p.suffix.lower() not in SUPPORTED_SUFFIXES:
        raise MeshError(f"{p}: unsupported mesh format {p.suffix!r} (supported: {SUPPORTED_SUFFIXES})")
    try:
        mesh = trimesh.load_scene(p).to_mesh()
    except Exception as exc:  # trimesh raises many types for bad files
        raise MeshError(f"{p}: could not be read as a mesh ({type(exc).__name__}: {exc})") from exc
    check_mesh(mesh, str(p))
    return mesh


def check_mesh(mesh: trimesh.Trimesh, label: str) -> None:
    """Raise MeshError (prefixed by ``label``) unless the mesh has faces and a size in metres."""
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise MeshError(f"{label}: mesh has no faces (a point cloud or an empty file?)")
    if not np.all(np.isfinite(mesh.vertices)):
        raise MeshError(f"{label}: mesh has non-finite vertex coordinates")
    longest = float(np.max(mesh.extents))
    if longest > MAX_SIDE_M:
        raise MeshError(
            f"{label}: longest side is {longest:g} m, over {MAX_SIDE_M:g} m: looks like millimetres? "
            "(scale it to metres, e.g. by 0.001)"
        )
    if longest < MIN_SIDE_M:
        raise MeshError(
            f"{label}: longest side is {longest:g} m, under {MIN_SIDE_M * 1000:g} mm: not in metres?"
        )


def merge_positions(vertices: NDArray[np.float64], faces: NDArray[np.int64]) -> tuple[F64, I64, I64]:
    """Merge vertices that share a position (UV seams): (positions, faces into them, first index)."""
    v = np.asarray(vertices, dtype=np.float64)
    first, inverse = trimesh.grouping.unique_rows(v, digits=9, keep_order=True)
    first = np.asarray(first, dtype=np.int64)
    return v[first], np.asarray(inverse, dtype=np.int64)[np.asarray(faces, dtype=np.int64)], first


def merged_geometry(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Geometry-only copy with seam vertices merged by position (watertight if the surface is closed)."""
    v, f, _ = merge_positions(mesh.vertices, mesh.faces)
    return trimesh.Trimesh(v, f, process=False)


def closed_colour_mesh(textured: trimesh.Trimesh) -> trimesh.Trimesh:
    """The mesh with seam vertices merged (closed if the surface is) and vertex colours
    sampled from its texture: same positions and faces as the OBJ that :func:`write_textured_obj` writes."""
    pos, faces, first = merge_positions(textured.vertices, textured.faces)
    vis, colours = textured.visual, None
    if isinstance(vis, trimesh.visual.TextureVisuals) and vis.uv is not None:
        image = getattr(vis.material, "image", None) or getattr(vis.material, "baseColorTexture", None)
        if image is not None:
            colours = trimesh.visual.uv_to_color(np.asarray(vis.uv)[first], image)
    elif isinstance(vis, trimesh.visual.ColorVisuals) and vis.kind == "vertex":
        colours = np.asarray(vis.vertex_colors)[first]
    return trimesh.Trimesh(pos, faces, vertex_colors=colours, process=False)


# ---------------------------------------------------------------- collision (recon.collision)


def decompose(
    geometry: trimesh.Trimesh,
    *,
    seed: int = 0,
    cache_dir: str | os.PathLike[str] | None = None,
    timeout_s: float = COACD_TIMEOUT_S,
) -> tuple[list[Piece], dict[str, object]]:
    """Convex pieces (V, F) in the mesh frame (m), cached: :func:`recon.collision.decompose` with the
    simulator's settings (:data:`recon.collision.SIM_COLLISION`)."""
    return _collision.decompose(
        geometry,
        seed=seed,
        cache_dir=cache_dir,
        timeout_s=timeout_s,
        config=SIM_COLLISION,
        coacd_runner=_run_coacd,
    )


# ---------------------------------------------------------------- visual


def _colour_source(mesh: trimesh.Trimesh) -> tuple[str, Image.Image | None, NDArray[np.uint8] | None]:
    """(kind, texture image, colours): kind is texture, vertex, face, material or none."""
    vis = mesh.visual
    if isinstance(vis, trimesh.visual.TextureVisuals):
        mat = vis.material
        image = getattr(mat, "image", None) or getattr(mat, "baseColorTexture", None)
        if image is not None and vis.uv is not None and len(vis.uv) == len(mesh.vertices):
            return "texture", image, None
        colour = np.asarray(getattr(mat, "main_color", [200, 200, 200, 255]), dtype=np.uint8)[:3]
        return "material", None, colour.reshape(1, 3)
    if isinstance(vis, trimesh.visual.ColorVisuals) and vis.kind in ("vertex", "face"):
        colours = vis.vertex_colors if vis.kind == "vertex" else vis.face_colors
        return str(vis.kind), None, np.asarray(colours, dtype=np.uint8)[:, :3]
    return "none", None, None


def _visual_key(mesh: trimesh.Trimesh, kind: str, image: Image.Image | None, colours: object) -> str:
    h = hashlib.sha256(f"{_CACHE_VERSION}:{kind}:{BAKE_TEXTURE_PX}:{MAX_TEXTURE_PX}".encode())
    h.update(np.ascontiguousarray(mesh.vertices, dtype="<f8").tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype="<i8").tobytes())
    if kind == "texture" and image is not None:
        h.update(np.ascontiguousarray(mesh.visual.uv, dtype="<f8").tobytes())  # type: ignore[union-attr]
        h.update(f"{image.size}".encode())
        h.update(np.asarray(image.convert("RGB")).tobytes())
    elif colours is not None:
        h.update(np.ascontiguousarray(colours).tobytes())
    return h.hexdigest()


def _write_visual(
    mesh: trimesh.Trimesh, obj_path: Path, kind: str, image: Image.Image | None, colours: object
) -> None:
    pos, pos_faces, first = merge_positions(mesh.vertices, mesh.faces)
    if kind == "none":
        write_textured_obj(obj_path, pos, pos_faces)
        return
    if kind == "texture" and image is not None:
        img = image.convert("RGB")
        if max(img.size) > MAX_TEXTURE_PX:
            s = MAX_TEXTURE_PX / max(img.size)
            img = img.resize(
                (max(1, round(img.size[0] * s)), max(1, round(img.size[1] * s))), Image.Resampling.LANCZOS
            )
        write_textured_obj(obj_path, pos, pos_faces, mesh.visual.uv, mesh.faces, img)  # type: ignore[union-attr]
        return
    cols = np.asarray(colours, dtype=np.float64)
    vmapping, uv_faces, uvs = unwrap_uv(pos, pos_faces)
    if kind == "vertex":
        cv = cols[first]

        def colour_fn(face: I64, bary: F64) -> NDArray[np.uint8]:
            c = np.einsum("kj,kjc->kc", bary, cv[pos_faces[face]])
            return np.clip(np.rint(c), 0, 255).astype(np.uint8)

    else:

        def colour_fn(face: I64, bary: F64) -> NDArray[np.uint8]:
            return cols[face if kind == "face" else np.zeros_like(face)].astype(np.uint8)

    img_arr = bake_texture(uvs, uv_faces, colour_fn)
    write_textured_obj(obj_path, pos, vmapping[uv_faces], uvs, uv_faces, img_arr)


def prepare_visual(mesh: trimesh.Trimesh, out_dir: Path) -> tuple[Path, Path | None, dict[str, object]]:
    """Write (or reuse) visual.obj/.mtl/.png under ``out_dir``/visual-<key>/, atomically as a folder.

    Returns (OBJ path, PNG path or None, info). Texture images are re-encoded as PNG (at most
    MAX_TEXTURE_PX a side); vertex, face or material colours are baked into an xatlas UV texture.
    """
    kind, image, colours = _colour_source(mesh)
    final = Path(out_dir) / f"visual-{_visual_key(mesh, kind, image, colours)[:20]}"
    hit = _atomic_dir(
        final, "visual.obj", lambda tmp: _write_visual(mesh, tmp / "visual.obj", kind, image, colours)
    )
    png = final / "visual.png"
    return final / "visual.obj", (png if png.is_file() else None), {"colour_source": kind, "cache_hit": hit}


# ---------------------------------------------------------------- object


def _resolve_source(
    source: str | os.PathLike[str] | trimesh.Trimesh, seed: int, cache_root: Path
) -> tuple[trimesh.Trimesh, str, dict[str, object], float | None]:
    """(mesh, default name, source info, demo default mass)."""
    if isinstance(source, trimesh.Trimesh):
        check_mesh(source, "in-memory mesh")
        return source, "object", {"source": "in-memory mesh"}, None
    p = Path(source)
    if (
        isinstance(source, str)
        and not p.exists()
        and not p.suffix
        and "/" not in source
        and os.sep not in source
    ):
        from robot.sim import demo_objects

        if source not in demo_objects.DEMO_OBJECTS:
            known = ", ".join(demo_objects.demo_object_names())
            raise UnknownNameError(f"{source!r} is neither a mesh file nor a demo object (known: {known})")
        # Generated once per (name, seed, generator code) and cached like the rest.
        code = Path(demo_objects.__file__).read_bytes() + Path(__file__).read_bytes()
        key = hashlib.sha256(f"{source}:{seed}:".encode() + code).hexdigest()[:20]
        folder = cache_root / "demo" / f"{source}-{int(seed)}-{key}"
        obj = Path(source) / f"{source}.obj"
        _atomic_dir(folder, str(obj), lambda tmp: demo_objects.generate_demo_object(source, tmp, seed=seed))
        info: dict[str, object] = {"source": f"demo:{source}", "demo_seed": int(seed)}
        return load_mesh(folder / obj), source, info, demo_objects.DEMO_OBJECTS[source].mass_kg
    mesh = load_mesh(p)
    stem = p.stem if p.stem.lower() not in _GENERIC_STEMS else p.resolve().parent.name
    return mesh, stem, {"source": str(p.resolve())}, None


def _check_positive(value: float | None, what: str) -> None:
    if value is not None and not (np.isfinite(value) and value > 0):
        raise InvalidInputError(f"{what} must be a positive finite number, got {value!r}")


def _mass_properties(
    geometry: trimesh.Trimesh,
    mass_kg: float | None,
    density_kg_m3: float | None,
    default_mass_kg: float | None,
) -> dict[str, object]:
    """Mass (kg), volume (m^3), centre of mass (m, in O) and inertia about it (kg m^2, axes of O)."""
    closed = is_closed_oriented(geometry) and abs(geometry.volume) > 0
    solid = geometry if closed else geometry.convex_hull
    volume = abs(float(solid.volume))
    if mass_kg is not None:
        mass, how = float(mass_kg), "given"
    elif density_kg_m3 is not None:
        mass, how = float(density_kg_m3) * volume, "density"
    elif default_mass_kg is not None:
        mass, how = float(default_mass_kg), "demo_default"
    else:
        raise InvalidInputError("give mass or density: prepare_object needs mass_kg or density_kg_m3")
    inertia = np.asarray(solid.moment_inertia, dtype=np.float64) * np.sign(solid.volume) * mass / volume
    return {
        "mass_kg": mass,
        "mass_method": how,
        "volume_m3": volume,
        "volume_method": "mesh" if closed else "convex_hull (mesh not closed)",
        "watertight": bool(geometry.is_watertight),
        "closed": bool(closed),
        "density_kg_m3": mass / volume,
        "com_O_m": np.asarray(solid.center_mass, dtype=np.float64).tolist(),
        "inertia_com_kgm2": inertia.tolist(),
    }


def _object_name(name: str | None, default: str) -> str:
    if name is None:
        clean = "".join(c if c.isascii() and (c.isalnum() or c in "_-") else "_" for c in default)
        return clean.strip("_") or "object"
    if not name or not all(c.isascii() and (c.isalnum() or c in "_-") for c in name):
        raise InvalidInputError(f"object name {name!r} may hold only letters, digits, '_' and '-'")
    return name


def prepare_object(
    source: str | os.PathLike[str] | trimesh.Trimesh,
    *,
    name: str | None = None,
    mass_kg: float | None = None,
    density_kg_m3: float | None = None,
    cache_dir: str | os.PathLike[str] | None = None,
    seed: int = 0,
    coacd_timeout_s: float = COACD_TIMEOUT_S,
) -> ObjectAsset:
    """Load a mesh file (or a demo object by name, or a Trimesh) and make it ready to spawn.

    The object frame O is the mesh's own frame (metres), unchanged. Mass: ``mass_kg``, else
    ``density_kg_m3`` x volume (the convex hull's when the surface is not closed even after
    filling small holes), else a demo object's default mass. The visual OBJ/PNG and the convex
    pieces are cached under ``cache_dir`` (default: $SCANCELL_CACHE_DIR or ~/.cache/scancell)
    by content hash; ``seed`` picks a demo object's texture and seeds CoACD.

    ``asset.mesh`` has exactly the visual OBJ's positions and faces, seam vertices merged (so
    it is watertight when the source is closed), with vertex colours sampled from the texture;
    ``load_mesh(asset.visual_obj_path)`` gives the textured mesh. ``asset.metadata`` holds
    ``volume_m3``, ``volume_method``, ``com_O_m`` (centre of mass, m, in O),
    ``inertia_com_kgm2`` (3x3 about the centre of mass, axes of O), ``bbox_center_O_m``,
    ``extents_m``, ``collision`` (method, reason, pieces, cache hit), ``visual`` and ``timings_s``.
    """
    _check_positive(mass_kg, "mass_kg")
    _check_positive(density_kg_m3, "density_kg_m3")
    if name is not None:
        _object_name(name, "")
    timings: dict[str, float] = {}
    t = time.perf_counter()
    root = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    mesh, default_name, meta, default_mass = _resolve_source(source, seed, root)
    obj_name = _object_name(name, default_name)
    geometry = merged_geometry(mesh)
    if not is_closed_oriented(geometry):  # small (triangle or quad) holes of scans can be closed
        filled = geometry.copy()
        trimesh.repair.fill_holes(filled)
        if is_closed_oriented(filled):
            geometry, meta["holes_filled"] = filled, True
    mass = _mass_properties(geometry, mass_kg, density_kg_m3, default_mass)
    timings["load_s"] = time.perf_counter() - t
    t = time.perf_counter()
    pieces, collision = decompose(geometry, seed=seed, cache_dir=root, timeout_s=coacd_timeout_s)
    timings["collision_s"] = time.perf_counter() - t
    key = str(collision["content_hash"])
    t = time.perf_counter()
    obj_path, png_path, visual = prepare_visual(mesh, root / key)
    visual_mesh = closed_colour_mesh(load_mesh(obj_path))
    timings["visual_s"] = time.perf_counter() - t
    meta.update(mass)
    meta.update(
        {
            "seed": int(seed),
            "bbox_center_O_m": np.asarray(mesh.bounds, dtype=np.float64).mean(axis=0).tolist(),
            "centroid_O_m": mass["com_O_m"],
            "extents_m": np.asarray(mesh.extents, dtype=np.float64).tolist(),
            "collision": {k: v for k, v in collision.items() if k != "content_hash"},
            "visual": visual,
            "timings_s": {k: round(v, 3) for k, v in timings.items()},
        }
    )
    return ObjectAsset(
        name=obj_name,
        mesh=visual_mesh,
        visual_obj_path=obj_path,
        texture_png_path=png_path,
        collision_pieces=pieces,
        mass_kg=float(mass["mass_kg"]),  # type: ignore[arg-type]
        content_hash=key,
        metadata=meta,
    )

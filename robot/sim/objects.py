"""Load any textured mesh and prepare it for the simulator (:class:`ObjectAsset`).

All geometry stays in the mesh's own frame O, in metres: the ground truth compares
against the mesh as given. :func:`prepare_object` writes a MuJoCo-ready visual (one
OBJ with ``vt`` + one PNG), computes the mass and a convex decomposition (CoACD, run
in a time-bounded child process), and caches both by content hash under a cache
folder, written atomically. Texture helpers (UV unwrap, texel rasterisation, OBJ
writer) are shared with :mod:`robot.sim.demo_objects`.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import fast_simplification
import numpy as np
import trimesh
import xatlas
from numpy.typing import NDArray
from PIL import Image

from robot.errors import InvalidInputError, MeshError, UnknownNameError
from robot.sim.object_asset import ObjectAsset

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
Piece = tuple[F64, I64]

SUPPORTED_SUFFIXES = (".obj", ".glb", ".gltf", ".ply", ".stl", ".off")
MAX_SIDE_M = 2.0
MIN_SIDE_M = 0.005
BAKE_TEXTURE_PX = 1024
MAX_TEXTURE_PX = 2048
DECIMATE_FACES = 4000
MAX_PIECE_VERTICES = 64
MIN_DECOMPOSE_SIDE_M = 0.015
CONVEX_VOLUME_RATIO = 0.99
COACD_TIMEOUT_S = 120.0
COACD_PARAMS: dict[str, object] = {
    "threshold": 0.08,
    "max_convex_hull": 16,
    "preprocess_mode": "on",  # set to "off" for closed, oriented meshes (keeps thin walls, 5x faster)
    "preprocess_resolution": 50,
    "resolution": 500,
    "mcts_nodes": 10,
    "mcts_iterations": 30,
    "mcts_max_depth": 2,
    "merge": True,
    "decimate": False,  # CoACD's own hull decimation shrinks pieces; convex_piece() caps vertices instead
}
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


def is_closed_oriented(mesh: trimesh.Trimesh) -> bool:
    """True if every directed edge a->b is matched by an edge b->a: a closed, consistently
    oriented surface (non-manifold edges allowed), whose divergence-theorem volume is valid."""
    f = np.asarray(mesh.faces, dtype=np.int64)
    if len(f) == 0:
        return False
    e = f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    n = int(e.max()) + 1
    return bool(np.array_equal(np.sort(e[:, 0] * n + e[:, 1]), np.sort(e[:, 1] * n + e[:, 0])))


# ---------------------------------------------------------------- texture helpers


def unwrap_uv(
    vertices: NDArray[np.float64],
    faces: NDArray[np.int64],
    resolution: int = BAKE_TEXTURE_PX,
    padding: int = 4,
) -> tuple[I64, I64, F64]:
    """UV-unwrap with xatlas into one square atlas of ``resolution`` px.

    Returns (vmapping, uv_faces, uvs): new vertex i copies position ``vertices[vmapping[i]]``
    and has UV ``uvs[i]`` (OBJ convention, v up from the image bottom, in [0, 1]).
    """
    v32 = np.ascontiguousarray(vertices, dtype=np.float32)
    f32 = np.ascontiguousarray(faces, dtype=np.uint32)
    area = float(trimesh.triangles.area(np.asarray(vertices)[np.asarray(faces)]).sum())
    tpu = np.sqrt(0.7 * resolution * resolution / max(area, 1e-12))
    for _ in range(20):
        atlas = xatlas.Atlas()
        atlas.add_mesh(v32, f32)
        pack = xatlas.PackOptions()
        pack.resolution, pack.padding, pack.bilinear = resolution, padding, True
        pack.texels_per_unit = float(tpu)
        atlas.generate(xatlas.ChartOptions(), pack)
        if atlas.atlas_count == 1:
            break
        tpu *= 0.92
    else:
        raise MeshError("xatlas could not pack the UV charts into one atlas")
    vmapping, uv_faces, uvs = atlas[0]
    return vmapping.astype(np.int64), uv_faces.astype(np.int64), uvs.astype(np.float64)


def rasterize_uv(
    uvs: NDArray[np.float64], uv_faces: NDArray[np.int64], resolution: int
) -> tuple[I64, I64, F64]:
    """Texels whose centres lie in a UV triangle: (flat pixel index, face index, barycentrics (K, 3)).

    Pixel (row r, column c) has its centre at u = (c + 0.5) / W, v = 1 - (r + 0.5) / H.
    Vectorised over triangles (in chunks) and texels.
    """
    res = int(resolution)
    tri = np.asarray(uvs, dtype=np.float64)[np.asarray(uv_faces)]  # (F, 3, 2)
    xy = np.stack([tri[..., 0] * res - 0.5, (1.0 - tri[..., 1]) * res - 0.5], axis=-1)
    out_pix, out_face, out_bary = [], [], []
    chunk = 20000
    for s in range(0, len(xy), chunk):
        t = xy[s : s + chunk]
        lo = np.clip(np.ceil(t.min(axis=1)), 0, res - 1).astype(np.int64)
        hi = np.clip(np.floor(t.max(axis=1)), 0, res - 1).astype(np.int64)
        w, h = np.maximum(hi[:, 0] - lo[:, 0] + 1, 0), np.maximum(hi[:, 1] - lo[:, 1] + 1, 0)
        n = w * h
        fid = np.repeat(np.arange(len(t)), n)
        local = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
        px = lo[fid, 0] + local % np.maximum(w[fid], 1)
        py = lo[fid, 1] + local // np.maximum(w[fid], 1)
        a, b, c = t[fid, 0], t[fid, 1], t[fid, 2]
        den = (b[:, 1] - c[:, 1]) * (a[:, 0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (a[:, 1] - c[:, 1])
        ok = np.abs(den) > 1e-12
        den = np.where(ok, den, 1.0)
        l0 = ((b[:, 1] - c[:, 1]) * (px - c[:, 0]) + (c[:, 0] - b[:, 0]) * (py - c[:, 1])) / den
        l1 = ((c[:, 1] - a[:, 1]) * (px - c[:, 0]) + (a[:, 0] - c[:, 0]) * (py - c[:, 1])) / den
        bary = np.stack([l0, l1, 1.0 - l0 - l1], axis=1)
        inside = ok & np.all(bary >= -1e-9, axis=1)
        out_pix.append(py[inside] * res + px[inside])
        out_face.append(fid[inside] + s)
        out_bary.append(bary[inside])
    return np.concatenate(out_pix), np.concatenate(out_face), np.concatenate(out_bary)


def bake_texture(
    uvs: NDArray[np.float64],
    uv_faces: NDArray[np.int64],
    colour_fn: Callable[[I64, F64], NDArray[np.uint8]],
    resolution: int = BAKE_TEXTURE_PX,
) -> NDArray[np.uint8]:
    """Bake an (H, W, 3) uint8 texture: ``colour_fn(face_index, barycentrics) -> (K, 3) uint8`` per texel.

    Texels outside every UV island take the colour of the nearest covered texel, so
    bilinear filtering and mipmaps show no seams.
    """
    from scipy import ndimage

    res = int(resolution)
    pix, face, bary = rasterize_uv(uvs, uv_faces, res)
    flat = np.zeros((res * res, 3), dtype=np.uint8)
    flat[pix] = colour_fn(face, bary)
    covered = np.zeros(res * res, dtype=bool)
    covered[pix] = True
    img = flat.reshape(res, res, 3)
    mask = covered.reshape(res, res)
    if mask.any() and not mask.all():
        _, (ri, ci) = ndimage.distance_transform_edt(~mask, return_indices=True)
        img = img[ri, ci]
    return img


def _atomic_write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.chmod(tmp, 0o644)  # mkstemp makes 0600 files; caches may be shared
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _atomic_dir(final: Path, marker: str, writer: Callable[[Path], object]) -> bool:
    """Fill folder ``final`` with ``writer(tmp)`` in a temporary sibling, then rename it into place.

    A folder that exists is complete (``marker`` is a file inside it). Returns True on a cache hit.
    """
    if (final / marker).is_file():
        return True
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=final.parent, prefix=f".{final.name}.tmp-"))
    try:
        writer(tmp)
        os.chmod(tmp, 0o755)  # mkdtemp makes 0700 folders
        os.rename(tmp, final)
    except OSError:
        if not (final / marker).is_file():  # another process won the race: keep its folder
            raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return False


def write_textured_obj(
    obj_path: Path,
    vertices: NDArray[np.float64],
    faces: NDArray[np.int64],
    uvs: NDArray[np.float64] | None = None,
    uv_faces: NDArray[np.int64] | None = None,
    texture: NDArray[np.uint8] | Image.Image | None = None,
) -> None:
    """Write OBJ (v, vt, ``f v/vt``) + MTL + PNG named after ``obj_path``'s stem, each atomically.

    Positions in metres, frame unchanged. Without ``uvs`` the OBJ has no ``vt`` and no texture.
    """
    obj_path = Path(obj_path)
    stem = obj_path.stem
    lines = [f"# scancell object, metres\nmtllib {stem}.mtl\nusemtl material_0"]
    lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in np.asarray(vertices, dtype=np.float64)]
    mtl = "newmtl material_0\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nd 1\nillum 1\n"
    f1 = np.asarray(faces, dtype=np.int64) + 1
    if uvs is not None and uv_faces is not None and texture is not None:
        lines += [f"vt {u:.9g} {v:.9g}" for u, v in np.asarray(uvs, dtype=np.float64)]
        t1 = np.asarray(uv_faces, dtype=np.int64) + 1
        lines += [f"f {a}/{d} {b}/{e} {c}/{g}" for (a, b, c), (d, e, g) in zip(f1, t1, strict=True)]
        mtl += f"map_Kd {stem}.png\n"
        image = texture if isinstance(texture, Image.Image) else Image.fromarray(np.asarray(texture))
        buf = _png_bytes(image.convert("RGB"))
        _atomic_write(obj_path.with_suffix(".png"), buf)
    else:
        lines += [f"f {a} {b} {c}" for a, b, c in f1]
    _atomic_write(obj_path.with_suffix(".mtl"), mtl.encode())
    _atomic_write(obj_path, ("\n".join(lines) + "\n").encode())


def _png_bytes(image: Image.Image) -> bytes:
    buf = io.BytesIO()
    image.save(buf, format="PNG", compress_level=6)
    return buf.getvalue()


# ---------------------------------------------------------------- collision

_COACD_SCRIPT = r"""
import json, sys
import numpy as np
import coacd
coacd.set_log_level("error")
d = np.load(sys.argv[1])
parts = coacd.run_coacd(coacd.Mesh(d["vertices"], d["faces"]), **json.loads(str(d["params"])))
out = {"n": np.array(len(parts))}
for i, (v, f) in enumerate(parts):
    out[f"v{i}"] = np.asarray(v, dtype=np.float64)
    out[f"f{i}"] = np.asarray(f, dtype=np.int64)
np.savez(sys.argv[2], **out)
"""


def _run_coacd(vertices: F64, faces: I64, params: dict[str, object], timeout_s: float) -> list[Piece]:
    """Run CoACD in a child process bounded by ``timeout_s`` (raises TimeoutError or RuntimeError)."""
    with tempfile.TemporaryDirectory(prefix="scancell-coacd-") as tmp:
        inp, out = Path(tmp) / "in.npz", Path(tmp) / "out.npz"
        np.savez(inp, vertices=vertices, faces=faces, params=np.array(json.dumps(params)))
        try:
            proc = subprocess.run(
                [sys.executable, "-c", _COACD_SCRIPT, str(inp), str(out)],
                capture_output=True,
                timeout=timeout_s,
                check=False,
            )
        except subprocess.TimeoutExpired as exc:
            raise TimeoutError(f"CoACD took longer than {timeout_s:g} s") from exc
        if proc.returncode != 0 or not out.is_file():
            tail = proc.stderr.decode(errors="replace").strip()[-500:]
            raise RuntimeError(f"CoACD failed (exit {proc.returncode}): {tail}")
        with np.load(out) as d:
            return [(d[f"v{i}"], d[f"f{i}"]) for i in range(int(d["n"]))]


def convex_piece(points: NDArray[np.float64], max_vertices: int = MAX_PIECE_VERTICES) -> Piece | None:
    """Convex hull (V, F) of points with at most ``max_vertices`` vertices, or None if degenerate.

    A hull with more vertices is replaced by the hull of a farthest-point subset of its vertices.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(pts) < 4:
        return None
    try:
        hull = trimesh.convex.convex_hull(pts)
        if len(hull.vertices) > max_vertices:
            hull = trimesh.convex.convex_hull(_farthest_points(np.asarray(hull.vertices), max_vertices))
    except Exception:  # qhull rejects flat or degenerate point sets
        return None
    if len(hull.faces) < 4 or not hull.volume > 1e-12:
        return None
    return np.asarray(hull.vertices, dtype=np.float64), np.asarray(hull.faces, dtype=np.int64)


def _farthest_points(points: F64, k: int) -> F64:
    chosen = [int(np.argmax(np.linalg.norm(points - points.mean(axis=0), axis=1)))]
    dist = np.linalg.norm(points - points[chosen[0]], axis=1)
    for _ in range(k - 1):
        chosen.append(int(np.argmax(dist)))
        dist = np.minimum(dist, np.linalg.norm(points - points[chosen[-1]], axis=1))
    return points[chosen]


def default_cache_dir() -> Path:
    """Cache folder: $SCANCELL_CACHE_DIR, else ~/.cache/scancell."""
    env = os.environ.get("SCANCELL_CACHE_DIR")
    return Path(env) if env else Path.home() / ".cache" / "scancell"


def decomposition_params(seed: int = 0) -> dict[str, object]:
    """Every parameter that changes the collision pieces (part of the cache key)."""
    return {
        "coacd": {**COACD_PARAMS, "seed": int(seed)},
        "decimate_faces": DECIMATE_FACES,
        "max_piece_vertices": MAX_PIECE_VERTICES,
        "min_decompose_side_m": MIN_DECOMPOSE_SIDE_M,
        "convex_volume_ratio": CONVEX_VOLUME_RATIO,
        "version": _CACHE_VERSION,
    }


def content_hash(geometry: trimesh.Trimesh, params: dict[str, object]) -> str:
    """sha256 of the vertices (float64) and faces (int64) bytes plus the decomposition params."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(geometry.vertices, dtype="<f8").tobytes())
    h.update(np.ascontiguousarray(geometry.faces, dtype="<i8").tobytes())
    h.update(json.dumps(params, sort_keys=True).encode())
    return h.hexdigest()


def _read_pieces(path: Path) -> tuple[list[Piece], dict[str, object]] | None:
    try:
        with np.load(path, allow_pickle=False) as d:
            pieces = [
                (d[f"v{i}"].astype(np.float64), d[f"f{i}"].astype(np.int64)) for i in range(int(d["n"]))
            ]
            info: dict[str, object] = json.loads(str(d["info"]))
    except Exception:  # truncated or foreign file: recompute
        return None
    return (pieces, info) if pieces else None


def decompose(
    geometry: trimesh.Trimesh,
    *,
    seed: int = 0,
    cache_dir: str | os.PathLike[str] | None = None,
    timeout_s: float = COACD_TIMEOUT_S,
) -> tuple[list[Piece], dict[str, object]]:
    """Convex pieces (V, F) in the mesh frame (m) of a geometry, cached by content hash.

    CoACD on a copy decimated to <= DECIMATE_FACES faces, in a child process bounded by
    ``timeout_s``. Tiny or (nearly) convex meshes, and failed runs, get the convex hull;
    ``info["method"]``/``info["reason"]`` say which. Timed-out runs are not cached.
    """
    params = decomposition_params(seed)
    key = content_hash(geometry, params)
    path = Path(cache_dir or default_cache_dir()) / key / "collision.npz"
    cached = _read_pieces(path) if path.is_file() else None
    if cached is not None:
        return cached[0], {**cached[1], "cache_hit": True, "content_hash": key}
    t0 = time.perf_counter()
    pieces: list[Piece] = []
    info: dict[str, object] = {"method": "convex_hull", "decomposed_faces": 0, "preprocess_mode": ""}
    closed = is_closed_oriented(geometry)
    cacheable = True
    if float(np.max(geometry.extents)) < MIN_DECOMPOSE_SIDE_M:
        info["reason"] = "tiny mesh"
    elif closed and abs(geometry.volume) >= CONVEX_VOLUME_RATIO * geometry.convex_hull.volume:
        info["reason"] = "mesh is convex"
    else:
        pieces, cacheable, extra = _coacd_pieces(geometry, dict(params["coacd"]), timeout_s)  # type: ignore[call-overload]
        info.update(extra)
    if not pieces:
        hull = convex_piece(np.asarray(geometry.vertices))
        if hull is None:
            raise MeshError("mesh is flat or degenerate: its convex hull has no volume")
        pieces = [hull]
    info.update(n_pieces=len(pieces), time_s=round(time.perf_counter() - t0, 3))
    if cacheable:
        arrays: dict[str, NDArray[np.generic]] = {
            "n": np.array(len(pieces)),
            "info": np.array(json.dumps(info)),
        }
        for i, (pv, pf) in enumerate(pieces):
            arrays[f"v{i}"], arrays[f"f{i}"] = pv, pf
        buf = io.BytesIO()
        np.savez(buf, **arrays)  # type: ignore[arg-type]
        _atomic_write(path, buf.getvalue())
    return pieces, {**info, "cache_hit": False, "content_hash": key}


def _coacd_pieces(
    geometry: trimesh.Trimesh, params: dict[str, object], timeout_s: float
) -> tuple[list[Piece], bool, dict[str, object]]:
    """CoACD on the geometry decimated to DECIMATE_FACES: (capped pieces, cacheable, info)."""
    v, f = np.asarray(geometry.vertices, np.float64), np.asarray(geometry.faces, np.int64)
    if len(f) > DECIMATE_FACES:
        v, f = fast_simplification.simplify(v, f, target_count=DECIMATE_FACES)
        v, f = np.asarray(v, np.float64), np.asarray(f, np.int64)
    # A closed, oriented input needs no remeshing (which would erode thin walls and is slow).
    params["preprocess_mode"] = "off" if is_closed_oriented(trimesh.Trimesh(v, f, process=False)) else "on"
    info: dict[str, object] = {"decomposed_faces": len(f), "preprocess_mode": params["preprocess_mode"]}
    try:
        raw = _run_coacd(v, f, params, timeout_s)
    except TimeoutError as exc:
        return [], False, {**info, "reason": str(exc)}
    except (RuntimeError, OSError, ValueError) as exc:
        return [], True, {**info, "reason": f"CoACD failed: {exc}"}
    pieces = [p for p in (convex_piece(rv) for rv, _ in raw) if p is not None]
    if not pieces:
        return [], True, {**info, "reason": "CoACD returned no usable piece"}
    return pieces, True, {**info, "method": "coacd", "reason": ""}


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

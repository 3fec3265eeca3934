"""UV unwrapping, texel rasterisation, texture baking and the textured OBJ writer.

Shared by the simulator's object loader (:mod:`robot.sim.objects`), the demo objects and
the asset export. Positions are in metres in the mesh's own frame, never changed here.
UVs follow the OBJ convention: u to the right, v up from the image bottom, both in [0, 1].
Files are written atomically (a temporary sibling renamed into place).
"""

from __future__ import annotations

import io
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import trimesh
import xatlas
from numpy.typing import NDArray
from PIL import Image

from robot.errors import MeshError

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

BAKE_TEXTURE_PX = 1024
"""Default side of a baked texture atlas (px)."""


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


def atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary sibling renamed into place (mode 0644)."""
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


def atomic_dir(final: Path, marker: str, writer: Callable[[Path], object]) -> bool:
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
    normals: bool = False,
    with_material: bool = True,
) -> None:
    """Write OBJ (v, vt, ``f v/vt``) + MTL + PNG named after ``obj_path``'s stem, each atomically.

    Positions in metres, frame unchanged. Without ``uvs`` the OBJ has no ``vt`` and no texture.
    With ``normals`` each position gets an area-weighted vertex normal (``vn``, unit length), which
    Drake's OBJ reader requires. ``with_material=False`` (untextured only) writes no MTL.
    """
    obj_path = Path(obj_path)
    stem = obj_path.stem
    textured = uvs is not None and uv_faces is not None and texture is not None
    header = f"mtllib {stem}.mtl\nusemtl material_0" if with_material or textured else "o piece"
    lines = [f"# scancell object, metres\n{header}"]
    lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in np.asarray(vertices, dtype=np.float64)]
    mtl = "newmtl material_0\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nd 1\nillum 1\n"
    f1 = np.asarray(faces, dtype=np.int64) + 1
    if normals:
        lines += [f"vn {x:.6g} {y:.6g} {z:.6g}" for x, y, z in vertex_normals(vertices, faces)]
    if uvs is not None and uv_faces is not None and texture is not None:
        lines += [f"vt {u:.9g} {v:.9g}" for u, v in np.asarray(uvs, dtype=np.float64)]
        t1 = np.asarray(uv_faces, dtype=np.int64) + 1
        if normals:
            lines += [
                f"f {a}/{d}/{a} {b}/{e}/{b} {c}/{g}/{c}" for (a, b, c), (d, e, g) in zip(f1, t1, strict=True)
            ]
        else:
            lines += [f"f {a}/{d} {b}/{e} {c}/{g}" for (a, b, c), (d, e, g) in zip(f1, t1, strict=True)]
        mtl += f"map_Kd {stem}.png\n"
        image = texture if isinstance(texture, Image.Image) else Image.fromarray(np.asarray(texture))
        buf = _png_bytes(image.convert("RGB"))
        atomic_write(obj_path.with_suffix(".png"), buf)
    elif normals:
        lines += [f"f {a}//{a} {b}//{b} {c}//{c}" for a, b, c in f1]
    else:
        lines += [f"f {a} {b} {c}" for a, b, c in f1]
    if with_material or textured:
        atomic_write(obj_path.with_suffix(".mtl"), mtl.encode())
    atomic_write(obj_path, ("\n".join(lines) + "\n").encode())


def _png_bytes(image: Image.Image) -> bytes:
    buf = io.BytesIO()
    image.save(buf, format="PNG", compress_level=6)
    return buf.getvalue()


def vertex_normals(vertices: NDArray[np.float64], faces: NDArray[np.int64]) -> F64:
    """Area-weighted unit vertex normals (V, 3) of a triangle mesh (outward for outward-wound faces)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    n_face = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # length = 2 x area
    out = np.zeros_like(v)
    for k in range(3):
        np.add.at(out, f[:, k], n_face)
    norm = np.linalg.norm(out, axis=1, keepdims=True)
    out = np.where(norm > 1e-300, out / np.maximum(norm, 1e-300), [0.0, 0.0, 1.0])
    return out

"""Texture: a UV atlas (xatlas) baked from the frames that see each texel best.

Each texel of the atlas is a point on the mesh (position and face normal in the canonical
frame O'). It is projected into a spread of frames through the tracked poses; a frame
counts for a texel when the texel is visible there (observed depth agrees), lies in the
object mask, is not behind or next to the gripper and is away from depth edges. The
frames are weighted by frontality (cosine between normal and viewing ray) raised to a
power, times the distance to the nearest depth edge, and blended, so seams between the
best frames fade. Texels no frame saw (the closed-up bottom) take the colour of the
nearest seen texel in 3D. Writes OBJ + MTL + PNG and GLB.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from numpy.typing import NDArray
from PIL import Image
from scipy import ndimage
from scipy.spatial import cKDTree

from recon.uv_bake import rasterize_uv, write_textured_obj
from robot.errors import MeshError
from robot.transforms import transform_points

F64 = NDArray[np.float64]
Progress = Callable[[float, str], None]


@dataclass
class TextureConfig:
    """Settings of :func:`bake`."""

    resolution_px: int = 1024
    """Atlas size (px, square)."""
    frames: int = 16
    """Frames (evenly spaced) that colours are taken from."""
    visibility_tol_m: float = 0.004
    """A texel is visible in a frame when its depth is within this (m) of the observed depth."""
    gripper_margin_px: int = 4
    """Texels this close (px) to the gripper mask are not coloured from that frame."""
    edge_jump_m: float = 0.01
    """Neighbouring-pixel depth jump (m) that makes a depth edge."""
    edge_falloff_px: float = 6.0
    """Weight rises linearly from 0 at a depth edge to 1 this far (px) from it."""
    frontal_power: float = 4.0
    """Exponent on the frontality cosine (higher = closer to picking the single best frame)."""


@dataclass
class TextureResult:
    """A baked texture and the UV layout it belongs to."""

    image: NDArray[np.uint8]
    """(R, R, 3) uint8 RGB atlas."""
    uvs: F64
    """(U, 2) UV coordinates (OBJ convention, v up)."""
    uv_faces: NDArray[np.int64]
    """(F, 3) indices into ``uvs`` per face."""
    vmapping: NDArray[np.int64]
    """(U,) position index of each UV vertex."""
    coverage: float
    """Fraction of texels seen by at least one frame."""


def unwrap(
    vertices: F64, faces: NDArray[np.int64], resolution: int, padding: int | None = None
) -> tuple[NDArray[np.int64], NDArray[np.int64], F64]:
    """xatlas UV atlas in one square image of ``resolution`` px: (vmapping, uv_faces, uvs in [0, 1], v up).

    One chart-growing iteration (xatlas' default is several; the charts are a little less
    even, the atlas about 4x faster), texel density chosen to fill about 70% of the image.
    """
    import xatlas

    area = float(trimesh.triangles.area(np.asarray(vertices)[np.asarray(faces)]).sum())
    tpu = np.sqrt(0.7 * resolution * resolution / max(area, 1e-12))
    chart = xatlas.ChartOptions()
    chart.max_iterations = 1
    padding = max(1, resolution // 256) if padding is None else padding
    tpu_try = [0.0] + [float(tpu) * 0.8**k for k in range(8)]  # 0: xatlas fits the resolution itself
    for tpu in tpu_try:
        atlas = xatlas.Atlas()
        atlas.add_mesh(np.ascontiguousarray(vertices, np.float32), np.ascontiguousarray(faces, np.uint32))
        pack = xatlas.PackOptions()
        pack.resolution, pack.padding, pack.bilinear, pack.texels_per_unit = (
            resolution,
            padding,
            True,
            float(tpu),
        )
        atlas.generate(chart, pack)
        if atlas.atlas_count == 1:
            vmapping, uv_faces, uvs = atlas[0]
            return vmapping.astype(np.int64), uv_faces.astype(np.int64), uvs.astype(np.float64)
    raise MeshError("texture: xatlas could not pack the UV charts into one atlas")


def _edge_distance(depth: NDArray[np.float32], jump_m: float) -> NDArray[np.float64]:
    d = depth.astype(np.float64)
    edge = d <= 0
    edge[1:] |= np.abs(np.diff(d, axis=0)) > jump_m
    edge[:, 1:] |= np.abs(np.diff(d, axis=1)) > jump_m
    return np.asarray(ndimage.distance_transform_edt(~edge), dtype=np.float64)


def bake(
    mesh: trimesh.Trimesh,
    frames: list[tuple[NDArray[np.uint8], NDArray[np.float32], NDArray[np.uint8], NDArray[np.uint8], F64]],
    K: F64,
    config: TextureConfig | None = None,
    progress: Progress | None = None,
) -> TextureResult:
    """Bake a texture for ``mesh`` (in O') from ``frames`` = [(rgb, depth, object mask, gripper mask, X_CO')]."""
    c = config or TextureConfig()
    report = progress or (lambda f, s: None)
    res = c.resolution_px
    vmapping, uv_faces, uvs = unwrap(np.asarray(mesh.vertices), np.asarray(mesh.faces), res)
    pix, face, bary = rasterize_uv(uvs, uv_faces, res)
    tri = np.asarray(mesh.vertices)[np.asarray(mesh.faces)[face]]
    P = np.einsum("kj,kjd->kd", bary, tri)
    Nrm = np.asarray(mesh.face_normals)[face]
    acc = np.zeros((len(P), 3))
    wsum = np.zeros(len(P))
    for step, (rgb, depth, omask, gmask, X_CO) in enumerate(frames):
        H, W = depth.shape
        p_all = transform_points(X_CO, P)
        ray = p_all / np.linalg.norm(p_all, axis=1, keepdims=True)
        cos_all = -np.einsum("kd,kd->k", Nrm @ X_CO[:3, :3].T, ray)
        sel = np.nonzero((cos_all > 0.1) & (p_all[:, 2] > 1e-3))[0]  # front-facing texels only
        p, cos = p_all[sel], cos_all[sel]
        z = p[:, 2]
        u = np.rint(p[:, 0] / z * K[0, 0] + K[0, 2]).astype(np.int64)
        v = np.rint(p[:, 1] / z * K[1, 1] + K[1, 2]).astype(np.int64)
        ok = (u >= 0) & (u < W) & (v >= 0) & (v < H)
        uu, vv = np.where(ok, u, 0), np.where(ok, v, 0)
        d = depth[vv, uu]
        near_grip = ndimage.binary_dilation(gmask > 0, iterations=c.gripper_margin_px)
        ok &= (np.abs(d - z) < c.visibility_tol_m) & (omask[vv, uu] > 0) & ~near_grip[vv, uu]
        edge = np.clip(_edge_distance(depth, c.edge_jump_m)[vv, uu] / c.edge_falloff_px, 0.0, 1.0)
        w = np.where(ok, cos**c.frontal_power * edge, 0.0)
        acc[sel] += w[:, None] * rgb[vv, uu].astype(np.float64)
        wsum[sel] += w
        report((step + 1) / len(frames), f"texture frame {step + 1}/{len(frames)}")
    seen = wsum > 1e-6
    col = np.zeros((len(P), 3))
    col[seen] = acc[seen] / wsum[seen, None]
    if seen.any() and not seen.all():
        _, nn = cKDTree(P[seen]).query(P[~seen])
        col[~seen] = col[seen][nn]
    flat = np.zeros((res * res, 3), np.uint8)
    flat[pix] = np.clip(col, 0, 255).astype(np.uint8)
    covered = np.zeros(res * res, bool)
    covered[pix] = True
    img = flat.reshape(res, res, 3)
    if covered.any() and not covered.all():
        _, (ri, ci) = ndimage.distance_transform_edt(~covered.reshape(res, res), return_indices=True)
        img = img[ri, ci]
    return TextureResult(img, uvs, uv_faces, vmapping, float(seen.mean()) if len(seen) else 0.0)


def write_visual(mesh: trimesh.Trimesh, tex: TextureResult, out_dir: Path, name: str) -> dict[str, Any]:
    """Write ``<name>.obj/.mtl/.png`` (positions shared, closed) and ``<name>.glb`` into ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    obj = out_dir / f"{name}.obj"
    write_textured_obj(
        obj, np.asarray(mesh.vertices), np.asarray(mesh.faces), tex.uvs, tex.uv_faces, tex.image
    )
    glb_mesh = trimesh.Trimesh(
        np.asarray(mesh.vertices)[tex.vmapping],
        tex.uv_faces,
        visual=trimesh.visual.TextureVisuals(uv=tex.uvs, image=Image.fromarray(tex.image)),
        process=False,
    )
    glb = out_dir / f"{name}.glb"
    tmp = glb.with_name(glb.name + ".tmp")
    data = glb_mesh.export(file_type="glb")
    assert isinstance(data, bytes)
    tmp.write_bytes(data)
    tmp.replace(glb)
    return {"obj": obj.name, "mtl": f"{name}.mtl", "png": f"{name}.png", "glb": glb.name}

"""Procedurally generated demo objects: watertight, textured, in metres, graspable.

Object frame O: origin at the centre of the base (bottom face at z = 0), z up. Each
object carries a rich, non-repeating texture baked from a 3D procedural colour field
evaluated at every texel's surface position, so tracking, ICP and colour segmentation
have something to hold on to. Geometry is fixed; the seed chooses the texture. The
same seed gives byte-identical OBJ and PNG files.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from numpy.typing import NDArray
from PIL import Image

from robot.errors import UnknownNameError
from robot.sim.objects import bake_texture, unwrap_uv, write_textured_obj

F64 = NDArray[np.float64]
F32 = NDArray[np.float32]
TEXTURE_PX = 1024
SECTIONS = 96


@dataclass(frozen=True)
class DemoSpec:
    """A demo object: geometry builder, default mass and nominal size."""

    build: Callable[[], trimesh.Trimesh]
    """Returns the watertight geometry in O (metres), without texture."""
    mass_kg: float
    """Realistic default mass."""
    extents_m: tuple[float, float, float]
    """Nominal axis-aligned size (x, y, z) in O."""
    description: str = ""


# ---------------------------------------------------------------- geometry


def _revolve(profile: list[tuple[float, float]] | F64) -> trimesh.Trimesh:
    """Solid of revolution about z of an (r, z) profile that starts and ends on the axis."""
    mesh = trimesh.creation.revolve(np.asarray(profile, dtype=np.float64), sections=SECTIONS)
    mesh.merge_vertices()
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _arc(c: tuple[float, float], r: float, a0: float, a1: float, n: int) -> F64:
    t = np.linspace(a0, a1, n)
    return np.stack([c[0] + r * np.cos(t), c[1] + r * np.sin(t)], axis=1)


def _box() -> trimesh.Trimesh:
    return trimesh.creation.box(
        extents=(0.06, 0.09, 0.15), transform=trimesh.transformations.translation_matrix((0, 0, 0.075))
    )


def _can() -> trimesh.Trimesh:
    r, h = 0.033, 0.10
    prof = np.concatenate(
        [
            [[0.0, 0.0]],
            _arc((r - 0.004, 0.004), 0.004, -np.pi / 2, 0.0, 6),  # rounded bottom edge
            np.stack([np.full(8, r), np.linspace(0.01, h - 0.01, 8)], axis=1),  # wall rows
            _arc((r - 0.0015, h - 0.0015), 0.0015, 0.0, np.pi, 7),  # rolled top rim
            [[r - 0.004, h - 0.004], [0.0, h - 0.004]],  # recessed lid
        ]
    )
    return _revolve(prof)


def _bottle() -> trimesh.Trimesh:
    r, rn = 0.030, 0.0125
    t = np.linspace(0.0, 1.0, 14)[1:-1]
    shoulder = np.stack([rn + (r - rn) * 0.5 * (1 + np.cos(np.pi * t)), 0.125 + 0.045 * t], axis=1)
    prof = np.concatenate(
        [
            [[0.0, 0.0]],
            _arc((r - 0.005, 0.005), 0.005, -np.pi / 2, 0.0, 6),
            np.stack([np.full(8, r), np.linspace(0.02, 0.125, 8)], axis=1),
            shoulder,
            [[rn, 0.170], [rn, 0.186], [0.0145, 0.187], [0.0145, 0.198], [0.0135, 0.2], [0.0, 0.2]],
        ]
    )
    return _revolve(prof)


def _bowl() -> trimesh.Trimesh:
    R, H, wall, r_foot = 0.075, 0.05, 0.006, 0.035
    hc = H - wall / 2  # the rounded rim adds wall/2 on top of the outer curve
    th = np.linspace(0.0, np.pi / 2, 16)
    outer = np.stack([r_foot + (R - r_foot) * np.sin(th), hc * (1 - np.cos(th))], axis=1)
    d = np.stack([(R - r_foot) * np.cos(th), hc * np.sin(th)], axis=1)  # tangent
    n_in = np.stack([-d[:, 1], d[:, 0]], axis=1) / np.linalg.norm(d, axis=1, keepdims=True)
    inner = outer + wall * n_in
    rim = _arc((R - wall / 2, hc), wall / 2, 0.0, np.pi, 9)[1:-1]
    prof = np.concatenate([[[0.0, 0.0]], outer, rim, inner[::-1], [[0.0, wall]]])
    return _revolve(prof)


def _mug() -> trimesh.Trimesh:
    R, H, wall, floor = 0.040, 0.095, 0.0045, 0.006
    body = trimesh.creation.cylinder(
        R, H, sections=SECTIONS, transform=trimesh.transformations.translation_matrix((0, 0, H / 2))
    )
    X_handle = trimesh.transformations.rotation_matrix(np.pi / 2, (1, 0, 0))
    X_handle[:3, 3] = (R + 0.008, 0.0, 0.05)
    handle = trimesh.creation.torus(0.025, 0.006, major_sections=64, minor_sections=20, transform=X_handle)
    cavity = trimesh.creation.cylinder(
        R - wall,
        H,
        sections=SECTIONS,
        transform=trimesh.transformations.translation_matrix((0, 0, floor + H / 2)),
    )
    solid = trimesh.boolean.union([body, handle], engine="manifold")
    return trimesh.boolean.difference([solid, cavity], engine="manifold")


def _l_block() -> trimesh.Trimesh:
    a = trimesh.creation.box(bounds=[[-0.05, -0.035, 0.0], [0.05, -0.005, 0.04]])
    b = trimesh.creation.box(bounds=[[-0.05, -0.035, 0.0], [-0.02, 0.035, 0.04]])
    return trimesh.boolean.union([a, b], engine="manifold")


DEMO_OBJECTS: dict[str, DemoSpec] = {
    "box": DemoSpec(_box, 0.20, (0.06, 0.09, 0.15), "cracker-box-like cardboard box"),
    "can": DemoSpec(_can, 0.35, (0.066, 0.066, 0.10), "soup can with rims and a recessed lid"),
    "bottle": DemoSpec(_bottle, 0.30, (0.06, 0.06, 0.20), "bottle: body, shoulder, neck and lip"),
    "bowl": DemoSpec(_bowl, 0.15, (0.15, 0.15, 0.05), "thick-walled bowl with a real cavity"),
    "mug": DemoSpec(_mug, 0.30, (0.119, 0.08, 0.095), "mug with a cavity and a handle"),
    "l_block": DemoSpec(_l_block, 0.10, (0.10, 0.07, 0.04), "L-shaped wooden block"),
}
"""Demo object name -> spec."""


# ---------------------------------------------------------------- procedural texture


def _value_noise(P: F32, freq: float, rng: np.random.Generator) -> F32:
    """Smooth 3D value noise in [0, 1] at points P (m), ``freq`` lattice cells per metre.

    The lattice is randomly rotated and offset and covers all of P, so it never repeats.
    """
    R, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    Q = P @ R.T.astype(np.float32)
    g = (Q - Q.min(axis=0)) * np.float32(freq) + rng.random(3).astype(np.float32)
    g0 = np.floor(g)
    f = g - g0
    w = f * f * f * (f * (f * np.float32(6.0) - np.float32(15.0)) + np.float32(10.0))
    i0 = g0.astype(np.int32)
    n = [int(x) + 2 for x in i0.max(axis=0)]
    grid = rng.random(n[0] * n[1] * n[2], dtype=np.float32)
    base = (i0[:, 0] * np.int32(n[1]) + i0[:, 1]) * np.int32(n[2]) + i0[:, 2]
    wx1, wy1, wz1 = w[:, 0], w[:, 1], w[:, 2]
    wx0, wy0, wz0 = 1 - wx1, 1 - wy1, 1 - wz1
    out = np.zeros(len(P), dtype=np.float32)
    for dx, wx in ((0, wx0), (1, wx1)):
        for dy, wy in ((0, wy0), (1, wy1)):
            b = base + np.int32((dx * n[1] + dy) * n[2])
            lo_z = grid.take(b)
            lo_z *= wz0
            b += 1
            hi_z = grid.take(b)
            hi_z *= wz1
            lo_z += hi_z
            lo_z *= wx * wy
            out += lo_z
    return out


def _fbm(P: F32, freq: float, octaves: int, rng: np.random.Generator) -> F32:
    """Multi-octave value noise, normalised to about [0, 1]."""
    total, norm, amp = np.zeros(len(P), dtype=np.float32), 0.0, 1.0
    for k in range(octaves):
        total += amp * _value_noise(P, freq * 2.0**k, rng)
        norm += amp
        amp *= 0.5
    return total / np.float32(norm)


def _hsv(h: F64, s: F64, v: F64) -> F64:
    """HSV in [0, 1] -> RGB in [0, 1], vectorised."""
    i = np.floor(h * 6.0).astype(np.int64) % 6
    f = h * 6.0 - np.floor(h * 6.0)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    table = np.stack([[v, t, p], [q, v, p], [p, v, t], [p, q, v], [t, p, v], [v, p, q]])  # (6, 3, N)
    return table[i, :, np.arange(len(h))]


def colour_field(
    P_in: NDArray[np.floating], surface_points: F64, rng: np.random.Generator
) -> NDArray[np.uint8]:
    """Colours (N, 3) uint8 of surface points P (m): noise between seed-chosen colours + sharp marks.

    Layers: a 4-colour ramp driven by 3-octave value noise, fine brightness noise, two warped
    stripe families, hard-edged discs around centres drawn from ``surface_points``, dark speckles.
    """
    from scipy.spatial import cKDTree

    P: F32 = np.asarray(P_in, dtype=np.float32)
    hues = (rng.random() + np.arange(4) * 0.618034 + rng.uniform(-0.05, 0.05, 4)) % 1.0
    palette = _hsv(hues, rng.uniform(0.35, 0.9, 4), rng.uniform(0.35, 0.95, 4)).astype(np.float32)
    t = np.clip((_fbm(P, 20.0, 3, rng) - 0.5) * 2.6 + 0.5, 0.0, 1.0) * np.float32(2.999)
    i = t.astype(np.int64)
    a = (t - i)[:, None]
    col = palette[i] * (1 - a) + palette[i + 1] * a
    col *= (0.75 + 0.5 * _value_noise(P, 150.0, rng))[:, None]
    warp = _value_noise(P, 12.0, rng)
    for _ in range(2):
        d = rng.normal(size=3)
        k = np.float32(2 * np.pi / rng.uniform(0.012, 0.03))
        phase = (P @ (d / np.linalg.norm(d)).astype(np.float32)) * k + 8 * warp
        col[np.sin(phase) > 0.8] = _hsv(rng.random(1), rng.uniform(0.5, 1.0, 1), rng.uniform(0.1, 0.9, 1))[0]
    n_blobs = min(48, len(surface_points))
    centres = surface_points[rng.choice(len(surface_points), size=n_blobs, replace=False)]
    radii = rng.uniform(0.003, 0.011, n_blobs)
    blob_col = _hsv(rng.random(n_blobs), rng.uniform(0.6, 1.0, n_blobs), rng.uniform(0.4, 1.0, n_blobs))
    dist, idx = cKDTree(centres).query(P, k=4, distance_upper_bound=float(radii.max()))
    hit = np.isfinite(dist)
    hit[hit] = dist[hit] < radii[idx[hit]]
    best = np.where(hit, idx, -1).max(axis=1)  # the later blob is painted on top
    col[best >= 0] = blob_col[best[best >= 0]]
    col[_value_noise(P, 900.0, rng) > 0.82] *= 0.25
    return np.clip(np.rint(col * 255.0), 0, 255).astype(np.uint8)


@functools.lru_cache(maxsize=16)
def _textured(
    name: str, seed: int
) -> tuple[F64, NDArray[np.int64], NDArray[np.int64], F64, NDArray[np.uint8]]:
    """(positions, position faces, uv faces, uvs, texture (H, W, 3)) of a demo object; read-only arrays."""
    if name not in DEMO_OBJECTS:
        raise UnknownNameError(f"unknown demo object {name!r} (known: {', '.join(demo_object_names())})")
    geom = DEMO_OBJECTS[name].build()
    pos, faces = np.asarray(geom.vertices, dtype=np.float64), np.asarray(geom.faces, dtype=np.int64)
    vmapping, uv_faces, uvs = unwrap_uv(pos, faces, TEXTURE_PX)
    pos_faces = vmapping[uv_faces]
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), *name.encode()]))
    tri = pos[pos_faces]
    area = trimesh.triangles.area(tri)
    fi = rng.choice(len(tri), size=256, p=area / area.sum())
    b = rng.dirichlet(np.ones(3), size=256)
    surface = np.einsum("kj,kjc->kc", b, tri[fi])

    def colour_fn(face: NDArray[np.int64], bary: F64) -> NDArray[np.uint8]:
        return colour_field(np.einsum("kj,kjc->kc", bary, tri[face]), surface, rng)

    image = bake_texture(uvs, uv_faces, colour_fn, TEXTURE_PX)
    out = (pos, pos_faces, uv_faces, uvs, image)
    for arr in out:
        arr.flags.writeable = False
    return out


def demo_object_names() -> list[str]:
    """Names of the demo objects."""
    return list(DEMO_OBJECTS)


def demo_mesh(name: str, seed: int = 0) -> trimesh.Trimesh:
    """Textured demo mesh in O (metres): vertices split at UV seams, closed once merged by position."""
    pos, pos_faces, uv_faces, uvs, image = _textured(name, int(seed))
    vertices = np.zeros((len(uvs), 3))
    vertices[uv_faces.ravel()] = pos[pos_faces.ravel()]
    visual = trimesh.visual.TextureVisuals(uv=uvs.copy(), image=Image.fromarray(image.copy()))
    return trimesh.Trimesh(vertices=vertices, faces=uv_faces.copy(), visual=visual, process=False)


def generate_demo_object(name: str, out_dir: str | Path, seed: int = 0) -> Path:
    """Write <out_dir>/<name>/<name>.obj + .mtl + .png (metres, frame O); return the OBJ path."""
    pos, pos_faces, uv_faces, uvs, image = _textured(name, int(seed))
    obj_path = Path(out_dir) / name / f"{name}.obj"
    write_textured_obj(obj_path, pos, pos_faces, uvs, uv_faces, image)
    return obj_path

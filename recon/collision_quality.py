"""How well collision pieces stand for a mesh: piece count, volume ratio, surface distances.

Everything in the mesh frame O, metres. Distances are exact point-to-triangle distances
(Open3D raycasting scene) at sampled surface points; inside tests against convex pieces
use their outward face planes.
"""

from __future__ import annotations

import numpy as np
import trimesh
from numpy.typing import NDArray

from recon.primitives import raycasting_scene, surface_distance

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
Piece = tuple[F64, I64]


def _closed(mesh: trimesh.Trimesh) -> bool:
    f = np.asarray(mesh.faces, dtype=np.int64)
    e = f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    n = int(e.max()) + 1
    return bool(np.array_equal(np.sort(e[:, 0] * n + e[:, 1]), np.sort(e[:, 1] * n + e[:, 0])))


def _inside_any(pieces: list[Piece], p: F64) -> NDArray[np.bool_]:
    """Whether points (N, 3) lie inside at least one convex piece (outward face planes)."""
    inside = np.zeros(len(p), dtype=bool)
    for v, f in pieces:
        tri = v[f]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        inside |= np.all((p @ n.T) - np.einsum("ij,ij->i", n, tri[:, 0]) <= 1e-9, axis=1)
    return inside


def collision_metrics(mesh: trimesh.Trimesh, pieces: list[Piece], n_samples: int = 4000) -> dict[str, float]:
    """Pieces, total hull volume over mesh volume, and distances between the two surfaces (m).

    ``max_outside_m``: largest distance from the mesh surface of a collision-surface point that
    lies outside the mesh (the collision sticks out); ``max_uncovered_m``: largest distance to
    the collision surface of a mesh-surface point no piece covers (the collision falls short);
    ``max_distance_m`` the larger of the two. Sampled with ``n_samples`` points each way.
    """
    hulls = [trimesh.Trimesh(v, f, process=False) for v, f in pieces]
    vol_mesh = abs(float(mesh.volume)) if _closed(mesh) else float(mesh.convex_hull.volume)
    vol_hulls = float(sum(abs(h.volume) for h in hulls))
    mesh_scene, hull_scene = raycasting_scene([mesh]), raycasting_scene(hulls)
    union = trimesh.util.concatenate(hulls)
    p_col = np.asarray(trimesh.sample.sample_surface(union, n_samples, seed=1)[0])
    closed = _closed(mesh)
    d_col = surface_distance(mesh_scene, p_col, signed=closed)
    outside = d_col[d_col > 0] if closed else d_col
    p_mesh = np.asarray(trimesh.sample.sample_surface(mesh, n_samples, seed=2)[0])
    uncovered = ~_inside_any(pieces, p_mesh)
    d_mesh = surface_distance(hull_scene, p_mesh[uncovered]) if uncovered.any() else np.zeros(1)
    max_out = float(outside.max()) if len(outside) else 0.0
    max_unc = float(d_mesh.max())
    return {
        "pieces": float(len(pieces)),
        "hull_volume_m3": vol_hulls,
        "mesh_volume_m3": vol_mesh,
        "hull_volume_ratio": vol_hulls / max(vol_mesh, 1e-300),
        "max_outside_m": max_out,
        "max_uncovered_m": max_unc,
        "max_distance_m": max(max_out, max_unc),
        "max_hull_vertices": float(max(len(v) for v, _ in pieces)),
    }

"""Move the TSDF's surface onto the observed points, each side onto the points seen from that side.

A TSDF represents a wall thinner than its truncation badly: the views of the far side vote
"inside" for the air beyond the near side (they see it behind their surface), so the fused wall
comes out thicker than it is (the YCB bowl's 0.9 mm wall: about 2-5 mm, depending on the
truncation), and a smaller truncation or voxel soon loses the wall altogether (holes where no
voxel centre falls inside it). The depth points themselves are not thickened: each one lies on
the side of the wall its camera saw.

:func:`snap_to_points` moves every marching-cubes vertex along its outward normal by the median
offset of the observed points near its normal line that were seen from the side that normal
faces (the camera in front of the surface: ``n . (c - p) > 0``). The outer sheet of a bowl's
wall goes to the outer surface's points, the inner sheet to the inner's. The mesh's topology is
unchanged. Vertices with too few such points (unseen space, the grid's closing faces) stay.
Frames: O object, C camera. Units: m.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from recon.backends import FusionInput, frame_points_O

F64 = NDArray[np.float64]


@dataclass
class SnapConfig:
    """Settings of :func:`snap_to_points`."""

    enabled: bool = True
    """Snap the fused surface onto the observed points."""
    thin_only: bool = True
    """Only on thin-walled objects (:attr:`recon.backends.tsdf.TSDFConfig.thin_fraction`), which
    the TSDF thickens. On every object the moved vertices can make the surface cross itself: the
    console's e2e box reconstruction was refused by the asset stage ("mesh intersects itself")."""
    per_frame: int = 4000
    """Masked points taken from each fused frame."""
    neighbours: int = 128
    """Nearest points examined per vertex."""
    radius_m: float = 0.004
    """Largest distance (m) of a point from its vertex (and of the vertex's move)."""
    lateral_m: float = 0.002
    """Largest distance (m) of a point from the vertex's normal line."""
    min_facing: float = 0.1
    """A point counts for a vertex when the cosine between the vertex normal and the
    direction to the point's camera is at least this."""
    min_points: int = 3
    """Fewest such points that move a vertex."""
    spread_iterations: int = 40
    """Rounds in which vertices that did not move take their moved neighbours' mean shift."""


def observed_points(inputs: FusionInput, idx: list[int], per_frame: int) -> tuple[F64, F64]:
    """About ``per_frame`` masked, non-gripper object points of each frame in ``idx`` (in O) and the
    unit direction from each toward its camera's centre (in O)."""
    pts, dirs = [], []
    for i in idx:
        p, X_OC = frame_points_O(inputs, i, per_frame, exclude_gripper=True)
        if len(p):
            v = X_OC[:3, 3] - p
            pts.append(p)
            dirs.append(v / np.linalg.norm(v, axis=1, keepdims=True))
    if not pts:
        return np.zeros((0, 3)), np.zeros((0, 3))
    return np.concatenate(pts), np.concatenate(dirs)


def snap_to_points(
    verts: F64, normals: F64, points: F64, views: F64, cfg: SnapConfig
) -> tuple[F64, NDArray[np.bool_]]:
    """Vertices (V, 3) moved along their unit outward ``normals`` by the median normal offset of the
    ``points`` (with unit directions ``views`` toward their cameras) around them that face the
    same way (:class:`SnapConfig`), and the mask of vertices that moved."""
    V = np.asarray(verts, np.float64)
    if len(points) < cfg.min_points or len(V) == 0:
        return V.copy(), np.zeros(len(V), bool)
    n = np.asarray(normals, np.float64)
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    tree = cKDTree(points)
    out = V.copy()
    moved = np.zeros(len(V), bool)
    chunk = 20000
    for a in range(0, len(V), chunk):  # chunks bound the (chunk, k, 3) arrays
        v, nn = V[a : a + chunk], n[a : a + chunk]
        dist, j = tree.query(v, k=min(cfg.neighbours, len(points)), distance_upper_bound=cfg.radius_m)
        ok = np.isfinite(dist)
        j = np.where(ok, j, 0)
        d = points[j] - v[:, None, :]
        t = np.einsum("vkj,vj->vk", d, nn)
        lat = np.linalg.norm(d - t[..., None] * nn[:, None, :], axis=2)
        ok &= lat < cfg.lateral_m
        ok &= np.einsum("vkj,vj->vk", views[j], nn) >= cfg.min_facing
        cnt = ok.sum(axis=1)
        go = cnt >= cfg.min_points
        if not go.any():
            continue
        tt = np.where(ok[go], t[go], np.nan)
        shift = np.nanmedian(tt, axis=1)
        out[a : a + chunk][go] = v[go] + shift[:, None] * nn[go]
        moved[a : a + chunk][go] = True
    return out, moved


def snap_mesh(
    verts: F64,
    faces: NDArray[np.int64],
    normals: F64,
    movable: NDArray[np.bool_],
    points: F64,
    views: F64,
    cfg: SnapConfig,
) -> tuple[F64, int]:
    """:func:`snap_to_points` on the ``movable`` vertices of a mesh, the shifts then spread
    (:func:`spread_shifts`, ``cfg.spread_iterations``) to movable vertices too sparsely seen to
    move on their own (a thickened wall seen at grazing angles). Returns the vertices and the
    number that moved on their own."""
    V = np.asarray(verts, np.float64)
    n = np.asarray(normals, np.float64)
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    idx = np.flatnonzero(movable)
    moved_v, moved = snap_to_points(V[idx], n[idx], points, views, cfg)
    shift = np.zeros(len(V))
    shift[idx] = np.einsum("ij,ij->i", moved_v - V[idx], n[idx])
    known = np.zeros(len(V), bool)
    known[idx[moved]] = True
    if cfg.spread_iterations > 0:
        shift = spread_shifts(len(V), faces, shift, known | ~movable, cfg.spread_iterations)
    shift[~movable] = 0.0
    return V + shift[:, None] * n, int(moved.sum())


def thin_wall_fraction(points: F64, views: F64, wall_m: float, max_dot: float, sample: int = 20000) -> float:
    """Fraction of (up to ``sample``) observed points with another point within ``wall_m`` that its
    camera saw from the other side (view directions' cosine below ``max_dot``): near 1 on a bowl's
    or a cup's wall seen inside and out, near 0 on a solid object."""
    if len(points) < 10:
        return 0.0
    step = max(1, len(points) // sample)
    q, qv = points[::step], views[::step]
    dist, j = cKDTree(points).query(q, k=32, distance_upper_bound=wall_m)
    ok = np.isfinite(dist)
    j = np.where(ok, j, 0)
    opposite = ok & (np.einsum("qkj,qj->qk", views[j], qv) < max_dot)
    return float(opposite.any(axis=1).mean())


def spread_shifts(
    n_vertices: int, faces: NDArray[np.int64], shift: F64, known: NDArray[np.bool_], iterations: int
) -> F64:
    """``shift`` (V,) extended from the ``known`` vertices to their neighbours over the mesh's edges:
    ``iterations`` rounds in which each unknown vertex takes the mean of its neighbours' values
    (known ones keep theirs; a vertex no known value reaches keeps 0)."""
    from scipy.sparse import coo_matrix

    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.concatenate([e, e[:, ::-1]])
    A = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n_vertices, n_vertices)).tocsr()
    A.data[:] = 1.0
    val = np.where(known, shift, 0.0)
    have = known.astype(np.float64)
    for _ in range(iterations):
        s, c = A @ (val * have), A @ have
        new = ~known & (c > 0)
        val[new] = s[new] / c[new]
        have[new] = 1.0
    return val

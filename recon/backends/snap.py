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

:func:`snap_mesh` keeps the two sheets apart, which the points alone do not: frames of the two
sides tracked ~1 mm apart put the inner side's points beyond the outer's on a 0.9 mm wall, and
moves of 1-3 mm along noisy normals fold a 1 mm mesh (the YCB bowl's snapped surface crossed
itself on 16 % of its area). The move directions are smoothed (:func:`smooth_normals`), no vertex
passes the medial surface between it and the mesh across from it (:func:`wall_room`), and the
shifts are taken back where the moved mesh still crosses itself (:func:`undo_crossings`).
Frames: O object, C camera. Units: m.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from recon.backends import FusionInput, frame_points_O
from recon.crossing import vertex_adjacency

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
    normal_rings: int = 8
    """The direction each vertex moves along: the mesh's area-weighted face normals, averaged
    over this many rings of neighbours (0: the ``normals`` given, the TSDF gradient's). On a wall
    two voxels thick the gradient's normals are noisy (5 % of the YCB bowl's vertices more than
    38° from the faces'), and moves of 1-3 mm along them folded the 1 mm mesh: 127k crossing
    edges and 27k flipped faces of 230k; averaged over 8 rings, 21k and 5.9k."""
    medial_gap_m: float = 0.0003
    """Each vertex stops this far (m, in all) short of the medial surface between it and the mesh
    across from it along its normal (:func:`wall_room`): the two sheets of a thin wall move toward
    each other by at most half their distance less half this, so they keep at least this apart
    and never pass each other (the YCB bowl's, 0.9 mm apart, crossed on 16 % of the area where
    the two sides' points, from frames tracked ~1 mm apart, overlap)."""
    repair_rounds: int = 8
    """Rounds of :func:`undo_crossings` after the snap: the shifts of the vertices around edges
    that pass through a triangle are halved (zeroed in the last round)."""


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
        dist, j = tree.query(
            v, k=min(cfg.neighbours, len(points)), distance_upper_bound=cfg.radius_m, workers=-1
        )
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
) -> tuple[F64, dict[str, int]]:
    """:func:`snap_to_points` on the ``movable`` vertices of a mesh, the shifts then spread
    (:func:`spread_shifts`, ``cfg.spread_iterations``) to movable vertices too sparsely seen to
    move on their own (a thickened wall seen at grazing angles), held on their own side of the
    medial surface (:func:`wall_room`, ``cfg.medial_gap_m``) and taken back where the moved
    surface still crosses itself (:func:`undo_crossings`). Returns the vertices and counts: moved
    on their own (``snapped``), shifts shortened at the medial surface (``medial_limited``), and
    vertices whose shift :func:`undo_crossings` reduced (``crossing_reduced``) or could not clear
    (``crossing_left``)."""
    V = np.asarray(verts, np.float64)
    F = np.asarray(faces, np.int64)
    n = np.asarray(normals, np.float64)
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    if cfg.normal_rings > 0:
        n = smooth_normals(V, F, cfg.normal_rings, n)
    idx = np.flatnonzero(movable)
    moved_v, moved = snap_to_points(V[idx], n[idx], points, views, cfg)
    shift = np.zeros(len(V))
    shift[idx] = np.einsum("ij,ij->i", moved_v - V[idx], n[idx])
    known = np.zeros(len(V), bool)
    known[idx[moved]] = True
    if cfg.spread_iterations > 0:
        shift = spread_shifts(len(V), F, shift, known | ~movable, cfg.spread_iterations)
    shift[~movable] = 0.0
    go = np.flatnonzero(shift != 0.0)
    limited = 0
    if len(go):
        room_in, room_out = wall_room(V, F, n, go)
        lo = -np.maximum(0.5 * (room_in - cfg.medial_gap_m), 0.0)
        hi = np.maximum(0.5 * (room_out - cfg.medial_gap_m), 0.0)
        clipped = np.clip(shift[go], lo, hi)
        limited = int((clipped != shift[go]).sum())
        shift[go] = clipped
    shift, reduced, left = undo_crossings(V, F, n, shift, cfg.repair_rounds)
    counts = {
        "snapped": int(moved.sum()),
        "medial_limited": limited,
        "crossing_reduced": reduced,
        "crossing_left": left,
    }
    return V + shift[:, None] * n, counts


def smooth_normals(verts: F64, faces: NDArray[np.int64], rings: int, like: F64) -> F64:
    """(V, 3) unit vertex normals: the area-weighted normals of the faces around each vertex,
    averaged ``rings`` times with its neighbours' (over the mesh's edges), turned to agree with
    ``like`` (the outward normals given) on the whole (the winding's sign is not assumed)."""
    V = np.asarray(verts, np.float64)
    F = np.asarray(faces, np.int64)
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    m = np.zeros_like(V)
    for k in range(3):
        np.add.at(m, F[:, k], fn)
    A = vertex_adjacency(len(V), F)
    for _ in range(rings):
        m = m / np.maximum(np.linalg.norm(m, axis=1, keepdims=True), 1e-12)
        m = m + A @ m
    m = m / np.maximum(np.linalg.norm(m, axis=1, keepdims=True), 1e-12)
    if np.einsum("ij,ij->", m, like) < 0:
        m = -m
    return m


def wall_room(
    verts: F64, faces: NDArray[np.int64], normals: F64, which: NDArray[np.int64]
) -> tuple[F64, F64]:
    """For the vertices ``which``: the distance (m) along ``-normals`` (into the solid) and along
    ``+normals`` to the first triangle of the mesh that does not hold the vertex (inf where the
    ray leaves the mesh). On a thin wall, the distance in is the wall's thickness at the vertex;
    half of it is the medial surface."""
    from recon.crossing import raycasting_scene, tensor

    V = np.asarray(verts, np.float64)
    F = np.asarray(faces, np.int64)
    scene, c = raycasting_scene(V, F)
    w = np.asarray(which, np.int64)
    out = []
    for sign in (-1.0, 1.0):
        rays = np.concatenate([V[w] - c, sign * normals[w]], axis=1)
        hit = scene.list_intersections(tensor(rays))
        t = hit["t_hit"].numpy().astype(np.float64)
        ray = hit["ray_ids"].numpy().astype(np.int64)
        prim = hit["primitive_ids"].numpy().astype(np.int64)
        other = (t > 0) & ~(F[prim] == w[ray, None]).any(axis=1)
        room = np.full(len(w), np.inf)
        np.minimum.at(room, ray[other], t[other])
        out.append(room)
    return out[0], out[1]


def undo_crossings(
    verts: F64, faces: NDArray[np.int64], normals: F64, shift: F64, rounds: int
) -> tuple[F64, int, int]:
    """``shift`` (V,) along ``normals`` reduced until the moved mesh no longer crosses itself
    (:func:`recon.crossing.crossing_pairs`): in each of ``rounds`` rounds the shifts of the
    vertices of crossing edges and of the triangles they pass through, and of those vertices'
    neighbours, are halved (zeroed in the last round; the unmoved surface, marching cubes', does
    not cross itself). Returns the shifts, how many vertices had theirs reduced, and how many
    crossing vertices with a shift were left after the last round.

    After the first round only the edges that can reach a triangle around a vertex whose shift
    changed are cast again (:func:`_edges_near`), with those whose earlier crossing was through
    such a triangle: the others cross the same triangles as before (on the YCB bowl's 224k faces,
    9 full checks took 4-7 s; the 8 re-checks now cast 52 % of the edges down to 0.4 %,
    443k casts in all where the cells around the changed vertices took 1.23M)."""
    from recon.crossing import crossing_pairs, unique_edges

    s = np.array(shift, np.float64)
    V0 = np.asarray(verts, np.float64)
    F = np.asarray(faces, np.int64)
    touched = np.zeros(len(s), bool)
    if rounds <= 0 or not np.any(s):
        return s, 0, 0
    ring = vertex_adjacency(len(s), F)
    E = unique_edges(F)
    pe, pf = np.zeros(0, np.int64), np.zeros(0, np.int64)
    changed: NDArray[np.bool_] | None = None
    c0 = V0.mean(axis=0)

    def bad_now() -> NDArray[np.bool_]:
        nonlocal pe, pf
        V = V0 + s[:, None] * normals
        if changed is None:
            pe, pf = crossing_pairs(V, F, E, center=c0)
        else:
            near = _edges_near(V, E, F, changed)
            near[pe[changed[F[pf]].any(axis=1)]] = True  # pairs through a triangle that moved
            keep = ~near[pe]
            ids = np.flatnonzero(near)
            e2, f2 = crossing_pairs(V, F, E[ids], center=c0)
            pe, pf = np.concatenate([pe[keep], ids[e2]]), np.concatenate([pf[keep], f2])
        out = np.zeros(len(s), bool)
        out[E[pe].ravel()] = True
        out[F[pf].ravel()] = True
        return out & (s != 0)

    for r in range(rounds):
        bad = bad_now()
        if not bad.any():
            return s, int(touched.sum()), 0
        bad |= (ring @ bad.astype(np.float64)) > 0
        bad &= s != 0
        s[bad] = 0.0 if r == rounds - 1 else 0.5 * s[bad]
        changed = bad
        touched |= bad
    left = bad_now()
    return s, int(touched.sum()), int(left.sum())


def _edges_near(
    V: F64, E: NDArray[np.int64], F: NDArray[np.int64], moved: NDArray[np.bool_]
) -> NDArray[np.bool_]:
    """(E,) mask of the edges that can pass through a triangle holding a ``moved`` vertex (V,), at
    the positions ``V``, or that hold one: the midpoint lies within half the edge's length plus
    the longest edge of those triangles of a moved vertex (a segment through a triangle passes
    within the triangle's longest edge of each of its corners)."""
    which = np.flatnonzero(moved)
    if len(which) == 0 or len(E) == 0:
        return np.zeros(len(E), bool)
    tri = V[F[moved[F].any(axis=1)]]
    reach = float(np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(initial=0.0))
    a, b = V[E[:, 0]], V[E[:, 1]]
    bound = (0.5 * np.linalg.norm(b - a, axis=1) + reach) * (1 + 1e-9)
    dist, _ = cKDTree(V[which]).query(0.5 * (a + b), distance_upper_bound=float(bound.max()))
    return np.asarray(dist <= bound)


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
    A = vertex_adjacency(n_vertices, faces)
    val = np.where(known, shift, 0.0)
    have = known.astype(np.float64)
    for _ in range(iterations):
        s, c = A @ (val * have), A @ have
        new = ~known & (c > 0)
        val[new] = s[new] / c[new]
        have[new] = 1.0
    return val

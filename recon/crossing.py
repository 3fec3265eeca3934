"""Where a closed triangle mesh crosses itself, fast enough for a mesh of a few hundred thousand faces.

Two triangles that cross (not coplanar) meet along a segment whose ends lie where an edge of
one passes through the other, so every crossing shows as an edge that passes through a triangle
it does not belong to. :func:`crossing_edges` casts each edge as a ray (Open3D's Embree
``RaycastingScene``) from just after its first vertex to just before its second and reports the
edges that hit a triangle on the way. Open3D's exact pairwise test
(:func:`recon.inertia.self_intersection_area`, the asset stage's) tests every pair of bounding
boxes: ~2 s at 16k faces, minutes at the 190k faces of a thin wall fused at 1 mm; this is ~0.2 s.
Hits on a triangle that shares a vertex with the edge are left out, as the exact test leaves out
pairs of triangles that share one. Units: those of the vertices.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


def raycasting_scene(vertices: F64, faces: NDArray[np.int64], center: F64 | None = None) -> tuple[Any, F64]:
    """An Open3D ``RaycastingScene`` of the mesh, in coordinates less ``center`` (default their mean;
    float32 then keeps ~1e-8 of the extent), and that centre: rays and points given to it must be
    shifted by it too."""
    import open3d as o3d

    V = np.asarray(vertices, np.float64)
    c = np.asarray(center, np.float64) if center is not None else V.mean(axis=0) if len(V) else np.zeros(3)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(tensor(V - c), tensor(np.asarray(faces, np.int64), np.uint32))
    return scene, c


def tensor(a: NDArray[Any], dtype: type = np.float32) -> Any:
    """``a`` as an Open3D tensor of ``dtype``."""
    import open3d as o3d

    return o3d.core.Tensor(np.ascontiguousarray(a, dtype=dtype))  # type: ignore[call-overload]


def unique_edges(faces: NDArray[np.int64]) -> NDArray[np.int64]:
    """(E, 2) the mesh's undirected edges, each once (lower vertex index first)."""
    f = np.asarray(faces, np.int64)
    if len(f) == 0:
        return np.zeros((0, 2), np.int64)
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    m = int(e.max()) + 1
    # sorted 1-D keys: np.unique(axis=0) took 1.1 s on the YCB bowl's 230k faces, and numpy 2.4's
    # np.unique of 1-D values (hashed) 0.6 s; a sort takes 15 ms
    key = np.sort(e[:, 0] * m + e[:, 1])
    key = key[np.r_[True, key[1:] != key[:-1]]]
    return np.stack([key // m, key % m], axis=1)


def crossing_edges(
    vertices: F64,
    faces: NDArray[np.int64],
    end_gap: float = 1e-3,
    inside: float = 1e-4,
    min_sine: float = 1e-3,
    edges: NDArray[np.int64] | None = None,
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Every (edge, triangle) pair of the mesh where the edge passes through a triangle that does
    not hold either of its vertices.

    Returns ``(edges (C, 2) vertex indices, faces (C,) indices into ``faces``)``; an edge appears
    once per triangle it passes through. Each edge is cast from ``end_gap`` of its length after
    its first vertex to ``end_gap`` before its second; a hit counts where all three barycentric
    coordinates exceed ``inside`` (through the triangle, not along its border) and the edge is not
    in the triangle's plane (the sine of its angle to the plane above ``min_sine``). ``edges``:
    :func:`unique_edges` of ``faces`` where the caller already has them (they depend on the faces only).
    """
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    if len(F) == 0:
        return np.zeros((0, 2), np.int64), np.zeros(0, np.int64)
    E = unique_edges(F) if edges is None else np.asarray(edges, np.int64)
    which, prim = crossing_pairs(V, F, E, end_gap, inside, min_sine)
    return E[which], prim


def crossing_pairs(
    vertices: F64,
    faces: NDArray[np.int64],
    edges: NDArray[np.int64],
    end_gap: float = 1e-3,
    inside: float = 1e-4,
    min_sine: float = 1e-3,
    center: F64 | None = None,
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """:func:`crossing_edges` for the given ``edges`` (E, 2) only (each cast through the whole
    mesh): (indices into ``edges``, indices into ``faces``) of the crossing pairs. ``center``: that
    of :func:`raycasting_scene`; a caller that casts the same mesh again after moving some vertices
    passes a fixed one, so the pairs it does not move come out the same (in float32, an edge that
    grazes a triangle's corner can flip with the shift)."""
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    E = np.asarray(edges, np.int64).reshape(-1, 2)
    if len(F) == 0 or len(E) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    scene, c = raycasting_scene(V, F, center)
    Vc = V - c
    a, b = Vc[E[:, 0]], Vc[E[:, 1]]
    d = b - a
    rays = np.concatenate([a + end_gap * d, (1.0 - 2.0 * end_gap) * d], axis=1).astype(np.float32)
    # list only the rays that hit something before their end: Embree lists every hit along the
    # whole line (5 per edge on the YCB bowl, 1.8M), the occlusion test stops at t = 1 and
    # leaves about a third (most of them graze the edge's own triangles)
    cast = np.flatnonzero(scene.test_occlusions(tensor(rays), tnear=0.0, tfar=1.0).numpy())
    hit = scene.list_intersections(tensor(rays[cast]))
    t = hit["t_hit"].numpy()
    ray = cast[hit["ray_ids"].numpy().astype(np.int64)]
    prim = hit["primitive_ids"].numpy().astype(np.int64)
    uv = hit["primitive_uvs"].numpy()
    # through the triangle's inside: a ray that only touches its border (an edge lying on a
    # grid plane of marching cubes, through another triangle's vertex) is not a crossing
    bary = np.stack([uv[:, 0], uv[:, 1], 1.0 - uv[:, 0] - uv[:, 1]], axis=1)
    keep = (t > 0.0) & (t < 1.0) & (bary.min(axis=1) > inside)
    ray, prim = ray[keep], prim[keep]
    # a ray along its edge grazes the triangles at the edge's ends (float32): those do not count,
    # nor do triangles the edge lies in the plane of (in float32 a ray in a triangle's plane, as
    # marching cubes' edges on one grid plane are, can report a hit anywhere along it)
    tri = F[prim]
    own = (tri == E[ray, 0:1]).any(axis=1) | (tri == E[ray, 1:2]).any(axis=1)
    fn = np.cross(V[tri[:, 1]] - V[tri[:, 0]], V[tri[:, 2]] - V[tri[:, 0]])
    de = d[ray]
    sin = np.abs(np.einsum("ij,ij->i", fn, de)) / np.maximum(
        np.linalg.norm(fn, axis=1) * np.linalg.norm(de, axis=1), 1e-300
    )
    ok = ~own & (sin > min_sine)
    return ray[ok], prim[ok]


def crossing_vertices(
    vertices: F64, faces: NDArray[np.int64], edges: NDArray[np.int64] | None = None
) -> NDArray[np.bool_]:
    """(V,) True on the vertices of the edges that pass through a triangle and of the triangles
    they pass through (:func:`crossing_edges`; ``edges`` as there)."""
    E, f = crossing_edges(vertices, faces, edges=edges)
    out = np.zeros(len(vertices), bool)
    out[E.ravel()] = True
    out[np.asarray(faces, np.int64)[f].ravel()] = True
    return out


def crossing_area_fraction(vertices: F64, faces: NDArray[np.int64]) -> float:
    """Share of the surface area held by the triangles involved in a crossing (each crossing edge's
    two triangles and the triangle it passes through; :func:`crossing_edges`): the asset stage's
    figure (:func:`recon.inertia.self_intersection_area`, which it refuses at
    :data:`recon.inertia.MINOR_INTERSECTION_AREA`), from above."""
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    E, hit = crossing_edges(V, F)
    if len(E) == 0:
        return 0.0
    area = 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
    # faces holding a crossing edge: both its vertices among the face's
    flagged = np.zeros(len(F), bool)
    flagged[hit] = True
    key = np.sort(E, axis=1)
    fe = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    on = _rows_in(fe, key)
    flagged[np.tile(np.arange(len(F)), 3)[on]] = True
    return float(area[flagged].sum() / max(float(area.sum()), 1e-300))


def _rows_in(a: NDArray[np.int64], b: NDArray[np.int64]) -> NDArray[np.bool_]:
    """Mask of the rows of ``a`` (N, 2) that occur in ``b`` (M, 2) (non-negative integers)."""
    m = int(max(a.max(initial=0), b.max(initial=0))) + 1
    return np.isin(a[:, 0] * m + a[:, 1], b[:, 0] * m + b[:, 1])


def vertex_adjacency(n_vertices: int, faces: NDArray[np.int64]) -> Any:
    """(V, V) scipy CSR vertex adjacency over the mesh's edges, both directions, entries 1."""
    from scipy.sparse import coo_matrix

    e = unique_edges(faces)
    e = np.concatenate([e, e[:, ::-1]])
    return coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n_vertices, n_vertices)).tocsr()


def untangle(
    vertices: F64, faces: NDArray[np.int64], rounds: int = 6, rings: int = 2, passes: int = 3
) -> tuple[F64, int]:
    """Vertices moved so the mesh stops crossing itself where it folded locally (a decimation's
    collapse across a thin wall): in each of up to ``rounds`` rounds the vertices of crossing edges
    and triangles (:func:`crossing_vertices`), grown by ``rings`` rings, take ``passes`` steps
    halfway to their neighbours' mean; the rest stay. Returns the vertices and how many moved.
    (The YCB bowl decimated to 20k faces: 0.055 % of the area crossing, 326 vertices, clean after
    two rounds, 0.3 s.)"""
    V = np.array(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    A = vertex_adjacency(len(V), F)
    deg = np.maximum(np.asarray(A.sum(axis=1)).ravel(), 1.0)
    E = unique_edges(F)
    moved = np.zeros(len(V), bool)
    for _ in range(rounds):
        bad = crossing_vertices(V, F, E)
        if not bad.any():
            break
        for _ in range(rings):
            bad |= (A @ bad.astype(np.float64)) > 0
        rows = np.flatnonzero(bad)
        for _ in range(passes):
            V[rows] = 0.5 * V[rows] + 0.5 * (A[rows] @ V) / deg[rows, None]
        moved |= bad
    return V, int(moved.sum())

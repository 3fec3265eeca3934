"""Decimation to a target face count that keeps a closed mesh closed and manifold.

Quadric edge collapse (fast-simplification) places vertices well but does not check the link
condition: on a thin wall (a bowl's, 1 mm, two sheets a voxel apart) it collapses edges across
the sheets and leaves hundreds of non-manifold edges, and the mesh step then kept the full
surface (115k faces; the texture step took 128 s). :func:`decimate` tries, in order, until one
result passes ``check`` (watertight, consistently wound, manifold):

1. fast-simplification's quadric collapse to the target (the best surface where it stays manifold);
2. Open3D's quadric collapse to the target (on the YCB bowl at a 1 mm voxel, 186k -> 20k faces,
   it stayed closed and manifold where fast-simplification left 847 doubled faces and 1264
   edges shared by four faces; decimation error 0.27 vs 0.29 mm mean);
3. the same two at 1.5x and 2.5x the target;
4. manifold3d's simplification, which only makes collapses that keep a manifold (it stalls
   above the target on fine meshes: 186k -> 63k at any tolerance);

and keeps the full mesh only where all fail. Units: metres.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import trimesh

Check = Callable[[trimesh.Trimesh], bool]
Repair = Callable[[trimesh.Trimesh], trimesh.Trimesh]


def quadric(mesh: trimesh.Trimesh, target: int) -> trimesh.Trimesh:
    """fast-simplification's quadric collapse of ``mesh`` to about ``target`` faces (no checks)."""
    import fast_simplification

    reduction = max(0.0, min(0.99, 1.0 - target / max(len(mesh.faces), 1)))
    v, f = fast_simplification.simplify(
        np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces, np.int32), target_reduction=reduction
    )
    return trimesh.Trimesh(np.asarray(v, np.float64), np.asarray(f, np.int64), process=False)


def _to_manifold(mesh: trimesh.Trimesh) -> Any:
    import manifold3d

    m = manifold3d.Manifold(
        manifold3d.Mesh(
            vert_properties=np.asarray(mesh.vertices, np.float32), tri_verts=np.asarray(mesh.faces, np.uint32)
        )
    )
    if m.status() != manifold3d.Error.NoError or m.is_empty():
        raise ValueError(f"not a manifold ({m.status()})")
    return m


def _from_manifold(m: Any) -> trimesh.Trimesh:
    out = m.to_mesh()
    return trimesh.Trimesh(
        np.asarray(out.vert_properties, np.float64)[:, :3], np.asarray(out.tri_verts, np.int64), process=False
    )


def manifold_simplify(
    mesh: trimesh.Trimesh, target: int, tolerance_faces: float = 0.15, max_tries: int = 12
) -> trimesh.Trimesh | None:
    """manifold3d's topology-preserving simplification of a manifold ``mesh`` to about ``target``
    faces: its tolerance (m) bisected on a log scale until the count is within ``tolerance_faces``
    of ``target`` (or at most it, after ``max_tries``). None where manifold3d refuses the mesh."""
    try:
        m = _to_manifold(mesh)
    except ValueError:
        return None
    extent = float(np.max(mesh.extents))
    lo, hi = 1e-7 * extent, 0.05 * extent
    best: trimesh.Trimesh | None = None
    for _ in range(max_tries):
        tol = float(np.sqrt(lo * hi))
        cand = m.simplify(tol)
        n = cand.num_tri()
        if n > target:
            lo = tol
        else:
            hi = tol
            best = _from_manifold(cand)
        if abs(n - target) <= tolerance_faces * target:
            return _from_manifold(cand)
    return best


def quadric_open3d(mesh: trimesh.Trimesh, target: int) -> trimesh.Trimesh:
    """Open3D's quadric collapse of ``mesh`` to ``target`` faces (no checks; slower than
    fast-simplification, ~3 s on 190k faces, but on the thin walls seen it stays manifold)."""
    import open3d as o3d

    om = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(mesh.vertices, np.float64)),
        o3d.utility.Vector3iVector(np.asarray(mesh.faces, np.int32)),
    )
    s = om.simplify_quadric_decimation(int(target))
    return trimesh.Trimesh(np.asarray(s.vertices), np.asarray(s.triangles, np.int64), process=False)


def decimate(
    mesh: trimesh.Trimesh,
    target: int,
    check: Check,
    repair: Repair,
    scales: tuple[float, ...] = (1.0, 1.5, 2.5),
    use_manifold: bool = True,
    open3d: bool = True,
) -> tuple[trimesh.Trimesh, dict[str, Any]]:
    """``mesh`` (closed, manifold) decimated to about ``target`` faces, each candidate passed
    through ``repair`` (merge, orient, separate pinches) and kept only where ``check`` holds;
    the info names the method that won. The mesh itself where it is already small enough.
    ``scales``: the multiples of ``target`` tried by both quadric methods, in order (``open3d``
    False: fast-simplification's only); ``use_manifold``: then manifold3d's simplification."""
    n0 = len(mesh.faces)
    if target <= 0 or n0 <= target:
        return mesh, {"decimated": False}

    def attempt(make: Callable[[], trimesh.Trimesh | None]) -> trimesh.Trimesh | None:
        try:
            cand = make()
        except Exception:  # a library that refuses its input: the next method
            return None
        if cand is None or len(cand.faces) == 0:
            return None
        cand = repair(cand)
        return cand if check(cand) else None

    tried: list[str] = []
    methods: list[tuple[str, Callable[[], trimesh.Trimesh | None]]] = []
    for extra in scales:
        n = int(extra * target)
        sfx = "" if extra == 1.0 else f"_{extra}x"
        methods.append((f"quadric{sfx}", lambda n=n: quadric(mesh, n)))  # type: ignore[misc]
        if open3d:
            methods.append((f"quadric_open3d{sfx}", lambda n=n: quadric_open3d(mesh, n)))  # type: ignore[misc]
    if use_manifold:
        methods.append(("manifold", lambda: manifold_simplify(mesh, target)))
    for name, make in methods:
        got = attempt(make)
        if got is not None:
            return got, {
                "decimated": True,
                "method": name,
                "failed": tried,
                "reduction": 1 - len(got.faces) / n0,
            }
        tried.append(name)
    return mesh, {
        "decimated": False,
        "failed": tried,
        "reason": "every decimation broke a check; kept the full mesh",
    }

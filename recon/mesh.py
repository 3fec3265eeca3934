"""From a backend's raw surface to a clean, closed, decimated mesh in a canonical frame.

Steps: merge duplicate vertices, keep the largest connected component, close holes,
orient faces outwards, decimate to a target face count (:mod:`recon.decimate`: quadric
error, else a topology-preserving simplification) and check the result: watertight,
consistently wound, edge- and vertex-manifold (manifold3d accepts it) with a positive volume.
A decimation that breaks any check is not used. The canonical object frame O' has its origin at the
mesh's volume centroid and its axes parallel to the tracking frame O (the frame of the
first grasp's ``X_GO`` estimate); ``X_OO'`` is returned. Units: metres.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from robot.errors import MeshError

F64 = NDArray[np.float64]


@dataclass
class MeshConfig:
    """Settings of :func:`build_mesh`."""

    target_faces: int = 20000
    """Decimate to about this many triangles (0 keeps all)."""
    keep_largest: bool = True
    """Keep only the largest connected component."""
    smooth_iterations: int = 0
    """Taubin smoothing passes before decimation (0 = none)."""
    max_crossing_area: float = 5e-4
    """Where the full mesh's share of the area on triangles that cross the surface
    (:func:`recon.crossing.crossing_area_fraction`) is below this, a decimation is kept only if its
    share stays below this too (:func:`_decimate_uncrossed`). The asset stage refuses 1e-3
    (:data:`recon.inertia.MINOR_INTERSECTION_AREA`); on the YCB bowl's 1 mm wall quadric collapse
    made the two sides cross on 0.9 % of the area at 20k faces, 0.2 % at 50k."""
    crossing_smooth_iterations: int = 10
    """Taubin passes on the full mesh before a second decimation, where the first crosses itself:
    a thin wall's noise (the snapped YCB bowl's) is what the collapses fold across the other side
    (after 10 passes, 0.01 % at 50k faces)."""


@dataclass
class MeshResult:
    """The finished mesh and the checks it passed."""

    mesh: trimesh.Trimesh
    """Closed triangle mesh in the canonical frame O' (m)."""
    vertex_observed: NDArray[np.bool_]
    """(V,) True where the vertex lies on observed surface, False on closed-up unseen space."""
    X_OOc: F64
    """Pose of the canonical frame O' in the tracking frame O (a translation to the centroid)."""
    checks: dict[str, Any] = field(default_factory=dict)
    """Watertight, winding, manifold, volume, faces before/after decimation."""


def load_mesh(path: Path | str) -> trimesh.Trimesh:
    """A triangle mesh from a file (scenes concatenated); MeshError when it holds no triangles."""
    p = Path(path)
    if not p.is_file():
        raise MeshError(f"{p}: mesh file does not exist")
    m = trimesh.load(p, force="mesh", process=False)
    if not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0:
        raise MeshError(f"{p}: holds no triangles")
    return m


def mesh_checks(mesh: trimesh.Trimesh) -> dict[str, Any]:
    """Watertight / winding / manifold (manifold3d) / volume of a mesh, checked not assumed."""
    out: dict[str, Any] = {
        "watertight": bool(mesh.is_watertight),
        "winding_consistent": bool(mesh.is_winding_consistent),
        "faces": len(mesh.faces),
        "vertices": len(mesh.vertices),
    }
    try:
        import manifold3d

        m = manifold3d.Manifold(
            manifold3d.Mesh(
                vert_properties=np.asarray(mesh.vertices, np.float32),
                tri_verts=np.asarray(mesh.faces, np.uint32),
            )
        )
        out["manifold"] = m.status() == manifold3d.Error.NoError and not m.is_empty()
    except Exception as exc:
        out["manifold"] = False
        out["manifold_error"] = str(exc)
    out["volume_m3"] = float(mesh.volume) if out["watertight"] else None
    # a reader that merges vertices by position (OBJ with UV seams, the asset step) must get the
    # same closed surface: no two distinct vertices may share a position
    out["positions_unique"] = _coincident(mesh).size == 0
    out["ok"] = bool(
        out["watertight"]
        and out["winding_consistent"]
        and out["manifold"]
        and out["positions_unique"]
        and (out["volume_m3"] or 0) > 0
    )
    return out


def _coincident(mesh: trimesh.Trimesh) -> NDArray[np.int64]:
    """Indices of vertices that share their position (to 1 nm) with an earlier vertex."""
    first, _ = trimesh.grouping.unique_rows(np.asarray(mesh.vertices), digits=9, keep_order=True)
    dup = np.ones(len(mesh.vertices), dtype=bool)
    dup[np.asarray(first, dtype=np.int64)] = False
    return np.flatnonzero(dup).astype(np.int64)


def _separate_coincident(mesh: trimesh.Trimesh, step_m: float = 2e-6) -> trimesh.Trimesh:
    """Move each vertex that shares a position with another (a pinch left by decimation) ``step_m``
    toward the centroid of its own neighbours, so that merging by position keeps the topology."""
    dup = _coincident(mesh)
    if dup.size == 0:
        return mesh
    v = np.array(mesh.vertices, dtype=np.float64)
    nb = mesh.vertex_neighbors
    for i in dup:  # a handful of vertices, not a hot path
        d = v[list(nb[i])].mean(axis=0) - v[i] if len(nb[i]) else np.array([step_m, 0.0, 0.0])
        v[i] += step_m * d / max(float(np.linalg.norm(d)), 1e-12)
    return trimesh.Trimesh(v, np.asarray(mesh.faces), process=False)


def _via_manifold(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Round trip through manifold3d (drops duplicate and folded faces); the input when it refuses."""
    import manifold3d

    try:
        M = manifold3d.Manifold(
            manifold3d.Mesh(
                vert_properties=np.asarray(mesh.vertices, np.float32),
                tri_verts=np.asarray(mesh.faces, np.uint32),
            )
        )
    except Exception:
        return mesh
    if M.status() != manifold3d.Error.NoError or M.is_empty():
        return mesh
    out = M.to_mesh()
    return trimesh.Trimesh(
        np.asarray(out.vert_properties, np.float64)[:, :3], np.asarray(out.tri_verts, np.int64), process=False
    )


def _close(mesh: trimesh.Trimesh, keep_largest: bool) -> trimesh.Trimesh:
    mesh.merge_vertices()
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.remove_unreferenced_vertices()
    if keep_largest:
        parts = mesh.split(only_watertight=False)
        if len(parts) > 1:
            mesh = max(parts, key=lambda p: len(p.faces))
    if not mesh.is_watertight:
        trimesh.repair.fill_holes(mesh)
    if not mesh.is_watertight:
        mesh = _fan_fill(mesh)
    _orient(mesh)
    if not mesh.is_watertight:
        mesh = _via_manifold(mesh)
        _orient(mesh)
    return mesh


def _fan_fill(mesh: trimesh.Trimesh, max_edges: int = 64) -> trimesh.Trimesh:
    """Close each boundary loop of at most ``max_edges`` edges with a fan around a new vertex at
    its centroid (``fill_holes`` only closes triangles and quads; marching cubes on a thin wall
    leaves the odd hexagon). Each open edge (a, b), as its face has it, gets the face (b, a, c)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    e = np.asarray(mesh.edges)
    key = np.sort(e, axis=1)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    open_e = e[cnt[inv.ravel()] == 1]
    if len(open_e) == 0:
        return mesh
    nv = len(mesh.vertices)
    g = coo_matrix((np.ones(len(open_e)), (open_e[:, 0], open_e[:, 1])), shape=(nv, nv))
    _, lab = connected_components(g, directed=False)
    loop = lab[open_e[:, 0]]
    ids, loop_idx, sizes = np.unique(loop, return_inverse=True, return_counts=True)
    small = sizes[loop_idx] <= max_edges
    if not small.any():
        return mesh
    V = np.asarray(mesh.vertices)
    sums = [np.bincount(loop_idx, weights=V[open_e[:, 0], k], minlength=len(ids)) for k in range(3)]
    centres = np.stack(sums, 1) / sizes[:, None].astype(np.float64)
    new_v = nv + loop_idx[small]  # one new vertex per loop (unused ones are dropped below)
    faces = np.concatenate([np.asarray(mesh.faces), np.stack([open_e[small, 1], open_e[small, 0], new_v], 1)])
    out = trimesh.Trimesh(np.concatenate([V, centres]), faces, process=False)
    out.remove_unreferenced_vertices()
    return out


def _orient(mesh: trimesh.Trimesh) -> None:
    """Consistent winding, normals outward. Marching cubes and the decimation keep a consistent
    winding, so the (slow: ~3 s per call on 100k faces) traversal of ``fix_winding`` runs only
    where the check fails; the inversion test (signed volume) is cheap."""
    if not mesh.is_winding_consistent:
        trimesh.repair.fix_winding(mesh)
    trimesh.repair.fix_inversion(mesh)


def _decimate(
    mesh: trimesh.Trimesh,
    target: int,
    max_crossing_area: float = np.inf,
    scales: tuple[float, ...] = (1.0, 1.5, 2.5),
    use_manifold: bool = True,
    open3d: bool = True,
) -> tuple[trimesh.Trimesh, dict[str, Any]]:
    """:func:`recon.decimate.decimate` with this module's repair (close, orient, separate pinches;
    with a finite ``max_crossing_area``, :func:`recon.crossing.untangle` too) and checks
    (:func:`mesh_checks`, and a crossing area below ``max_crossing_area``)."""
    from recon.crossing import crossing_area_fraction, untangle
    from recon.decimate import decimate

    def repair(m: trimesh.Trimesh) -> trimesh.Trimesh:
        m = _separate_coincident(_close(m, True))
        if not np.isinf(max_crossing_area):  # a local fold of the collapse smoothed out
            m.vertices = untangle(m.vertices, m.faces)[0]
        return m

    def check(m: trimesh.Trimesh) -> bool:
        if not mesh_checks(m)["ok"]:
            return False
        return bool(
            np.isinf(max_crossing_area) or crossing_area_fraction(m.vertices, m.faces) < max_crossing_area
        )

    return decimate(
        mesh,
        target,
        check=check,
        repair=repair,
        scales=scales,
        use_manifold=use_manifold,
        open3d=open3d,
    )


def _decimate_uncrossed(
    full: trimesh.Trimesh, c: MeshConfig, crossing_before: float
) -> tuple[trimesh.Trimesh, dict[str, Any]]:
    """The decimation :func:`build_mesh` keeps. A full mesh that crosses itself on less than
    ``c.max_crossing_area`` of its area must decimate below that too: first fast-simplification's
    quadric at the target; where it crosses (a thin wall), both quadric methods after
    ``c.crossing_smooth_iterations`` Taubin passes at 1x, 1.5x and 2.5x the target, then manifold3d;
    where everything crosses, the decimation without the limit (as for a full mesh that already
    crosses). (Open3D's quadric on the unsmoothed thin wall crossed as often and took 3 s.)"""
    if crossing_before >= c.max_crossing_area:
        return _decimate(full, c.target_faces)
    mesh, dec = _decimate(
        full, c.target_faces, c.max_crossing_area, scales=(1.0,), use_manifold=False, open3d=False
    )
    if dec.get("decimated") or len(full.faces) <= c.target_faces:
        return mesh, dec
    tried = list(dec.get("failed", []))
    if c.crossing_smooth_iterations > 0:
        smooth = full.copy()
        trimesh.smoothing.filter_taubin(smooth, iterations=c.crossing_smooth_iterations)
        if mesh_checks(smooth)["ok"]:
            mesh, dec = _decimate(smooth, c.target_faces, c.max_crossing_area)
            if dec.get("decimated"):
                dec["failed"] = tried + list(dec.get("failed", []))
                dec["smoothed_before_decimation"] = c.crossing_smooth_iterations
                return mesh, dec
            tried += [f"smoothed_{n}" for n in dec.get("failed", [])]
    mesh, dec = _decimate(full, c.target_faces)
    dec["crossing_limit_failed"] = tried
    return mesh, dec


def build_mesh(
    vertices: F64,
    faces: NDArray[np.int64],
    vertex_observed: NDArray[np.bool_],
    config: MeshConfig | None = None,
) -> MeshResult:
    """Clean, close, decimate and check a raw surface in O; raise MeshError if it cannot be closed."""
    c = config or MeshConfig()
    if len(faces) == 0:
        raise MeshError("mesh: the backend produced no triangles")
    raw = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces, np.int64), process=False)
    mesh = _close(raw, c.keep_largest)
    if c.smooth_iterations > 0:
        trimesh.smoothing.filter_taubin(mesh, iterations=c.smooth_iterations)
    mesh = _separate_coincident(mesh)
    before = mesh_checks(mesh)
    if not before["ok"]:
        raise MeshError(f"mesh: the fused surface is not closed and manifold after repair ({before})")
    full = mesh
    from recon.crossing import crossing_area_fraction

    crossing_before = crossing_area_fraction(mesh.vertices, mesh.faces)
    mesh, dec = _decimate_uncrossed(mesh, c, crossing_before)
    if dec.get("decimated"):
        # decimated surface -> dense samples of the full one (includes a ~0.1 mm sampling floor)
        dense = trimesh.sample.sample_surface(full, 200000, seed=0)[0]
        d, _ = cKDTree(dense).query(trimesh.sample.sample_surface(mesh, 20000, seed=1)[0])
        dec["decimation_error_mean_mm"], dec["decimation_error_p99_mm"] = (
            float(d.mean() * 1e3),
            float(np.percentile(d, 99) * 1e3),
        )
    checks = mesh_checks(mesh)
    checks.update(dec)
    checks["faces_before_decimation"] = before["faces"]
    checks["crossing_area_before_decimation"] = crossing_before
    checks["crossing_area_fraction"] = crossing_area_fraction(mesh.vertices, mesh.faces)
    _, nearest = cKDTree(np.asarray(vertices)).query(mesh.vertices)
    observed = np.asarray(vertex_observed, bool)[nearest]
    centroid = np.asarray(mesh.center_mass, np.float64)
    X_OOc = np.eye(4)
    X_OOc[:3, 3] = centroid
    mesh.apply_translation(-centroid)
    checks["observed_area_fraction"] = float(
        (mesh.area_faces * observed[mesh.faces].mean(axis=1)).sum() / max(mesh.area, 1e-12)
    )
    return MeshResult(mesh, observed, X_OOc, checks)

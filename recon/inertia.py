"""Inertial properties from a watertight mesh and a mass, and the repairs that make a mesh a solid.

Frames and units: everything is in the mesh frame O, metres, kilograms. The centre of
mass ``com_O_m`` is a point in O; ``inertia_com_kgm2`` is the 3x3 inertia tensor about the
centre of mass, with O's axes. The volume integrals are exact for a closed, consistently
oriented polyhedron (divergence theorem), so a box or a finely tessellated cylinder
gives the analytic tensor. The mass comes from the robot (``measured``), the user
(``given``) or ``density x volume``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
import trimesh
from numpy.typing import NDArray

from recon.collision import is_closed_oriented
from robot.errors import InvalidInputError, MeshError

F64 = NDArray[np.float64]
MASS_SOURCES = ("measured", "given", "density", "identified")


@dataclass
class InertialProperties:
    """Rigid-body inertial parameters in the object frame O."""

    mass_kg: float
    """Total mass."""
    com_O_m: F64
    """Centre of mass (3,) in O (m)."""
    inertia_com_kgm2: F64
    """Inertia tensor (3, 3) about the centre of mass, axes of O (kg m^2)."""
    method: str = "mesh"
    """``mesh`` (volume integrals of the watertight mesh) or ``identified`` (from robot data)."""
    mass_source: str = "given"
    """Where the mass came from: ``measured``, ``given``, ``density`` or ``identified``."""
    volume_m3: float = 0.0
    """Volume of the solid (0 when unknown)."""

    def principal(self) -> tuple[F64, F64]:
        """Principal moments (3,) ascending (kg m^2) and the rotation R_OI (columns: principal axes, det +1)."""
        evals, evecs = np.linalg.eigh(0.5 * (self.inertia_com_kgm2 + self.inertia_com_kgm2.T))
        if np.linalg.det(evecs) < 0:
            evecs[:, 0] *= -1
        return evals, evecs

    def is_physical(self, rtol: float = 1e-9) -> bool:
        """Positive mass, positive-definite tensor, principal moments obeying the triangle inequality."""
        if not (np.isfinite(self.mass_kg) and self.mass_kg > 0):
            return False
        m, _ = self.principal()
        tol = rtol * float(np.abs(m).max())
        return bool(m[0] > 0 and m[0] + m[1] >= m[2] - tol)

    def to_json(self) -> dict[str, object]:
        """JSON-ready dict (report.json)."""
        return {
            "mass_kg": float(self.mass_kg),
            "com_O_m": np.asarray(self.com_O_m, dtype=float).tolist(),
            "inertia_com_kgm2": np.asarray(self.inertia_com_kgm2, dtype=float).tolist(),
            "method": self.method,
            "mass_source": self.mass_source,
            "volume_m3": float(self.volume_m3),
            "density_kg_m3": float(self.mass_kg / self.volume_m3) if self.volume_m3 > 0 else None,
        }


def check_mass(mass_kg: float | None, density_kg_m3: float | None) -> None:
    """Raise InvalidInputError for a mass or density <= 0 or not finite, or when both are missing."""
    for value, what in ((mass_kg, "mass_kg"), (density_kg_m3, "density_kg_m3")):
        if value is not None and not (np.isfinite(value) and value > 0):
            raise InvalidInputError(f"{what} must be a positive finite number, got {value!r}")
    if mass_kg is None and density_kg_m3 is None:
        raise InvalidInputError("no mass is known: give a mass (kg) or a density (kg/m^3)")


def mesh_inertia(
    solid: trimesh.Trimesh,
    mass_kg: float | None = None,
    density_kg_m3: float | None = None,
    mass_source: str = "given",
) -> InertialProperties:
    """Centre of mass and inertia about it of a closed, oriented mesh (O, metres) of uniform density.

    The mass is ``mass_kg`` (labelled ``mass_source``: measured or given), else
    ``density_kg_m3 x volume``. Raises InvalidInputError for a bad or missing mass and
    MeshError for a mesh that is not closed or has no volume.
    """
    check_mass(mass_kg, density_kg_m3)
    if not is_closed_oriented(solid):
        raise MeshError("inertia needs a closed, consistently oriented mesh (repair it first)")
    props = solid.mass_properties  # density 1; a mesh wound inwards has a negative volume
    volume = float(props["volume"])
    if not abs(volume) > 1e-12:
        raise MeshError(f"mesh encloses no volume ({volume:g} m^3)")
    sign = np.sign(volume)
    volume = abs(volume)
    if mass_kg is not None:
        mass, source = float(mass_kg), mass_source
    else:
        mass, source = float(density_kg_m3) * volume, "density"  # type: ignore[arg-type]
    inertia = np.asarray(props["inertia"], dtype=np.float64) * sign * mass / volume
    return InertialProperties(
        mass_kg=mass,
        com_O_m=np.asarray(props["center_mass"], dtype=np.float64),
        inertia_com_kgm2=0.5 * (inertia + inertia.T),
        method="mesh",
        mass_source=source,
        volume_m3=volume,
    )


def kept_faces(faces: NDArray[np.int64]) -> NDArray[np.bool_]:
    """Mask of faces to keep: no repeated vertex, and not one of a coincident pair (either winding).

    Dropping a face together with its twin leaves a closed surface closed.
    """
    f = np.asarray(faces, dtype=np.int64)
    ok = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    _, inv, counts = np.unique(np.sort(f, axis=1), axis=0, return_inverse=True, return_counts=True)
    return ok & (counts[inv.ravel()] == 1)


def _drop_bad_faces(mesh: trimesh.Trimesh) -> tuple[trimesh.Trimesh, int, int]:
    """Merge vertices by position; drop faces with a repeated vertex and coincident face pairs."""
    v, f = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)
    first, inverse = trimesh.grouping.unique_rows(v, digits=9)
    v, f = v[first], np.asarray(inverse, dtype=np.int64)[f]
    repeated = ~((f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2]))
    keep = kept_faces(f)
    out = trimesh.Trimesh(v, f[keep], process=False)
    out.remove_unreferenced_vertices()
    return out, int(repeated.sum()), int((~keep & ~repeated).sum())


MINOR_INTERSECTION_AREA = 1e-3
"""Self-intersections whose triangles hold less than this share of the surface area are accepted
(slivers of marching-cubes meshes); they are recorded in the repair report."""


def self_intersection_area(mesh: trimesh.Trimesh) -> tuple[int, float]:
    """(pairs of intersecting non-adjacent triangles, the share of the surface area their faces hold).

    Open3D's exact test; about 2 s for 16k faces.
    """
    om = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(mesh.vertices)),
        o3d.utility.Vector3iVector(np.asarray(mesh.faces)),
    )
    pairs = np.asarray(om.get_self_intersecting_triangles())
    if len(pairs) == 0:
        return 0, 0.0
    area = np.asarray(mesh.area_faces)
    return len(pairs), float(area[np.unique(pairs)].sum() / max(float(area.sum()), 1e-300))


def self_intersecting(mesh: trimesh.Trimesh) -> bool:
    """Whether triangles intersect beyond slivers (a share of the area >= MINOR_INTERSECTION_AREA)."""
    return self_intersection_area(mesh)[1] >= MINOR_INTERSECTION_AREA


def watertight_solid(
    mesh: trimesh.Trimesh, check_self_intersection: bool = True, allow_convex_hull: bool = False
) -> tuple[trimesh.Trimesh, dict[str, object]]:
    """A closed, outward-oriented, non-self-intersecting copy of ``mesh`` (O, metres), and what was done.

    Repairs, in order: merge seam vertices, drop degenerate and duplicated faces, fix the
    winding, fill small holes, union overlapping components (manifold3d). A mesh still open
    or self-intersecting is refused with a MeshError naming the reason, or replaced by its
    convex hull when ``allow_convex_hull`` (recorded as ``repair["action"] = "convex_hull"``).
    """
    solid, degenerate, duplicate = _drop_bad_faces(mesh)
    report: dict[str, object] = {"degenerate_faces_removed": degenerate, "duplicate_faces_removed": duplicate}
    if not is_closed_oriented(solid):
        trimesh.repair.fix_winding(solid)
        trimesh.repair.fill_holes(solid)
        report["holes_filled"] = True
    reason = ""
    if not (is_closed_oriented(solid) and solid.is_watertight):
        n_open = len(trimesh.grouping.group_rows(solid.edges_sorted, require_count=1))
        reason = f"mesh is not watertight after repair ({n_open} open edges)"
    else:
        if solid.volume < 0:
            solid.invert()
            report["inverted"] = True
        n_pairs, share = self_intersection_area(solid) if check_self_intersection else (0, 0.0)
        if n_pairs:
            report["self_intersections"] = {"pairs": n_pairs, "area_fraction": share}
        if share >= MINOR_INTERSECTION_AREA:
            parts = solid.split(only_watertight=True)
            if len(parts) > 1:
                solid = trimesh.boolean.union(list(parts), engine="manifold")
                report["components_unioned"] = len(parts)
            if len(parts) <= 1 or self_intersecting(solid):
                reason = "mesh intersects itself"
    if reason:
        if not allow_convex_hull:
            raise MeshError(f"{reason}: refused (allow the convex hull fallback to accept it anyway)")
        report.update(action="convex_hull", reason=reason)
        return mesh.convex_hull, report
    changed = (
        degenerate
        or duplicate
        or any(k in report for k in ("holes_filled", "inverted", "components_unioned"))
    )
    report.update(action="repaired" if changed else "none", reason="")
    report["self_intersection_checked"] = bool(check_self_intersection)
    return solid, report

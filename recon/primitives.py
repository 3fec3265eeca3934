"""Primitive collision shapes for fast or GPU simulators: one box, cylinder or capsule, or a sphere set.

A :class:`Primitive` lives in the object frame O (metres); its own frame P is ``X_OP``
(cylinders and capsules along P's z). :func:`fit_primitives` tries a single box (oriented
bounding box), cylinder and capsule (about each principal axis) and keeps the best one
when no point of either surface is farther than a tolerance from the other; otherwise it
covers the surface with inscribed spheres chosen greedily. Distances use Open3D's
raycasting scene (exact point-to-triangle distances).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import open3d as o3d
import trimesh
from numpy.typing import NDArray

F64 = NDArray[np.float64]
SURFACE_SAMPLES = 3000


@dataclass
class Primitive:
    """A box, cylinder, capsule or sphere in the object frame O."""

    kind: str
    """``box``, ``cylinder``, ``capsule`` or ``sphere``."""
    X_OP: F64 = field(default_factory=lambda: np.eye(4))
    """Pose (4x4) of the primitive frame P in O; cylinders and capsules lie along P's z."""
    size_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Box: full side lengths along P's x, y, z (m)."""
    radius_m: float = 0.0
    """Cylinder, capsule or sphere radius (m)."""
    length_m: float = 0.0
    """Cylinder length, or the capsule's segment length between its sphere centres (m)."""

    def to_mesh(self) -> trimesh.Trimesh:
        """A closed triangle mesh of the primitive in O (metres)."""
        if self.kind == "box":
            return trimesh.creation.box(extents=self.size_m, transform=self.X_OP)
        if self.kind == "cylinder":
            return trimesh.creation.cylinder(self.radius_m, self.length_m, sections=48, transform=self.X_OP)
        if self.kind == "capsule":
            m = trimesh.creation.capsule(height=self.length_m, radius=self.radius_m, count=[24, 24])
            return m.apply_transform(self.X_OP)
        return trimesh.creation.icosphere(subdivisions=2, radius=self.radius_m).apply_translation(
            self.X_OP[:3, 3]
        )

    def signed_distance(self, p_O: F64) -> F64:
        """Signed distance (m, positive outside) of points (N, 3) in O to the primitive's surface."""
        R, t = self.X_OP[:3, :3], self.X_OP[:3, 3]
        p = (np.asarray(p_O, dtype=np.float64) - t) @ R  # in P
        if self.kind == "box":
            q = np.abs(p) - np.asarray(self.size_m) / 2
            return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)
        if self.kind == "cylinder":
            d = np.stack(
                [np.linalg.norm(p[:, :2], axis=1) - self.radius_m, np.abs(p[:, 2]) - self.length_m / 2], 1
            )
            return np.linalg.norm(np.maximum(d, 0.0), axis=1) + np.minimum(d.max(axis=1), 0.0)
        if self.kind == "capsule":
            z = np.clip(p[:, 2], -self.length_m / 2, self.length_m / 2)
            return np.linalg.norm(p - np.stack([0 * z, 0 * z, z], 1), axis=1) - self.radius_m
        return np.linalg.norm(p, axis=1) - self.radius_m

    def to_json(self) -> dict[str, object]:
        """JSON-ready description (report.json)."""
        return {
            "kind": self.kind,
            "X_OP": np.round(self.X_OP, 9).tolist(),
            "size_m": list(self.size_m),
            "radius_m": self.radius_m,
            "length_m": self.length_m,
        }


def raycasting_scene(meshes: list[trimesh.Trimesh]) -> o3d.t.geometry.RaycastingScene:
    """An Open3D raycasting scene holding the triangles of ``meshes`` (metres)."""
    scene = o3d.t.geometry.RaycastingScene()
    for m in meshes:
        scene.add_triangles(
            o3d.core.Tensor(np.asarray(m.vertices, dtype=np.float32)),  # type: ignore[call-overload]
            o3d.core.Tensor(np.asarray(m.faces, dtype=np.uint32)),  # type: ignore[call-overload]
        )
    return scene


def surface_distance(scene: o3d.t.geometry.RaycastingScene, p: F64, signed: bool = False) -> F64:
    """Distance (m) of points (N, 3) to the scene's triangles; ``signed``: negative inside (closed meshes)."""
    q = o3d.core.Tensor(np.asarray(p, dtype=np.float32))  # type: ignore[call-overload]
    d = scene.compute_signed_distance(q) if signed else scene.compute_distance(q)
    return d.numpy().astype(np.float64)


def _candidates(mesh: trimesh.Trimesh) -> list[Primitive]:
    """Box on the oriented bounding box; cylinder and capsule about each of its axes."""
    X_OB, extents = trimesh.bounds.oriented_bounds(mesh)
    X_OB = np.linalg.inv(X_OB)  # trimesh returns the transform that moves the mesh to the box frame
    out = [Primitive("box", X_OB, size_m=(float(extents[0]), float(extents[1]), float(extents[2])))]
    p_B = trimesh.transform_points(np.asarray(mesh.vertices), np.linalg.inv(X_OB))
    for axis in range(3):
        perm = [(axis + 1) % 3, (axis + 2) % 3, axis]
        R = np.eye(3)[:, perm]  # P's z = the box axis
        q = p_B @ R
        centre_xy = (q[:, :2].max(axis=0) + q[:, :2].min(axis=0)) / 2
        r = float(np.linalg.norm(q[:, :2] - centre_xy, axis=1).max())
        zlo, zhi = float(q[:, 2].min()), float(q[:, 2].max())
        X_BP = np.eye(4)
        X_BP[:3, :3] = R
        X_BP[:3, 3] = R @ np.array([*centre_xy, (zlo + zhi) / 2])
        X_OP = X_OB @ X_BP
        out.append(Primitive("cylinder", X_OP, radius_m=r, length_m=zhi - zlo))
        if zhi - zlo > 2 * r:
            out.append(Primitive("capsule", X_OP, radius_m=r, length_m=zhi - zlo - 2 * r))
    return out


def fit_error(primitive: Primitive, mesh_samples: F64, scene: o3d.t.geometry.RaycastingScene) -> float:
    """Largest distance (m) between the primitive's surface and the mesh surface, both ways (sampled)."""
    e1 = float(np.abs(primitive.signed_distance(mesh_samples)).max())
    prim_pts, _ = trimesh.sample.sample_surface(primitive.to_mesh(), 1000, seed=0)
    e2 = float(surface_distance(scene, np.asarray(prim_pts)).max())
    return max(e1, e2)


def sphere_set(
    mesh: trimesh.Trimesh, scene: o3d.t.geometry.RaycastingScene, samples: F64, max_spheres: int, tol_m: float
) -> list[Primitive]:
    """Inscribed spheres chosen greedily to cover the surface samples (within ``tol_m``)."""
    lo, hi = mesh.bounds
    n = 18
    axes = [np.linspace(lo[k], hi[k], n) for k in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    sd = surface_distance(scene, grid, signed=True)
    inside = sd < -1e-4
    centres, radii = grid[inside], -sd[inside]
    if len(centres) == 0:
        c = mesh.bounding_sphere.primitive
        return [Primitive("sphere", trimesh.transformations.translation_matrix(c.center), radius_m=c.radius)]
    d = np.linalg.norm(samples[None, :, :] - centres[:, None, :], axis=2)  # (C, S)
    covers = d <= (radii + tol_m)[:, None]
    uncovered = np.ones(len(samples), dtype=bool)
    chosen: list[int] = []
    while uncovered.any() and len(chosen) < max_spheres:
        gain = (covers & uncovered[None, :]).sum(axis=1)
        best = int(np.argmax(gain + 1e-3 * radii / radii.max()))
        if gain[best] == 0:
            break
        chosen.append(best)
        uncovered &= ~covers[best]
    return [
        Primitive("sphere", trimesh.transformations.translation_matrix(centres[i]), radius_m=float(radii[i]))
        for i in chosen
    ]


def fit_primitives(
    mesh: trimesh.Trimesh, tolerance_m: float, max_spheres: int
) -> tuple[list[Primitive], dict[str, object]]:
    """One box, cylinder or capsule within ``tolerance_m`` of the mesh, else a set of at most ``max_spheres`` spheres.

    Returns (primitives, info with ``primitive`` kind and ``fit_error_m``, the best single fit's error).
    """
    scene = raycasting_scene([mesh])
    samples = np.asarray(trimesh.sample.sample_surface(mesh, SURFACE_SAMPLES, seed=0)[0])
    cands = _candidates(mesh)
    errors = [fit_error(c, samples, scene) for c in cands]
    best = int(np.argmin(errors))
    if errors[best] <= tolerance_m:
        return [cands[best]], {"primitive": cands[best].kind, "fit_error_m": errors[best]}
    spheres = sphere_set(mesh, scene, samples, max_spheres, tolerance_m)
    return spheres, {"primitive": "sphere_set", "fit_error_m": errors[best], "n_spheres": len(spheres)}

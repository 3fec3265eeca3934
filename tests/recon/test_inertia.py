"""Inertia from watertight meshes (analytic box and cylinder), mass inputs, and mesh repair."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from recon.inertia import InertialProperties, check_mass, kept_faces, mesh_inertia, watertight_solid
from robot.errors import InvalidInputError, MeshError


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max() / np.abs(b).max())


def test_box_inertia_is_the_analytic_tensor_about_an_offset_rotated_com() -> None:
    a, b, c, m = 0.06, 0.09, 0.15, 0.35
    R = trimesh.transformations.euler_matrix(0.3, -0.7, 1.1)
    R[:3, 3] = (0.02, -0.01, 0.075)
    box = trimesh.creation.box(extents=(a, b, c), transform=R)
    props = mesh_inertia(box, mass_kg=m, mass_source="measured")
    I_local = m / 12 * np.diag([b**2 + c**2, a**2 + c**2, a**2 + b**2])
    want = R[:3, :3] @ I_local @ R[:3, :3].T
    assert _rel(props.inertia_com_kgm2, want) < 1e-3
    np.testing.assert_allclose(props.com_O_m, R[:3, 3], atol=1e-9)
    assert props.mass_kg == m and props.mass_source == "measured" and props.is_physical()
    assert props.volume_m3 == pytest.approx(a * b * c, rel=1e-9)


def test_cylinder_inertia_from_density_is_analytic() -> None:
    r, h, rho = 0.033, 0.10, 700.0
    cyl = trimesh.creation.cylinder(radius=r, height=h, sections=512)
    props = mesh_inertia(cyl, density_kg_m3=rho)
    m = rho * np.pi * r**2 * h
    assert props.mass_kg == pytest.approx(m, rel=1e-3) and props.mass_source == "density"
    want = np.diag([m * (3 * r**2 + h**2) / 12] * 2 + [m * r**2 / 2])
    assert _rel(props.inertia_com_kgm2, want) < 1e-3
    moments, R = props.principal()
    assert np.all(moments > 0) and np.linalg.det(R) == pytest.approx(1.0)


def test_inverted_mesh_gives_the_same_tensor() -> None:
    box = trimesh.creation.box(extents=(0.1, 0.05, 0.02))
    inv = box.copy()
    inv.invert()
    a, b = mesh_inertia(box, mass_kg=1.0), mesh_inertia(inv, mass_kg=1.0)
    np.testing.assert_allclose(a.inertia_com_kgm2, b.inertia_com_kgm2, rtol=1e-9)


@pytest.mark.parametrize(
    "mass, density", [(0.0, None), (-1.0, None), (float("nan"), None), (None, 0.0), (None, None)]
)
def test_bad_mass_or_missing_density_is_refused(mass: float | None, density: float | None) -> None:
    with pytest.raises(InvalidInputError, match=r"mass|density"):
        check_mass(mass, density)
    with pytest.raises(InvalidInputError):
        mesh_inertia(trimesh.creation.box(), mass_kg=mass, density_kg_m3=density)


def test_physical_consistency_check() -> None:
    bad = InertialProperties(1.0, np.zeros(3), np.diag([1.0, 1.0, 3.0]))  # violates the triangle inequality
    assert not bad.is_physical()
    assert InertialProperties(1.0, np.zeros(3), np.diag([1.0, 1.5, 2.0])).is_physical()
    assert not InertialProperties(-1.0, np.zeros(3), np.eye(3)).is_physical()


def test_repair_drops_duplicate_and_degenerate_faces_and_fills_holes() -> None:
    box = trimesh.creation.box(extents=(0.05, 0.05, 0.05))
    f = np.vstack([box.faces, box.faces[:1, ::-1], [[0, 0, 1]]])  # a twin face and a degenerate one
    noisy = trimesh.Trimesh(box.vertices, f, process=False)
    assert kept_faces(noisy.faces).sum() == len(box.faces) - 1
    solid, rep = watertight_solid(noisy)
    assert solid.is_watertight and rep["action"] == "repaired" and rep["degenerate_faces_removed"] == 1
    lidless = trimesh.Trimesh(box.vertices, box.faces[box.face_normals[:, 2] < 0.5])
    solid, rep = watertight_solid(lidless)
    assert solid.is_watertight and rep["holes_filled"]
    assert mesh_inertia(solid, mass_kg=1.0).volume_m3 == pytest.approx(0.05**3, rel=1e-9)


def test_open_mesh_is_refused_or_replaced_by_its_hull() -> None:
    tube = trimesh.creation.cylinder(radius=0.03, height=0.1, sections=32)
    tube = trimesh.Trimesh(tube.vertices, tube.faces[np.abs(tube.face_normals[:, 2]) < 0.5])  # no caps
    with pytest.raises(MeshError, match="not watertight"):
        watertight_solid(tube)
    hull, rep = watertight_solid(tube, allow_convex_hull=True)
    assert rep["action"] == "convex_hull" and "watertight" in str(rep["reason"]) and hull.is_watertight


def test_self_intersection_is_unioned_or_refused() -> None:
    a = trimesh.creation.box(extents=(0.06, 0.06, 0.06))
    b = trimesh.creation.box(
        extents=(0.06, 0.06, 0.06), transform=trimesh.transformations.translation_matrix((0.03, 0, 0))
    )
    overlapping = trimesh.util.concatenate([a, b])
    solid, rep = watertight_solid(overlapping)
    assert rep["components_unioned"] == 2 and solid.is_watertight
    assert mesh_inertia(solid, mass_kg=1.0).volume_m3 == pytest.approx(0.09 * 0.06 * 0.06, rel=1e-6)
    folded = trimesh.creation.box(extents=(0.06, 0.06, 0.06))
    v = folded.vertices.copy()
    top = np.argmax(v @ [1.0, 1.0, 1.0])
    v[top] = [-0.06, -0.06, -0.06]  # one corner pushed through the opposite faces
    with pytest.raises(MeshError, match="intersects itself"):
        watertight_solid(trimesh.Trimesh(v, folded.faces, process=False))

"""Topology-safe decimation (recon.decimate): a thin-walled bowl stays closed and manifold near its target."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from recon.decimate import decimate, manifold_simplify, quadric_open3d
from recon.mesh import _close, _separate_coincident, build_mesh, mesh_checks


def _thin_bowl(wall_m: float = 0.0008, voxel_m: float = 0.0004) -> trimesh.Trimesh:
    """Marching cubes of a hemispherical shell (radius 20 mm, ``wall_m`` thick), the cut at its
    equator closed: two sheets about two voxels apart, as the TSDF leaves a bowl's wall."""
    from skimage.measure import marching_cubes

    r = 0.02
    ax = np.arange(-r - 4 * voxel_m, r + 4 * voxel_m, voxel_m)
    z = np.arange(-r - 4 * voxel_m, 4 * voxel_m, voxel_m)
    X, Y, Z = np.meshgrid(ax, ax, z, indexing="ij")
    shell = np.abs(np.sqrt(X**2 + Y**2 + Z**2) - r) - wall_m / 2
    field = np.maximum(shell, Z + voxel_m)  # below the equator only
    v, f, _, _ = marching_cubes(field, 0.0, spacing=(voxel_m,) * 3)
    m = trimesh.Trimesh(v, f, process=False)
    m = _separate_coincident(_close(m, True))
    assert mesh_checks(m)["ok"]
    return m


@pytest.fixture(scope="module")
def bowl() -> trimesh.Trimesh:
    return _thin_bowl()


def _repair(m: trimesh.Trimesh) -> trimesh.Trimesh:
    return _separate_coincident(_close(m, True))


@pytest.mark.parametrize("target", [2000, 6000])
def test_thin_wall_decimates_closed_manifold_near_target(bowl: trimesh.Trimesh, target: int) -> None:
    out, info = decimate(bowl, target, lambda m: bool(mesh_checks(m)["ok"]), _repair)
    chk = mesh_checks(out)
    assert info["decimated"], info
    assert chk["watertight"] and chk["manifold"] and chk["winding_consistent"] and chk["ok"]
    assert abs(len(out.faces) - target) <= 0.15 * target, (len(out.faces), info)
    # the surface stays where it was (the wall is 0.8 mm thick: no sheet may collapse far)
    from scipy.spatial import cKDTree

    d, _ = cKDTree(bowl.sample(40000, seed=0)).query(out.sample(5000, seed=1))
    assert float(np.mean(d)) < 0.0004


def test_a_method_that_breaks_the_mesh_is_skipped(bowl: trimesh.Trimesh) -> None:
    """A check that refuses the first candidates: the next method's result is used, named in the info."""
    seen: list[int] = []

    def check(m: trimesh.Trimesh) -> bool:
        seen.append(len(m.faces))
        return len(seen) > 1 and bool(mesh_checks(m)["ok"])

    out, info = decimate(bowl, 3000, check, _repair)
    assert info["decimated"] and info["method"] == "quadric_open3d" and info["failed"] == ["quadric"]
    assert mesh_checks(out)["ok"]


def test_nothing_passes_keeps_the_full_mesh(bowl: trimesh.Trimesh) -> None:
    out, info = decimate(bowl, 3000, lambda m: False, _repair)
    assert out is bowl and not info["decimated"] and "reason" in info


def test_open3d_and_manifold_simplifications_are_closed(bowl: trimesh.Trimesh) -> None:
    o = _repair(quadric_open3d(bowl, 3000))
    assert mesh_checks(o)["ok"] and len(o.faces) == 3000
    m = manifold_simplify(bowl, len(bowl.faces) // 2)
    assert m is not None and mesh_checks(_repair(m))["ok"]
    assert len(m.faces) < len(bowl.faces)


def test_build_mesh_reports_the_method(bowl: trimesh.Trimesh) -> None:
    from recon.mesh import MeshConfig

    res = build_mesh(
        np.asarray(bowl.vertices),
        np.asarray(bowl.faces),
        np.ones(len(bowl.vertices), bool),
        MeshConfig(target_faces=4000),
    )
    assert res.checks["ok"] and res.checks["decimated"] and res.checks["method"]
    assert abs(res.checks["faces"] - 4000) <= 600

"""A thin-walled bowl through the ``tsdf`` backend: its wall (0.9 mm) is about a voxel thick, and
with depth noise marching cubes opened tunnels through it wherever no voxel stayed inside (the
YCB bowl's surface had genus 615). The inside grown by a voxel (``thin_dilate_voxels``) closes
them (here genus 201 -> 2); the snap takes the thickening off again."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from recon.backends import FusionInput
from recon.backends.tsdf import TSDFBackend, TSDFConfig
from tests.recon.scenes import look_at

R, WALL = 0.05, 0.0009
"""Outer radius and wall of the bowl (a hemispherical shell, opening up: z <= 0), m."""


def _sphere_ts(o: np.ndarray, d: np.ndarray, r: float) -> list[np.ndarray]:
    a, b, c = (d * d).sum(-1), (d * o).sum(-1), o @ o - r * r
    disc = b * b - a * c
    s = np.sqrt(np.maximum(disc, 0.0))
    return [np.where(disc > 0, (-b - s) / a, np.inf), np.where(disc > 0, (-b + s) / a, np.inf)]


def bowl_scene(n_views: int = 36, size: int = 160, f: float = 400.0, dist: float = 0.3) -> FusionInput:
    """Ray-cast frames of the bowl from above and below, exact masks; depth noise 0.6 mm and each
    frame's pose 0.5 mm off (per axis), as tracked frames are."""
    rng = np.random.default_rng(0)
    K = np.array([[f, 0, (size - 1) / 2], [0, f, (size - 1) / 2], [0, 0, 1.0]])
    vv, uu = np.mgrid[0:size, 0:size]
    d_C = np.stack([(uu - K[0, 2]) / f, (vv - K[1, 2]) / f, np.ones((size, size))], -1).reshape(-1, 3)
    rgbs, depths, objs, grips, X_CO = [], [], [], [], []
    elev = np.radians(np.resize([70.0, -40.0, 45.0, -65.0, 25.0, -15.0], n_views))
    for phi, el in zip(np.linspace(0, 2 * np.pi, n_views, endpoint=False), elev, strict=True):
        X_OC = look_at(dist * np.array([np.cos(el) * np.cos(phi), np.cos(el) * np.sin(phi), np.sin(el)]))
        o, d = X_OC[:3, 3], d_C @ X_OC[:3, :3].T
        cand = []
        for t in _sphere_ts(o, d, R) + _sphere_ts(o, d, R - WALL):  # a sphere's surface, below the rim
            cand.append(np.where((t > 0) & (o[2] + t * d[:, 2] <= 0.0), t, np.inf))
        tp = -o[2] / np.where(np.abs(d[:, 2]) < 1e-12, 1e-12, d[:, 2])  # the rim's annulus at z = 0
        rp = np.linalg.norm(o[:2] + tp[:, None] * d[:, :2], axis=1)
        cand.append(np.where((tp > 0) & (rp >= R - WALL) & (rp <= R), tp, np.inf))
        t = np.min(cand, axis=0)
        hit = np.isfinite(t)
        z = np.where(hit, t, 0.0) + rng.normal(0.0, 6e-4, len(t)) * hit  # ray length = camera z (d_C z = 1)
        rgbs.append(np.full((size, size, 3), 180, np.uint8))
        depths.append(np.where(hit, z, 0.0).astype(np.float32).reshape(size, size))
        objs.append((hit * 255).astype(np.uint8).reshape(size, size))
        grips.append(np.zeros((size, size), np.uint8))
        X_CO.append(np.linalg.inv(X_OC))
        X_CO[-1][:3, 3] += rng.normal(0.0, 5e-4, 3)
    return FusionInput(K, rgbs, depths, objs, grips, X_CO, [])


def _largest(res: object) -> trimesh.Trimesh:
    m = trimesh.Trimesh(res.vertices, res.faces, process=False)  # type: ignore[attr-defined]
    m.merge_vertices()
    return max(m.split(only_watertight=False), key=lambda p: len(p.faces))


@pytest.fixture(scope="module")
def scene() -> FusionInput:
    return bowl_scene()


def test_a_thin_wall_fuses_without_tunnels_and_snaps_back_onto_its_faces(scene: FusionInput) -> None:
    res = TSDFBackend(TSDFConfig()).reconstruct(scene)
    assert res.info["thin_wall_fraction"] >= TSDFConfig().thin_fraction  # fused as a thin wall
    m = _largest(res)
    genus = (2 - m.euler_number) // 2
    assert m.is_watertight and genus <= 3, f"genus {genus}"  # 201 without (the next test)
    # the snapped sheets lie on the bowl's two faces, not a voxel outside them
    r = np.linalg.norm(m.vertices, axis=1)
    below = m.vertices[:, 2] < -0.01
    err = np.minimum(np.abs(r - R), np.abs(r - (R - WALL)))[below]
    assert np.median(err) < 2.5e-4 and np.percentile(err, 90) < 7e-4


def test_without_growing_the_inside_the_wall_has_tunnels(scene: FusionInput) -> None:
    """The case the setting is for (this test fails if the scene stops being hard)."""
    m = _largest(TSDFBackend(TSDFConfig(thin_dilate_voxels=0)).reconstruct(scene))
    assert (2 - m.euler_number) // 2 >= 50

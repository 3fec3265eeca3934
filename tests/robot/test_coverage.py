"""Voxel confidence map (robot.coverage): Alg. 1 update, eq. 4.17, Alg. 2 prediction, eq. 4.18-4.19.

Synthetic depth comes from ray casting the true shapes (analytic sphere, Open3D box
mesh) at 640x480 with D415-like intrinsics. Timings are printed, not asserted.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from pathlib import Path
from typing import Literal

import numpy as np
import open3d as o3d
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from robot.coverage import (
    ConfidenceMap,
    CoverageConfig,
    camera_in_map,
    gripper_mask_from_geometry,
    object_pose_in_grasp,
)
from robot.coverage_predict import DisplayModel, display_cameras_M
from robot.gripper import WSG50
from robot.transforms import invert, look_at, make_pose, rot_x, rot_z, transform_points

K = np.array([[615.0, 0.0, 320.0], [0.0, 615.0, 240.0], [0.0, 0.0, 1.0]])
HW = (480, 640)


def _pixel_dirs_C() -> NDArray[np.float64]:
    H, W = HW
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1).reshape(-1, 3)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


DIRS_C = _pixel_dirs_C()


def render_sphere(radius: float, X_WO: NDArray[np.float64], X_WC: NDArray[np.float64]) -> NDArray[np.float32]:
    """Depth (H, W) float32 m of a sphere centred at the origin of O; 0 where missed."""
    X_OC = invert(X_WO) @ X_WC
    o = X_OC[:3, 3]
    d = DIRS_C @ X_OC[:3, :3].T
    b = d @ o
    disc = b * b - (o @ o - radius * radius)
    t = -b - np.sqrt(np.maximum(disc, 0.0))
    z = np.where((disc > 0) & (t > 0), t * DIRS_C[:, 2], 0.0)
    return z.reshape(HW).astype(np.float32)


class MeshRenderer:
    """Depth renderer of a mesh given in its object frame O (Open3D RaycastingScene)."""

    def __init__(self, mesh_O: o3d.geometry.TriangleMesh) -> None:
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh_O))

    def depth(self, X_WO: NDArray[np.float64], X_WC: NDArray[np.float64]) -> NDArray[np.float32]:
        X_OC = invert(X_WO) @ X_WC
        d = DIRS_C @ X_OC[:3, :3].T
        rays = np.concatenate([np.broadcast_to(X_OC[:3, 3], d.shape), d], axis=1).astype(np.float32)
        t = self.scene.cast_rays(o3d.core.Tensor.from_numpy(rays))["t_hit"].numpy()
        return np.where(np.isfinite(t), t * DIRS_C[:, 2], 0.0).reshape(HW).astype(np.float32)


def box_mesh(ext: NDArray[np.float64]) -> o3d.geometry.TriangleMesh:
    m = o3d.geometry.TriangleMesh.create_box(*ext)
    m.translate(-ext / 2)
    return m


# ----------------------------------------------------------------------------- sphere


SPHERE_R = 0.05
SPHERE_X_WO0 = make_pose(None, [0.5, 0.0, SPHERE_R])


@functools.lru_cache(maxsize=1)
def _sphere_template() -> ConfidenceMap:
    rng = np.random.default_rng(0)
    v = rng.normal(size=(40000, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    pts_W = transform_points(SPHERE_X_WO0, SPHERE_R * v)
    return ConfidenceMap.from_cloud(pts_W, None, SPHERE_X_WO0, CoverageConfig(fill_bottom=False))


def sphere_map() -> ConfidenceMap:
    return _sphere_template().copy()


def test_from_cloud_sphere_voxels_and_outward_normals() -> None:
    m = sphere_map()
    s = m.voxel_size_m
    r = np.linalg.norm(m.positions_M, axis=1)
    assert np.all(np.abs(r - SPHERE_R) < s)  # voxels lie on the surface
    radial = m.positions_M / r[:, None]
    assert np.percentile(np.sum(radial * m.normals_M, axis=1), 1) > 0.95  # outward PCA normals
    expected = 4 * np.pi * SPHERE_R**2 / s**2  # about one voxel per s^2 of surface
    assert 0.8 * expected < m.n_voxels < 1.6 * expected
    assert np.all(m.confidence == 0) and not m.is_bottom.any()


def test_sphere_seen_from_one_side_is_about_half_observed() -> None:
    m = sphere_map()
    X_WC = look_at(SPHERE_X_WO0[:3, 3] + [-0.6, 0.0, 0.05], SPHERE_X_WO0[:3, 3])
    depth = render_sphere(SPHERE_R, SPHERE_X_WO0, X_WC)
    gains = [m.update(depth, K, X_WC, SPHERE_X_WO0) for _ in range(20)]  # 20 frames of a static view
    frac = m.observed_fraction()
    assert 0.4 <= frac <= 0.6, frac
    assert gains[0].n_hits > 0 and gains[0].confidence_gain > 0
    cam_M = camera_in_map(X_WC, SPHERE_X_WO0)[:3, 3]
    radial = m.positions_M / np.linalg.norm(m.positions_M, axis=1, keepdims=True)
    to_cam = cam_M - m.positions_M
    cos_true = np.sum(radial * to_cam, axis=1) / np.linalg.norm(to_cam, axis=1)
    assert m.seen_mask()[cos_true > 0.2].mean() > 0.98  # everything clearly facing the camera is seen
    assert np.all(m.confidence[cos_true < -0.2] == 0)  # the far side gained nothing
    assert not m.is_fully_seen()


def test_full_gripper_mask_adds_nothing() -> None:
    m = sphere_map()
    X_WC = look_at(SPHERE_X_WO0[:3, 3] + [-0.4, 0.0, 0.05], SPHERE_X_WO0[:3, 3])
    depth = render_sphere(SPHERE_R, SPHERE_X_WO0, X_WC)
    g = m.update(depth, K, X_WC, SPHERE_X_WO0, gripper_mask=np.full(HW, 255, np.uint8))
    assert g.n_rays == 0 and g.confidence_gain == 0.0
    assert np.all(m.confidence == 0)


def test_half_gripper_mask_only_other_half_gains() -> None:
    m = sphere_map()
    X_WC = look_at(SPHERE_X_WO0[:3, 3] + [-0.4, 0.0, 0.05], SPHERE_X_WO0[:3, 3])
    depth = render_sphere(SPHERE_R, SPHERE_X_WO0, X_WC)
    mask = np.zeros(HW, np.uint8)
    mask[:, : HW[1] // 2] = 255  # left half of the image is "gripper"
    for _ in range(4):
        m.update(depth, K, X_WC, SPHERE_X_WO0, gripper_mask=mask)
    X_CM = invert(camera_in_map(X_WC, SPHERE_X_WO0))
    p_C = transform_points(X_CM, m.positions_M)
    u = K[0, 0] * p_C[:, 0] / p_C[:, 2] + K[0, 2]
    margin_px = 1.5 * m.config.hit_radius * K[0, 0] / p_C[:, 2].min()  # a hit credits voxels within r
    gained = m.confidence > 0
    assert gained.sum() > 100
    assert np.all(u[gained] >= HW[1] / 2 - margin_px)
    # the visible right half did gain
    facing = -np.sum(m.normals_M * (m.positions_M - camera_in_map(X_WC, SPHERE_X_WO0)[:3, 3]), axis=1) > 0
    right = facing & (u > HW[1] / 2 + margin_px)
    assert gained[right].mean() > 0.95


def test_depth_that_occludes_the_object_discards_hits() -> None:
    m = sphere_map()
    X_WC = look_at(SPHERE_X_WO0[:3, 3] + [-0.4, 0.0, 0.05], SPHERE_X_WO0[:3, 3])
    occluder = np.full(HW, 0.2, np.float32)  # something 20 cm from the camera everywhere
    g = m.update(occluder, K, X_WC, SPHERE_X_WO0)
    assert g.n_rays > 0 and g.n_hits == 0 and np.all(m.confidence == 0)
    no_depth = sphere_map()
    assert no_depth.update(None, K, X_WC, SPHERE_X_WO0, image_size=HW).n_hits > 0


@settings(max_examples=25, deadline=None)
@given(
    az=st.floats(-np.pi, np.pi),
    el=st.floats(-1.4, 1.4),
    dist=st.floats(0.2, 1.2),
    yaw=st.floats(-np.pi, np.pi),
    roll=st.floats(-np.pi, np.pi),
    seed=st.integers(0, 2**16),
)
def test_confidences_stay_in_unit_interval_and_never_decrease(
    az: float, el: float, dist: float, yaw: float, roll: float, seed: int
) -> None:
    m = sphere_map()
    rng = np.random.default_rng(seed)
    m.confidence = rng.uniform(0.0, 1.0, m.n_voxels) * (rng.uniform(size=m.n_voxels) < 0.5)
    X_WO = make_pose(rot_z(yaw) @ rot_x(roll), [0.5, 0.1, 0.3])
    eye = X_WO[:3, 3] + dist * np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
    X_WC = look_at(eye, X_WO[:3, 3] + rng.normal(scale=0.05, size=3), up=(0.0, 0.0, 1.0))
    depth = render_sphere(SPHERE_R, X_WO, X_WC)
    mask = (rng.uniform(size=HW) < 0.3).astype(np.uint8) * 255
    for dep, msk in ((depth, None), (None, mask), (depth, mask)):
        before = m.confidence.copy()
        g = m.update(dep, K, X_WC, X_WO, gripper_mask=msk, image_size=HW)
        assert np.all(m.confidence >= before)
        assert np.all((m.confidence >= 0.0) & (m.confidence <= 1.0))
        assert g.confidence_gain >= 0.0 and g.observed_after >= g.observed_before


# ----------------------------------------------------------------------------- eq. 4.17, patches, io


def test_eq_4_17_thresholds() -> None:
    m = sphere_map()
    n = m.n_voxels
    k = int(np.ceil(0.95 * n))
    m.confidence[:] = 0.0
    m.confidence[:k] = 0.91
    assert m.observed_fraction() == pytest.approx(k / n) and m.is_fully_seen()
    m.confidence[: k - 1] = 0.91
    m.confidence[k - 1 :] = 0.9  # exactly at tau_c does not count (strict >)
    assert not m.is_fully_seen()
    assert m.unseen_mask().sum() == n - k + 1


def test_save_load_round_trip(tmp_path: Path) -> None:
    m = sphere_map()
    m.confidence = np.linspace(0, 1, m.n_voxels)
    path = tmp_path / "map.npz"
    m.save(path)
    back = ConfidenceMap.load(path)
    np.testing.assert_array_equal(back.positions_M, m.positions_M)
    np.testing.assert_array_equal(back.confidence, m.confidence)
    np.testing.assert_allclose(back.normals_M, m.normals_M, atol=1e-12)
    np.testing.assert_array_equal(back.X_WO0, m.X_WO0)
    assert back.config == m.config
    arr = back.to_arrays(make_pose(rot_z(0.5), [0.1, 0.2, 0.3]))
    np.testing.assert_allclose(
        arr.positions_W, transform_points(make_pose(rot_z(0.5), [0.1, 0.2, 0.3]), arr.positions_M)
    )
    assert arr.seen.sum() == m.seen_mask().sum()


def test_given_normals_are_used() -> None:
    rng = np.random.default_rng(1)
    v = rng.normal(size=(20000, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    m = ConfidenceMap.from_cloud(
        transform_points(SPHERE_X_WO0, SPHERE_R * v), v, SPHERE_X_WO0, CoverageConfig(fill_bottom=False)
    )
    radial = m.positions_M / np.linalg.norm(m.positions_M, axis=1, keepdims=True)
    assert np.min(np.sum(radial * m.normals_M, axis=1)) > 0.98


def test_bottom_fill_modes_on_an_l_shaped_footprint() -> None:
    """'hull' fills the notch of an L (conservative), 'outline' follows the closed outline."""
    rng = np.random.default_rng(3)
    poly = np.array([[0, 0], [0.1, 0], [0.1, 0.04], [0.04, 0.04], [0.04, 0.1], [0, 0.1]])
    walls = []
    for a, b in zip(poly, np.roll(poly, -1, axis=0), strict=True):
        t = rng.uniform(size=(3000, 1))
        walls.append(np.concatenate([a + t * (b - a), rng.uniform(0, 0.04, (3000, 1))], axis=1))
    top = rng.uniform(0, 0.1, (20000, 2))
    top = top[(top[:, 0] < 0.04) | (top[:, 1] < 0.04)]
    pts = np.concatenate([*walls, np.concatenate([top, np.full((len(top), 1), 0.04)], axis=1)])
    X_WO0 = make_pose(None, [0.4, 0.0, 0.0])
    pts_W = transform_points(X_WO0, pts)
    notch, arm = np.array([0.06, 0.06]), np.array([0.02, 0.08])  # notch: inside the hull, outside the L
    modes: tuple[tuple[Literal["hull", "outline"], bool], ...] = (("hull", True), ("outline", False))
    for mode, notch_filled in modes:
        m = ConfidenceMap.from_cloud(pts_W, None, X_WO0, CoverageConfig(bottom_fill_mode=mode))
        xy = m.positions_M[m.is_bottom, :2]
        assert np.min(np.linalg.norm(xy - arm, axis=1)) < m.voxel_size_m
        assert (np.min(np.linalg.norm(xy - notch, axis=1)) < m.voxel_size_m) == notch_filled


def test_sorted_key_lookup_matches_dense_table(monkeypatch: pytest.MonkeyPatch) -> None:
    import robot.coverage as cov

    dense = sphere_map()
    monkeypatch.setattr(cov, "_DENSE_GRID_MAX_CELLS", 0)
    sparse = sphere_map()
    assert sparse._dense is None
    X_WC = look_at(SPHERE_X_WO0[:3, 3] + [-0.4, 0.1, 0.2], SPHERE_X_WO0[:3, 3])
    depth = render_sphere(SPHERE_R, SPHERE_X_WO0, X_WC)
    dense.update(depth, K, X_WC, SPHERE_X_WO0)
    sparse.update(depth, K, X_WC, SPHERE_X_WO0)
    np.testing.assert_allclose(sparse.confidence, dense.confidence)
    assert dense.confidence.max() > 0


# ----------------------------------------------------------------------------- gripper mask


def test_gripper_mask_covers_the_projected_boxes() -> None:
    X_WC = look_at([0.0, 0.0, 0.4], [0.5, 0.0, 0.3])
    disp = DisplayModel.in_front_of_camera(X_WC, K)
    rng = np.random.default_rng(2)
    for theta in (0.0, 1.0, 2.5):
        X_WG = disp.X_WG(theta)
        mask = gripper_mask_from_geometry(K, X_WC, X_WG, WSG50, 0.06, HW, dilate_px=0.75)  # rounding
        assert mask.dtype == np.uint8 and set(np.unique(mask)) <= {0, 255}
        X_CG = invert(X_WC) @ X_WG
        for lo, hi in WSG50.collision_boxes(0.06):
            p_C = transform_points(X_CG, rng.uniform(lo, hi, size=(300, 3)))
            uv = np.rint(p_C[:, :2] / p_C[:, 2:3] * [K[0, 0], K[1, 1]] + K[:2, 2]).astype(int)
            ok = (uv[:, 0] >= 0) & (uv[:, 0] < HW[1]) & (uv[:, 1] >= 0) & (uv[:, 1] < HW[0])
            assert np.all(mask[uv[ok, 1], uv[ok, 0]] == 255)
        # an object point between the open fingers, seen past them, is not masked
        assert 0.05 < mask.mean() / 255 < 0.6
    # a gripper partly behind the camera is clipped, not mirrored
    X_WG = make_pose(X_WC[:3, :3], X_WC[:3, 3] + X_WC[:3, 2] * 0.02)
    mask = gripper_mask_from_geometry(K, X_WC, X_WG, WSG50, None, HW)
    assert mask.any()
    behind = make_pose(X_WC[:3, :3], X_WC[:3, 3] - X_WC[:3, 2] * 0.5)
    assert not gripper_mask_from_geometry(K, X_WC, behind, WSG50, None, HW).any()


# ----------------------------------------------------------------------------- box: bottom fill and regrasp


BOX_EXT = np.array([0.10, 0.08, 0.06])
BOX_X_WO0 = make_pose(rot_z(0.4), [0.55, 0.05, BOX_EXT[2] / 2])
SCAN_X_WC = look_at([0.0, -0.5, 0.5], [0.45, 0.0, 0.35])
L_GRASP = WSG50.grasp_center_G()[0]


def grasp_X_MG(x_M: list[float], y_M: list[float]) -> NDArray[np.float64]:
    """Grasp whose approach +x_G and closing +y_G are given in M, grasp centre on the box centre."""
    x, y = np.asarray(x_M, float), np.asarray(y_M, float)
    return make_pose(np.stack([x, y, np.cross(x, y)], axis=1), -L_GRASP * x)


CANDIDATES = np.stack(
    [
        grasp_X_MG([0, 0, -1], [1, 0, 0]),  # top-down: turns about the vertical, bottom edge-on
        grasp_X_MG([0, 0, -1], [0, 1, 0]),  # top-down, other closing axis
        grasp_X_MG([0, 0, 1], [1, 0, 0]),  # from below: palm on the bottom
        grasp_X_MG([0, 1, 0], [1, 0, 0]),  # horizontal side grasp: the turn shows the bottom
    ]
)
EXPOSING = 3


@pytest.fixture(scope="module")
def box_scene() -> dict[str, object]:
    renderer = MeshRenderer(box_mesh(BOX_EXT))
    pts_O = np.asarray(box_mesh(BOX_EXT).sample_points_uniformly(40000).points)
    pts_O = pts_O[pts_O[:, 2] > -BOX_EXT[2] / 2 + 1e-3]  # the support side was not seen
    m = ConfidenceMap.from_cloud(transform_points(BOX_X_WO0, pts_O), None, BOX_X_WO0)
    c = BOX_X_WO0[:3, 3]
    for az in np.linspace(0, 2 * np.pi, 8, endpoint=False):  # views from above and the sides
        for el in np.deg2rad([15.0, 45.0, 80.0]):
            X_WC = look_at(
                c + 0.5 * np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)]), c
            )
            depth = renderer.depth(BOX_X_WO0, X_WC)
            for _ in range(2):
                m.update(depth, K, X_WC, BOX_X_WO0)
    return {"map": m, "renderer": renderer, "display": DisplayModel.in_front_of_camera(SCAN_X_WC, K)}


def test_bottom_fill_is_a_downward_layer_over_the_footprint(box_scene: dict[str, object]) -> None:
    m = box_scene["map"]
    assert isinstance(m, ConfidenceMap)
    s = m.voxel_size_m
    bottom = m.is_bottom
    n_footprint = BOX_EXT[0] * BOX_EXT[1] / s**2
    assert 0.75 * n_footprint < bottom.sum() <= 1.05 * n_footprint
    normals_W = m.normals_M[bottom] @ BOX_X_WO0[:3, :3].T
    np.testing.assert_allclose(normals_W, np.tile([0.0, 0.0, -1.0], (bottom.sum(), 1)), atol=1e-9)
    assert np.all(np.abs(m.positions_M[bottom, 2] + BOX_EXT[2] / 2) < s)
    assert np.all(np.abs(m.positions_M[bottom, :2]) <= BOX_EXT[:2] / 2 + s)


def test_box_seen_from_above_and_sides_has_its_bottom_unseen(box_scene: dict[str, object]) -> None:
    m = box_scene["map"]
    assert isinstance(m, ConfidenceMap)
    seen = m.seen_mask()
    assert not seen[m.is_bottom].any()
    side_or_top = ~m.is_bottom & (m.positions_M[:, 2] > -BOX_EXT[2] / 2 + 2 * m.voxel_size_m)
    assert seen[side_or_top].mean() > 0.95
    assert not m.is_fully_seen()
    patch = m.largest_unobserved_patch()
    assert patch is not None
    assert patch.n_voxels >= m.is_bottom.sum()
    assert patch.mean_normal_M[2] < -0.9
    assert patch.centroid_M[2] < -BOX_EXT[2] / 2 + m.voxel_size_m
    assert patch.area_m2 == pytest.approx(BOX_EXT[0] * BOX_EXT[1], rel=0.25)


def test_prediction_picks_the_grasp_that_exposes_the_bottom(box_scene: dict[str, object]) -> None:
    m, renderer, disp = box_scene["map"], box_scene["renderer"], box_scene["display"]
    assert (
        isinstance(m, ConfidenceMap) and isinstance(renderer, MeshRenderer) and isinstance(disp, DisplayModel)
    )
    before = m.confidence.copy()
    pred = m.predict_gain(CANDIDATES, disp)
    np.testing.assert_array_equal(m.confidence, before)  # prediction leaves the map alone
    assert pred.best_index == EXPOSING
    assert pred.delta_observed[EXPOSING] > 0.1
    others = np.delete(pred.delta_observed, EXPOSING)
    assert np.all(others < 0.5 * pred.delta_observed[EXPOSING])
    # eq. 4.18 / 4.19
    cfg = m.config
    np.testing.assert_allclose(pred.confidence_improvement_cost, -cfg.w_conf_improve * pred.delta_observed)
    np.testing.assert_allclose(pred.additional_cost, pred.confidence_improvement_cost)
    heavy = np.zeros(len(CANDIDATES))
    heavy[EXPOSING] = 10.0 * cfg.w_conf_improve  # a very bad individual cost outweighs the gain
    assert m.predict_gain(CANDIDATES, disp, individual_costs=heavy).best_index != EXPOSING
    np.testing.assert_allclose(pred.openings_m[EXPOSING], BOX_EXT[0] + m.voxel_size_m, atol=m.voxel_size_m)

    # Simulate that display: render the true box at the predicted poses, mask the gripper.
    sim = m.copy()
    X_MC = display_cameras_M(CANDIDATES[EXPOSING], disp, cfg.n_predict_views)[0]
    for k, X_WG in enumerate(disp.gripper_poses(cfg.n_predict_views)):
        X_WO = object_pose_in_grasp(X_WG, CANDIDATES[EXPOSING])
        np.testing.assert_allclose(
            camera_in_map(SCAN_X_WC, X_WO), X_MC[k], atol=1e-12
        )  # Alg. 2 == Alg. 1 frame
        mask = gripper_mask_from_geometry(K, SCAN_X_WC, X_WG, WSG50, pred.openings_m[EXPOSING], HW)
        sim.update(renderer.depth(X_WO, SCAN_X_WC), K, SCAN_X_WC, X_WO, gripper_mask=mask)
    bottom_seen = sim.seen_mask()[m.is_bottom].mean()
    assert bottom_seen > 0.95, bottom_seen
    simulated_delta = sim.observed_fraction() - m.observed_fraction()
    assert simulated_delta == pytest.approx(pred.delta_observed[EXPOSING], abs=0.03)


def test_prediction_treats_the_closing_region_as_occluded(box_scene: dict[str, object]) -> None:
    m, disp = box_scene["map"], box_scene["display"]
    assert isinstance(m, ConfidenceMap) and isinstance(disp, DisplayModel)
    fresh = m.copy()
    fresh.confidence[:] = 0.0
    pred = fresh.predict_gain(CANDIDATES[EXPOSING], disp, return_confidences=True)
    assert pred.predicted_confidence is not None
    q_G = transform_points(invert(CANDIDATES[EXPOSING]), fresh.positions_M)
    lo, hi = WSG50.closing_region
    inside = np.all((q_G >= lo) & (q_G <= hi), axis=1)
    assert inside.sum() > 20
    assert np.all(pred.predicted_confidence[0, inside] == 0.0)
    assert pred.predicted_confidence[0, ~inside].max() > 0.9


# ----------------------------------------------------------------------------- timings (printed)


def _median_ms(fn: object, n: int) -> float:
    assert callable(fn)
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts) * 1e3)


def test_timing_update_and_predict(capsys: pytest.CaptureFixture[str]) -> None:
    """A 20 cm cube (5 mm voxels, ~10k voxels) 0.5-0.6 m from a 640x480 camera."""
    ext = np.array([0.2, 0.2, 0.2])
    pts_O = np.asarray(box_mesh(ext).sample_points_uniformly(60000).points)
    X_WO = make_pose(rot_z(0.3), [0.5, 0.0, 0.1])
    m = ConfidenceMap.from_cloud(transform_points(X_WO, pts_O), None, X_WO)
    X_WC = look_at([0.05, 0.1, 0.35], [0.5, 0.0, 0.1])
    depth = MeshRenderer(box_mesh(ext)).depth(X_WO, X_WC)
    m.update(depth, K, X_WC, X_WO)  # builds the ray-cast scene once
    g = m.update(depth, K, X_WC, X_WO)
    update_ms = _median_ms(lambda: m.update(depth, K, X_WC, X_WO), 30)
    full = m.copy(dataclasses.replace(m.config, pixel_stride=1))
    full.update(depth, K, X_WC, X_WO)
    full_ms = _median_ms(lambda: full.update(depth, K, X_WC, X_WO), 5)

    disp = DisplayModel.in_front_of_camera(X_WC, K)
    fresh = m.copy()
    fresh.confidence[:] = 0.0  # worst case: every voxel still unseen
    cand = grasp_X_MG([0, 1, 0], [1, 0, 0])[None]
    cand[0, :3, 3] = [0.0, -0.05, 0.0]
    fresh.predict_gain(cand, disp)
    predict_ms = _median_ms(lambda: fresh.predict_gain(cand, disp), 10)
    rng = np.random.default_rng(0)
    batch = np.stack(
        [make_pose(rot_z(a) @ rot_x(b), cand[0, :3, 3]) @ cand[0] for a, b in rng.uniform(-3, 3, (50, 2))]
    )
    batch_ms = _median_ms(lambda: fresh.predict_gain(batch, disp), 3)
    with capsys.disabled():
        print(
            f"\n[coverage timing] {m.n_voxels} voxels, {m.raycaster.n_triangles} splat triangles; "
            f"update_ms={update_ms:.2f} (stride {g.pixel_stride}, {g.n_rays} rays, {g.n_hits} hits), "
            f"update_ms at stride 1={full_ms:.1f}; predict_ms (8 views, 1 candidate, all unseen)={predict_ms:.2f}; "
            f"predict 50 candidates={batch_ms:.0f} ms"
        )


# ----------------------------------------------------------------------------- slips


def test_depth_consistency_drops_when_the_object_turned_in_the_grasp(box_scene: dict[str, object]) -> None:
    renderer = box_scene["renderer"]
    assert isinstance(renderer, MeshRenderer)
    m = box_scene["map"].copy()  # type: ignore[union-attr]
    good = m.update(renderer.depth(BOX_X_WO0, SCAN_X_WC), K, SCAN_X_WC, BOX_X_WO0)
    assert good.depth_consistency is not None and good.depth_consistency > 0.9
    turned = BOX_X_WO0 @ make_pose(rot_x(np.deg2rad(90.0)), [0.0, 0.0, 0.0])
    bad = m.update(renderer.depth(turned, SCAN_X_WC), K, SCAN_X_WC, BOX_X_WO0)
    assert bad.depth_consistency is not None and bad.depth_consistency < 0.5
    assert m.update(None, K, SCAN_X_WC, BOX_X_WO0, image_size=HW).depth_consistency is None


def test_a_slip_during_a_display_takes_back_its_credit_and_the_regrasp_still_sees_the_bottom() -> None:
    """The object turns 90 deg in the fingers half-way through a display: the frames after the slip
    would credit the bottom at the wrong pose. The tracker detects the slip, takes that credit back,
    and a later display at the re-registered pose sees the bottom."""
    from robot.cell import CameraInfo
    from robot.coverage_tracking import CoverageTracker, RegraspConfig
    from robot.events import SlipDetected
    from robot.pointcloud import PointCloud

    renderer = MeshRenderer(box_mesh(BOX_EXT))
    pts_O = np.asarray(box_mesh(BOX_EXT).sample_points_uniformly(40000).points)
    pts_O = pts_O[pts_O[:, 2] > -BOX_EXT[2] / 2 + 1e-3]
    events: list[object] = []
    cam = CameraInfo("scan", HW[1], HW[0], K, SCAN_X_WC)
    tracker = CoverageTracker(
        PointCloud(transform_points(BOX_X_WO0, pts_O)),
        BOX_X_WO0,
        cam,
        RegraspConfig(slip_detection=True),
        events.append,
        "box",
    )
    X_GO = object_pose_in_grasp(BOX_X_WO0, BOX_X_WO0 @ grasp_X_MG([0, 1, 0], [1, 0, 0]))
    slip = make_pose(rot_x(np.deg2rad(90.0)), [0.0, 0.0, 0.0])  # in O: the object turns about its x
    c = SCAN_X_WC[:3, 3] + 0.45 * SCAN_X_WC[:3, 2]  # display point in front of the camera

    view = c - SCAN_X_WC[:3, 3]
    axis = np.cross(view, [0.0, 0.0, 1.0])
    axis /= np.linalg.norm(axis)  # horizontal, across the view: a turn shows top, front, bottom, back

    def display(grasp: int, slipped_after: int | None) -> None:
        from scipy.spatial.transform import Rotation

        for k, a in enumerate(np.linspace(0.0, 2 * np.pi, 40, endpoint=False)):
            R = Rotation.from_rotvec(a * axis).as_matrix() @ BOX_X_WO0[:3, :3]
            X_WO = make_pose(R, c)  # where the robot's kinematics put the object
            X_WG = X_WO @ invert(X_GO)
            X_WO_true = X_WO @ (slip if slipped_after is not None and k >= slipped_after else np.eye(4))
            tracker.update(renderer.depth(X_WO_true, SCAN_X_WC), float(k), X_WG, X_GO, 0.09, grasp)

    display(0, slipped_after=10)
    slips = [e for e in events if isinstance(e, SlipDetected)]
    assert len(slips) == 1 and slips[0].grasp_index == 0
    assert 0 in tracker.slipped_grasps
    bottom = tracker.map.is_bottom
    after_slip = tracker.map.confidence.copy()
    display(1, slipped_after=None)  # the next grasp, with the pose the re-registration gave
    assert not [e for e in events if isinstance(e, SlipDetected) and e.grasp_index == 1]
    assert tracker.map.confidence[bottom].mean() > after_slip[bottom].mean()
    assert np.all(tracker.map.confidence >= after_slip - 1e-12)


def test_in_hand_alignment_corrects_a_pushed_grasp_before_crediting_the_map() -> None:
    """The fingers pushed the box 15 mm along the closing axis and turned it 6 deg: the tracker
    measures the offset from the display's first frames (the map credits the true pose) while a
    tracker without the correction keeps the kinematic estimate."""
    from scipy.spatial.transform import Rotation

    from robot.cell import CameraInfo
    from robot.coverage_tracking import CoverageTracker, RegraspConfig
    from robot.inhand_registration import InHandConfig
    from robot.pointcloud import PointCloud

    renderer = MeshRenderer(box_mesh(BOX_EXT))
    pts_O = np.asarray(box_mesh(BOX_EXT).sample_points_uniformly(40000).points)
    pts_O = pts_O[pts_O[:, 2] > -BOX_EXT[2] / 2 + 1e-3]
    cam = CameraInfo("scan", HW[1], HW[0], K, SCAN_X_WC)
    X_GO = object_pose_in_grasp(BOX_X_WO0, BOX_X_WO0 @ grasp_X_MG([0, 1, 0], [1, 0, 0]))
    push = make_pose(rot_z(np.deg2rad(6.0)), [0.015, 0.0, 0.0])  # in O
    X_GO_true = X_GO @ push
    c = SCAN_X_WC[:3, 3] + 0.45 * SCAN_X_WC[:3, 2]
    axis = np.cross(c - SCAN_X_WC[:3, 3], [0.0, 0.0, 1.0])
    axis /= np.linalg.norm(axis)
    trackers = {
        on: CoverageTracker(
            PointCloud(transform_points(BOX_X_WO0, pts_O)),
            BOX_X_WO0,
            cam,
            RegraspConfig(inhand=InHandConfig(enabled=on, frames=6, frame_step=1)),
            lambda e: None,
            "box",
        )
        for on in (True, False)
    }
    for k, a in enumerate(np.linspace(0.0, np.pi, 12, endpoint=False)):
        X_WO = make_pose(Rotation.from_rotvec(a * axis).as_matrix() @ BOX_X_WO0[:3, :3], c)
        X_WG = X_WO @ invert(X_GO)  # where the robot believes the object is
        depth = renderer.depth(X_WG @ X_GO_true, SCAN_X_WC)
        for t in trackers.values():
            t.update(depth, float(k), X_WG, X_GO, 0.09, 0)
    on, off = trackers[True], trackers[False]
    res = on.finish_grasp(0)
    assert res is not None and res.accepted and res.fitness_after > res.fitness_before
    err = invert(X_GO_true) @ on.grasp_offset(0, X_GO)
    assert np.linalg.norm(err[:3, 3]) < 0.003
    assert np.degrees(np.arccos(np.clip((np.trace(err[:3, :3]) - 1) / 2, -1, 1))) < 1.5
    assert off.finish_grasp(0) is None and np.allclose(off.grasp_offset(0, X_GO), X_GO)
    assert len(on.history) == len(off.history)  # every buffered frame was applied
    # the displays' object model (regrasp registration) lies on the box, in O, at the measured offset
    model = on.model_points()
    assert len(model) > len(on.map.positions_M) // 2
    inside = np.abs(model) <= BOX_EXT / 2 + 0.003
    assert np.mean(np.all(inside, axis=1)) > 0.97
    depth_in = np.min(BOX_EXT / 2 - np.abs(model), axis=1)  # distance inside the nearest face
    assert np.mean(depth_in < 0.004) > 0.95


def test_in_hand_alignment_rejects_points_that_are_not_the_object() -> None:
    from robot.inhand_registration import align_in_hand

    pts_O = np.asarray(box_mesh(BOX_EXT).sample_points_uniformly(20000).points)
    m = ConfidenceMap.from_cloud(pts_O, None, np.eye(4), CoverageConfig(fill_bottom=False))
    rng = np.random.default_rng(0)
    noise = rng.uniform(-0.1, 0.1, size=(3000, 3))
    res = align_in_hand(noise, m.positions_M, m.normals_M, np.eye(4))
    assert not res.accepted and np.allclose(res.X_GO, np.eye(4)) and res.reason

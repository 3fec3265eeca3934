"""Planning clouds: back-projection, crops, support removal, downsampling, normals, clusters."""

from __future__ import annotations

import numpy as np
import pytest

from robot.pointcloud import (
    Box,
    PointCloud,
    crop_box,
    depth_to_points,
    estimate_normals,
    euclidean_clusters,
    flatten_cluster,
    principal_axes,
    principal_axis_xy,
    remove_statistical_outliers,
    remove_support,
    voxel_downsample,
)
from robot.transforms import look_at, make_pose, rot_z, transform_points

K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])


def sphere(n: int = 2000, r: float = 0.05, c=(0.5, 0.0, 0.3)) -> np.ndarray:
    g = np.random.default_rng(0).normal(size=(n, 3))
    return np.asarray(c) + r * g / np.linalg.norm(g, axis=1, keepdims=True)


def box_surface(size, centre, spacing=0.005) -> np.ndarray:
    lo, hi = np.asarray(centre) - np.asarray(size) / 2, np.asarray(centre) + np.asarray(size) / 2
    axes = [np.arange(lo[i], hi[i] + 1e-9, spacing) for i in range(3)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    on = np.any(np.isclose(g, lo, atol=1e-9) | np.isclose(g, hi, atol=1e-9), axis=1)
    return g[on]


def test_depth_back_projection_round_trip() -> None:
    X_WC = look_at([0.0, -0.6, 0.5], [0.0, 0.0, 0.1])
    pts_W = np.random.default_rng(1).uniform([-0.1, -0.1, 0.0], [0.1, 0.1, 0.2], size=(300, 3))
    p_C = transform_points(np.linalg.inv(X_WC), pts_W)
    uv = (p_C @ K.T)[:, :2] / p_C[:, 2:]
    u, v = np.round(uv).astype(int).T
    depth = np.zeros((480, 640), np.float32)
    depth[v, u] = p_C[:, 2]
    rgb = np.zeros((480, 640, 3), np.uint8)
    rgb[v, u] = [10, 20, 30]
    cloud = depth_to_points(depth, K, X_WC, rgb)
    assert len(cloud) == len(np.unique(v * 640 + u))
    assert cloud.colors is not None and np.all(cloud.colors == [10, 20, 30])
    # Each back-projected point is within half a pixel (~0.6 mm at 0.7 m) of a true point.
    d = np.linalg.norm(cloud.points[:, None] - pts_W[None], axis=2).min(axis=1)
    assert d.max() < 2e-3


def test_crop_and_support_removal() -> None:
    table = np.c_[np.random.default_rng(2).uniform(-0.3, 0.3, (400, 2)), np.zeros(400)]
    obj = box_surface((0.05, 0.05, 0.05), (0.0, 0.0, 0.03))
    wall = box_surface((0.01, 0.2, 0.1), (0.25, 0.0, 0.05))
    far = np.array([[2.0, 0.0, 0.1]])
    cloud = PointCloud(np.vstack([table, obj, wall, far]))
    cropped = crop_box(cloud, [-0.5, -0.5, -0.1], [0.5, 0.5, 0.5])
    assert len(cropped) == len(cloud) - 1
    kept = remove_support(
        cropped, z_min_m=0.0, boxes=[Box((0.24, -0.1, 0.0), (0.26, 0.1, 0.1))], margin_m=0.002
    )
    assert np.all(np.abs(kept.points[:, 0]) < 0.03) and np.all(kept.points[:, 2] > 0.002)
    posed = Box((-0.01, -0.1, 0.0), (0.01, 0.1, 0.1), make_pose(rot_z(0.0), [0.25, 0.0, 0.0]))
    assert posed.contains(wall, margin_m=1e-6).all()


def test_voxel_downsample_keeps_one_point_per_voxel() -> None:
    p = np.random.default_rng(3).uniform(0, 0.1, (5000, 3))
    n = np.tile([0.0, 0.0, 1.0], (5000, 1))
    down = voxel_downsample(PointCloud(p, n), 0.02)
    assert len(down) == 125
    assert down.normals is not None and np.allclose(np.linalg.norm(down.normals, axis=1), 1.0)
    assert len(np.unique(np.floor(down.points / 0.02), axis=0)) == 125


def test_normals_outward_from_centroid_and_toward_camera() -> None:
    p = sphere()
    c = estimate_normals(PointCloud(p), k=16)
    radial = (p - p.mean(axis=0)) / np.linalg.norm(p - p.mean(axis=0), axis=1, keepdims=True)
    assert c.normals is not None and np.einsum("ij,ij->i", c.normals, radial).min() > 0.95
    cam = np.array([0.5, -1.0, 0.3])
    front = p[p[:, 1] < -0.02]  # a single-view cap facing the camera
    c2 = estimate_normals(PointCloud(front), k=16, orient="camera", camera_position_W=cam)
    assert c2.normals is not None and np.all(np.einsum("ij,ij->i", c2.normals, cam - front) > 0)


def test_statistical_outliers_removed() -> None:
    p = np.vstack([sphere(), [[0.9, 0.9, 0.9], [0.5, 0.0, 0.6]]])
    kept = remove_statistical_outliers(PointCloud(p), k=10, std_ratio=2.0)
    assert len(kept) >= 1990 and not np.any(np.all(np.isclose(kept.points, [0.9, 0.9, 0.9]), axis=1))


def test_clustering_separates_two_boxes_5cm_apart() -> None:
    a = box_surface((0.06, 0.09, 0.15), (0.0, 0.0, 0.075))
    b = box_surface((0.06, 0.09, 0.15), (0.06 + 0.05, 0.0, 0.075))  # 5 cm gap between faces
    clusters = euclidean_clusters(PointCloud(np.vstack([a, b])), tolerance_m=0.01, min_points=10)
    assert len(clusters) == 2
    assert sorted(len(c) for c in clusters) == sorted([len(a), len(b)])
    xs = sorted(c.points[:, 0].mean() for c in clusters)
    assert xs == pytest.approx([0.0, 0.11], abs=1e-6)


def test_flatten_cluster_and_principal_axis() -> None:
    yaw = 0.5
    pts = transform_points(
        make_pose(rot_z(yaw), [0.2, 0.1, 0.0]), box_surface((0.15, 0.06, 0.08), (0, 0, 0.04))
    )
    flat = flatten_cluster(PointCloud(pts), 0.005)
    assert np.allclose(flat.points[:, 2], pts[:, 2].max())
    assert flat.normals is not None and np.allclose(flat.normals, [0, 0, 1])
    assert len(flat) < len(pts)
    a = principal_axis_xy(flat.points)
    assert a[2] == 0.0 and abs(a @ [np.cos(yaw), np.sin(yaw), 0.0]) > 0.999
    _, axes, var = principal_axes(pts)
    assert np.all(np.diff(var) <= 0) and np.linalg.det(axes) == pytest.approx(1.0)

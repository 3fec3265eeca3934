"""Planning clouds from the cell's cameras: the object on the stage, the objects in the bin.

Everything here uses only what a real cell offers (RGBD frames, K, X_WC, the known
layout of the table, bins and stage); units are metres, points in the world frame W.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from robot.cell import Cell
from robot.pointcloud import (
    PointCloud,
    crop_box,
    depth_to_points,
    estimate_normals,
    euclidean_clusters,
    remove_statistical_outliers,
    voxel_downsample,
)


@dataclass(frozen=True)
class WorkspaceLayout:
    """Where the cell's fixed furniture is (W, m): what perception crops and removes."""

    stage_center_xy_m: tuple[float, float]
    """Centre of the scanning stage top."""
    stage_size_m: tuple[float, float, float]
    """Stage size x, y and height (top at z = height)."""
    input_bin_center_xy_m: tuple[float, float]
    """Centre of the input bin."""
    output_bin_center_xy_m: tuple[float, float]
    """Centre of the output bin."""
    bin_inner_size_m: tuple[float, float, float]
    """Inner size x, y and wall height of the bins."""
    bin_floor_z_m: float
    """Height of the bins' inner floor."""
    stage_rim_m: tuple[float, float] = (0.0, 0.0)
    """Height and thickness of the lip around the stage top."""

    @property
    def stage_top_z_m(self) -> float:
        """Height of the stage top."""
        return float(self.stage_size_m[2])


@dataclass(frozen=True)
class CloudConfig:
    """How planning clouds are made."""

    voxel_m: float = 0.003
    """Voxel size of the merged cloud."""
    above_support_m: float = 0.004
    """Points closer than this to the supporting surface (stage top, bin floor) are removed."""
    max_height_m: float = 0.30
    """Crop height above the support."""
    stage_margin_m: float = 0.06
    """How far beyond the stage's edges an object may overhang."""
    bin_wall_margin_m: float = 0.012
    """Points within this distance of a bin wall are removed."""
    normal_neighbours: int = 16
    """k of the PCA normals."""
    outlier_std_ratio: float = 2.5
    """Statistical outlier removal threshold."""
    cluster_tolerance_m: float = 0.008
    """Points closer than this belong to the same object."""
    min_cluster_points: int = 40
    """Smaller clusters are noise."""


def _camera_cloud(cell: Cell, camera: str, lo: np.ndarray, hi: np.ndarray, cfg: CloudConfig) -> PointCloud:
    info = cell.cameras()[camera]
    frame = cell.capture(camera)
    cloud = depth_to_points(frame.depth_m, info.K, info.X_WC, frame.rgb)
    cloud = crop_box(cloud, lo, hi)
    if len(cloud) < cfg.normal_neighbours + 1:
        return cloud
    cloud = voxel_downsample(cloud, cfg.voxel_m)
    if len(cloud) < cfg.normal_neighbours + 1:
        return PointCloud(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3), np.uint8))
    return estimate_normals(cloud, cfg.normal_neighbours, orient="camera", camera_position_W=info.X_WC[:3, 3])


def merge(clouds: Sequence[PointCloud], cfg: CloudConfig) -> PointCloud:
    """Concatenate clouds (normals, colours kept), voxel-downsample and remove outliers."""
    parts = [c for c in clouds if len(c)]
    if not parts:
        return PointCloud(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3), np.uint8))
    normals = None if any(c.normals is None for c in parts) else np.concatenate([c.normals for c in parts])  # type: ignore[misc]
    colors = None if any(c.colors is None for c in parts) else np.concatenate([c.colors for c in parts])  # type: ignore[misc]
    cloud = PointCloud(np.concatenate([c.points for c in parts]), normals, colors)
    cloud = voxel_downsample(cloud, cfg.voxel_m)
    return remove_statistical_outliers(cloud, cfg.normal_neighbours, cfg.outlier_std_ratio)


def observe_stage(
    cell: Cell, layout: WorkspaceLayout, cameras: Sequence[str], cfg: CloudConfig | None = None
) -> PointCloud:
    """The object on the stage from several cameras: merged, with outward normals (W)."""
    cfg = cfg or CloudConfig()
    cx, cy = layout.stage_center_xy_m
    sx, sy, top = layout.stage_size_m
    lo = np.array(
        [cx - sx / 2 - cfg.stage_margin_m, cy - sy / 2 - cfg.stage_margin_m, top + cfg.above_support_m]
    )
    hi = np.array(
        [cx + sx / 2 + cfg.stage_margin_m, cy + sy / 2 + cfg.stage_margin_m, top + cfg.max_height_m]
    )
    cloud = merge([_camera_cloud(cell, cam, lo, hi, cfg) for cam in cameras], cfg)
    rim_h, rim_t = layout.stage_rim_m
    if rim_h > 0 and len(cloud):  # the lip around the stage is furniture, not object
        d = np.abs(cloud.points[:, :2] - np.array([cx, cy]))
        on_rim = np.any(d > np.array([sx, sy]) / 2 - rim_t - 0.004, axis=1) & (
            cloud.points[:, 2] < top + rim_h + 0.004
        )
        cloud = cloud.select(~on_rim)
    if len(cloud) > 3 * cfg.min_cluster_points:  # keep the object, drop stray specks (e.g. a finger tip)
        clusters = euclidean_clusters(cloud, cfg.cluster_tolerance_m, cfg.min_cluster_points)
        if clusters:
            cloud = clusters[0]
    return cloud


def observe_bin(
    cell: Cell, layout: WorkspaceLayout, camera: str, cfg: CloudConfig | None = None, which: str = "input"
) -> tuple[list[PointCloud], PointCloud]:
    """Objects in a bin as clusters (largest first) and the whole cropped bin cloud (W)."""
    cfg = cfg or CloudConfig()
    cx, cy = layout.input_bin_center_xy_m if which == "input" else layout.output_bin_center_xy_m
    ix, iy, _ = layout.bin_inner_size_m
    m = cfg.bin_wall_margin_m
    lo = np.array([cx - ix / 2 + m, cy - iy / 2 + m, layout.bin_floor_z_m + cfg.above_support_m])
    hi = np.array([cx + ix / 2 - m, cy + iy / 2 - m, layout.bin_floor_z_m + cfg.max_height_m])
    cloud = _camera_cloud(cell, camera, lo, hi, cfg)
    if len(cloud) == 0:
        return [], cloud
    cloud = remove_statistical_outliers(cloud, cfg.normal_neighbours, cfg.outlier_std_ratio)
    return euclidean_clusters(cloud, cfg.cluster_tolerance_m, cfg.min_cluster_points), cloud


def support_points(layout: WorkspaceLayout, where: str, spacing_m: float = 0.015) -> np.ndarray:
    """Points (W, m) on the surfaces an object rests on, as grasp-planning obstacles.

    ``where`` is ``stage`` (the stage top, a little wider than it) or ``input``/``output`` (the
    bin's floor and walls). Candidates are backed off until the fingers clear these too.
    """

    def grid(x0: float, x1: float, y0: float, y1: float, z: float) -> np.ndarray:
        xs = np.arange(x0, x1 + 1e-9, spacing_m)
        ys = np.arange(y0, y1 + 1e-9, spacing_m)
        X, Y = np.meshgrid(xs, ys, indexing="ij")
        return np.stack([X.ravel(), Y.ravel(), np.full(X.size, z)], axis=1)

    if where == "stage":
        cx, cy = layout.stage_center_xy_m
        sx, sy, top = layout.stage_size_m
        m = 0.04
        pts = [grid(cx - sx / 2 - m, cx + sx / 2 + m, cy - sy / 2 - m, cy + sy / 2 + m, top)]
        rim_h, rim_t = layout.stage_rim_m
        if rim_h > 0:
            band = grid(cx - sx / 2, cx + sx / 2, cy - sy / 2, cy + sy / 2, top + rim_h)
            edge = np.any(
                np.abs(band[:, :2] - np.array([cx, cy])) > np.array([sx, sy]) / 2 - rim_t - 1e-9, axis=1
            )
            pts.append(band[edge])
        return np.vstack(pts)
    cx, cy = layout.input_bin_center_xy_m if where == "input" else layout.output_bin_center_xy_m
    ix, iy, wall = layout.bin_inner_size_m
    floor = grid(cx - ix / 2, cx + ix / 2, cy - iy / 2, cy + iy / 2, layout.bin_floor_z_m)
    zs = np.arange(layout.bin_floor_z_m, layout.bin_floor_z_m + wall + 1e-9, spacing_m)
    walls = []
    for x in (cx - ix / 2, cx + ix / 2):
        Y, Z = np.meshgrid(np.arange(cy - iy / 2, cy + iy / 2 + 1e-9, spacing_m), zs, indexing="ij")
        walls.append(np.stack([np.full(Y.size, x), Y.ravel(), Z.ravel()], axis=1))
    for y in (cy - iy / 2, cy + iy / 2):
        X, Z = np.meshgrid(np.arange(cx - ix / 2, cx + ix / 2 + 1e-9, spacing_m), zs, indexing="ij")
        walls.append(np.stack([X.ravel(), np.full(X.size, y), Z.ravel()], axis=1))
    return np.vstack([floor, *walls])

"""Planning point clouds: depth back-projection, cropping, downsampling, normals, clusters.

Everything here is vectorised numpy/scipy (no open3d import, which is slow to load).
Points are (N, 3) float64 metres in the world frame W unless a docstring says
otherwise; normals are (N, 3) unit vectors; colours are (N, 3) uint8 RGB.
Cameras follow OpenCV (x right, y down, z forward), intrinsics ``K`` is 3x3.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from robot.errors import InvalidInputError
from robot.transforms import invert, transform_points

FloatArray = NDArray[np.float64]


@dataclass
class PointCloud:
    """Points (N, 3) in W (m), with optional unit normals (N, 3) and uint8 RGB colours (N, 3)."""

    points: FloatArray
    normals: FloatArray | None = None
    colors: NDArray[np.uint8] | None = None

    def __post_init__(self) -> None:
        self.points = np.asarray(self.points, dtype=np.float64).reshape(-1, 3)
        n = len(self.points)
        if self.normals is not None:
            self.normals = np.asarray(self.normals, dtype=np.float64).reshape(-1, 3)
            if len(self.normals) != n:
                raise InvalidInputError("normals and points differ in length")
        if self.colors is not None:
            self.colors = np.asarray(self.colors, dtype=np.uint8).reshape(-1, 3)
            if len(self.colors) != n:
                raise InvalidInputError("colors and points differ in length")

    def __len__(self) -> int:
        return len(self.points)

    def select(self, index: ArrayLike) -> PointCloud:
        """Sub-cloud from a boolean mask or an integer index array."""
        idx = np.asarray(index)
        return PointCloud(
            self.points[idx],
            None if self.normals is None else self.normals[idx],
            None if self.colors is None else self.colors[idx],
        )

    def transformed(self, X_AW: ArrayLike) -> PointCloud:
        """The cloud expressed in frame A, given ``X_AW`` (normals rotated, colours kept)."""
        X = np.asarray(X_AW, dtype=np.float64)
        normals = None if self.normals is None else self.normals @ X[:3, :3].T
        return PointCloud(transform_points(X, self.points), normals, self.colors)


@dataclass(frozen=True)
class Box:
    """A box given by lower/upper corners ``lo``, ``hi`` (m) in its own frame B, posed by ``X_WB``.

    ``X_WB = None`` means B = W, i.e. an axis-aligned world box (table, bin wall, stage top).
    """

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    X_WB: FloatArray | None = None

    def contains(self, points_W: FloatArray, margin_m: float = 0.0) -> NDArray[np.bool_]:
        """Boolean (N,) mask of points within the box grown by ``margin_m`` on every side."""
        p = points_W if self.X_WB is None else transform_points(invert(self.X_WB), points_W)
        lo = np.asarray(self.lo) - margin_m
        hi = np.asarray(self.hi) + margin_m
        return np.all((p >= lo) & (p <= hi), axis=1)


def depth_to_points(
    depth_m: ArrayLike,
    K: ArrayLike,
    X_WC: ArrayLike,
    rgb: ArrayLike | None = None,
    *,
    mask: ArrayLike | None = None,
    min_depth_m: float = 1e-3,
    max_depth_m: float = np.inf,
) -> PointCloud:
    """Back-project an (H, W) float depth image (m, 0 = invalid) to world points.

    Pixel (u, v) = (column, row) with depth z gives ``p_C = z K^-1 [u, v, 1]`` in the OpenCV
    camera frame C, then ``p_W = X_WC p_C``. ``rgb`` (H, W, 3) uint8 gives per-point colours;
    ``mask`` (H, W) keeps only nonzero pixels.
    """
    d = np.asarray(depth_m, dtype=np.float64)
    Kf = np.asarray(K, dtype=np.float64)
    valid = np.isfinite(d) & (d > min_depth_m) & (d < max_depth_m)
    if mask is not None:
        valid &= np.asarray(mask) != 0
    v, u = np.nonzero(valid)
    z = d[v, u]
    x = (u - Kf[0, 2]) * z / Kf[0, 0]
    y = (v - Kf[1, 2]) * z / Kf[1, 1]
    p_W = transform_points(X_WC, np.stack([x, y, z], axis=1))
    colors = None if rgb is None else np.asarray(rgb)[v, u, :3].astype(np.uint8)
    return PointCloud(p_W, None, colors)


def crop_box(cloud: PointCloud, lo: ArrayLike, hi: ArrayLike) -> PointCloud:
    """Keep points inside the world axis-aligned box [lo, hi] (m): the workspace crop."""
    keep = np.all((cloud.points >= np.asarray(lo)) & (cloud.points <= np.asarray(hi)), axis=1)
    return cloud.select(keep)


def remove_support(
    cloud: PointCloud,
    *,
    z_min_m: float | None = None,
    boxes: Sequence[Box] = (),
    margin_m: float = 0.0,
) -> PointCloud:
    """Drop support surfaces: points with z <= ``z_min_m`` and points inside any of ``boxes``.

    ``margin_m`` grows every box (and raises ``z_min_m``) to swallow depth noise (m).
    """
    drop = np.zeros(len(cloud), dtype=bool)
    if z_min_m is not None:
        drop |= cloud.points[:, 2] <= z_min_m + margin_m
    for box in boxes:
        drop |= box.contains(cloud.points, margin_m)
    return cloud.select(~drop)


def voxel_downsample(cloud: PointCloud, voxel_size_m: float) -> PointCloud:
    """Average points (and normals, colours) falling in the same cubic voxel of edge ``voxel_size_m``."""
    if len(cloud) == 0:
        return cloud
    if voxel_size_m <= 0:
        raise InvalidInputError("voxel_size_m must be positive")
    ijk = np.floor(cloud.points / voxel_size_m).astype(np.int64)
    ijk -= ijk.min(axis=0)
    dims = ijk.max(axis=0) + 1
    key = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    _, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
    m = len(counts)

    def mean(a: FloatArray) -> FloatArray:
        return np.stack([np.bincount(inv, a[:, k], m) for k in range(3)], axis=1) / counts[:, None]

    normals = None
    if cloud.normals is not None:
        normals = mean(cloud.normals)
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    colors = (
        None if cloud.colors is None else np.round(mean(cloud.colors.astype(np.float64))).astype(np.uint8)
    )
    return PointCloud(mean(cloud.points), normals, colors)


def estimate_normals(
    cloud: PointCloud,
    k: int = 16,
    orient: Literal["centroid", "camera"] = "centroid",
    camera_position_W: ArrayLike | None = None,
) -> PointCloud:
    """Normals by PCA over the k nearest neighbours, oriented outward.

    ``orient="centroid"`` flips each normal away from the cloud's centroid (closed, multi-view
    object clouds); ``orient="camera"`` flips it toward ``camera_position_W`` (single-view clouds).
    """
    n = len(cloud)
    if n < 3:
        raise InvalidInputError("need at least 3 points to estimate normals")
    _, nbr = cKDTree(cloud.points).query(cloud.points, k=min(k, n))
    nb = cloud.points[nbr]
    nb = nb - nb.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", nb, nb)
    normals = np.linalg.eigh(cov)[1][:, :, 0]
    if orient == "centroid":
        ref = cloud.points - cloud.points.mean(axis=0)
    elif orient == "camera":
        if camera_position_W is None:
            raise InvalidInputError('orient="camera" needs camera_position_W')
        ref = np.asarray(camera_position_W, dtype=np.float64) - cloud.points
    else:
        raise InvalidInputError(f"unknown orientation {orient!r}")
    normals *= np.where(np.einsum("ij,ij->i", normals, ref) < 0, -1.0, 1.0)[:, None]
    return PointCloud(cloud.points, normals, cloud.colors)


def remove_statistical_outliers(cloud: PointCloud, k: int = 16, std_ratio: float = 2.0) -> PointCloud:
    """Drop points whose mean distance to their k neighbours exceeds mean + ``std_ratio`` * std."""
    if len(cloud) <= k:
        return cloud
    dist, _ = cKDTree(cloud.points).query(cloud.points, k=k + 1)
    mean_d = dist[:, 1:].mean(axis=1)
    return cloud.select(mean_d <= mean_d.mean() + std_ratio * mean_d.std())


def euclidean_clusters(
    cloud: PointCloud, tolerance_m: float = 0.01, min_points: int = 20
) -> list[PointCloud]:
    """Split a cloud into objects: connected components of the graph linking points closer than
    ``tolerance_m`` (m). Clusters smaller than ``min_points`` are dropped; largest first."""
    n = len(cloud)
    if n == 0:
        return []
    pairs = cKDTree(cloud.points).query_pairs(tolerance_m, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    sizes = np.bincount(labels)
    order = [lab for lab in np.argsort(-sizes, kind="stable") if sizes[lab] >= min_points]
    return [cloud.select(labels == lab) for lab in order]


def principal_axes(points: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
    """PCA of (N, 3) points: (centroid (3,), axes (3, 3) as rows, variances (3,)), largest first.

    Each axis is signed so that its largest-magnitude component is positive (deterministic).
    """
    p = np.asarray(points, dtype=np.float64)
    c = p.mean(axis=0)
    w, v = np.linalg.eigh(np.cov((p - c).T))
    axes = v[:, ::-1].T.copy()
    big = np.argmax(np.abs(axes), axis=1)
    axes *= np.sign(axes[np.arange(3), big])[:, None]
    if np.linalg.det(axes) < 0:
        axes[2] *= -1.0
    return c, axes, w[::-1].copy()


def flatten_cluster(cloud: PointCloud, voxel_size_m: float = 0.005) -> PointCloud:
    """Bin-picking "flattening" (4.5.1): move every point up to the cluster's highest z, then
    voxel-downsample again. Normals of the flat cloud are world +z (up)."""
    p = cloud.points.copy()
    p[:, 2] = p[:, 2].max()
    flat = voxel_downsample(PointCloud(p), voxel_size_m)
    return PointCloud(flat.points, np.tile([0.0, 0.0, 1.0], (len(flat), 1)))


def principal_axis_xy(points: ArrayLike) -> FloatArray:
    """First principal axis (3,) of the points' xy projection: a unit world vector with z = 0,
    signed so its largest component is positive."""
    xy = np.asarray(points, dtype=np.float64)[:, :2]
    w, v = np.linalg.eigh(np.cov((xy - xy.mean(axis=0)).T))
    a = v[:, int(np.argmax(w))]
    a = a * np.sign(a[int(np.argmax(np.abs(a)))])
    return np.array([a[0], a[1], 0.0])

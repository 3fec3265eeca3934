"""Initialisation of the voxel confidence map from the object's cloud (thesis 4.3.3,
"Uncertainty Map Initialization").

:func:`voxels_from_cloud` turns the unoccluded cloud taken before the first grasp into
the voxels of :meth:`robot.coverage.ConfidenceMap.from_cloud`: the cloud is downsampled
to the voxel grid (one voxel per occupied cell, at the mean of its points), the unseen
bottom is filled over the shape traced by the lowest points, and each voxel gets an
outward normal (the mean given normal, or local PCA). Frames as in :mod:`robot.coverage`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage
from scipy.spatial import ConvexHull, QhullError, cKDTree

from robot.errors import InvalidInputError
from robot.transforms import invert, transform_points
from robot.voxel_raycast import unit_vectors

if TYPE_CHECKING:
    from robot.coverage import CoverageConfig

F64 = NDArray[np.float64]
Mat4 = NDArray[np.float64]


def voxels_from_cloud(
    points_W: ArrayLike, normals_W: ArrayLike | None, X_WO0: ArrayLike, cfg: CoverageConfig
) -> tuple[F64, F64, Mat4, NDArray[np.bool_]]:
    """The voxels of a new map: ``(positions_M (N, 3), normals_M (N, 3), X_WV0, is_bottom (N,))``.

    ``points_W`` (N, 3) m and optional ``normals_W`` (N, 3) are in the world, with the
    object at ``X_WO0`` resting on its support (W z up); non-finite points are dropped.
    The grid frame V has the axes of W and its origin at a grid corner below the cloud,
    padded by the hit radius. Bottom voxels (``cfg.fill_bottom``) sit at the height of the
    lowest voxel with downward normals; other normals are the mean given normal per voxel,
    or local PCA over ``cfg.normal_neighbours`` voxels oriented away from the centroid.
    """
    s = cfg.voxel_size_m
    p = np.asarray(points_W, dtype=np.float64).reshape(-1, 3)
    finite = np.all(np.isfinite(p), axis=1)
    p = p[finite]
    if len(p) == 0:
        raise InvalidInputError("from_cloud needs at least one finite point")
    pad = int(np.ceil(cfg.hit_radius / s)) + 2
    origin_W = np.floor(p.min(axis=0) / s) * s - pad * s
    X_WV0 = np.eye(4)
    X_WV0[:3, 3] = origin_W
    cell = np.floor((p - origin_W) / s).astype(np.int64)
    ijk, inverse, counts = np.unique(cell, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    pos = np.zeros((len(ijk), 3))
    np.add.at(pos, inverse, p - origin_W)
    pos /= counts[:, None]
    pos = np.clip(pos, (ijk + 1e-6) * s, (ijk + 1 - 1e-6) * s)  # stay inside the cell despite rounding

    given: F64 | None = None
    if normals_W is not None:
        given = np.zeros((len(ijk), 3))
        np.add.at(given, inverse, np.asarray(normals_W, dtype=np.float64).reshape(-1, 3)[finite])

    is_bottom = np.zeros(len(ijk), bool)
    if cfg.fill_bottom:
        extra = _bottom_positions(ijk, pos, cfg)
        if len(extra):
            pos = np.concatenate([pos, extra])
            is_bottom = np.concatenate([is_bottom, np.ones(len(extra), bool)])
            if given is not None:
                given = np.concatenate([given, np.zeros((len(extra), 3))])

    normals_V = _pca_normals(pos, cfg.normal_neighbours)  # V has the axes of W
    if given is not None:
        ok = np.linalg.norm(given, axis=1) > 1e-9
        normals_V[ok] = unit_vectors(given[ok])
    normals_V[is_bottom] = np.array([0.0, 0.0, -1.0])
    R_MW = np.asarray(X_WO0, dtype=np.float64)[:3, :3].T
    X_MV = invert(X_WO0) @ X_WV0
    return transform_points(X_MV, pos), normals_V @ R_MW.T, X_WV0, is_bottom


def _bottom_positions(ijk: NDArray[np.int64], pos_V: F64, cfg: CoverageConfig) -> F64:
    """Bottom-fill voxel positions (V, m): the empty cells of the lowest voxel layer inside
    the shape traced by the voxels within ``bottom_band`` of the lowest one, at its height."""
    s = cfg.voxel_size_m
    z0 = float(pos_V[:, 2].min())
    k0 = int(np.floor(z0 / s))
    ij = np.unique(ijk[pos_V[:, 2] <= z0 + cfg.bottom_band][:, :2], axis=0)
    lo = ij.min(axis=0)
    dims = ij.max(axis=0) - lo + 1
    inside: NDArray[np.bool_] | None = None
    if cfg.bottom_fill_mode == "hull" and len(ij) >= 3:
        try:
            eq = ConvexHull(ij.astype(np.float64)).equations  # a*i + b*j + c <= 0 inside
            gi, gj = np.meshgrid(np.arange(dims[0]) + lo[0], np.arange(dims[1]) + lo[1], indexing="ij")
            pts = np.stack([gi.ravel(), gj.ravel()], axis=1).astype(np.float64)
            inside = np.all(pts @ eq[:, :2].T + eq[:, 2] <= 1e-6, axis=1).reshape(tuple(dims))
        except QhullError:  # collinear outline: fall back to the outline fill
            inside = None
    if inside is None:
        occ = np.zeros(tuple(int(d) + 2 for d in dims), dtype=bool)
        occ[ij[:, 0] - lo[0] + 1, ij[:, 1] - lo[1] + 1] = True
        occ |= ndimage.binary_closing(occ, structure=np.ones((3, 3), bool))
        inside = ndimage.binary_fill_holes(occ)[1:-1, 1:-1]
    cells = np.argwhere(inside) + lo
    taken = ijk[ijk[:, 2] == k0][:, :2]
    if len(taken) and len(cells):
        span = int(max(cells[:, 1].max(), taken[:, 1].max()) - min(cells[:, 1].min(), taken[:, 1].min()) + 1)
        off = int(min(cells[:, 1].min(), taken[:, 1].min()))
        cells = cells[
            ~np.isin(cells[:, 0] * span + cells[:, 1] - off, taken[:, 0] * span + taken[:, 1] - off)
        ]
    out = np.empty((len(cells), 3))
    out[:, :2] = (cells + 0.5) * s
    out[:, 2] = max(z0, k0 * s)
    return out


def _pca_normals(points: F64, k: int) -> F64:
    """Local-PCA normals (smallest principal axis of k neighbours), oriented away from the centroid."""
    n = len(points)
    if n < 3:
        return unit_vectors(points - points.mean(axis=0) + 1e-12)
    k = int(min(max(k, 3), n))
    _, nb = cKDTree(points).query(points, k=k)
    q = points[nb] - points[nb].mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", q, q)
    _, vecs = np.linalg.eigh(cov)
    normals = vecs[:, :, 0]
    out = points - points.mean(axis=0)
    flip = np.einsum("ij,ij->i", normals, out) < 0
    normals[flip] *= -1
    return unit_vectors(normals)

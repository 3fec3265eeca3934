"""Gripper occlusion mask for the confidence map update: the palm and finger boxes of the
gripper rasterised into the scanning camera's image.

:func:`gripper_mask_from_geometry` draws the boxes of :meth:`GripperGeometry.collision_boxes`
at a gripper pose as filled convex polygons (:func:`project_box_polygon` clips each box at
the near plane and projects it); rays through a masked pixel are occluded by the gripper
and add nothing to the map (thesis Algorithm 1 line 5).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import ConvexHull, QhullError

from robot.gripper import WSG50, GripperGeometry
from robot.transforms import invert, transform_points

Mat4 = NDArray[np.float64]
F64 = NDArray[np.float64]


_BOX_EDGES = np.array(
    [[0, 1], [2, 3], [4, 5], [6, 7], [0, 2], [1, 3], [4, 6], [5, 7], [0, 4], [1, 5], [2, 6], [3, 7]]
)


def _box_corners(lo: F64, hi: F64) -> F64:
    """The 8 corners of an axis-aligned box, bit 0 -> z, bit 1 -> y, bit 2 -> x."""
    b = (np.arange(8)[:, None] >> np.array([2, 1, 0])[None, :]) & 1
    return np.where(b == 1, hi[None, :], lo[None, :])


def project_box_polygon(K: F64, X_CB: Mat4, lo: F64, hi: F64, near_m: float = 1e-3) -> F64 | None:
    """Image polygon (m, 2) px of a box (corners lo, hi in frame B) clipped at the near plane.

    The box cut by the plane z_C = near is convex; its vertices are the corners in front
    and the points where edges cross the plane, and its image is the convex hull of
    their projections. Returns None when the box lies wholly behind the near plane.
    """
    c = transform_points(X_CB, _box_corners(np.asarray(lo, float), np.asarray(hi, float)))
    front = c[:, 2] > near_m
    if not front.any():
        return None
    a, b = c[_BOX_EDGES[:, 0]], c[_BOX_EDGES[:, 1]]
    cross = (a[:, 2] > near_m) != (b[:, 2] > near_m)
    t = (near_m - a[cross, 2]) / (b[cross, 2] - a[cross, 2])
    pts = np.concatenate([c[front], a[cross] + t[:, None] * (b[cross] - a[cross])])
    uvw = pts @ np.asarray(K, dtype=np.float64).T
    return np.asarray(uvw[:, :2] / uvw[:, 2:3], dtype=np.float64)


def _fill_convex(mask: NDArray[np.bool_], uv: F64, dilate_px: float) -> None:
    """Set the pixels whose centre lies in the convex hull of ``uv`` (grown by dilate_px)."""
    H, W = mask.shape
    try:
        eq = ConvexHull(uv).equations  # unit normals: a*u + b*v + c = signed distance (px)
    except (QhullError, ValueError):
        return
    u0 = int(max(0, np.floor(uv[:, 0].min() - dilate_px)))
    u1 = int(min(W - 1, np.ceil(uv[:, 0].max() + dilate_px)))
    v0 = int(max(0, np.floor(uv[:, 1].min() - dilate_px)))
    v1 = int(min(H - 1, np.ceil(uv[:, 1].max() + dilate_px)))
    if u1 < u0 or v1 < v0:
        return
    uu, vv = np.meshgrid(np.arange(u0, u1 + 1), np.arange(v0, v1 + 1))
    d = uu[..., None] * eq[:, 0] + vv[..., None] * eq[:, 1] + eq[:, 2]
    mask[v0 : v1 + 1, u0 : u1 + 1] |= np.all(d <= dilate_px, axis=-1)


def gripper_mask_from_geometry(
    K: ArrayLike,
    X_WC: ArrayLike,
    X_WG: ArrayLike,
    geometry: GripperGeometry = WSG50,
    opening_m: float | None = None,
    image_size: tuple[int, int] = (480, 640),
    dilate_px: float = 0.0,
) -> NDArray[np.uint8]:
    """Gripper mask (H, W) uint8 0/255 rasterised from the palm and finger boxes of ``geometry``.

    The boxes (in G, :meth:`GripperGeometry.collision_boxes` at ``opening_m``, default
    fully open) are placed at ``X_WG``, clipped at the camera's near plane, projected
    with ``K`` from ``X_WC`` and filled as convex polygons (pixel centres at integer
    coordinates). ``dilate_px`` grows each polygon by that many pixels. Only the gripper
    is drawn, not the arm behind it.
    """
    Kf = np.asarray(K, dtype=np.float64)
    H, W = int(image_size[0]), int(image_size[1])
    X_CG = invert(X_WC) @ np.asarray(X_WG, dtype=np.float64)
    mask = np.zeros((H, W), dtype=bool)
    for lo, hi in geometry.collision_boxes(opening_m):
        uv = project_box_polygon(Kf, X_CG, lo, hi)
        if uv is not None:
            _fill_convex(mask, uv, dilate_px)
    return (mask * 255).astype(np.uint8)

"""The object's pose in the gripper, measured at the start of each display.

The loop's estimate ``X_GO = X_WG^-1 X_WO`` of a display grasp comes from the object pose on
the stage before the pick (the first cloud's frame, or a registration of the object after a
place) and the grasp as executed. Closing the fingers pushes the object (a box edge, the short
arm of an L: up to ~20 mm along the closing axis), and a registration after Alg. 3's flip can
be a few degrees off; the confidence map would then credit the display at the wrong pose.

:func:`align_in_hand` corrects ``X_GO`` from the first frames of the display: the depth of
``frames`` display frames (gripper-mask pixels removed, cropped to a sphere about the assumed
object) is back-projected into the gripper frame G (the wrist moves, G is where the object is
fixed) and registered by damped, robust point-to-plane ICP (Tukey weights) to the confidence
map's voxels placed at the assumed ``X_GO``. The correction is kept only when it raises the
share of observed points lying on the map (``fitness``) and stays within bounds; otherwise the
kinematic estimate stays. Units: m, rad.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from robot.errors import InvalidInputError
from robot.pointcloud import depth_to_points
from robot.transforms import invert, transform_points

F64 = NDArray[np.float64]


@dataclass
class InHandConfig:
    """Settings of :func:`align_in_hand`."""

    enabled: bool = True
    """Correct each display grasp's ``X_GO`` from its first frames."""
    frames: int = 12
    """Display frames buffered before the correction (about 2.6° of wrist turn each in the cell)."""
    frame_step: int = 2
    """Use every n-th of the buffered frames for the point set (the others only wait)."""
    pixel_step: int = 2
    """Back-project every n-th pixel in each image direction."""
    voxel_m: float = 0.003
    """Voxel edge the observed points are thinned to before ICP (m)."""
    crop_margin_m: float = 0.03
    """Observed points farther than the map's radius plus this from the assumed object centre are
    dropped (m): the arm, the background."""
    distances_m: tuple[float, ...] = (0.03, 0.015, 0.008, 0.004)
    """ICP correspondence distance of each level, coarse to fine (m)."""
    iterations: int = 30
    """ICP iterations per level at most."""
    damping: float = 1e-2
    """Levenberg damping of each ICP step, relative to the mean curvature of the problem: directions
    the points do not constrain (a round object's turn about its axis) stay where the prior put them."""
    fitness_distance_m: float = 0.004
    """An observed point lies on the map when a voxel centre is within this (m)."""
    min_points: int = 200
    """Fewer observed points than this: no correction."""
    min_fitness_gain: float = 0.03
    """The correction is kept only when it raises the fitness by at least this much ..."""
    min_fitness: float = 0.35
    """... to at least this."""
    max_translation_m: float = 0.08
    """Corrections that move the object's centre farther than this are rejected (m)."""
    max_rotation_rad: float = math.radians(60.0)
    """Corrections that turn the object more than this are rejected (rad)."""


@dataclass
class InHandResult:
    """Outcome of :func:`align_in_hand`."""

    X_GO: F64
    """The estimate to use: corrected when ``accepted``, else the prior."""
    accepted: bool
    fitness_before: float
    fitness_after: float
    translation_m: float
    """How far the correction moves the object's centre."""
    rotation_rad: float
    n_points: int
    reason: str = ""


def observed_points_G(
    depth_m: NDArray[np.floating],
    K: F64,
    X_WC: F64,
    X_WG: F64,
    gripper_mask: NDArray[np.generic] | None,
    centre_G: F64,
    radius_m: float,
    pixel_step: int = 2,
) -> F64:
    """Depth pixels off the gripper mask, back-projected into G and kept within ``radius_m`` of
    ``centre_G`` ((n, 3) m)."""
    d = np.asarray(depth_m, dtype=np.float64)
    keep = np.zeros(d.shape, bool)
    keep[::pixel_step, ::pixel_step] = True
    if gripper_mask is not None:
        keep &= np.asarray(gripper_mask) == 0
    cloud = depth_to_points(d, K, X_WC, mask=keep)
    p_G = transform_points(invert(X_WG), cloud.points)
    return p_G[np.linalg.norm(p_G - centre_G, axis=1) <= radius_m]


def _fitness(points: F64, tree: cKDTree, d: float) -> float:
    if len(points) == 0:
        return 0.0
    dist, _ = tree.query(points, distance_upper_bound=d)
    return float(np.mean(np.isfinite(dist)))


def _damped_step(P: F64, tree: cKDTree, Q: F64, N: F64, centre: F64, d: float, damping: float) -> F64:
    """One point-to-plane Gauss-Newton step (Tukey weights, correspondences within ``d``) moving
    ``P`` onto the surface (``Q``, normals ``N``), rotating about ``centre``. The damping keeps the
    step from moving along directions the points do not constrain (a round object's turn about its
    axis), which plain ICP lets drift."""
    dist, j = tree.query(P, distance_upper_bound=d)
    ok = np.isfinite(dist)
    if np.count_nonzero(ok) < 6:
        return np.eye(4)
    p, q, n = P[ok] - centre, Q[j[ok]] - centre, N[j[ok]]
    r = np.einsum("ij,ij->i", q - p, n)  # signed distances along the normals
    w = np.clip(1.0 - (r / d) ** 2, 0.0, None) ** 2  # Tukey biweight
    A = np.hstack([np.cross(p, n), n])
    H = (A * w[:, None]).T @ A
    g = (A * w[:, None]).T @ r
    lam = damping * max(float(np.trace(H)) / 6.0, 1e-12)
    x = np.linalg.solve(H + lam * np.eye(6), g)
    w_rot, t = x[:3], x[3:]
    angle = float(np.linalg.norm(w_rot))
    R = np.eye(3)
    if angle > 1e-12:
        k = w_rot / angle
        Kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
        R = np.eye(3) + np.sin(angle) * Kx + (1.0 - np.cos(angle)) * Kx @ Kx
    out = np.eye(4)
    out[:3, :3] = R
    out[:3, 3] = centre + t - R @ centre
    return out


def align_in_hand(
    points_G: F64,
    map_points_M: F64,
    map_normals_M: F64,
    X_GO: F64,
    config: InHandConfig | None = None,
) -> InHandResult:
    """Correct ``X_GO`` so that the observed ``points_G`` (in G) lie on the map (M = O frame).

    ICP moves the observed points onto the map voxels at the assumed pose: ``T p_G ~ X_GO p_M``,
    so the object held at the true ``X_GO' = T^-1 X_GO``.
    """
    cfg = config or InHandConfig()
    X_GO = np.asarray(X_GO, dtype=np.float64)
    if X_GO.shape != (4, 4):
        raise InvalidInputError("X_GO must be a 4x4 matrix")
    P = np.asarray(points_G, dtype=np.float64).reshape(-1, 3)
    if len(P):
        _, first = np.unique(np.floor(P / cfg.voxel_m).astype(np.int64), axis=0, return_index=True)
        P = P[np.sort(first)]
    tgt_pts = transform_points(X_GO, np.asarray(map_points_M, dtype=np.float64))
    tgt_nrm = np.asarray(map_normals_M, dtype=np.float64) @ X_GO[:3, :3].T
    tree = cKDTree(tgt_pts)
    before = _fitness(P, tree, cfg.fitness_distance_m)
    if len(P) < cfg.min_points:
        return InHandResult(X_GO, False, before, before, 0.0, 0.0, len(P), "too few observed points")
    T = np.eye(4)
    centre = tgt_pts.mean(axis=0)
    for d in cfg.distances_m:
        for _ in range(cfg.iterations):
            step = _damped_step(transform_points(T, P), tree, tgt_pts, tgt_nrm, centre, d, cfg.damping)
            T = step @ T
            if np.linalg.norm(step[:3, 3]) < 1e-5 and abs(np.trace(step[:3, :3]) - 3.0) < 1e-9:
                break
    after = _fitness(transform_points(T, P), tree, cfg.fitness_distance_m)
    X_new = invert(T) @ X_GO
    D = invert(X_GO) @ X_new
    c_M = np.asarray(map_points_M, dtype=np.float64).mean(axis=0)
    dt = float(np.linalg.norm(transform_points(D, c_M[None])[0] - c_M))
    da = float(np.arccos(np.clip((np.trace(D[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)))
    if dt > cfg.max_translation_m or da > cfg.max_rotation_rad:
        reason = f"correction too large ({dt * 1e3:.1f} mm, {math.degrees(da):.1f} deg)"
    elif after < cfg.min_fitness or after < before + cfg.min_fitness_gain:
        reason = f"fitness {before:.2f} -> {after:.2f} is no improvement"
    else:
        return InHandResult(X_new, True, before, after, dt, da, len(P))
    return InHandResult(X_GO, False, before, after, dt, da, len(P), reason)

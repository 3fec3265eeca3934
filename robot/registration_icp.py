"""Internals of :func:`robot.registration.register`: cloud preparation, ICP, scoring and RANSAC.

- :func:`prepare_cloud`: voxel-downsampled copy of a cloud with a KD-tree and outward normals;
- :func:`icp_planar` (4-DoF: yaw about world z plus a translation, Huber-weighted
  point-to-plane or closed-form point-to-point) and :func:`icp_6dof` (open3d ICP, coloured
  ICP when asked), coarse to fine through a list of correspondence distances;
- :func:`evaluate_motion`: fitness both ways with a normal check, rmse and colour agreement,
  combined into one score (higher is better);
- :func:`ransac_motion`: FPFH + RANSAC global estimate;
- the planar-motion helpers :func:`turn_about`, :func:`translation`, :func:`apply_motion`
  and :func:`project_planar`.

All clouds and motions are in the world frame W (m), as in :mod:`robot.registration`. open3d is
imported lazily (it is slow to load).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from robot.pointcloud import PointCloud, estimate_normals, voxel_downsample
from robot.transforms import invert

if TYPE_CHECKING:
    from robot.registration import RegistrationConfig

FloatArray = NDArray[np.float64]


# --------------------------------------------------------------------------- planar motions


def _rot_z(yaw: float) -> FloatArray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def turn_about(yaw: float, centre: FloatArray) -> FloatArray:
    """4x4 rotation by ``yaw`` about the world-z line through ``centre``."""
    X = np.eye(4)
    X[:3, :3] = _rot_z(yaw)
    X[:3, 3] = centre - X[:3, :3] @ centre
    return X


def translation(p: FloatArray) -> FloatArray:
    """4x4 pure translation by ``p``."""
    X = np.eye(4)
    X[:3, 3] = p
    return X


def apply_motion(X: FloatArray, p: FloatArray) -> FloatArray:
    """Points ``p`` (n, 3) moved by the 4x4 motion ``X``."""
    return p @ X[:3, :3].T + X[:3, 3]


def _yaw_of(R: FloatArray) -> float:
    """Angle of the rotation about z closest (Frobenius) to ``R``."""
    return math.atan2(R[1, 0] - R[0, 1], R[0, 0] + R[1, 1])


def project_planar(X: ArrayLike, centre_W: ArrayLike) -> FloatArray:
    """The motion closest to ``X`` that is a turn about world z plus a translation, keeping the image
    of ``centre_W`` (use the object's centroid: the world origin is far from the object)."""
    Xa = np.asarray(X, dtype=np.float64)
    c = np.asarray(centre_W, dtype=np.float64)
    out = np.eye(4)
    out[:3, :3] = _rot_z(_yaw_of(Xa[:3, :3]))
    out[:3, 3] = Xa[:3, :3] @ c + Xa[:3, 3] - out[:3, :3] @ c
    return out


# --------------------------------------------------------------------------- preprocessing


@dataclass
class PreparedCloud:
    points: FloatArray
    normals: FloatArray
    colors: FloatArray | None  # float RGB in [0, 1]
    tree: cKDTree
    o3d_cloud: Any = None  # open3d copy, made on first use


def prepare_cloud(
    cloud: PointCloud, voxel_m: float, normals: bool = True, normal_k: int = 16
) -> PreparedCloud:
    """Voxel-downsampled copy (``voxel_m`` 0: as is) with a KD-tree and, if asked, outward normals."""
    c = voxel_downsample(cloud, voxel_m) if voxel_m > 0 else cloud
    if normals and c.normals is None:
        c = estimate_normals(c, k=normal_k, orient="centroid")
    n = np.zeros_like(c.points) if c.normals is None else np.asarray(c.normals)
    colors = None if c.colors is None else c.colors.astype(np.float64) / 255.0
    return PreparedCloud(c.points, n, colors, cKDTree(c.points))


def _o3d_cloud(p: PreparedCloud) -> Any:
    """The open3d point cloud of ``p`` (cached)."""
    if p.o3d_cloud is None:
        import open3d as o3d

        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p.points))
        pc.normals = o3d.utility.Vector3dVector(p.normals)
        if p.colors is not None:
            pc.colors = o3d.utility.Vector3dVector(p.colors)
        p.o3d_cloud = pc
    return p.o3d_cloud


# --------------------------------------------------------------------------- ICP


def icp_planar(
    src: PreparedCloud, tgt: PreparedCloud, X: FloatArray, distances: Sequence[float], cfg: RegistrationConfig
) -> FloatArray:
    """4-DoF ICP (yaw about world z, x, y, z), point-to-plane or point-to-point, Huber-weighted."""
    X = X.copy()
    radius = float(np.sqrt(np.mean(np.sum((src.points - src.points.mean(axis=0)) ** 2, axis=1))))
    for d in distances:
        for _ in range(cfg.icp_max_iterations):
            p = apply_motion(X, src.points)
            dist, idx = tgt.tree.query(p, distance_upper_bound=d)
            m = np.isfinite(dist)
            if m.sum() < 6:
                break
            p, q = p[m], tgt.points[idx[m]]
            c = p.mean(axis=0)
            pc = p - c
            if cfg.point_to_plane:
                n = tgt.normals[idx[m]]
                r = np.einsum("ij,ij->i", n, p - q)
                J = np.column_stack([n[:, 1] * pc[:, 0] - n[:, 0] * pc[:, 1], n])
                w = np.minimum(1.0, (d / 3.0) / np.maximum(np.abs(r), 1e-12))
                H = (J * w[:, None]).T @ J
                g = (J * w[:, None]).T @ r
                H += np.eye(4) * (1e-9 + 1e-6 * np.trace(H))
                delta = -np.linalg.solve(H, g)
                dyaw, dt = float(delta[0]), delta[1:]
            else:  # closed-form 2D Kabsch + mean z
                qc = q - q.mean(axis=0)
                sxx = np.sum(pc[:, 0] * qc[:, 0] + pc[:, 1] * qc[:, 1])
                sxy = np.sum(pc[:, 0] * qc[:, 1] - pc[:, 1] * qc[:, 0])
                dyaw = math.atan2(sxy, sxx)
                dt = q.mean(axis=0) - c
            step = translation(dt) @ turn_about(dyaw, c)
            X = step @ X
            if abs(dyaw) * radius + float(np.linalg.norm(dt)) < cfg.icp_tolerance_m:
                break
    return X


def icp_6dof(
    src: PreparedCloud,
    tgt: PreparedCloud,
    X: FloatArray,
    distances: Sequence[float],
    cfg: RegistrationConfig,
    colored: bool,
) -> FloatArray:
    """open3d ICP through ``distances`` (coloured ICP if asked)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    s, t = _o3d_cloud(src), _o3d_cloud(tgt)
    crit = reg.ICPConvergenceCriteria(
        relative_fitness=1e-7, relative_rmse=1e-7, max_iteration=cfg.icp_max_iterations
    )
    for d in distances:
        if colored:
            est_c = reg.TransformationEstimationForColoredICP(lambda_geometric=cfg.color_lambda_geometric)
            with contextlib.suppress(RuntimeError):  # no correspondences within d: keep the estimate
                X = np.asarray(reg.registration_colored_icp(s, t, d, X, est_c, crit).transformation)
            continue
        est: Any
        if cfg.point_to_plane:
            est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=d))
        else:
            est = reg.TransformationEstimationPointToPoint()
        X = np.asarray(reg.registration_icp(s, t, d, X, est, crit).transformation)
    return X.copy()


# --------------------------------------------------------------------------- scoring


@dataclass
class MotionScore:
    score: float
    fitness: float
    target_fitness: float
    rmse: float
    color_agreement: float | None


def evaluate_motion(
    src: PreparedCloud, tgt: PreparedCloud, X: FloatArray, cfg: RegistrationConfig, color: bool
) -> MotionScore:
    """Fitness both ways, rmse and (colour) agreement of ``X``; higher ``score`` is better.

    A point is matched when the other cloud has a point within ``fitness_distance_m`` whose normal
    is within ``normal_tolerance_rad`` of its own (either sign): surfaces that merely cross, like a
    sphere through a box, do not count. With colours the score counts matched points that agree
    in colour minus those that disagree (a look-alike pose of a symmetric shape that puts
    differently coloured faces together loses).
    """
    d, cos_tol = cfg.fitness_distance_m, math.cos(cfg.normal_tolerance_rad)
    R = X[:3, :3]
    ps = apply_motion(X, src.points)
    ds, is_ = tgt.tree.query(ps, distance_upper_bound=d)
    ms = np.isfinite(ds)
    ms[ms] = np.abs(np.einsum("ij,ij->i", src.normals[ms] @ R.T, tgt.normals[is_[ms]])) > cos_tol
    pt = apply_motion(invert(X), tgt.points)  # target in the source's frame: reuse the source tree
    dt, it = src.tree.query(pt, distance_upper_bound=d)
    mt = np.isfinite(dt)
    mt[mt] = np.abs(np.einsum("ij,ij->i", src.normals[it[mt]] @ R.T, tgt.normals[mt])) > cos_tol
    fs, ft = float(ms.mean()), float(mt.mean())
    rmse = float(np.sqrt(np.mean(ds[ms] ** 2))) if ms.any() else math.inf
    if not color or src.colors is None or tgt.colors is None:
        return MotionScore(0.5 * (fs + ft), fs, ft, rmse, None)
    tol = cfg.color_tolerance * math.sqrt(3.0)
    agree_s = np.linalg.norm(src.colors[ms] - tgt.colors[is_[ms]], axis=1) < tol
    agree_t = np.linalg.norm(tgt.colors[mt] - src.colors[it[mt]], axis=1) < tol
    n_agree, n_match = int(agree_s.sum() + agree_t.sum()), int(ms.sum() + mt.sum())
    good_s = (2 * int(agree_s.sum()) - int(ms.sum())) / len(ps)
    good_t = (2 * int(agree_t.sum()) - int(mt.sum())) / len(pt)
    agreement = n_agree / n_match if n_match else 0.0
    return MotionScore(0.5 * (good_s + good_t), fs, ft, rmse, agreement)


def ransac_motion(src: PreparedCloud, tgt: PreparedCloud, cfg: RegistrationConfig) -> FloatArray | None:
    """FPFH + RANSAC global estimate (None when RANSAC finds nothing)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    s, t = _o3d_cloud(src), _o3d_cloud(tgt)
    param = o3d.geometry.KDTreeSearchParamHybrid(radius=cfg.fpfh_radius_m, max_nn=cfg.fpfh_max_nn)
    fpfh: Any = reg.compute_fpfh_feature  # its stub wants `indices`; omitted means every point
    fs, ft = fpfh(s, param), fpfh(t, param)
    if cfg.ransac_seed is not None:
        o3d.utility.random.seed(cfg.ransac_seed)
    res = reg.registration_ransac_based_on_feature_matching(
        s,
        t,
        fs,
        ft,
        True,
        cfg.ransac_distance_m,
        reg.TransformationEstimationPointToPoint(False),
        3,
        [
            reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
            reg.CorrespondenceCheckerBasedOnDistance(cfg.ransac_distance_m),
        ],
        reg.RANSACConvergenceCriteria(cfg.ransac_max_iterations, cfg.ransac_confidence),
    )
    if res.fitness <= 0:
        return None
    return np.asarray(res.transformation).copy()

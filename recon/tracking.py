"""Object pose per frame (``X_CO``) from the kinematic prior, refined by ICP against the model so far.

The prior of frame i is ``X_CO = X_WC^-1 X_WG_i X_GO`` with ``X_GO`` the grasp offset of
the frame's grasp (meta.json ``grasps[k]["X_GO_estimate"]``). Each frame's masked points
are registered to the model built from the frames before it (point-to-plane ICP; coloured
ICP where the geometry leaves a direction unconstrained, e.g. a can turning about its
axis). The offset follows the refined poses (slow creep); a jump above the slip
thresholds is reported as a slip and the offset re-estimated from the refined pose.
Without kinematics (an imported scan) the prior is the previous frame's pose.

Frames: C camera (OpenCV), O object (the frame of the first grasp's ``X_GO`` estimate),
G gripper, W world. Units: metres, radians.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from robot.errors import DatasetError
from robot.transforms import invert, pose_error, transform_points

F64 = NDArray[np.float64]
Progress = Callable[[float, str], None]


@dataclass
class TrackerConfig:
    """Settings of :class:`Tracker`."""

    icp: bool = True
    """Refine the prior with ICP against the model built so far."""
    voxel_m: float = 0.002
    """Voxel size (m) that frame clouds are thinned to before ICP."""
    model_voxel_m: float = 0.002
    """Voxel size (m) of the accumulated model cloud."""
    max_correspondence_m: float = 0.004
    """ICP correspondence distance (m) with a kinematic prior."""
    model_free_correspondence_m: float = 0.008
    """ICP correspondence distance (m) without kinematics (frame-to-model only)."""
    icp_iterations: int = 12
    """ICP iterations per frame."""
    max_points: int = 2500
    """At most about this many frame points enter the ICP with a prior."""
    ambiguity_ratio: float = 0.05
    """Use coloured ICP when the smallest/largest eigenvalue of the point-to-plane normal
    matrix (rotations scaled by the object's radius) falls below this."""
    min_fitness: float = 0.5
    """An ICP result whose inlier fraction is below this is rejected (the prior is kept)."""
    max_step_m: float = 0.01
    """An ICP correction larger than this (m) is rejected as a failure."""
    max_step_rad: float = 0.1
    """An ICP correction larger than this (rad) is rejected as a failure."""
    slip_m: float = 0.003
    """A correction of the grasp offset above this (m) counts as a slip."""
    slip_rad: float = 0.035
    """A correction of the grasp offset above this (rad) counts as a slip."""
    sigma_point_m: float = 0.004
    """Point-to-plane residual standard deviation (m) of the ICP with a prior."""
    sigma_prior_m: float = 0.001
    """Standard deviation (m) of the kinematic prior's translation per frame."""
    sigma_prior_rad: float = 0.005
    """Standard deviation (rad) of the kinematic prior's rotation per frame."""
    follow_constrained: bool = False
    """Where the model pins every direction, the grasp offset follows each refined pose (slow
    creep in the grasp); where a direction is free (a can's axis) it changes only at slips."""
    follow_gain: float = 0.1
    """Fraction of the way the offset moves toward each refined pose (a low-pass on creep)."""
    slip_frames: int = 3
    """Consecutive frames above the slip thresholds that make a slip."""
    max_icp_frames: int = 90
    """With kinematics, refine at most this many evenly spaced keyframes by ICP; the frames
    between take their keyframe's correction on top of their own kinematic prior."""
    model_every: int = 6
    """Rebuild the model cloud (downsample, normals, search tree) after this many new frames."""
    warmup_frames: int = 1
    """Frames fused into the model from the prior alone before ICP starts."""


@dataclass
class TrackResult:
    """Tracked poses and what happened on the way."""

    X_CO: list[F64]
    """Object pose in the camera per frame, 4x4."""
    method: list[str]
    """Per frame: ``prior``, ``icp``, ``colored`` or ``rejected``."""
    slips: list[int] = field(default_factory=list)
    """Frames at which a slip was detected (offset re-estimated)."""
    fitness: list[float] = field(default_factory=list)
    """ICP inlier fraction per frame (0 where none ran)."""


def grasp_offsets(dataset: Any) -> dict[int, F64]:
    """``X_GO`` estimate per grasp index from meta.json (DatasetError when one is malformed)."""
    out: dict[int, F64] = {}
    for i, g in enumerate(dataset.meta.grasps):
        if "X_GO_estimate" not in g or g["X_GO_estimate"] is None:
            continue
        X = np.asarray(g["X_GO_estimate"], dtype=np.float64)
        if X.shape != (4, 4) or not np.all(np.isfinite(X)):
            raise DatasetError(f"{dataset.root / 'meta.json'}: grasps[{i}].X_GO_estimate is not a finite 4x4")
        out[int(g.get("index", i))] = X
    return out


def prior_poses(dataset: Any) -> list[F64]:
    """Kinematic prior ``X_CO = X_WC^-1 X_WG X_GO`` per frame (identity offset where none is known)."""
    offs = grasp_offsets(dataset)
    X_CW = invert(dataset.X_WC)
    first = offs[min(offs)] if offs else np.eye(4)
    return [X_CW @ r.X_WG_array @ offs.get(r.grasp_index, first) for r in dataset.records]


def has_kinematics(dataset: Any) -> bool:
    """True when the scan carries gripper poses and at least one grasp offset."""
    return bool(grasp_offsets(dataset)) and all(np.asarray(r.X_WG).shape == (4, 4) for r in dataset.records)


def _cloud(points: F64, colors: NDArray[np.uint8] | None, voxel: float, normals_radius: float | None) -> Any:
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    if colors is not None:
        pc.colors = o3d.utility.Vector3dVector(colors.astype(np.float64) / 255.0)
    pc = pc.voxel_down_sample(voxel)
    if normals_radius is not None:
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=normals_radius, max_nn=30))
    return pc


def icp_with_prior(
    src: F64,
    model_pts: F64,
    model_normals: F64,
    tree: Any,
    max_dist_m: float,
    sigma_point_m: float,
    sigma_prior_m: float,
    sigma_prior_rad: float,
    iterations: int,
) -> tuple[F64, float]:
    """Point-to-plane Gauss-Newton with a Gaussian prior on the correction (the kinematic prior).

    ``src`` (N, 3) are the frame's points in O placed by the prior; returns the correction ``D``
    (4x4, in O: ``p_O = D p_src``) and the inlier fraction. Directions the geometry leaves
    unconstrained (a can's axis) stay at the prior instead of drifting.
    """
    from scipy.spatial.transform import Rotation

    c0 = src.mean(axis=0)
    D = np.eye(4)
    prior_info = np.diag([1 / sigma_prior_rad**2] * 3 + [1 / sigma_prior_m**2] * 3)
    xi_total = np.zeros(6)
    fit = 0.0
    for _ in range(iterations):
        p = transform_points(D, src)
        dist, idx = tree.query(p, distance_upper_bound=max_dist_m)
        ok = np.isfinite(dist)
        fit = float(ok.mean())
        if ok.sum() < 20:
            break
        q, nrm, pp = model_pts[idx[ok]], model_normals[idx[ok]], p[ok] - c0
        r = np.einsum("ij,ij->i", nrm, p[ok] - q)
        J = np.concatenate([np.cross(pp, nrm), nrm], axis=1)
        A = J.T @ J / sigma_point_m**2 + prior_info
        b = -J.T @ r / sigma_point_m**2 - prior_info @ xi_total
        xi = np.linalg.solve(A, b)
        xi_total = xi_total + xi
        step = np.eye(4)
        step[:3, :3] = Rotation.from_rotvec(xi[:3]).as_matrix()
        step[:3, 3] = c0 + xi[3:] - step[:3, :3] @ c0
        D = step @ D
        if np.linalg.norm(xi[:3]) < 1e-6 and np.linalg.norm(xi[3:]) < 1e-7:
            break
    return D, fit


def _blend(A: F64, B: F64, w: float) -> F64:
    """Pose a fraction ``w`` of the way from ``A`` to ``B`` (rotation along the geodesic)."""
    from scipy.spatial.transform import Rotation

    D = invert(A) @ B
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(w * Rotation.from_matrix(D[:3, :3]).as_rotvec()).as_matrix()
    out[:3, 3] = w * D[:3, 3]
    return A @ out


def _ambiguity(points: F64, normals: F64) -> float:
    """Smallest/largest eigenvalue of the point-to-plane normal matrix (rotation scaled by radius)."""
    c = points - points.mean(axis=0)
    r = max(float(np.sqrt((c**2).sum(axis=1).mean())), 1e-6)
    J = np.concatenate([np.cross(c, normals) / r, normals], axis=1)
    ev = np.linalg.eigvalsh(J.T @ J)
    return float(ev[0] / max(ev[-1], 1e-12))


class Tracker:
    """Frame-to-model tracking seeded by the kinematic prior."""

    def __init__(self, config: TrackerConfig) -> None:
        self.config = config

    def track(
        self,
        dataset: Any,
        masks: Sequence[NDArray[np.uint8]],
        progress: Progress | None = None,
    ) -> TrackResult:
        """Track every frame of ``dataset`` (a :class:`recon.dataset.ScanDataset`) given object masks."""
        import open3d as o3d

        c = self.config
        report = progress or (lambda f, s: None)
        n = len(dataset)
        if len(masks) != n:
            raise DatasetError(f"{dataset.root}: {len(masks)} masks for {n} frames")
        kin = has_kinematics(dataset)
        offs = grasp_offsets(dataset) if kin else {}
        X_CW = invert(dataset.X_WC)
        K = np.asarray(dataset.K)
        reg = o3d.pipelines.registration
        model: Any = None
        model_pts: list[F64] = []
        model_cols: list[NDArray[np.uint8]] = []
        out: list[F64] = []
        method: list[str] = []
        fitness: list[float] = []
        slips: list[int] = []
        corr: dict[int, F64] = {}  # grasp index -> offset correction X_GO(current) = X_GO_est @ corr
        radius, streak = 0.05, 0
        model_cache: tuple[F64, F64, Any, float] | None = None
        stride = max(1, int(np.ceil(n / c.max_icp_frames))) if kin else 1
        key_corr: dict[int, F64] = {}  # grasp -> correction inv(prior_k) X_k at the last keyframe
        for i, rec in enumerate(dataset.records):
            if kin and i % stride != 0:
                g = rec.grasp_index if rec.grasp_index in offs else min(offs)
                prior = X_CW @ rec.X_WG_array @ offs[g] @ corr.get(g, np.eye(4))
                out.append(prior @ key_corr.get(g, np.eye(4)))
                method.append("keyframe")
                fitness.append(0.0)
                continue
            depth = dataset.depth(i)
            if not np.any(depth > 0):
                raise DatasetError(f"{dataset.root / 'depth'}: frame {i} has no valid depth (all zero)")
            m = np.asarray(masks[i]) > 0
            if kin:
                g = rec.grasp_index if rec.grasp_index in offs else min(offs)
                X_GO = offs[g] @ corr.get(g, np.eye(4))
                prior = X_CW @ rec.X_WG_array @ X_GO
            else:
                # constant velocity in the camera frame: X_i = (X_{i-1} X_{i-2}^-1) X_{i-1}
                prior = (
                    (out[-1] @ invert(out[-2]) @ out[-1])
                    if len(out) >= 2
                    else (out[-1] if out else np.eye(4))
                )
            vs, us = np.nonzero(m & (depth > 0))
            z = depth[vs, us].astype(np.float64)
            p_C = np.stack([(us - K[0, 2]) * z / K[0, 0], (vs - K[1, 2]) * z / K[1, 1], z], 1)
            rgb = dataset.rgb(i)[vs, us]
            X = prior
            how, fit = "prior", 0.0
            if not kin and not out and len(p_C):
                X = np.eye(4)
                X[:3, 3] = p_C.mean(axis=0)  # model-free: O at the first view's centroid, axes of C
                prior = X
            if c.icp and model is not None and len(p_C) >= 50 and i >= c.warmup_frames:
                src = _cloud(
                    transform_points(invert(prior), p_C), rgb, c.voxel_m, None if kin else 3 * c.voxel_m
                )
                dist = c.max_correspondence_m if kin else c.model_free_correspondence_m
                if model_cache is None:
                    from scipy.spatial import cKDTree

                    mp, mn = np.asarray(model.points), np.asarray(model.normals)
                    model_cache = (mp, mn, cKDTree(mp), _ambiguity(mp, mn))
                amb = model_cache[3]
                crit = reg.ICPConvergenceCriteria(max_iteration=c.icp_iterations)
                if kin:
                    sp = np.asarray(src.points)
                    D, fit = icp_with_prior(
                        sp[:: max(1, len(sp) // c.max_points)],
                        model_cache[0],
                        model_cache[1],
                        model_cache[2],
                        dist,
                        c.sigma_point_m,
                        c.sigma_prior_m,
                        c.sigma_prior_rad,
                        c.icp_iterations,
                    )
                    how = "icp"
                else:
                    # coarse to fine; coloured where the geometry leaves a direction free
                    colored = amb < c.ambiguity_ratio
                    how = "colored" if colored else "icp"
                    D = np.eye(4)
                    for scale in (4.0, 2.0, 1.0):
                        s_pc = src.voxel_down_sample(c.voxel_m * scale) if scale > 1 else src
                        if scale > 1:
                            s_pc.estimate_normals(
                                o3d.geometry.KDTreeSearchParamHybrid(radius=3 * c.voxel_m * scale, max_nn=30)
                            )
                        est = (
                            reg.TransformationEstimationForColoredICP()
                            if colored
                            else reg.TransformationEstimationPointToPlane()
                        )
                        fn = reg.registration_colored_icp if colored else reg.registration_icp
                        res = fn(s_pc, model, dist * scale / 2, D, est, crit)
                        D = np.asarray(res.transformation)
                    fit = float(res.fitness)
                dt, da = pose_error(D, np.eye(4))
                if fit < c.min_fitness or dt > c.max_step_m or da > c.max_step_rad:
                    how = "rejected"
                else:
                    X = prior @ invert(D)
            if kin and how == "icp":
                # a slip: the correction stays above the thresholds for slip_frames frames in a row
                g = rec.grasp_index if rec.grasp_index in offs else min(offs)
                step = pose_error(prior, X)
                streak = streak + 1 if (step[0] > c.slip_m or step[1] > c.slip_rad) else 0
                if streak >= c.slip_frames:
                    corr[g] = invert(offs[g]) @ invert(rec.X_WG_array) @ dataset.X_WC @ X
                    slips.append(i)
                    streak = 0
                elif c.follow_constrained and model_cache is not None and model_cache[3] >= c.ambiguity_ratio:
                    # every direction is pinned by the geometry: let the offset follow slow creep
                    target = invert(offs[g]) @ invert(rec.X_WG_array) @ dataset.X_WC @ X
                    corr[g] = _blend(corr.get(g, np.eye(4)), target, c.follow_gain)
            if kin:
                key_corr[rec.grasp_index if rec.grasp_index in offs else min(offs)] = invert(prior) @ X
            out.append(X)
            method.append(how)
            fitness.append(fit)
            if len(p_C):
                p_O = transform_points(invert(X), p_C)
                model_pts.append(p_O)
                model_cols.append(rgb)
                if len(model_pts) > c.model_every or model is None:
                    allp = np.concatenate(model_pts)
                    radius = float(np.linalg.norm(allp.max(0) - allp.min(0))) / 2
                    model = _cloud(allp, np.concatenate(model_cols), c.model_voxel_m, 3 * c.model_voxel_m)
                    model_pts = [np.asarray(model.points)]
                    model_cols = [(np.asarray(model.colors) * 255).astype(np.uint8)]
                    model_cache = None
            report((i + 1) / n, f"tracking frame {i + 1}/{n}")
        del radius
        return TrackResult(out, method, slips, fitness)

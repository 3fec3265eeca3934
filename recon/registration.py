"""Registration of partial models of a held object: the kinematic prior, grasp to grasp.

``X_CO`` of frame i from the kinematic prior is ``X_WC^-1 X_WG_i X_GO`` with ``X_GO`` the
grasp offset of the frame's grasp (meta.json ``grasps[k]["X_GO_estimate"]``,
:func:`grasp_offsets`, :func:`prior_poses`).

With several grasps (the loop's scans), each grasp's ``X_GO`` estimate comes from its own
registration of the re-placed object and they disagree by millimetres and degrees; before
tracking, :func:`align_grasps` registers each grasp's partial model (:func:`_partial_model`:
masked points of frames spread over the grasp, placed by its offset) to the model of the grasps
before it (:func:`register_partial`: ICP from the prior, FPFH + RANSAC fallback,
colour-checked scores) and corrects its offset, so every frame lands in the first grasp's
object frame.

Frames: C camera (OpenCV), O object, G gripper, W world. Units: metres, radians.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from robot.errors import DatasetError
from robot.transforms import invert, pose_error, transform_points

if TYPE_CHECKING:
    from recon.tracking import TrackerConfig

F64 = NDArray[np.float64]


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


def _ambiguity(points: F64, normals: F64) -> float:
    """Smallest/largest eigenvalue of the point-to-plane normal matrix (rotation scaled by radius)."""
    c = points - points.mean(axis=0)
    r = max(float(np.sqrt((c**2).sum(axis=1).mean())), 1e-6)
    J = np.concatenate([np.cross(c, normals) / r, normals], axis=1)
    ev = np.linalg.eigvalsh(J.T @ J)
    return float(ev[0] / max(ev[-1], 1e-12))


def _masked_points(dataset: Any, masks: Sequence[NDArray[np.uint8]], i: int) -> tuple[F64, NDArray[np.uint8]]:
    """Frame ``i``'s masked depth back-projected into C (N, 3) and its colours (N, 3)."""
    K = np.asarray(dataset.K)
    depth = dataset.depth(i)
    vs, us = np.nonzero((np.asarray(masks[i]) > 0) & (depth > 0))
    z = depth[vs, us].astype(np.float64)
    p_C = np.stack([(us - K[0, 2]) * z / K[0, 0], (vs - K[1, 2]) * z / K[1, 1], z], 1)
    return p_C, dataset.rgb(i)[vs, us]


def inlier_score(src: Any, tgt: Any, voxel_m: float, color_tol: float) -> Callable[[F64], float]:
    """``score(T)``: the fraction of ``src``'s points that ``T`` puts within 1.5 ``voxel_m`` of a
    ``tgt`` point of a similar colour (mean |RGB| below ``color_tol``, 0-1) where both clouds carry
    colour (so a symmetric object turned onto its twin pose, textured differently, scores low)."""
    from scipy.spatial import cKDTree

    sp = np.asarray(src.points)
    coloured = src.has_colors() and tgt.has_colors()
    sc, tc = (np.asarray(src.colors), np.asarray(tgt.colors)) if coloured else (None, None)
    tree = cKDTree(np.asarray(tgt.points))

    def score(T: F64) -> float:
        dist, idx = tree.query(transform_points(T, sp), distance_upper_bound=1.5 * voxel_m)
        ok = np.isfinite(dist)
        if sc is not None and tc is not None:
            ok[ok] = np.abs(sc[ok] - tc[idx[ok]]).mean(axis=1) < color_tol
        return float(ok.mean())

    return score


def register_partial(
    src: Any,
    tgt: Any,
    config: TrackerConfig,
    fine: tuple[Any, Any] | None = None,
    starts: Sequence[F64] = (),
) -> tuple[F64, str, float]:
    """Register partial model ``src`` to ``tgt`` (Open3D clouds with normals and colours).

    Returns ``T`` (``p_tgt = T p_src``), the method that won (``icp``, ``global``, ``colored``
    suffix where the geometry leaves a direction free) and the inlier fraction at 1.5 voxels
    (colour-consistent inliers where both clouds carry colour).
    Candidates: coarse-to-fine point-to-plane ICP from the identity (the kinematic prior) and
    from each of ``starts``; FPFH + RANSAC followed by the same ICP. The global one wins only by a clear margin,
    so a symmetric object keeps the turn nearest the prior. The winner is refined on
    ``fine`` (the same clouds at a finer voxel) when given.
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    v = config.align_voxel_m
    est = reg.TransformationEstimationPointToPlane()

    def refine(T0: F64, d0: float | None = None) -> F64:
        T = T0
        d = config.align_max_m if d0 is None else d0
        while True:
            res = reg.registration_icp(src, tgt, d, T, est, reg.ICPConvergenceCriteria(max_iteration=30))
            T = np.asarray(res.transformation)
            if d <= 1.5 * v:
                return T
            d = max(d / 2, 1.5 * v)

    tp = np.asarray(tgt.points)
    coloured = src.has_colors() and tgt.has_colors()
    score = inlier_score(src, tgt, v, config.align_color_tol)

    T_icp = refine(np.eye(4))
    best, how, fit = T_icp, "icp", score(T_icp)
    for T0 in starts:  # further starts of the same ICP (e.g. shifted along the closing axis)
        # coarse-to-fine and fine only: from a start that already fits (an L-block pushed 19.7 mm
        # along the closing axis, 0.82 of its points on the target at the -20 mm start) the 30 mm
        # first level pulled it into a turn by 88 degrees; only where the start fits better than the best
        for d0 in (None, 4 * v) if score(np.asarray(T0)) > fit else (None,):
            T_s = refine(np.asarray(T0), d0)
            fit_s = score(T_s)
            if fit_s > fit + config.align_global_margin:
                best, how, fit = T_s, "icp_shifted", fit_s
    if fit < config.align_global_below:
        try:
            o3d.utility.random.seed(0)
            kd = o3d.geometry.KDTreeSearchParamHybrid(radius=5 * v, max_nn=100)
            fpfh: Any = reg.compute_fpfh_feature  # its stub wants `indices`; omitted means every point
            fs = fpfh(src, kd)
            ft = fpfh(tgt, kd)
            glob = reg.registration_ransac_based_on_feature_matching(
                src,
                tgt,
                fs,
                ft,
                True,
                3 * v,
                reg.TransformationEstimationPointToPoint(False),
                3,
                [
                    reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
                    reg.CorrespondenceCheckerBasedOnDistance(3 * v),
                ],
                reg.RANSACConvergenceCriteria(100000, 0.999),
            )
            T_glob = refine(np.asarray(glob.transformation))
            fit_glob = score(T_glob)
            if fit_glob > fit + config.align_global_margin:
                best, how, fit = T_glob, "global", fit_glob
        except RuntimeError:  # too few points for features
            pass
    # final step on the finer clouds; coloured where asked or where the geometry leaves a
    # direction free (a can's axis, a box seen on one or two faces)
    fsrc, ftgt = fine if fine is not None else (src, tgt)
    fv = config.align_fine_voxel_m if fine is not None else v
    use_col = coloured and (
        config.align_colored or _ambiguity(tp, np.asarray(tgt.normals)) < config.ambiguity_ratio
    )
    res: Any = None
    if use_col:
        try:
            res = reg.registration_colored_icp(
                fsrc,
                ftgt,
                1.5 * fv,
                best,
                reg.TransformationEstimationForColoredICP(),
                reg.ICPConvergenceCriteria(max_iteration=30),
            )
        except RuntimeError:  # no correspondences at 1.5 fine voxels
            use_col = False
    if res is None:
        res = reg.registration_icp(
            fsrc, ftgt, 1.5 * fv, best, est, reg.ICPConvergenceCriteria(max_iteration=30)
        )
    T_fin = np.asarray(res.transformation)
    fit_fin = score(T_fin)
    if fit_fin >= fit - 0.02 and pose_error(T_fin, best)[0] < 3 * v:
        best, how, fit = T_fin, how + ("+colored" if use_col else "+fine"), fit_fin
    return best, how, fit


def align_grasps(
    dataset: Any, masks: Sequence[NDArray[np.uint8]], config: TrackerConfig
) -> tuple[dict[int, F64], dict[int, dict[str, Any]]]:
    """Correction ``C_g`` per grasp (``X_GO = X_GO_estimate @ C_g``) into the first grasp's object frame.

    Each grasp's partial model (``align_frames`` frames spread over the grasp, placed by the
    grasp's own prior) is registered to the model of the grasps before it, already aligned.
    """
    offs = grasp_offsets(dataset)
    order, frames = _grasp_frames(dataset, offs)
    corr: dict[int, F64] = {}
    info: dict[int, dict[str, Any]] = {}
    if len(order) < 2:
        return corr, info
    v = config.align_voxel_m
    model_p: list[F64] = []
    model_c: list[NDArray[np.uint8]] = []
    for g in order:
        part = _partial_model(dataset, masks, frames[g], offs[g], config.align_frames)
        if part is None:
            info[g] = {"method": "none", "reason": "no masked points"}
            continue
        P, Cc, n_read = part
        if not model_p:
            model_p, model_c = [P], [Cc]
            continue
        src = _cloud(P, Cc, v, 3 * v)
        allp, allc = np.concatenate(model_p), np.concatenate(model_c)
        tgt = _cloud(allp, allc, v, 3 * v)
        fv = config.align_fine_voxel_m
        fine = (_cloud(P, Cc, fv, 3 * fv), _cloud(allp, allc, fv, 3 * fv))
        T, how, fit = register_partial(src, tgt, config, fine)
        dt, da = pose_error(T, np.eye(4))
        entry: dict[str, Any] = {
            "method": how,
            "fitness": fit,
            "correction_mm": dt * 1e3,
            "correction_deg": float(np.degrees(da)),
            "frames": n_read,
        }
        if fit < config.align_min_fitness:
            entry["applied"] = False
            T = np.eye(4)
        else:
            entry["applied"] = True
            corr[g] = invert(T)
        info[g] = entry
        model_p.append(transform_points(T, P))
        model_c.append(Cc)
    return corr, info


def _partial_model(
    dataset: Any,
    masks: Sequence[NDArray[np.uint8]],
    idx: list[int],
    X_GO: F64,
    n: int,
    per_frame: Sequence[F64] | None = None,
) -> tuple[F64, NDArray[np.uint8], int] | None:
    """One grasp's object points in O, their colours and the number of frames read, from ``n`` of its
    frames ``idx`` spread over the grasp, placed by the kinematic prior with offset ``X_GO``
    (``X_GO @ per_frame[i]`` where per-frame offsets are given); None when no frame has masked points."""
    X_CW = invert(dataset.X_WC)
    pick = np.unique(np.linspace(0, len(idx) - 1, min(len(idx), n)).round().astype(int))
    pts, cols = [], []
    for j in pick:
        i = idx[int(j)]
        p_C, rgb = _masked_points(dataset, masks, i)
        if len(p_C):
            X = X_GO if per_frame is None else X_GO @ per_frame[i]
            pts.append(transform_points(invert(X_CW @ dataset.records[i].X_WG_array @ X), p_C))
            cols.append(rgb)
    if not pts:
        return None
    return np.concatenate(pts), np.concatenate(cols), len(pick)


def _grasp_frames(dataset: Any, offs: dict[int, F64]) -> tuple[list[int], dict[int, list[int]]]:
    """Grasp indices in the order they were displayed, and the frame indices of each."""
    order: list[int] = []
    frames: dict[int, list[int]] = {}
    for i, r in enumerate(dataset.records):
        if r.grasp_index in offs:
            if r.grasp_index not in frames:
                order.append(r.grasp_index)
                frames[r.grasp_index] = []
            frames[r.grasp_index].append(i)
    return order, frames

"""Object pose per frame (``X_CO``) from the kinematic prior, refined by ICP against the model so far.

The prior of frame i is ``X_CO = X_WC^-1 X_WG_i X_GO`` with ``X_GO`` the grasp offset of
the frame's grasp (meta.json ``grasps[k]["X_GO_estimate"]``). With kinematics (default,
``TrackerConfig.refine``) evenly spaced keyframes are refined together against one model of
all of them, anchored to their priors and median-smoothed over time, and the frames between
interpolated (:mod:`recon.pose_refine`): the object's pose in the hand changes slowly (a
rim-held bowl swings, a mug slides) or in steps (slips), and a median keeps steps.
With ``refine.enabled`` off, or without kinematics (an imported scan; the prior is then the
previous frame's pose), each frame's masked points are registered to the model built from the
frames before it (point-to-plane ICP; coloured ICP where the geometry leaves a direction
unconstrained, e.g. a can turning about its axis); with kinematics the offset then follows
the refined poses and a jump above the slip thresholds is reported as a slip. That
frame-to-model path drifted on the sim scans (it registers each frame to a model holding the
errors of the frames before it): generated bowl 3.25 mm, mug 1.47 mm with the constant offset
removed, where the prior alone was 0.29 / 0.94 mm and the keyframe refinement gives 0.20 / 0.23.

With several grasps (the loop's scans), :func:`recon.registration.align_grasps` first brings
every grasp into the first grasp's object frame; where the dataset keeps the object's initial
observation, :func:`recon.initial_alignment.align_to_initial` re-estimates the first grasp's
offset from the display frames (the object moves as the fingers close).

Frames: C camera (OpenCV), O object (the frame of the first grasp's ``X_GO`` estimate,
corrected by the initial observation where there is one),
G gripper, W world. Units: metres, radians.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from recon.color_refine import TurnConfig, align_turn, refine_turns
from recon.initial_alignment import align_to_initial, initial_observation
from recon.pose_refine import RefineConfig, interpolate_corrections, refine_keyframes
from recon.registration import (
    _ambiguity,
    _cloud,
    _grasp_frames,
    _masked_points,
    _partial_model,
    align_grasps,
    grasp_offsets,
    has_kinematics,
)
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
    smooth_keyframes: int = 1
    """With kinematics, the ICP corrections of this many consecutive keyframes (same grasp,
    no slip between) are median-filtered (1: off). 9 lowers the loop box scan's per-grasp
    error from 0.72/1.07/0.52 to 0.50/0.71/0.37 mm, but is off until the mesh stage's repair
    copes with the surface it then gave (not manifold after repair, once)."""
    align_grasps: bool = True
    """With several grasps, bring each grasp's object frame into the first grasp's before
    tracking: the grasp's partial model (its frames placed by its own kinematic prior) is
    registered to the model of the grasps before it (ICP from the prior, a global FPFH +
    RANSAC fallback), since each grasp's ``X_GO`` estimate comes from a separate
    registration and they disagree by millimetres and degrees."""
    align_frames: int = 16
    """Frames (evenly spaced over the grasp) that build a grasp's partial model."""
    align_voxel_m: float = 0.0025
    """Voxel size (m) of the partial models registered between grasps."""
    align_max_m: float = 0.03
    """Largest correspondence distance (m) of the coarse-to-fine ICP between grasps."""
    align_global_margin: float = 0.05
    """The global (RANSAC) candidate replaces the ICP-from-prior one only when its inlier
    fraction is higher by this much (a symmetric object fits equally well turned)."""
    align_fine_voxel_m: float = 0.0015
    """Voxel size (m) of the final refinement of a grasp alignment."""
    align_colored: bool = True
    """Final refinement of a grasp alignment by coloured ICP (else point-to-plane, coloured
    only where the geometry leaves a direction free)."""
    align_color_tol: float = 0.12
    """An inlier of a grasp alignment's score also agrees in colour to this (mean |RGB|, 0-1)."""
    align_min_fitness: float = 0.15
    """A grasp alignment whose inlier fraction is below this is not applied."""
    align_global_below: float = 0.6
    """The global (FPFH + RANSAC) candidate is searched only when the ICP from the prior scores
    below this inlier fraction (colour-consistent): the search was ~23 s of the bowl's 213 s
    run under load, and the final alignments it could replace scored 0.74-0.83 on single-grasp
    scans where the prior was right within a few mm (0.30 on a loop regrasp: it still runs there)."""
    initial_observation: bool = True
    """Where the dataset has the object's initial observation (``initial_observation.npz``:
    the stage cloud that grasp 0's ``X_GO`` estimate was made from, points in W and the
    ``X_WO`` estimate), re-estimate grasp 0's offset by registering its display partial model
    (in G) to that cloud (in O): the estimate is made before the grasp, and the object
    moves while the fingers close and settles in them (an L-block centred on its short arm
    moves 20 mm). Every later grasp follows through its alignment to grasp 0."""
    initial_after_tracking: bool = True
    """Register the tracked model (grasp 0's frames placed by their tracked poses) to the initial
    observation after tracking and move every pose by that one correction, instead of the
    frames placed by the prior before tracking: an object that creeps in the fingers during
    the display smears the prior-placed model (a bottle moving 1.8 mm: a 30 degree wrong turn
    about its axis at inlier fraction 0.35)."""
    initial_shifts_m: tuple[float, ...] = (-0.02, -0.01, 0.01, 0.02)
    """Further ICP starts for the initial alignment: shifts (m) along the closing axis."""
    refine: RefineConfig = field(default_factory=RefineConfig)
    """With kinematics: every keyframe refined against a model of all keyframes, anchored to its
    prior and median-smoothed over time (:mod:`recon.pose_refine`), instead of frame-to-model ICP."""
    turn: TurnConfig = field(default_factory=TurnConfig)
    """The turn about a direction the geometry leaves free (a bottle's or a bowl's axis) from
    colour (:mod:`recon.color_refine`): the tracked model's turn matched to the initial
    observation, and with ``turn.keyframes`` each keyframe's after the keyframe refinement."""
    initial_polish_m: tuple[float, ...] = (0.004, 0.003, 0.002)
    """After the initial alignment, a robust (Tukey) point-to-plane refinement at these distances
    (m; empty: none), kept unless its inlier fraction drops by more than 0.01."""
    initial_tight_m: tuple[float, ...] = (0.004, 0.003, 0.002, 0.0015, 0.001)
    """Last step of the initial alignment: robust (Tukey) point-to-plane ICP at these
    correspondence distances (m; empty: none) on clouds thinned to ``initial_tight_voxel_m``,
    kept unless fewer source points lie within ``initial_tight_voxel_m`` of the observation.
    The inlier fraction at 1.5 coarse voxels (3.75 mm) cannot tell a 2.5 mm error from the truth:
    the mug held by a side grasp was registered 2.5 mm / 1.0 degree off at 0.389 against 0.40 at
    the truth, where 14 % against 36 % of its points lie within 1 mm."""
    initial_tight_voxel_m: float = 0.001
    """Voxel size (m) of the clouds of the tight step, and its inlier distance."""
    initial_max_m: float = 0.08
    """Largest correction (m) accepted from the initial observation (a larger one is a failure):
    a bowl held by its rim swings 30 degrees and 50 mm about the fingers when lifted."""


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
    grasp_alignment: dict[int, dict[str, Any]] = field(default_factory=dict)
    """Per grasp index after the first: the correction applied to its ``X_GO`` estimate
    (``correction_mm`` / ``correction_deg``), the method and the inlier fraction."""
    initial_alignment: dict[str, Any] = field(default_factory=dict)
    """Grasp 0's offset re-estimated from the initial observation (empty where the dataset
    has none): ``correction_mm`` / ``correction_deg``, method, inlier fraction, ``applied``."""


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


def _smooth_corrections(
    dataset: Any,
    offs: dict[int, F64],
    X: list[F64],
    priors: list[F64],
    method: list[str],
    slips: list[int],
    window: int,
) -> list[F64]:
    """Running median of the ICP corrections ``prior^-1 X`` over ``window`` keyframes.

    Within a grasp (and between slips) the object is held rigidly or creeps slowly, so a
    keyframe whose ICP slid along a face (a box seen on one face) stands out from its
    neighbours; the median drops it. Rejected keyframes keep no vote. Frames between
    keyframes take the smoothed correction of the keyframe before them.
    """
    from scipy.spatial.transform import Rotation

    seg_of = []
    seg, last_g = 0, None
    slip_set = set(slips)
    for i, r in enumerate(dataset.records):
        g = r.grasp_index if r.grasp_index in offs else min(offs)
        if g != last_g or i in slip_set:
            seg += 1
            last_g = g
        seg_of.append(seg)
    out = list(X)
    half = window // 2
    for s in sorted(set(seg_of)):
        frames = [i for i in range(len(X)) if seg_of[i] == s]
        keys = [i for i in frames if method[i] in ("icp", "colored")]
        if len(keys) < 3:
            continue
        vec = []
        for i in keys:
            D = invert(priors[i]) @ X[i]
            vec.append(np.concatenate([Rotation.from_matrix(D[:3, :3]).as_rotvec(), D[:3, 3]]))
        V = np.array(vec)
        sm = {}
        for k, i in enumerate(keys):
            w = V[max(0, k - half) : k + half + 1]
            m = np.median(w, axis=0)
            D = np.eye(4)
            D[:3, :3] = Rotation.from_rotvec(m[:3]).as_matrix()
            D[:3, 3] = m[3:]
            sm[i] = D
        cur: F64 | None = None
        for i in frames:
            if i in sm:
                cur = sm[i]
            elif method[i] != "keyframe":
                cur = None  # a rejected / prior keyframe: the prior, as before
            if cur is not None:
                out[i] = priors[i] @ cur
    return out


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
        align_info: dict[int, dict[str, Any]] = {}
        if kin and c.align_grasps:
            report(0.0, "aligning the grasps' object frames")
            corr, align_info = align_grasps(dataset, masks, c)
        init_info: dict[str, Any] = {}
        if kin and c.initial_observation and not c.initial_after_tracking:
            report(0.0, "registering grasp 0 to the initial observation")
            C0, init_info = align_to_initial(dataset, masks, c)
            if C0 is not None:
                # O becomes the initial observation's frame: X_GO_g = X_GO_est_g corr_g C0 for every grasp
                corr = {g: corr.get(g, np.eye(4)) @ C0 for g in offs}
        if kin and c.icp and c.refine.enabled:
            out, method, fitness = _track_refined(dataset, masks, offs, corr, c, report)
            return self._finish(dataset, masks, out, method, slips, fitness, align_info, init_info, report)
        radius, streak = 0.05, 0
        model_cache: tuple[F64, F64, Any, float] | None = None
        stride = max(1, int(np.ceil(n / c.max_icp_frames))) if kin else 1
        key_corr: dict[int, F64] = {}  # grasp -> correction inv(prior_k) X_k at the last keyframe
        priors: list[F64] = []  # per frame: the kinematic prior it was given
        for i, rec in enumerate(dataset.records):
            if kin and i % stride != 0:
                g = rec.grasp_index if rec.grasp_index in offs else min(offs)
                prior = X_CW @ rec.X_WG_array @ offs[g] @ corr.get(g, np.eye(4))
                out.append(prior @ key_corr.get(g, np.eye(4)))
                priors.append(prior)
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
            priors.append(prior)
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
        if kin and c.smooth_keyframes > 1:
            out = _smooth_corrections(dataset, offs, out, priors, method, slips, c.smooth_keyframes)
        return self._finish(dataset, masks, out, method, slips, fitness, align_info, init_info, report)

    def _finish(
        self,
        dataset: Any,
        masks: Sequence[NDArray[np.uint8]],
        out: list[F64],
        method: list[str],
        slips: list[int],
        fitness: list[float],
        align_info: dict[int, dict[str, Any]],
        init_info: dict[str, Any],
        report: Progress,
    ) -> TrackResult:
        """Register the tracked model to the initial observation where asked (one correction for all)."""
        c = self.config
        if has_kinematics(dataset) and c.initial_observation and c.initial_after_tracking:
            report(1.0, "registering the tracked model to the initial observation")
            C0, init_info = align_to_initial(dataset, masks, c, poses=out)
            if C0 is not None:
                out = [X @ C0 for X in out]  # O becomes the initial observation's frame
            if C0 is not None and c.turn.enabled:
                E, init_info["turn"] = _turn_to_initial(dataset, masks, out, c)
                out = [X @ invert(E) for X in out]
        return TrackResult(out, method, slips, fitness, align_info, init_info)


def _turn_to_initial(
    dataset: Any, masks: Sequence[NDArray[np.uint8]], poses: Sequence[F64], c: TrackerConfig
) -> tuple[F64, dict[str, float]]:
    """The turn about a free axis (:func:`recon.color_refine.align_turn`) that matches grasp 0's
    tracked model to the initial observation's colours; ``X_CO @ E^-1`` applies it."""
    init = initial_observation(dataset)
    offs = grasp_offsets(dataset)
    order, frames = _grasp_frames(dataset, offs)
    X_CW = invert(dataset.X_WC)
    per = [invert(X_CW @ dataset.records[i].X_WG_array) @ poses[i] for i in range(len(dataset))]
    part = _partial_model(dataset, masks, frames[order[0]], np.eye(4), c.align_frames, per) if order else None
    if init is None or part is None:
        return np.eye(4), {"applied": 0.0}
    return align_turn(part[0], part[1], init[0], init[1], c.turn)


def _track_refined(
    dataset: Any,
    masks: Sequence[NDArray[np.uint8]],
    offs: dict[int, F64],
    corr: dict[int, F64],
    c: TrackerConfig,
    report: Progress,
) -> tuple[list[F64], list[str], list[float]]:
    """Kinematic priors of every frame refined by :func:`recon.pose_refine.refine_keyframes` on
    ``max_icp_frames`` evenly spaced keyframes (the frames between interpolated)."""
    n = len(dataset)
    X_CW = invert(dataset.X_WC)
    grasp = [r.grasp_index if r.grasp_index in offs else min(offs) for r in dataset.records]
    priors = [
        X_CW @ r.X_WG_array @ offs[g] @ corr.get(g, np.eye(4))
        for r, g in zip(dataset.records, grasp, strict=True)
    ]
    stride = max(1, int(np.ceil(n / c.max_icp_frames)))
    keys, pts, cols = [], [], []
    for i in range(0, n, stride):
        if not np.any(dataset.depth(i) > 0):
            raise DatasetError(f"{dataset.root / 'depth'}: frame {i} has no valid depth (all zero)")
        p_C, rgb = _masked_points(dataset, masks, i)
        if len(p_C) >= 50:
            keys.append(i)
            pc = _cloud(p_C, rgb, c.voxel_m, None)
            pts.append(np.asarray(pc.points))
            cols.append((np.asarray(pc.colors) * 255).astype(np.uint8))
        report(0.5 * (i + 1) / n, f"reading keyframe {i + 1}/{n}")
    if len(keys) < 2:
        return priors, ["prior"] * n, [0.0] * n
    report(0.5, "refining the keyframes against a model of all of them")
    X_k, fit_k, _ = refine_keyframes([priors[i] for i in keys], pts, [grasp[i] for i in keys], c.refine)
    if c.turn.enabled and c.turn.keyframes:
        report(0.9, "refining the keyframes' turn about a free axis from colour")
        X_t, turned = refine_turns(X_k, pts, cols, [grasp[i] for i in keys], c.turn)
        if turned.get("applied"):
            # the turn's axis is the model's estimate: geometry re-fits the tilt it brought in,
            # its anchor keeps the turn where colour put it
            X_k, fit_k, _ = refine_keyframes(X_t, pts, [grasp[i] for i in keys], c.refine)
    D_k = [invert(priors[i]) @ X for i, X in zip(keys, X_k, strict=True)]
    D = interpolate_corrections(n, keys, D_k, grasp)
    out = [P @ Di for P, Di in zip(priors, D, strict=True)]
    method, fitness = ["keyframe"] * n, [0.0] * n
    for i, f in zip(keys, fit_k, strict=True):
        method[i] = "icp" if f >= c.refine.min_fitness else "rejected"
        fitness[i] = f
    return out, method, fitness

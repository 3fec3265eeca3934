"""The first grasp's offset re-estimated from the object's initial observation.

Where the dataset keeps the object's initial observation (the stage cloud the first grasp's
``X_GO`` estimate was made from, :func:`initial_observation`), :func:`align_to_initial`
re-estimates the first grasp's offset from the display frames themselves: the estimate is made
before the grasp, and the object moves as the fingers close (centring) and settles in them. The
grasp's partial model is registered to the observation (:func:`recon.registration.register_partial`),
polished, and tightened on 1 mm clouds (:func:`_tight_refine`).

Frames: C camera (OpenCV), O object, G gripper, W world. Units: metres, radians.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from recon.dataset import read_initial_observation
from recon.pose_refine import polish
from recon.registration import (
    _cloud,
    _grasp_frames,
    _partial_model,
    grasp_offsets,
    inlier_score,
    register_partial,
)
from robot.transforms import invert, pose_error, transform_points

if TYPE_CHECKING:
    from recon.tracking import TrackerConfig

F64 = NDArray[np.float64]


def initial_observation(dataset: Any) -> tuple[F64, NDArray[np.uint8]] | None:
    """The object's initial observation (:func:`recon.dataset.read_initial_observation`) in the
    frame O of grasp 0's estimate, or None: returns the points in O and their colours."""
    init = read_initial_observation(dataset.root)
    if init is None:
        return None
    P, C, X = init
    return transform_points(invert(X), P), C


def align_to_initial(
    dataset: Any,
    masks: Sequence[NDArray[np.uint8]],
    config: TrackerConfig,
    poses: Sequence[F64] | None = None,
) -> tuple[F64 | None, dict[str, Any]]:
    """Correction ``C`` of the first grasp's offset (``X_GO = X_GO_estimate @ C``) from the initial observation.

    The grasp's partial model (``align_frames`` frames spread over it, placed in O by the
    estimate, or by the tracked ``poses`` X_CO per frame where given: then ``C`` moves every
    tracked pose, ``X_CO @ C``) is registered to the initial observation (in O) by
    :func:`register_partial`. Returns (None, info) where the dataset has no initial
    observation or the result fails the checks (inlier fraction, size of the correction);
    ``info["fitness_uncorrected"]`` is the inlier fraction of the poses as they came.
    """
    init = initial_observation(dataset)
    if init is None:
        return None, {}
    offs = grasp_offsets(dataset)
    order, frames = _grasp_frames(dataset, offs)
    if not order or len(init[0]) < 100:
        return None, {"method": "none", "reason": "no grasp frames or too few initial points"}
    g = order[0]
    if poses is None:
        part = _partial_model(dataset, masks, frames[g], offs[g], config.align_frames)
    else:
        X_CW = invert(dataset.X_WC)
        # the tracked X_CO as if from a per-frame offset: X_GO_i = X_WG_i^-1 X_WC X_CO_i
        part = _partial_model(
            dataset,
            masks,
            frames[g],
            np.eye(4),
            config.align_frames,
            [invert(X_CW @ dataset.records[i].X_WG_array) @ poses[i] for i in range(len(dataset))],
        )
    if part is None:
        return None, {"method": "none", "reason": "no masked points"}
    P, Cc, n_read = part
    v, fv = config.align_voxel_m, config.align_fine_voxel_m
    Q, Qc = init
    # closing the fingers pushes an off-centre object along the closing axis (G's y): ICP also
    # starts from shifts along it (an L-block held by its short arm moves 20 mm)
    y_O = offs[g][:3, :3].T @ np.array([0.0, 1.0, 0.0])
    starts = []
    for d in config.initial_shifts_m:
        T0 = np.eye(4)
        T0[:3, 3] = d * y_O
        starts.append(T0)
    src, tgt = _cloud(P, Cc, v, 3 * v), _cloud(Q, Qc, v, 3 * v)
    fit_prior = inlier_score(src, tgt, v, config.align_color_tol)(np.eye(4))
    T, how, fit = register_partial(
        src, tgt, config, (_cloud(P, Cc, fv, 3 * fv), _cloud(Q, Qc, fv, 3 * fv)), starts
    )
    if config.initial_polish_m:
        # robust point-to-plane from the winner, kept unless it fits clearly worse
        fs, ft = _cloud(P, Cc, fv, None), _cloud(Q, Qc, fv, 3 * fv)
        tp = np.asarray(ft.points)
        T_p, _ = polish(
            np.asarray(fs.points), tp, np.asarray(ft.normals), T, config.refine, config.initial_polish_m
        )
        from scipy.spatial import cKDTree

        tree = cKDTree(tp)
        sp = np.asarray(fs.points)
        before, after = (
            float(np.isfinite(tree.query(transform_points(X, sp), distance_upper_bound=1.5 * fv)[0]).mean())
            for X in (T, T_p)
        )
        if after >= before - 0.01:
            T, how = T_p, how + "+polish"
    tight: dict[str, Any] = {}
    if config.initial_tight_m:
        T, tight = _tight_refine(P, Cc, Q, Qc, T, config)
        if tight["applied"]:
            how += "+tight"
    dt, da = pose_error(T, np.eye(4))
    info: dict[str, Any] = {
        "grasp": g,
        "method": how,
        "fitness": fit,
        "fitness_uncorrected": fit_prior,
        "correction_mm": dt * 1e3,
        "correction_deg": float(np.degrees(da)),
        "frames": n_read,
        "initial_points": len(Q),
    }
    if tight:
        info["tight"] = tight
    # applied even where it does not raise the inlier fraction (``fitness_uncorrected``): the
    # fraction is no judge of a round object's pose (the YCB soup can, tracked 2.0 mm / 0.9 deg
    # off: 0.760 uncorrected, 0.745 after the correction that brings it to 0.4 mm / 0.3 deg)
    ok = fit >= config.align_min_fitness and dt <= config.initial_max_m
    info["applied"] = bool(ok)
    return (invert(T) if ok else None), info


def _tight_refine(
    P: F64, Pc: NDArray[np.uint8], Q: F64, Qc: NDArray[np.uint8], T0: F64, config: TrackerConfig
) -> tuple[F64, dict[str, Any]]:
    """The initial alignment's tight step (``TrackerConfig.initial_tight_m``): returns ``T``
    (``T0`` where the step is refused) and what it did (the share of ``P``'s points within one
    tight voxel of ``Q`` before and after, and the move)."""
    import open3d as o3d
    from scipy.spatial import cKDTree

    reg = o3d.pipelines.registration
    v = config.initial_tight_voxel_m
    src, tgt = _cloud(P, Pc, v, None), _cloud(Q, Qc, v, 3 * v)
    sp = np.asarray(src.points)
    tree = cKDTree(np.asarray(tgt.points))

    def near(T: F64) -> float:
        return float(np.isfinite(tree.query(transform_points(T, sp), distance_upper_bound=v)[0]).mean())

    T = T0
    for d in config.initial_tight_m:
        est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=d / 2))
        res = reg.registration_icp(src, tgt, d, T, est, reg.ICPConvergenceCriteria(max_iteration=50))
        T = np.asarray(res.transformation)
    before, after = near(T0), near(T)
    dt, da = pose_error(T, T0)
    info = {
        "near_before": before,
        "near_after": after,
        "move_mm": dt * 1e3,
        "move_deg": float(np.degrees(da)),
        "applied": bool(after >= before),
    }
    return (T if info["applied"] else T0), info

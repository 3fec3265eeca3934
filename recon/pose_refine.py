"""Per-frame pose refinement of a kinematically tracked scan: multi-view, anchored, smoothed in time.

With a kinematic prior (``X_CO_i = X_CW X_WG_i X_GO``) the object's pose in the gripper is nearly
constant within a grasp; what changes is slow (a bowl held by its rim swings with the wrist turn,
a mug slides along the fingers) or a step (a slip). Frame-to-model ICP against a model grown
frame by frame drifts: each frame is registered to a model made of the frames before it, their
errors are built into it, and the slip rule then re-bases the offset on a drifted pose (the
generated bowl: prior 0.29 mm with the constant offset removed, frame-to-model 3.25 mm).

:func:`refine_keyframes` instead alternates, a few times over the whole grasp:

1. build one model from every keyframe placed by its current pose;
2. register each keyframe to it by robust (Tukey) point-to-plane Gauss-Newton whose unknown is
   the keyframe's correction ``D_i`` of its kinematic prior (``X_CO_i = P_i D_i^-1``), with a
   Gaussian anchor on ``D_i`` (directions the geometry leaves free, a bowl's turn about its axis,
   stay at the prior) and a fit check (a keyframe that fits badly keeps its correction);
3. median-filter the corrections over neighbouring keyframes of the same grasp (a real swing or
   slide is smooth, a step survives a median, single-frame ICP noise does not).

Frames between keyframes take the correction interpolated between theirs. Frames: C camera,
O object, G gripper. Units: m, rad.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from robot.transforms import invert, transform_points

F64 = NDArray[np.float64]


@dataclass
class RefineConfig:
    """Settings of :func:`refine_keyframes`."""

    enabled: bool = True
    """Refine every keyframe against a model of all keyframes (else frame-to-model ICP, as before)."""
    rounds: int = 6
    """Model rebuild + registration + smoothing rounds."""
    distances_m: tuple[float, ...] = (0.006, 0.004, 0.003, 0.002)
    """Tukey cut-off (correspondence distance) of each round (m); the last repeats for further rounds."""
    iterations: int = 3
    """Gauss-Newton iterations per keyframe and round (each round re-linearises from the last; on
    the YCB bowl's 85 keyframes 3 moved no pose more than 0.09 mm from where 5 put it, in 58 % of
    the time)."""
    sigma_point_m: float = 0.002
    """Point-to-plane residual scale (m) against which the anchor is weighed."""
    anchor_m: float = 0.004
    """Standard deviation (m) of the anchor of a keyframe's correction (translation at the model centre)."""
    anchor_rad: float = 0.01
    """Standard deviation (rad) of the anchor of a keyframe's correction (rotation)."""
    smooth_window: int = 21
    """Median filter over this many consecutive keyframes of one grasp (1: off). A long window (21
    keyframes, ~2 s of a 30 Hz scan with 90 keyframes) keeps a slow drift that neighbouring views
    agree on (the mug sliding 3.7 mm along the fingers) from being absorbed into the model: the
    generated mug 0.87 mm / 0.56 deg with the offset removed at 1, 0.23 mm / 0.11 deg at 21."""
    min_fitness: float = 0.5
    """A keyframe whose inlier fraction is below this keeps its previous correction."""
    model_voxel_m: float = 0.002
    """Voxel (m) of the model cloud."""
    max_points: int = 1000
    """At most about this many points per keyframe."""


def _xi(D: F64, c: F64) -> F64:
    """6-vector (rotation vector, displacement of ``c``) of the correction ``D``."""
    return np.concatenate([Rotation.from_matrix(D[:3, :3]).as_rotvec(), D[:3, :3] @ c + D[:3, 3] - c])


def _from_xi(xi: F64, c: F64) -> F64:
    """Inverse of :func:`_xi`."""
    D = np.eye(4)
    D[:3, :3] = Rotation.from_rotvec(xi[:3]).as_matrix()
    D[:3, 3] = c + xi[3:] - D[:3, :3] @ c
    return D


def _model(points: Sequence[F64], voxel: float) -> tuple[F64, F64]:
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.concatenate(points)))
    pc = pc.voxel_down_sample(voxel)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * voxel, max_nn=30))
    return np.asarray(pc.points), np.asarray(pc.normals)


def _register(
    src: F64, xi0: F64, c: F64, Q: F64, N: F64, tree: cKDTree, dmax: float, cfg: RefineConfig
) -> tuple[F64, float]:
    """Correction 6-vector of one keyframe (``src`` in the prior's O) from ``xi0``, and its inlier
    fraction: :func:`_register_batch` of that keyframe alone."""
    xi, fit = _register_batch([src], np.asarray(xi0, np.float64)[None], c, Q, N, tree, dmax, cfg)
    return xi[0], float(fit[0])


def _register_batch(
    src: Sequence[F64], xi0: F64, c: F64, Q: F64, N: F64, tree: cKDTree, dmax: float, cfg: RefineConfig
) -> tuple[F64, F64]:
    """Robust point-to-plane Gauss-Newton registration of every keyframe at once, pulled toward
    its prior: ``src[i]`` (in the prior's O) from ``xi0[i]`` (k, 6), one tree query per iteration
    for all their points, the normal equations summed per keyframe (the same steps and stops as
    one by one: a keyframe stops where it has fewer than 20 inliers or its step is below 1e-6).
    Returns the corrections (k, 6) and inlier fractions (k,)."""
    k = len(src)
    xi = np.array(xi0, np.float64).reshape(k, 6).copy()
    fit = np.zeros(k)
    if k == 0:
        return xi, fit
    sizes = np.array([len(s) for s in src])
    seg = np.repeat(np.arange(k), sizes)
    S = np.concatenate([np.asarray(s, np.float64).reshape(-1, 3) for s in src])
    info = np.diag([1 / cfg.anchor_rad**2] * 3 + [1 / cfg.anchor_m**2] * 3)
    active = sizes > 0
    for _ in range(cfg.iterations):
        if not active.any():
            break
        sel = active[seg]
        g_all, P0 = seg[sel], S[sel]
        R = Rotation.from_rotvec(xi[:, :3]).as_matrix()
        t = c + xi[:, 3:] - R @ c
        p = np.einsum("nij,nj->ni", R[g_all], P0) + t[g_all]
        dist, j = tree.query(p, distance_upper_bound=dmax, workers=-1)
        ok = np.isfinite(dist)
        n_ok = np.bincount(g_all, weights=ok, minlength=k)
        fit[active] = n_ok[active] / sizes[active]
        active &= n_ok >= 20
        m = ok & active[g_all]
        if not m.any():
            break
        g = g_all[m]  # sorted: the points are in keyframe order
        pm = p[m]
        q, nrm, pp = Q[j[m]], N[j[m]], pm - c
        r = np.einsum("ij,ij->i", nrm, pm - q)
        w = np.clip(1.0 - (r / dmax) ** 2, 0.0, None) ** 2  # Tukey biweight
        J = np.concatenate([np.cross(pp, nrm), nrm], axis=1)
        Jw = J * (w / cfg.sigma_point_m**2)[:, None]
        kf, start = np.unique(g, return_index=True)
        A = np.add.reduceat(Jw[:, :, None] * J[:, None, :], start, axis=0) + info
        b = -np.add.reduceat(Jw * r[:, None], start, axis=0) - xi[kf] @ info.T
        step = np.linalg.solve(A, b[:, :, None])[:, :, 0]
        xi[kf] += step  # first order: the corrections are small (mm, a degree or two)
        small = (np.linalg.norm(step[:, :3], axis=1) < 1e-6) & (np.linalg.norm(step[:, 3:], axis=1) < 1e-6)
        active[kf[small]] = False
    return xi, fit


def _median_smooth(V: F64, segments: Sequence[int], window: int) -> F64:
    """Running median of the rows of ``V`` over ``window`` neighbours with the same segment id."""
    if window <= 1:
        return V
    out = V.copy()
    seg = np.asarray(segments)
    half = window // 2
    for s in np.unique(seg):
        idx = np.flatnonzero(seg == s)
        if len(idx) < 3:
            continue
        W = V[idx]
        pad = np.concatenate([W[:1].repeat(half, 0), W, W[-1:].repeat(half, 0)])
        win = np.lib.stride_tricks.sliding_window_view(pad, window, axis=0)  # (k, 6, window)
        out[idx] = np.median(win, axis=2)
    return out


def refine_keyframes(
    priors: Sequence[F64],
    points_C: Sequence[F64],
    segments: Sequence[int],
    cfg: RefineConfig,
) -> tuple[list[F64], list[float], F64]:
    """Refined ``X_CO`` of each keyframe, its inlier fraction, and the corrections (k, 6).

    ``priors``: the keyframes' kinematic priors ``P_i``; ``points_C``: their masked points in C
    (thinned); ``segments``: a grasp/slip segment id per keyframe (smoothing stays inside one).
    """
    k = len(priors)
    src = []
    for P, p in zip(priors, points_C, strict=True):
        s = transform_points(invert(P), p)
        src.append(s[:: max(1, len(s) // cfg.max_points)] if len(s) else s)
    nonempty = [s for s in src if len(s)]
    if not nonempty:
        return list(priors), [0.0] * k, np.zeros((k, 6))
    c = np.concatenate(nonempty).mean(axis=0)
    V = np.zeros((k, 6))
    fit = np.zeros(k)
    for r in range(cfg.rounds):
        dmax = cfg.distances_m[min(r, len(cfg.distances_m) - 1)]
        Q, N = _model(
            [transform_points(_from_xi(V[i], c), src[i]) for i in range(k) if len(src[i])], cfg.model_voxel_m
        )
        tree = cKDTree(Q)
        newV = V.copy()
        use = np.array([len(s) >= 50 for s in src])
        xi, f = _register_batch(
            [s for s, u in zip(src, use, strict=True) if u], V[use], c, Q, N, tree, dmax, cfg
        )
        fit[use] = f
        take = np.flatnonzero(use)[f >= cfg.min_fitness]
        newV[take] = xi[f >= cfg.min_fitness]
        V = _median_smooth(newV, segments, cfg.smooth_window)
    X = [P @ invert(_from_xi(V[i], c)) for i, P in enumerate(priors)]
    return X, fit.tolist(), V


def interpolate_corrections(
    n: int, keys: Sequence[int], corrections: Sequence[F64], segments: Sequence[int]
) -> list[F64]:
    """Per frame ``0..n-1``: the keyframes' corrections (4x4, ``X_CO = P D``) interpolated linearly
    (rotation vector and translation) between the keyframes of the same segment around it;
    ``segments`` gives every frame's segment id; a frame with no keyframe of its segment on one
    side takes the nearest one's."""
    keys_a = np.asarray(keys)
    seg = np.asarray(segments)
    vec = np.array(
        [np.concatenate([Rotation.from_matrix(D[:3, :3]).as_rotvec(), D[:3, 3]]) for D in corrections]
    )
    out = [np.eye(4) for _ in range(n)]
    for s in np.unique(seg):
        frames = np.flatnonzero(seg == s)
        mine = np.flatnonzero(seg[keys_a] == s)
        if len(mine) == 0:
            continue
        kx = keys_a[mine]
        V = np.stack([np.interp(frames, kx, vec[mine, j]) for j in range(6)], axis=1)
        R = Rotation.from_rotvec(V[:, :3]).as_matrix()
        for f, Rm, t in zip(frames, R, V[:, 3:], strict=True):
            D = np.eye(4)
            D[:3, :3] = Rm
            D[:3, 3] = t
            out[int(f)] = D
    return out


def polish(
    src: F64, tgt: F64, tgt_normals: F64, T0: F64, cfg: RefineConfig, distances_m: Sequence[float]
) -> tuple[F64, float]:
    """Robust point-to-plane refinement of a registration ``p_tgt = T p_src`` from ``T0``: Tukey
    weights at each of ``distances_m`` (coarse to fine) and the anchor of ``cfg`` toward ``T0`` (a
    symmetric object's free turn stays where ``T0`` put it). Returns ``T`` and the inlier fraction
    at the last distance. Open3D's coloured ICP had left the YCB bowl tilted 1.6 degrees off the
    initial observation where this minimum, started from the truth, lies within 0.2 degrees."""
    tree = cKDTree(tgt)
    P = transform_points(T0, src)
    P = P[:: max(1, len(P) // (3 * cfg.max_points))]
    c = P.mean(axis=0)
    xi, fit = np.zeros(6), 0.0
    for d in distances_m:
        for _ in range(2):
            xi, fit = _register(P, xi, c, tgt, tgt_normals, tree, d, cfg)
    return _from_xi(xi, c) @ T0, fit

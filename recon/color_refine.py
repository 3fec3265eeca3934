"""The turn of each keyframe about an object's symmetry axis, from colour.

Geometry cannot see a bottle, a can or a bowl turn about its own axis: the keyframe refinement
(:func:`recon.pose_refine.refine_keyframes`) leaves that direction at the kinematic prior, and
an object that turns slowly in the fingers during the wrist turn (the bottle: 1.2 degrees over
the scan, the YCB bowl held by its rim: 1.1) keeps that error. Its texture does not.

:func:`refine_turns` takes the geometrically refined keyframes and, where the model leaves a
direction free (:func:`free_direction`: the smallest eigenvalue of the point-to-plane normal
matrix, rotations scaled by the model's radius, below ``max_ambiguity`` of the largest),
estimates one scalar per keyframe, its motion along that direction, a few times over:

1. build one coloured model from every keyframe placed by its current pose, with the gradient
   of the intensity in each point's tangent plane (:func:`tangent_gradients`);
2. per keyframe, robust Gauss-Newton on the intensity residual of its points against the
   model's linearised intensity (Park et al.'s coloured ICP, one unknown, a brightness offset
   removed per keyframe since the shading changes as the object turns under the lights);
3. fit one steady creep per grasp (a line over the keyframes' order, ``TurnConfig.creep``; else
   median-filter the scalars over neighbouring keyframes of the same grasp), and remove their
   mean (the model's own turn is a gauge the initial observation fixes afterwards).

With ``TurnConfig.keyframes`` (on by default) the tracker
(:mod:`recon.tracking`) runs it and re-fits the turned keyframes geometrically (the axis is the
model's estimate: a turn about a slightly wrong one tilts them; the refinement's anchor keeps the
turn). Always, after the initial alignment, :func:`align_turn` matches the tracked model's turn to
the initial observation's colours (one turn for every frame: the surface is unchanged).

Frames: C camera, O object. Units: m, rad; intensities 0-1.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from recon.pose_refine import _median_smooth
from robot.transforms import invert, transform_points

F64 = NDArray[np.float64]


@dataclass
class TurnConfig:
    """Settings of :func:`refine_turns`."""

    enabled: bool = True
    """Refine the keyframes' turn about a free direction from colour."""
    max_ambiguity: float = 0.04
    """A direction counts as free when its eigenvalue is below this fraction of the largest."""
    rounds: int = 3
    """Model rebuild + registration + smoothing rounds."""
    iterations: int = 4
    """Gauss-Newton iterations per keyframe and round."""
    model_voxel_m: float = 0.0015
    """Voxel (m) of the coloured model."""
    neighbours: int = 10
    """Model neighbours that fit each point's intensity gradient."""
    max_dist_m: float = 0.003
    """Correspondence distance (m)."""
    intensity_cut: float = 0.15
    """Tukey cut-off of the intensity residual (0-1)."""
    max_turn_rad: float = 0.05
    """Largest motion along the free direction (rad) a keyframe may take."""
    smooth_window: int = 21
    """Median filter over this many consecutive keyframes of one grasp."""
    max_points: int = 1500
    """At most about this many points per keyframe."""
    keyframes: bool = True
    """Also refine each keyframe's turn (:func:`refine_turns`, then a geometric re-fit), not only the
    tracked model's turn to the initial observation (:func:`align_turn`). With the running median
    (``creep`` off) it took the bottle's and the generated bowl's raw rotation from 0.49 / 0.55 to
    0.25 / 0.23 degrees but smeared the YCB soup can's surface (seen F1@1 0.97 -> 0.85); with one
    steady creep per grasp (``creep``, session 6): bottle 0.34 -> 0.16, generated bowl 0.52 -> 0.16,
    YCB bowl 0.52 -> 0.21 degrees, and the soup can's surface unchanged (seen F1@1 0.973 -> 0.975;
    same scans and masks)."""
    creep: bool = True
    """Smooth the keyframes' turns as one steady creep per grasp (a straight line over the
    keyframes' order, fitted with Tukey weights) instead of the running median: an object held
    by a rim or a cap turns slowly and steadily in the fingers (the YCB bowl: -0.8 to +0.6
    degrees, linear over the scan), and one rate per grasp cannot follow the colour noise of
    single keyframes."""
    search_deg: float = 6.0
    """Turns searched (degrees either way) when the tracked model meets the initial observation."""
    search_step_deg: float = 0.25
    """Step of that search (degrees)."""


def _gray(colors: NDArray[Any]) -> F64:
    c = np.asarray(colors, np.float64)
    c = c / 255.0 if c.max(initial=0.0) > 1.0 else c
    return c @ np.array([0.299, 0.587, 0.114])


def free_direction(points: F64, normals: F64, max_ratio: float = 1.0) -> tuple[F64, F64, float]:
    """The least constrained turn of a surface under point-to-plane registration.

    Of the two least constrained rigid motions (smallest eigenvalues of the normal matrix, rotations
    scaled by the cloud's radius about its centroid) whose eigenvalue is below ``max_ratio`` of the
    largest, the one that is most a rotation (a cylinder without caps also slides along its axis).
    Returns ``(omega, v, ratio)``: the motion ``p -> p + s (omega x p + v)`` (``|omega| = 1``, so ``s``
    is in radians) and its eigenvalue over the largest; ``omega`` is zero where that motion is
    mostly a translation (no turn to refine).
    """
    c = points.mean(axis=0)
    pc = points - c
    r = max(float(np.sqrt((pc**2).sum(axis=1).mean())), 1e-6)
    J = np.concatenate([np.cross(pc, normals) / r, normals], axis=1)
    ev, vec = np.linalg.eigh(J.T @ J)
    ratios = ev / max(float(ev[-1]), 1e-12)
    cand = [j for j in (0, 1) if ratios[j] < max_ratio] or [0]
    j = max(cand, key=lambda k: float(np.linalg.norm(vec[:3, k])))
    u = vec[:, j]
    if np.linalg.norm(u[:3]) < 0.5:  # mostly a translation
        return np.zeros(3), np.zeros(3), float(ratios[j])
    omega = u[:3] / r
    norm = float(np.linalg.norm(omega))
    omega, v = omega / norm, u[3:] / norm
    # a pure turn: no slide along the axis (where the caps are barely seen, the slide is nearly
    # free too, and the two least constrained motions mix; colour must not move the object along it)
    v = v - np.dot(v, omega) * omega
    v = v - np.cross(omega, c)  # the same motion about the origin of the frame
    return omega, v, float(ratios[j])


def tangent_gradients(Q: F64, N: F64, intensity: F64, k: int) -> F64:
    """Per model point, the least-squares gradient (M, 3) of ``intensity`` in its tangent plane
    from its ``k`` nearest neighbours."""
    _, nb = cKDTree(Q).query(Q, k=min(k + 1, len(Q)))
    d = Q[nb[:, 1:]] - Q[:, None, :]
    d -= np.einsum("mkj,mj->mk", d, N)[..., None] * N[:, None, :]
    di = intensity[nb[:, 1:]] - intensity[:, None]
    A = np.einsum("mki,mkj->mij", d, d) + 1e-9 * np.eye(3) + np.einsum("mi,mj->mij", N, N) * 1e-6
    b = np.einsum("mki,mk->mi", d, di)
    g = np.linalg.solve(A, b[..., None])[..., 0]
    return g - np.einsum("mj,mj->m", g, N)[:, None] * N


def _motion(s: float, omega: F64, v: F64) -> F64:
    """The rigid motion ``s`` along ``(omega, v)`` as a 4x4 (screw about the frame origin)."""
    E = np.eye(4)
    E[:3, :3] = Rotation.from_rotvec(s * omega).as_matrix()
    # first order in the translation: the turns are a degree or two
    E[:3, 3] = s * v
    return E


def _coloured_model(placed: Sequence[F64], gray: Sequence[F64], voxel: float) -> tuple[F64, F64, F64]:
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.concatenate(placed)))
    g = np.concatenate(gray)
    pc.colors = o3d.utility.Vector3dVector(np.repeat(g[:, None], 3, axis=1))
    pc = pc.voxel_down_sample(voxel)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * voxel, max_nn=30))
    return np.asarray(pc.points), np.asarray(pc.normals), np.asarray(pc.colors)[:, 0]


def _group_steps(
    p: F64,
    gi: F64,
    g: NDArray[np.int64],
    k: int,
    omega: F64,
    v: F64,
    Q: F64,
    GQ: F64,
    IQ: F64,
    tree: cKDTree,
    cfg: TurnConfig,
) -> F64:
    """One Gauss-Newton step along ``(omega, v)`` for each of ``k`` point groups (group ids ``g``)
    of points ``p`` (intensities ``gi``) against the model, in one tree query: the intensity
    residual to the model's plane at the nearest model point, less the group's median (its view's
    brightness offset), Tukey-weighted. NaN for a group with fewer than 50 matched points or no
    gradient along the motion."""
    dist, j = tree.query(p, distance_upper_bound=cfg.max_dist_m, workers=-1)
    ok = np.isfinite(dist)
    cnt = np.bincount(g[ok], minlength=k)
    m = ok & (cnt >= 50)[g]
    g, p, gi, j = g[m], p[m], gi[m], j[m]
    r = gi - (IQ[j] + np.einsum("ij,ij->i", GQ[j], p - Q[j]))
    r -= _group_median(r, g, k)[g]
    J = -np.einsum("ij,ij->i", GQ[j], np.cross(omega, p) + v)
    w = np.clip(1.0 - (r / cfg.intensity_cut) ** 2, 0.0, None) ** 2
    den = np.bincount(g, weights=w * J * J, minlength=k)
    num = np.bincount(g, weights=w * J * r, minlength=k)
    out = np.full(k, np.nan)
    go = (cnt >= 50) & (den > 1e-12)
    out[go] = -num[go] / den[go]
    return out


def _step(
    p: F64, gi: F64, omega: F64, v: F64, Q: F64, GQ: F64, IQ: F64, tree: cKDTree, cfg: TurnConfig
) -> float | None:
    """Gauss-Newton step along ``(omega, v)`` of points ``p`` (intensities ``gi``) against the model
    (:func:`_group_steps` of one group); None where it fails."""
    ds = _group_steps(p, gi, np.zeros(len(p), np.int64), 1, omega, v, Q, GQ, IQ, tree, cfg)[0]
    return None if np.isnan(ds) else float(ds)


def _turn_keyframes(
    s0: F64,
    M0: Sequence[F64],
    src: Sequence[F64],
    gray: Sequence[F64],
    omega: F64,
    v: F64,
    Q: F64,
    GQ: F64,
    IQ: F64,
    cfg: TurnConfig,
) -> F64:
    """Every keyframe's motion ``s`` along ``(omega, v)`` from ``s0``: up to ``cfg.iterations``
    :func:`_step` s each (clipped to ``max_turn_rad``; a keyframe stops where its step fails or falls
    below 1e-5), all keyframes in one tree query per iteration (:func:`_group_steps`): points
    ``src[i]`` (in C, intensities ``gray[i]``) placed by ``_motion(s_i) @ M0[i]``."""
    k = len(src)
    s = np.array(s0, np.float64)
    sizes = np.array([len(p) for p in src])
    seg = np.repeat(np.arange(k), sizes)
    S, G = np.concatenate(src), np.concatenate(gray)
    tree = cKDTree(Q)
    active = np.ones(k, bool)
    for _ in range(cfg.iterations):
        if not active.any():
            break
        M = np.stack([_motion(s[i], omega, v) @ M0[i] for i in range(k)])
        sel = active[seg]
        g, P = seg[sel], S[sel]
        p = np.einsum("nij,nj->ni", M[g, :3, :3], P) + M[g, :3, 3]
        ds = _group_steps(p, G[sel], g, k, omega, v, Q, GQ, IQ, tree, cfg)
        go = active & np.isfinite(ds)
        active &= go
        s[go] = np.clip(s[go] + ds[go], -cfg.max_turn_rad, cfg.max_turn_rad)
        active &= np.abs(np.where(go, ds, 0.0)) >= 1e-5
    return s


def _group_median(x: F64, g: NDArray[np.int64], k: int) -> F64:
    """Median of ``x`` over each group id ``g`` in ``range(k)`` (0 for an empty group), as np.median."""
    order = np.lexsort((x, g))
    xs, cnt = x[order], np.bincount(g, minlength=k)
    start = np.concatenate([[0], np.cumsum(cnt)[:-1]])
    out = np.zeros(k)
    has = cnt > 0
    lo = start[has] + (cnt[has] - 1) // 2
    hi = start[has] + cnt[has] // 2
    out[has] = 0.5 * (xs[lo] + xs[hi])
    return out


def refine_turns(
    X_CO: Sequence[F64],
    points_C: Sequence[F64],
    colors: Sequence[NDArray[np.uint8]],
    segments: Sequence[int],
    cfg: TurnConfig,
) -> tuple[list[F64], dict[str, float]]:
    """Keyframe poses ``X_CO`` with their turn about the model's free direction refined from colour.

    ``points_C`` / ``colors``: each keyframe's masked points in C and their RGB (0-255);
    ``segments``: a grasp id per keyframe (smoothing stays inside one). Returns the poses and a
    summary (``ambiguity``, ``turn_std_deg``; ``applied`` 0 where no direction is free).
    """
    k = len(X_CO)
    M0 = [invert(X) for X in X_CO]  # p_O = M_i p_C
    src, gray = [], []
    for p, col in zip(points_C, colors, strict=True):
        step = max(1, len(p) // cfg.max_points)
        src.append(np.asarray(p)[::step])
        gray.append(_gray(np.asarray(col)[::step]))
    use = [i for i in range(k) if len(src[i]) >= 50]
    if not cfg.enabled or len(use) < 3:
        return list(X_CO), {"applied": 0.0}
    placed0 = [transform_points(M0[i], src[i]) for i in use]
    Q, N, _ = _coloured_model(placed0, [gray[i] for i in use], cfg.model_voxel_m)
    omega, v, ratio = free_direction(Q, N, cfg.max_ambiguity)
    info = {"applied": 0.0, "ambiguity": ratio}
    if ratio >= cfg.max_ambiguity or not np.any(omega):
        return list(X_CO), info
    s = np.zeros(k)
    for _ in range(cfg.rounds):
        placed = [transform_points(_motion(s[i], omega, v) @ M0[i], src[i]) for i in use]
        Q, N, IQ = _coloured_model(placed, [gray[i] for i in use], cfg.model_voxel_m)
        GQ = tangent_gradients(Q, N, IQ, cfg.neighbours)
        new = s.copy()
        new[use] = _turn_keyframes(
            s[use],
            [M0[i] for i in use],
            [src[i] for i in use],
            [gray[i] for i in use],
            omega,
            v,
            Q,
            GQ,
            IQ,
            cfg,
        )
        sm = (
            _steady_creep(new, segments, use)
            if cfg.creep
            else _median_smooth(new[:, None], segments, cfg.smooth_window)[:, 0]
        )
        s = sm - sm[use].mean()
    out = [invert(_motion(s[i], omega, v) @ M0[i]) for i in range(k)]
    info.update({"applied": 1.0, "turn_std_deg": float(np.degrees(s[use].std()))})
    return out, info


def _steady_creep(s: F64, segments: Sequence[int], use: Sequence[int]) -> F64:
    """Per segment, the straight line through the turns ``s`` (rad) of the keyframes ``use`` over
    their order, by least squares reweighted with Tukey weights (cut at 3 robust deviations);
    keyframes of a segment with fewer than 3 used ones keep their value."""
    out = s.copy()
    seg = np.asarray(segments)
    used = np.zeros(len(s), bool)
    used[list(use)] = True
    for g in np.unique(seg):
        idx = np.flatnonzero(seg == g)
        ok = idx[used[idx]]
        if len(ok) < 3:
            continue
        t = np.searchsorted(idx, ok).astype(np.float64)
        A = np.stack([np.ones_like(t), t], 1)
        w = np.ones(len(ok))
        for _ in range(5):
            coef = np.linalg.lstsq(A * w[:, None], s[ok] * w, rcond=None)[0]
            r = s[ok] - A @ coef
            c = 3.0 * 1.4826 * max(float(np.median(np.abs(r - np.median(r)))), 1e-6)
            w = np.clip(1.0 - (r / c) ** 2, 0.0, None) ** 2
        out[idx] = coef[0] + coef[1] * np.arange(len(idx))
    return out


def align_turn(
    src: F64, src_colors: NDArray[np.uint8], tgt: F64, tgt_colors: NDArray[np.uint8], cfg: TurnConfig
) -> tuple[F64, dict[str, float]]:
    """Motion ``E`` (4x4, ``tgt ~ E src``) along the free direction of ``src`` that best matches
    the colours of two registered clouds (``src`` a tracked model, ``tgt`` the initial
    observation, both in O): a search over ``+-search_deg`` scored by the robust intensity cost,
    then Gauss-Newton from the best. The identity (and ``applied`` 0) where no direction is free
    or the colours do not prefer a turn."""
    Q, N, IQ = _coloured_model([tgt], [_gray(tgt_colors)], cfg.model_voxel_m)
    # the free direction of the tracked model (seen all round): a partial target (the stage's
    # view from above) mixes a tilt into its own least constrained motion
    Qs, Ns, _ = _coloured_model([src], [_gray(src_colors)], cfg.model_voxel_m)
    omega, v, ratio = free_direction(Qs, Ns, cfg.max_ambiguity)
    info = {"applied": 0.0, "ambiguity": ratio}
    if ratio >= cfg.max_ambiguity or not np.any(omega) or len(src) < 50:
        return np.eye(4), info
    GQ = tangent_gradients(Q, N, IQ, cfg.neighbours)
    tree = cKDTree(Q)
    step = max(1, len(src) // (10 * cfg.max_points))
    P, G = np.asarray(src)[step - 1 :: step], _gray(np.asarray(src_colors)[step - 1 :: step])

    def cost(s: float) -> float:
        dist, j = tree.query(transform_points(_motion(s, omega, v), P), distance_upper_bound=cfg.max_dist_m)
        ok = np.isfinite(dist)
        if ok.sum() < 50:
            return np.inf
        r = G[ok] - IQ[j[ok]]
        r -= np.median(r)
        rho = 1.0 - np.clip(1.0 - (r / cfg.intensity_cut) ** 2, 0.0, None) ** 3  # Tukey, 0-1
        return float(rho.mean() + (1.0 - ok.mean()))

    grid = np.radians(np.arange(-cfg.search_deg, cfg.search_deg + 1e-9, cfg.search_step_deg))
    costs = np.array([cost(float(s)) for s in grid])
    s = float(grid[int(np.argmin(costs))])
    for _ in range(3 * cfg.iterations):
        ds = _step(transform_points(_motion(s, omega, v), P), G, omega, v, Q, GQ, IQ, tree, cfg)
        if ds is None:
            break
        s = float(np.clip(s + ds, grid[0], grid[-1]))
        if abs(ds) < 1e-5:
            break
    if not cost(s) < cost(0.0):
        return np.eye(4), info
    info.update({"applied": 1.0, "turn_deg": float(np.degrees(s)), "cost": cost(s), "cost_before": cost(0.0)})
    return _motion(s, omega, v), info

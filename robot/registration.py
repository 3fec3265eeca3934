"""Re-registration of an object between two observations, and the shifted second grasp (thesis 4.3.2).

After the first pick, display and place the object rests on the stage again, a little displaced
or turned (by exactly a half turn about world z after Algorithm 3's "place flipped"). The cell
observes it again and :func:`register` aligns the *first* cloud (``source``, taken before the
first grasp) to the new one (``target``). Both clouds are in the world frame W (m), so the
result ``X_motion`` (= ``X_target_source``) is the object's motion in W::

    p_W_new = X_motion @ p_W_old,   X_WO_new = X_motion @ X_WO_old.

Pipeline: voxel downsampling and normals; a set of initial guesses (the caller's prior motion
when it has one; else, or when it fails, world-z turns about the centroids, plus an FPFH + RANSAC
global estimate when those fail or ``ransac="always"``); coarse-to-fine ICP from each
(point-to-plane; 4-DoF x, y, z, yaw when ``planar``; coloured ICP in 6-DoF mode when both clouds
have colours); the best candidate by a fitness score (colour-aware when colours exist) is refined
on a finer cloud and rejected below ``min_fitness``.

The cameras are fixed and the object turns, so the two clouds show partly different faces: after
a half turn the faces seen first face away. Observe again with the same cameras as the first
cloud (scan and stage cameras: about 60% overlap after a flip); from the scan camera alone only
the top stays in common and the result is rejected as unreliable.

:func:`shift_grasp_if_moved` then moves the planned second grasp with the object when it moved
more than 1 cm or 10° (DESIGN.md): ``X_WG_new = X_motion @ X_WG_planned``.

Symmetry: geometry alone cannot tell apart motions that map the object onto itself (a box
turned by a half turn about its vertical axis looks the same). Colours break the tie when they
exist; otherwise pass the motion the robot intended as ``X_prior`` (the nominal flip after
Algorithm 3, identity after a plain place), which is tried first. ``ambiguous`` in the result
flags a clearly different motion that fitted as well.

open3d is imported lazily (it is slow to load); everything else is vectorised numpy/scipy. The
ICP, RANSAC and scoring internals live in :mod:`robot.registration_icp`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from robot.errors import InvalidInputError, ScancellError
from robot.pointcloud import PointCloud
from robot.registration_icp import (
    MotionScore,
    PreparedCloud,
    apply_motion,
    evaluate_motion,
    icp_6dof,
    icp_planar,
    prepare_cloud,
    project_planar,
    ransac_motion,
    translation,
    turn_about,
)
from robot.transforms import invert

__all__ = [
    "RegistrationConfig",
    "RegistrationError",
    "RegistrationResult",
    "motion_magnitude",
    "project_planar",
    "register",
    "shift_grasp_if_moved",
]

FloatArray = NDArray[np.float64]


class RegistrationError(ScancellError):
    """The two clouds could not be registered reliably (fitness below the threshold)."""


@dataclass
class RegistrationConfig:
    """Parameters of :func:`register` (SI units: metres, radians)."""

    voxel_size_m: float = 0.005
    """Voxel edge of the clouds used for features, global search and the coarse ICP levels (m)."""
    refine_voxel_size_m: float = 0.0025
    """Voxel edge of the clouds of the final refinement (m); 0 refines on the raw clouds."""
    normal_radius_m: float = 0.01
    """Neighbourhood radius of the normals used by FPFH (m), about 2 voxels."""
    fpfh_radius_m: float = 0.025
    """FPFH feature radius (m), about 5 voxels."""
    fpfh_max_nn: int = 100
    """Most neighbours an FPFH feature looks at."""
    ransac: Literal["always", "fallback", "never"] = "fallback"
    """FPFH + RANSAC global estimate as one more initial guess of the global search: ``"always"``,
    ``"fallback"`` (only when no yaw candidate passes the fitness test; it costs 100-300 ms on
    two shared cores, the yaw candidates cover planar motion) or ``"never"``."""
    ransac_max_iterations: int = 20_000
    """RANSAC iteration cap."""
    ransac_confidence: float = 0.999
    """RANSAC stops early once this confidence of having found the best model is reached."""
    ransac_distance_m: float = 0.0075
    """Inlier distance of RANSAC's model check (m), about 1.5 voxels."""
    ransac_seed: int | None = 0
    """Seed of open3d's random generator before RANSAC (None leaves it alone)."""
    yaw_candidates_rad: tuple[float, ...] = (0.0, 0.5 * math.pi, math.pi, 1.5 * math.pi)
    """Global search: initial guesses turned by these angles about world z around the centroids
    (source centroid moved onto the target centroid). Robust for symmetric-ish objects that
    slide and turn on a table."""
    icp_distances_m: tuple[float, ...] = (0.02, 0.01, 0.005, 0.003)
    """Maximum correspondence distance of each ICP level, coarse to fine (m)."""
    icp_max_iterations: int = 30
    """ICP iterations per level at most."""
    icp_tolerance_m: float = 2e-5
    """A level ends when an iteration moves the points by less than this (m): translation plus
    yaw step times the cloud's RMS radius (planar ICP; open3d's relative criteria otherwise)."""
    point_to_plane: bool = True
    """Point-to-plane ICP (uses target normals); False for point-to-point."""
    use_color: bool = True
    """When both clouds have colours, score candidates by colour agreement too (this is what tells
    a symmetric shape's look-alike poses apart)."""
    colored_icp: bool = True
    """6-DoF mode with colours: the final refinement adds open3d's coloured ICP at the two finest
    levels (kept only when it scores no worse than geometric ICP)."""
    color_tolerance: float = 0.2
    """Two matched points agree in colour when their RGB distance, divided by 255·√3, is below this."""
    color_lambda_geometric: float = 0.968
    """Weight of the geometric term in open3d's coloured ICP (1 - weight of the photometric term)."""
    planar: bool = True
    """Constrain the motion to a rotation about world z plus a translation (an object resting on
    the stage only slides and turns): 4-DoF ICP, priors and RANSAC projected onto it."""
    fitness_distance_m: float = 0.005
    """Distance within which a point counts as matched for fitness, rmse and colour agreement (m)."""
    normal_tolerance_rad: float = math.radians(30.0)
    """A matched pair's normals must be within this angle (either sign) of each other."""
    min_fitness: float = 0.4
    """Results whose overlap (the larger of the source and target fitness) is below this are
    rejected; so is a colour agreement below ``min_color_agreement``."""
    min_color_agreement: float = 0.5
    """Lowest accepted fraction of matched points that agree in colour (when colours are used)."""
    tie_tolerance: float = 0.02
    """Candidates whose score is within this of the best count as equally good: among them the
    smallest motion away from the prior (identity without one) wins."""
    raise_on_reject: bool = True
    """Raise :class:`RegistrationError` on a rejected result; False returns it with ``reliable=False``."""
    min_points: int = 30
    """Fewest points each cloud must have after ``voxel_size_m`` downsampling."""

    def __post_init__(self) -> None:
        for name in ("voxel_size_m", "normal_radius_m", "fpfh_radius_m", "ransac_distance_m"):
            if getattr(self, name) <= 0:
                raise InvalidInputError(f"{name} must be positive")
        if self.fitness_distance_m <= 0:
            raise InvalidInputError("fitness_distance_m must be positive")
        if not self.icp_distances_m or min(self.icp_distances_m) <= 0:
            raise InvalidInputError("icp_distances_m must be a non-empty tuple of positive distances")
        if self.refine_voxel_size_m < 0:
            raise InvalidInputError("refine_voxel_size_m must be >= 0")
        if self.ransac not in ("always", "fallback", "never"):
            raise InvalidInputError(f"ransac must be 'always', 'fallback' or 'never', not {self.ransac!r}")


@dataclass
class RegistrationResult:
    """Outcome of :func:`register`."""

    X_motion: FloatArray
    """``X_target_source`` (4x4): maps source points onto the target, i.e. the object's motion in W
    (``X_WO_new = X_motion @ X_WO_old``)."""
    fitness: float
    """Fraction of the (voxel-downsampled) moved source points matched in the target: a target point
    within ``fitness_distance_m`` whose normal agrees within ``normal_tolerance_rad``."""
    target_fitness: float
    """The same fraction for the target points (high when the target is a partial view)."""
    inlier_rmse_m: float
    """RMS distance of the matched source points to their nearest target points (m)."""
    method: str
    """How the winning initial guess was found, e.g. ``"prior+planar-icp"``, ``"yaw180+planar-icp"``,
    ``"ransac+colored-icp"``."""
    reliable: bool
    """False when the result fell below ``min_fitness`` / ``min_color_agreement``."""
    ambiguous: bool = False
    """The global search found a clearly different motion (over 1 cm or 10° away) that scored as
    well: a symmetry of the object that neither colour nor the prior resolved. Always False when
    the prior was accepted."""
    color_agreement: float | None = None
    """Fraction of matched points whose colours agree (None without colours)."""
    n_candidates: int = 0
    """Distinct candidates left after the coarse ICP levels (guesses that met are merged)."""
    time_s: float = 0.0
    """Wall time of the registration (s)."""
    details: dict[str, Any] = field(default_factory=dict)
    """Per-candidate scores, for logs."""


# --------------------------------------------------------------------------- motion size


def motion_magnitude(X: ArrayLike, point_W: ArrayLike | None = None) -> tuple[float, float]:
    """Size of a motion ``X`` (4x4): (translation (m), rotation angle (rad) in [0, π]).

    The translation is how far ``point_W`` moves (``|X p - p|``); without it, the translation part
    of ``X`` (how far the world origin moves). For a turn about the object, pass a point on the
    object (its centroid, the grasp point): the world origin lies far from it.
    """
    Xa = np.asarray(X, dtype=np.float64)
    if Xa.shape != (4, 4):
        raise InvalidInputError("X must be a 4x4 matrix")
    if point_W is None:
        dt = float(np.linalg.norm(Xa[:3, 3]))
    else:
        p = np.asarray(point_W, dtype=np.float64).reshape(3)
        dt = float(np.linalg.norm(Xa[:3, :3] @ p + Xa[:3, 3] - p))
    cos = (np.trace(Xa[:3, :3]) - 1.0) / 2.0
    return dt, float(np.arccos(np.clip(cos, -1.0, 1.0)))


def shift_grasp_if_moved(
    X_WG_planned: ArrayLike,
    X_motion: ArrayLike,
    translation_threshold_m: float = 0.01,
    rotation_threshold_rad: float = math.radians(10.0),
    reference_point_W: ArrayLike | None = None,
) -> tuple[FloatArray, bool]:
    """Move the planned second grasp with the object when it moved (thesis 4.3.2, DESIGN.md).

    The object counts as moved when ``reference_point_W`` (default: the planned grasp's origin, so
    a turn about the object counts by how far it moves the grasp) moves more than
    ``translation_threshold_m`` or the rotation exceeds ``rotation_threshold_rad``. Returns
    ``(X_motion @ X_WG_planned, True)`` then, else ``(a copy of X_WG_planned, False)``.
    """
    X_WG = np.asarray(X_WG_planned, dtype=np.float64)
    Xm = np.asarray(X_motion, dtype=np.float64)
    if X_WG.shape != (4, 4):
        raise InvalidInputError("X_WG_planned must be a 4x4 matrix")
    ref = X_WG[:3, 3] if reference_point_W is None else reference_point_W
    dt, angle = motion_magnitude(Xm, ref)
    if dt > translation_threshold_m or angle > rotation_threshold_rad:
        return Xm @ X_WG, True
    return X_WG.copy(), False


# --------------------------------------------------------------------------- register


def _check_cloud(cloud: PointCloud, name: str) -> None:
    if not isinstance(cloud, PointCloud):
        raise InvalidInputError(f"{name} must be a robot.pointcloud.PointCloud")
    if not np.all(np.isfinite(cloud.points)):
        raise InvalidInputError(f"{name} has non-finite points")


def _distance_to(X: FloatArray, X_ref: FloatArray, centre: FloatArray) -> tuple[float, float]:
    """How far apart two motions put ``centre`` (m) and their relative rotation (rad)."""
    return motion_magnitude(X @ invert(X_ref), apply_motion(X_ref, centre[None])[0])


def _same_motion(X: FloatArray, Y: FloatArray, centre: FloatArray) -> bool:
    dt, da = _distance_to(X, Y, centre)
    return dt < 0.002 and da < math.radians(1.0)


def register(
    source: PointCloud,
    target: PointCloud,
    config: RegistrationConfig | None = None,
    *,
    X_prior: ArrayLike | None = None,
) -> RegistrationResult:
    """Register ``source`` (the object before the first grasp, in W) to ``target`` (the same object
    observed again, in W) and return its motion ``X_motion`` = ``X_target_source``.

    ``X_prior`` is the motion the robot expects (identity after a plain place, the half turn about
    the place point after Algorithm 3). When given it is refined first and kept unless it fails
    the fitness test; otherwise (or then) a global search runs: world-z turns by
    ``yaw_candidates_rad`` about the centroids and an FPFH + RANSAC estimate, each refined by ICP;
    the best score wins, ties going to the smallest motion away from the prior (or identity).

    Raises :class:`RegistrationError` when the result's overlap is below ``min_fitness`` (or its
    colour agreement below ``min_color_agreement``) unless ``config.raise_on_reject`` is False,
    and :class:`InvalidInputError` on malformed or too small clouds.
    """
    t0 = time.perf_counter()
    cfg = config or RegistrationConfig()
    _check_cloud(source, "source")
    _check_cloud(target, "target")
    src = prepare_cloud(source, cfg.voxel_size_m)
    tgt = prepare_cloud(target, cfg.voxel_size_m)
    if min(len(src.points), len(tgt.points)) < cfg.min_points:
        raise InvalidInputError(
            f"too few points to register: {len(src.points)} source, {len(tgt.points)} target "
            f"after {cfg.voxel_size_m * 1e3:.1f} mm voxels (need {cfg.min_points})"
        )
    color = cfg.use_color and src.colors is not None and tgt.colors is not None
    colored = color and cfg.colored_icp and not cfg.planar
    icp_name = "planar-icp" if cfg.planar else ("colored-icp" if colored else "icp")
    c_s, c_t = src.points.mean(axis=0), tgt.points.mean(axis=0)
    X_ref = np.eye(4) if X_prior is None else np.asarray(X_prior, dtype=np.float64)
    if X_ref.shape != (4, 4) or not np.allclose(X_ref[:3, :3].T @ X_ref[:3, :3], np.eye(3), atol=1e-6):
        raise InvalidInputError("X_prior must be a 4x4 rigid transform")

    def refine(
        X0: FloatArray, sub: PreparedCloud, sub_t: PreparedCloud, distances: Sequence[float]
    ) -> FloatArray:
        """Geometric ICP (coloured ICP runs only in the final refinement)."""
        if cfg.planar:
            return icp_planar(sub, sub_t, project_planar(X0, c_s), distances, cfg)
        return icp_6dof(sub, sub_t, X0, distances, cfg, False)

    tried: list[tuple[str, FloatArray, MotionScore]] = []

    coarse = cfg.icp_distances_m[:-1] or cfg.icp_distances_m
    merged: dict[str, list[str]] = {}

    def run(cands: list[tuple[str, FloatArray]]) -> None:
        """ICP through the coarse levels; candidates that meet after a level are merged."""
        alive = cands
        for d in coarse:
            nxt: list[tuple[str, FloatArray]] = []
            for name, X0 in alive:
                X = refine(X0, src, tgt, [d])
                twin = next((n for n, Y in nxt if _same_motion(X, Y, c_s)), None)
                if twin is None:
                    nxt.append((name, X))
                else:
                    merged.setdefault(twin, []).append(name)
            alive = nxt
        tried.extend((name, X, evaluate_motion(src, tgt, X, cfg, color)) for name, X in alive)

    def acceptable(s: MotionScore) -> bool:
        ok = max(s.fitness, s.target_fitness) >= cfg.min_fitness
        return ok and (s.color_agreement is None or s.color_agreement >= cfg.min_color_agreement)

    chosen: tuple[str, FloatArray, MotionScore] | None = None
    if X_prior is not None:
        recentred = translation(c_t - apply_motion(X_ref, c_s[None])[0]) @ X_ref
        run([("prior", X_ref), ("prior-centred", recentred)])
        best = max(tried, key=lambda c: c[2].score)
        if acceptable(best[2]):
            chosen = best
    ambiguous = False
    if chosen is None:
        cands = [("identity", np.eye(4))] if X_prior is None else []
        base = translation(c_t - c_s)
        for yaw in cfg.yaw_candidates_rad:
            cands.append((f"yaw{round(math.degrees(yaw)) % 360}", turn_about(yaw, c_t) @ base))
        if cfg.ransac == "always":
            X_r = ransac_motion(src, tgt, cfg)
            if X_r is not None:
                cands.append(("ransac", X_r))
        run(cands)
        if cfg.ransac == "fallback" and not any(acceptable(c[2]) for c in tried):
            X_r = ransac_motion(src, tgt, cfg)
            if X_r is not None:
                run([("ransac", X_r)])
        top = max(c[2].score for c in tried)
        near = [c for c in tried if c[2].score >= top - cfg.tie_tolerance]

        def away(c: tuple[str, FloatArray, MotionScore]) -> float:
            dt, da = _distance_to(c[1], X_ref, c_s)
            return da + dt / 0.05  # 5 cm of translation weigh like 1 rad

        # Ties (symmetries, equally good local optima) go to the smallest motion away from the prior.
        near.sort(key=away)
        chosen = near[0]
        for c in near[1:]:
            dt, da = _distance_to(c[1], chosen[1], c_s)
            if dt > 0.01 or da > math.radians(10.0):
                ambiguous = True
                break

    name, X, _ = chosen
    if cfg.refine_voxel_size_m != cfg.voxel_size_m:
        src_f = prepare_cloud(source, cfg.refine_voxel_size_m, normals=False)  # ICP uses target normals
        tgt_f = prepare_cloud(target, cfg.refine_voxel_size_m)
    else:
        src_f, tgt_f = src, tgt
    fine = cfg.icp_distances_m[-2:]  # the finest level runs only here
    if cfg.planar or not colored:
        X = refine(X, src_f, tgt_f, fine)
        s = evaluate_motion(src, tgt, X, cfg, color)
    else:  # coloured ICP can be pulled off by mismatched faces at partial overlap: keep it if no worse
        X_geo = icp_6dof(src_f, tgt_f, X, fine, cfg, False)
        X_col = icp_6dof(src_f, tgt_f, X_geo, fine, cfg, True)
        s_geo, s_col = (
            evaluate_motion(src, tgt, X_geo, cfg, color),
            evaluate_motion(src, tgt, X_col, cfg, color),
        )
        better = s_col.score >= s_geo.score - 1e-3 and s_col.rmse <= s_geo.rmse * 1.02
        X, s = (X_col, s_col) if better else (X_geo, s_geo)
        if not better:
            icp_name = "icp"
    reliable = acceptable(s)
    result = RegistrationResult(
        X_motion=X,
        fitness=s.fitness,
        target_fitness=s.target_fitness,
        inlier_rmse_m=s.rmse,
        method=f"{name}+{icp_name}",
        reliable=reliable,
        ambiguous=ambiguous,
        color_agreement=s.color_agreement,
        n_candidates=len(tried),
        time_s=time.perf_counter() - t0,
        details={
            c[0]: {
                "score": c[2].score,
                "fitness": c[2].fitness,
                "target_fitness": c[2].target_fitness,
                "merged": merged.get(c[0], []),
            }
            for c in tried
        },
    )
    if not reliable and cfg.raise_on_reject:
        agree = "" if s.color_agreement is None else f", colour agreement {s.color_agreement:.2f}"
        raise RegistrationError(
            f"registration rejected: fitness {s.fitness:.2f} / target fitness {s.target_fitness:.2f} "
            f"(need {cfg.min_fitness:.2f}){agree}, rmse {s.rmse * 1e3:.1f} mm, best guess {result.method}"
        )
    return result

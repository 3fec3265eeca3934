"""Grasp selection: display grasps (Method 1, Method 2), bin-pick and stable grasps (thesis 4.3, 4.5).

Clouds are object clouds in W (m) with outward unit normals. Poses are X_WG in the gripper frame
of robot/gripper.py. Kinematic feasibility is a callback ``feasible(X_WG) -> bool`` evaluated
lazily, best-ranked first, at most ``GraspConfig.max_feasibility_checks`` times, each pose once.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from robot.errors import PlanningError
from robot.grasping import costs
from robot.grasping.candidates import CandidateSet, closing_region_mask, evaluate_poses, generate_candidates
from robot.grasping.config import DisplayMethod, GraspConfig
from robot.gripper import WSG50, GripperGeometry
from robot.pointcloud import PointCloud, flatten_cluster, principal_axes, principal_axis_xy
from robot.transforms import invert, make_pose, transform_points

FloatArray = NDArray[np.float64]
FeasibleFn = Callable[[FloatArray], bool]
"""Kinematic feasibility of a gripper pose X_WG (4, 4): IK + collision, plugged in by the caller."""


class NoGraspError(PlanningError):
    """No candidate passed the filters and the feasibility callback."""


@dataclass
class GraspCandidate:
    """One chosen grasp: pose X_WG (4, 4), total cost, per-term costs, index into the scored set."""

    X_WG: FloatArray
    cost: float
    terms: dict[str, float]
    index: int
    origin_W: FloatArray


@dataclass
class ScoredGrasps:
    """All candidates with their costs, for ranking and for a console to colour outlines by cost."""

    candidates: CandidateSet
    cost: FloatArray
    """(M,) total cost; +inf where ``valid`` is False."""
    terms: dict[str, FloatArray]
    """Per-term (M,) cost arrays whose sum is ``cost`` on valid candidates."""
    valid: NDArray[np.bool_]
    """(M,) candidates passing the stage's filters."""

    def order(self) -> NDArray[np.intp]:
        """Indices of the valid candidates, best (lowest cost) first."""
        idx = np.nonzero(self.valid)[0]
        return idx[np.argsort(self.cost[idx], kind="stable")]

    def candidate(self, i: int, X_WG: FloatArray | None = None) -> GraspCandidate:
        """Candidate i as a :class:`GraspCandidate` (optionally with a refined pose)."""
        X = self.candidates.X_WG[i] if X_WG is None else X_WG
        terms = {k: float(v[i]) for k, v in self.terms.items()}
        return GraspCandidate(
            X.copy(), float(self.cost[i]), terms, int(i), self.candidates.origins_W[i].copy()
        )


@dataclass
class GraspSelection:
    """The chosen grasp and the scored candidates it came from."""

    grasp: GraspCandidate
    scored: ScoredGrasps
    feasibility_checks: int = 0


@dataclass
class GraspPair:
    """Two display grasps, in execution order (the more vertical one second, 4.5.2)."""

    first: GraspCandidate
    second: GraspCandidate
    cost: float
    terms: dict[str, float] = field(default_factory=dict)
    scored: ScoredGrasps | None = None
    feasibility_checks: int = 0


class _Feasibility:
    """Cached, budgeted wrapper of the feasibility callback."""

    def __init__(self, fn: FeasibleFn | None, budget: int, known: dict[int, bool] | None = None) -> None:
        self.fn, self.budget, self.calls = fn, budget, 0
        self.cache: dict[int, bool] = dict(known or {})

    def exhausted(self) -> bool:
        return self.fn is not None and self.calls >= self.budget

    def __call__(self, key: int, X_WG: FloatArray) -> bool:
        if self.fn is None:
            return True
        if key not in self.cache:
            if self.exhausted():
                return False
            self.calls += 1
            self.cache[key] = bool(self.fn(X_WG))
        return self.cache[key]


def _scored(cands: CandidateSet, terms: dict[str, FloatArray], valid: NDArray[np.bool_]) -> ScoredGrasps:
    total = np.sum(list(terms.values()), axis=0) if terms else np.zeros(len(cands))
    return ScoredGrasps(cands, np.where(valid, total, np.inf), terms, valid)


def score_sequential(
    cands: CandidateSet, cloud: PointCloud, axis_index: int, cfg: GraspConfig
) -> ScoredGrasps:
    """Method 1 costs (4.6) = alignment of G_x with PCA axis ``axis_index`` (4.3) + split ratios off
    that axis (4.5) + weighted antipodal cost (4.2). No Method 2 filters (the thesis has none here)."""
    _, axes, _ = principal_axes(cloud.points)
    ratios = costs.split_ratios(cands.origins_W, cloud.points, axes)
    terms = {
        "alignment": costs.axis_alignment_cost(cands.x_axes, axes[axis_index], cfg.w_alignment),
        "split_ratio": costs.split_ratio_cost_axis_aligned(ratios, axis_index, cfg.w_split_ratio),
        "antipodal": costs.antipodal_cost_weighted(cands.stats, cfg.w_antipodal),
    }
    return _scored(cands, terms, np.ones(len(cands), dtype=bool))


def _stable_mask(cands: CandidateSet, cfg: GraspConfig) -> NDArray[np.bool_]:
    """The Method 2 filters (4.10-4.13); (4.10) at ``tau_enclosed_fallback`` when fewer than
    ``min_filtered_candidates`` pass at ``tau_enclosed`` (large flat objects, short fingers)."""
    mask = costs.stable_grasp_mask(
        cands.stats, cfg.tau_enclosed, cfg.tau_all_aligned, cfg.tau_closing_aligned
    )
    if int(mask.sum()) < cfg.min_filtered_candidates and cfg.tau_enclosed_fallback < cfg.tau_enclosed:
        mask = costs.stable_grasp_mask(
            cands.stats, cfg.tau_enclosed_fallback, cfg.tau_all_aligned, cfg.tau_closing_aligned
        )
    return mask


def score_individual(cands: CandidateSet, cloud: PointCloud, cfg: GraspConfig) -> ScoredGrasps:
    """Method 2 individual cost (4.9) = split ratio (4.7) + hybrid antipodal (4.8); filters (4.10-4.13)."""
    _, axes, _ = principal_axes(cloud.points)
    ratios = costs.split_ratios(cands.origins_W, cloud.points, axes)
    terms = {
        "split_ratio": costs.split_ratio_cost(ratios, cfg.w_split_ratio),
        "antipodal": costs.antipodal_cost_hybrid(cands.stats, cfg.w_antipodal, cfg.w_all, cfg.w_closing),
    }
    return _scored(cands, terms, _stable_mask(cands, cfg))


def score_stable(cands: CandidateSet, cfg: GraspConfig) -> ScoredGrasps:
    """Stable grasps (4.5.1): hybrid antipodal cost (4.8) with the Method 2 filters (4.10-4.13)."""
    terms = {"antipodal": costs.antipodal_cost_hybrid(cands.stats, cfg.w_antipodal, cfg.w_all, cfg.w_closing)}
    return _scored(cands, terms, _stable_mask(cands, cfg))


def score_bin_pick(cands: CandidateSet, axis_W: FloatArray, cfg: GraspConfig) -> ScoredGrasps:
    """Bin picking (4.5.1): G_x down (world -z) and G_z along the flattened cluster's first principal
    axis ``axis_W`` (fingers close across it, on the wide faces). No antipodal term."""
    terms = {
        "vertical": costs.vertical_alignment_cost(cands.x_axes, cfg.w_vertical),
        "principal_axis": costs.axis_alignment_cost(cands.z_axes, axis_W, cfg.w_principal),
    }
    return _scored(cands, terms, np.ones(len(cands), dtype=bool))


def _first_feasible(
    scored: ScoredGrasps,
    cfg: GraspConfig,
    feasible: FeasibleFn | None,
    refine: Callable[[FloatArray], FloatArray | None] | None = None,
) -> GraspSelection:
    check = _Feasibility(feasible, cfg.max_feasibility_checks)
    for i in scored.order():
        X = scored.candidates.X_WG[i] if refine is None else refine(scored.candidates.X_WG[i])
        if X is not None and check(int(i), X):
            return GraspSelection(scored.candidate(int(i), X), scored, check.calls)
        if check.exhausted():
            break
    raise NoGraspError(f"no feasible grasp among {int(scored.valid.sum())} valid candidates")


def select_sequential_grasp(
    cloud: PointCloud,
    axis_index: int = 0,
    cfg: GraspConfig | None = None,
    gripper: GripperGeometry = WSG50,
    feasible: FeasibleFn | None = None,
    candidates: CandidateSet | None = None,
) -> GraspSelection:
    """Method 1 (4.3.1): the feasible grasp of lowest (4.6) cost whose G_x aligns with principal
    axis ``axis_index`` (0: first grasp, 1: second grasp, sampled on the cloud seen before it)."""
    cfg = cfg or GraspConfig()
    cands = candidates if candidates is not None else generate_candidates(cloud, cfg, gripper)
    return _first_feasible(score_sequential(cands, cloud, axis_index, cfg), cfg, feasible)


def pair_costs(
    scored: ScoredGrasps, index: NDArray[np.intp], cloud_points: FloatArray, cfg: GraspConfig
) -> dict[str, FloatArray]:
    """(n, n) matrices over the candidates ``index``: translation (4.14), rotation (4.15), total (4.16)."""
    cands = scored.candidates
    translation = costs.translation_cost_matrix(cands.origins_W[index], cloud_points, cfg.w_translation)
    rotation = costs.rotation_cost_matrix(cands.x_axes[index], cfg.w_rotation)
    total = costs.pair_cost_matrix(scored.cost[index], translation, rotation)
    return {"translation": translation, "rotation": rotation, "total": total}


def verticality(X_WG: FloatArray) -> float:
    """How much a grasp points down: G_x . (-z_W), in [-1, 1]."""
    return float(-X_WG[2, 0])


def select_grasp_pair(
    cloud: PointCloud,
    cfg: GraspConfig | None = None,
    gripper: GripperGeometry = WSG50,
    feasible: FeasibleFn | None = None,
    candidates: CandidateSet | None = None,
    max_abs_dot: float | None = None,
    known: dict[int, bool] | None = None,
    max_checks: int | None = None,
) -> GraspPair:
    """Method 2 (4.3.2): over the best ``max_pair_candidates`` filtered candidates, the feasible pair
    of lowest (4.16) cost; the more vertical grasp goes second (4.5.2).

    Feasibility is checked lazily, pairs in (4.16) order, each candidate at most once and at most
    ``max_checks`` (default ``cfg.max_feasibility_checks``) times. ``max_abs_dot`` keeps only pairs
    whose approach axes satisfy |x_i . x_j| <= it; ``known`` seeds the feasibility of candidate
    indices already checked by the caller (those cost no call)."""
    cfg = cfg or GraspConfig()
    cands = candidates if candidates is not None else generate_candidates(cloud, cfg, gripper)
    scored = score_individual(cands, cloud, cfg)
    index = scored.order()[: cfg.max_pair_candidates]
    n = len(index)
    if n < 2:
        raise NoGraspError(f"only {n} candidate(s) pass the Method 2 filters")
    mats = pair_costs(scored, index, cloud.points, cfg)
    keep = ~np.tri(n, dtype=bool)  # unordered: i < j
    if max_abs_dot is not None:
        x = cands.x_axes[index]
        keep &= np.abs(x @ x.T) <= max_abs_dot
    if known:
        ok_known = np.array([known.get(int(i), True) for i in index])
        keep &= ok_known[:, None] & ok_known[None, :]  # a pair with a known-infeasible member is out
    flat = np.where(keep, mats["total"], np.inf).ravel()
    check = _Feasibility(feasible, cfg.max_feasibility_checks if max_checks is None else max_checks, known)
    batch = min(64, n * (n - 1) // 2)
    while batch > 0:
        part = np.argpartition(flat, batch - 1)[:batch]
        part = part[np.argsort(flat[part], kind="stable")]
        for f in part:
            if not np.isfinite(flat[f]):
                batch = 0
                break
            a, b = divmod(int(f), n)
            ia, ib = int(index[a]), int(index[b])
            Xa, Xb = cands.X_WG[ia], cands.X_WG[ib]
            if check(ia, Xa) and check(ib, Xb):
                if verticality(Xa) > verticality(Xb):
                    ia, ib, a, b = ib, ia, b, a
                terms = {
                    "individual_first": float(scored.cost[ia]),
                    "individual_second": float(scored.cost[ib]),
                    "translation": float(mats["translation"][a, b]),
                    "rotation": float(mats["rotation"][a, b]),
                }
                return GraspPair(
                    scored.candidate(ia), scored.candidate(ib), float(flat[f]), terms, scored, check.calls
                )
            if check.exhausted():
                batch = 0
                break
        flat[part] = np.inf
    limit = "" if max_abs_dot is None else f" with |x_i . x_j| <= {max_abs_dot:g}"
    raise NoGraspError(f"no feasible pair{limit} among {n} candidates ({check.calls} checked)")


def select_display_grasps(
    cloud: PointCloud,
    cfg: GraspConfig | None = None,
    gripper: GripperGeometry = WSG50,
    feasible: FeasibleFn | None = None,
) -> GraspPair:
    """Both display grasps by ``cfg.method``. For Method 1 both come from this cloud (axes 0 and 1);
    the procedure may re-plan the second on the cloud seen after the first place."""
    cfg = cfg or GraspConfig()
    if DisplayMethod(cfg.method) is DisplayMethod.PAIR:
        return select_grasp_pair(cloud, cfg, gripper, feasible)
    cands = generate_candidates(cloud, cfg, gripper)
    one = select_sequential_grasp(cloud, 0, cfg, gripper, feasible, cands)
    two = select_sequential_grasp(cloud, 1, cfg, gripper, feasible, cands)
    checks = one.feasibility_checks + two.feasibility_checks
    return GraspPair(one.grasp, two.grasp, one.grasp.cost + two.grasp.cost, {}, one.scored, checks)


def select_bin_pick_grasp(
    cluster: PointCloud,
    cfg: GraspConfig | None = None,
    gripper: GripperGeometry = WSG50,
    obstacles: FloatArray | None = None,
    feasible: FeasibleFn | None = None,
) -> GraspSelection:
    """Bin-pick grasp (4.5.1) on one object's cluster (W, m; normals not needed).

    The cluster is flattened to its top, candidates are sampled on the flat cloud with their
    Darboux z seeded along its principal axis, and ranked by :func:`score_bin_pick`. Pass the
    rest of the bin cloud (other objects, walls, this object's unflattened points) as
    ``obstacles`` so fingers do not land on them.
    """
    cfg = cfg or GraspConfig()
    flat = flatten_cluster(cluster, cfg.flatten_voxel_m)
    axis = principal_axis_xy(flat.points)
    cands = generate_candidates(flat, cfg, gripper, obstacles=obstacles, z_hint=axis)
    return _first_feasible(score_bin_pick(cands, axis, cfg), cfg, feasible)


def centre_grasp(
    X_WG: FloatArray,
    points: FloatArray,
    normals: FloatArray,
    gripper: GripperGeometry = WSG50,
    clearance_m: float = 0.001,
    tol_m: float = 1e-4,
    obstacles: FloatArray | None = None,
) -> FloatArray | None:
    """Shift a grasp along its y so both fingers are equally far from the nearest cloud surface
    between them (4.5.1), re-backing-off along x after each shift (from the cloud and the
    ``obstacles`` the candidates were backed off from). None if the region empties."""
    X = np.asarray(X_WG, dtype=np.float64).copy()
    for _ in range(5):
        q = transform_points(invert(X), points)
        y = q[closing_region_mask(X, points, gripper), 1]
        if len(y) == 0:
            return None
        shift = 0.5 * (float(y.min()) + float(y.max()))
        if abs(shift) < tol_m:
            return X
        X = X @ make_pose(p=[0.0, shift, 0.0])
        Xs, _, stats = evaluate_poses(
            X[None], points, normals, gripper=gripper, clearance_m=clearance_m, obstacles=obstacles
        )
        if stats.n_closing[0] == 0:
            return None
        X = Xs[0]
    return X


def select_stable_grasp(
    cloud: PointCloud,
    cfg: GraspConfig | None = None,
    gripper: GripperGeometry = WSG50,
    feasible: FeasibleFn | None = None,
    candidates: CandidateSet | None = None,
    obstacles: FloatArray | None = None,
) -> GraspSelection:
    """Stable grasp (4.5.1: physical identification and bin placing): lowest hybrid antipodal cost
    (4.8) among candidates passing (4.10-4.13), centred along y (:func:`centre_grasp`, backed off
    from the cloud and ``obstacles``, which should be those the candidates were made with), feasible."""
    cfg = cfg or GraspConfig()
    if cloud.normals is None:
        raise ValueError("select_stable_grasp needs a cloud with normals")
    cands = candidates if candidates is not None else generate_candidates(cloud, cfg, gripper)
    pts, nrm = cloud.points, cloud.normals

    def refine(X: FloatArray) -> FloatArray | None:
        return centre_grasp(X, pts, nrm, gripper, cfg.contact_clearance_m, obstacles=obstacles)

    return _first_feasible(score_stable(cands, cfg), cfg, feasible, refine)

"""Grasp candidates, costs (eq. 4.1-4.16) and selection (Method 1, Method 2, bin pick, stable)."""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import pytest

from robot.grasping import (
    DisplayMethod,
    GraspConfig,
    NoGraspError,
    centre_grasp,
    closing_region_mask,
    evaluate_poses,
    generate_candidates,
    gripper_collides,
    select_bin_pick_grasp,
    select_display_grasps,
    select_grasp_pair,
    select_sequential_grasp,
    select_stable_grasp,
)
from robot.grasping import costs as gc
from robot.grasping.candidates import (
    darboux_frames,
    expand_grid,
    grid_transforms,
    points_in_box,
    select_origins,
)
from robot.grasping.selection import pair_costs, score_individual
from robot.gripper import WSG50
from robot.pointcloud import (
    PointCloud,
    euclidean_clusters,
    flatten_cluster,
    principal_axes,
    principal_axis_xy,
)
from robot.transforms import invert, make_pose, rot_x, rot_z, transform_points

E = np.e
# A lighter grid for most tests (2 CPU cores shared): 6 spins about x, no tilts, 3 y offsets.
FAST = GraspConfig(z_rotations_rad=(0.0,), z_offsets_m=(0.0,))


def box_cloud(size=(0.06, 0.09, 0.15), spacing=0.005, X_WB=None) -> PointCloud:
    """Points on the faces of a box centred at the origin of B, with outward normals, in W."""
    h = np.asarray(size) / 2
    pts, nrm = [], []
    for ax in range(3):
        o = [i for i in range(3) if i != ax]
        u = np.arange(-h[o[0]] + spacing / 2, h[o[0]], spacing)
        v = np.arange(-h[o[1]] + spacing / 2, h[o[1]], spacing)
        U, V = np.meshgrid(u, v, indexing="ij")
        for sgn in (-1.0, 1.0):
            p = np.zeros((U.size, 3))
            p[:, o[0]], p[:, o[1]], p[:, ax] = U.ravel(), V.ravel(), sgn * h[ax]
            n = np.zeros_like(p)
            n[:, ax] = sgn
            pts.append(p)
            nrm.append(n)
    p, n = np.vstack(pts), np.vstack(nrm)
    X = np.eye(4) if X_WB is None else X_WB
    return PointCloud(transform_points(X, p), n @ X[:3, :3].T)


def normals_of(c: PointCloud) -> np.ndarray:
    assert c.normals is not None
    return c.normals


X_WB = make_pose(rot_z(0.4) @ rot_x(0.3), [0.6, 0.1, 0.2])


@pytest.fixture(scope="module")
def box() -> PointCloud:
    return box_cloud(X_WB=X_WB)


# ---------------------------------------------------------------- costs on tiny clouds

TINY_P = np.array(
    [[0.03, -0.02, 0.0], [0.03, 0.02, 0.0], [0.05, 0.0, 0.005], [0.03, 0.0, 0.05], [0.2, 0.0, 0.0]]
)
TINY_N = np.array([[0.0, -1.0, 0.0], [0.0, 1.0, 0.0], [0.6, 0.8, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
# At X_WG = I the closing region (x in [0, .07], |y| <= .055, |z| <= .0125) holds points 0, 1, 2
# with n_y = -1, 1, 0.8; point 3 is off the pads (z), point 4 beyond the fingertips (x).
S_EXP = 2 * E + np.exp(0.64)


@pytest.fixture(scope="module")
def tiny_stats() -> gc.ClosingStats:
    _, _, stats = evaluate_poses(np.eye(4)[None], TINY_P, TINY_N, backoff=False)
    return stats


def test_closing_stats_by_hand(tiny_stats: gc.ClosingStats) -> None:
    assert tiny_stats.n_points == 5 and tiny_stats.n_closing[0] == 3 and tiny_stats.n_good[0] == 2
    assert closing_region_mask(np.eye(4), TINY_P).tolist() == [True, True, True, False, False]


def test_antipodal_costs_by_hand(tiny_stats: gc.ClosingStats) -> None:
    np.testing.assert_allclose(gc.antipodal_cost(tiny_stats), [-2.64], rtol=1e-6)  # (4.1)
    np.testing.assert_allclose(
        gc.antipodal_cost_weighted(tiny_stats, 2.0), [-2.0 / 5 * S_EXP], rtol=1e-6
    )  # (4.2)
    hybrid = gc.antipodal_cost_hybrid(tiny_stats, 2.0, 3.0, 0.5)  # (4.8)
    np.testing.assert_allclose(hybrid, [-2.0 * (3.0 / 5 + 0.5 / 3) * S_EXP], rtol=1e-6)


def test_filters_by_hand(tiny_stats: gc.ClosingStats) -> None:
    np.testing.assert_allclose(gc.enclosed_fraction(tiny_stats), [0.6])  # (4.10)
    all_al, cl_al = gc.aligned_fractions(tiny_stats)  # (4.12), (4.13)
    np.testing.assert_allclose(all_al, [0.4])
    np.testing.assert_allclose(cl_al, [2 / 3])
    assert gc.stable_grasp_mask(tiny_stats, 0.6, 0.4, 0.66)[0]
    assert not gc.stable_grasp_mask(tiny_stats, 0.61, 0.4, 0.66)[0]
    assert not gc.stable_grasp_mask(tiny_stats, 0.6, 0.41, 0.66)[0]
    assert not gc.stable_grasp_mask(tiny_stats, 0.6, 0.4, 0.67)[0]


def test_split_ratios_and_alignment_by_hand() -> None:
    cloud = np.array([[0.0, 0.0, 0.0], [0.4, 0.2, 0.1], [0.1, 0.1, 0.05]])
    r = gc.split_ratios([[0.1, 0.1, 0.0]], cloud, np.eye(3))  # (4.4): x 1-|2(.1-.2)/.4|, y centre, z edge
    np.testing.assert_allclose(r, [[0.5, 1.0, 0.0]])
    np.testing.assert_allclose(gc.split_ratio_cost_axis_aligned(r, 1, 2.0), [-1.0])  # (4.5): -2 (0.5 + 0)
    np.testing.assert_allclose(gc.split_ratio_cost(r, 2.0), [-3.0])  # (4.7): two largest 1 + 0.5
    axes = np.array([[1.0, 0.0, 0.0], [0.6, 0.8, 0.0], [0.0, -1.0, 0.0]])
    np.testing.assert_allclose(gc.axis_alignment_cost(axes, [0, 2, 0], 3.0), [0.0, -2.4, -3.0])  # (4.3)
    np.testing.assert_allclose(
        gc.vertical_alignment_cost(np.array([[0, 0, -1.0], [1, 0, 0]]), 2.0), [-2.0, 0.0]
    )


def test_pair_costs_by_hand_and_symmetric() -> None:
    origins = np.array([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0], [0.0, 0.4, 0.0]])
    cloud = np.array([[0.0, 0.0, 0.0], [0.3, 0.4, 0.0]])  # ||p_max - p_min|| = 0.5
    T = gc.translation_cost_matrix(origins, cloud)  # (4.14)
    np.testing.assert_allclose(T[0, 1], -np.exp(0.6))
    np.testing.assert_allclose(T[1, 2], -np.exp(1.0))
    x = np.array([[1.0, 0.0, 0.0], [0.5, np.sqrt(0.75), 0.0], [0.0, 0.0, -1.0]])
    R = gc.rotation_cost_matrix(x, 2.0)  # (4.15)
    np.testing.assert_allclose(R[0, 1], 2.0 * (np.exp(0.5) - 1) / (E - 1))
    np.testing.assert_allclose([R[0, 2], R[0, 0]], [0.0, 2.0], atol=1e-12)
    ind = np.array([-1.0, -2.0, -0.5])
    P = gc.pair_cost_matrix(ind, T, R)  # (4.16)
    np.testing.assert_allclose(P[0, 2], -1.5 + T[0, 2] + R[0, 2])
    assert np.all(np.isinf(np.diag(P)))
    for M in (T, R, P):
        np.testing.assert_allclose(M, M.T)


# ---------------------------------------------------------------- candidates


def test_darboux_frames_palm_faces_surface() -> None:
    n = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 0.6, 0.8]])
    X = darboux_frames(np.zeros((3, 3)), n)
    np.testing.assert_allclose(X[:, :3, 0], -n)
    for R in X[:, :3, :3]:
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)


def test_grid_expansion_count() -> None:
    cfg = GraspConfig()
    grid = grid_transforms(cfg)
    sizes = [cfg.x_rotations_rad, cfg.y_rotations_rad, cfg.z_rotations_rad, cfg.y_offsets_m, cfg.z_offsets_m]
    assert len(grid) == np.prod([len(s) for s in sizes])
    X = expand_grid(darboux_frames(np.zeros((4, 3)), np.tile([0, 0, 1.0], (4, 1))), grid)
    assert X.shape == (4 * len(grid), 4, 4)


def test_backoff_clears_gripper_and_is_tight(box: PointCloud) -> None:
    cands = generate_candidates(box, FAST)
    assert len(cands) > 100
    rng = np.random.default_rng(1)
    clear = FAST.contact_clearance_m
    for i in rng.choice(len(cands), 60, replace=False):
        X = cands.X_WG[i]
        assert not gripper_collides(X, box.points)  # palm + both fingers, fully open
        # Closing-region sums match a float64 recount, up to points within 10 um of a face
        # (the box grid puts many points exactly on the pad planes z = +-12.5 mm: ties).
        lo, hi = WSG50.closing_region
        inner = points_in_box(X, box.points, (lo + 1e-5, hi - 1e-5))
        outer = points_in_box(X, box.points, (lo - 1e-5, hi + 1e-5))
        assert 0 < inner.sum() <= cands.stats.n_closing[i] <= outer.sum()
        ny2 = (normals_of(box) @ X[:3, 1]) ** 2
        assert ny2[inner].sum() - 1e-3 <= cands.stats.sum_ny2[i] <= ny2[outer].sum() + 1e-3
        # Tight: 2 clearances further forward, a point is inside a gripper box.
        assert gripper_collides(X @ make_pose(p=[2 * clear, 0, 0]), box.points)


def test_generate_and_score_timing(box: PointCloud, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = GraspConfig()
    org = select_origins(box, cfg)
    X = expand_grid(darboux_frames(org.points, normals_of(org)), grid_transforms(cfg))[:6000]
    best = np.inf
    for _ in range(3):
        t0 = time.perf_counter()
        _, _, stats = evaluate_poses(X, box.points, normals_of(box))
        gc.antipodal_cost_hybrid(stats, 1.0, 2.0, 1.0)
        best = min(best, time.perf_counter() - t0)
    with capsys.disabled():
        print(
            f"\n[timing] back-off + closing stats + cost: {len(X)} poses x {len(box)} points: {best * 1e3:.1f} ms"
        )


# ---------------------------------------------------------------- selection


def _antipodal_on_box(X_WG: np.ndarray) -> bool:
    return bool(np.max(np.abs(X_WB[:3, :3].T @ X_WG[:3, 1])) > 0.98)


def test_method2_box_gives_perpendicular_antipodal_pair(box: PointCloud) -> None:
    pair = select_grasp_pair(box, GraspConfig())
    x1, x2 = pair.first.X_WG[:3, 0], pair.second.X_WG[:3, 0]
    assert abs(x1 @ x2) <= 0.2
    assert _antipodal_on_box(pair.first.X_WG) and _antipodal_on_box(pair.second.X_WG)
    assert -pair.second.X_WG[2, 0] >= -pair.first.X_WG[2, 0]  # more vertical grasp second
    parts = pair.terms
    total = parts["individual_first"] + parts["individual_second"] + parts["translation"] + parts["rotation"]
    assert pair.cost == pytest.approx(total)


def test_method2_feasibility_is_lazy_and_respected(box: PointCloud) -> None:
    calls: list[np.ndarray] = []

    def feasible(X: np.ndarray) -> bool:  # refuse approaches from below the box centre
        calls.append(X)
        return bool(X[2, 0] < 0.3)

    pair = select_grasp_pair(box, FAST, feasible=feasible)
    assert pair.first.X_WG[2, 0] < 0.3 and pair.second.X_WG[2, 0] < 0.3
    assert 2 <= len(calls) <= FAST.max_feasibility_checks
    with pytest.raises(NoGraspError):
        select_grasp_pair(box, replace(FAST, max_feasibility_checks=5), feasible=lambda X: False)


def test_pair_cost_matrix_symmetric_on_candidates(box: PointCloud) -> None:
    cands = generate_candidates(box, FAST)
    scored = score_individual(cands, box, FAST)
    idx = scored.order()[:200]
    mats = pair_costs(scored, idx, box.points, FAST)
    for k in ("translation", "rotation", "total"):
        np.testing.assert_allclose(mats[k], mats[k].T)


def test_pair_selection_timing(box: PointCloud, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = replace(GraspConfig(), tau_enclosed=0.0, tau_all_aligned=0.0, tau_closing_aligned=0.0)
    cands = generate_candidates(box, cfg)
    assert score_individual(cands, box, cfg).valid.sum() >= 500
    best = np.inf
    for _ in range(5):
        t0 = time.perf_counter()
        select_grasp_pair(box, cfg, candidates=cands)
        best = min(best, time.perf_counter() - t0)
    with capsys.disabled():
        print(
            f"\n[timing] Method 2 scoring + pair selection, {cfg.max_pair_candidates} candidates: {best * 1e3:.1f} ms"
        )


def test_method1_aligns_with_pca_axes(box: PointCloud) -> None:
    _, axes, _ = principal_axes(box.points)
    cands = generate_candidates(box, FAST)
    for a in (0, 1):
        sel = select_sequential_grasp(box, a, FAST, candidates=cands)
        assert abs(sel.grasp.X_WG[:3, 0] @ axes[a]) > 0.95
        assert _antipodal_on_box(sel.grasp.X_WG)
    pair = select_display_grasps(box, replace(FAST, method=DisplayMethod.SEQUENTIAL))
    assert abs(pair.first.X_WG[:3, 0] @ pair.second.X_WG[:3, 0]) < 0.2


def test_stable_grasp_is_centred(box: PointCloud) -> None:
    sel = select_stable_grasp(box, FAST)
    X = sel.grasp.X_WG
    assert not gripper_collides(X, box.points)
    y = transform_points(invert(X), box.points[closing_region_mask(X, box.points)])[:, 1]
    half = WSG50.max_opening_m / 2
    assert abs((y.min() + half) - (half - y.max())) <= 1e-3
    # An off-centre pose (shifted 2 cm along y) gets centred too.
    Xo = X @ make_pose(p=[0.0, 0.02, 0.0])
    Xc = centre_grasp(Xo, box.points, normals_of(box))
    assert Xc is not None
    y = transform_points(invert(Xc), box.points[closing_region_mask(Xc, box.points)])[:, 1]
    assert abs((y.min() + half) - (half - y.max())) <= 1e-3


def test_bin_pick_grasp_points_down_along_principal_axis() -> None:
    # A 15 x 9 x 6 cm box lying in a bin, yawed 30°, seen from above (top + two sides), and a
    # neighbour 5 cm away; the floor is already removed.
    def visible(size, X):
        c = box_cloud(size, 0.005, X)
        up = normals_of(c)[:, 2] > -0.5
        side = (normals_of(c) @ np.array([1.0, 0.0, 0.0]) > -0.5) | (np.abs(normals_of(c)[:, 2]) > 0.5)
        return c.select(up & side)

    obj = visible((0.15, 0.09, 0.06), make_pose(rot_z(np.pi / 6), [0.0, 0.0, 0.03]))
    other = visible((0.08, 0.08, 0.10), make_pose(rot_z(np.pi / 6), [0.0, 0.045 + 0.05 + 0.04, 0.05]))
    scene = PointCloud(np.vstack([obj.points, other.points]))
    clusters = euclidean_clusters(scene, 0.01)
    assert len(clusters) == 2
    cluster = min(clusters, key=lambda c: np.linalg.norm(c.points.mean(axis=0)))
    sel = select_bin_pick_grasp(cluster, FAST, obstacles=scene.points)
    X = sel.grasp.X_WG
    axis = principal_axis_xy(flatten_cluster(cluster).points)
    assert abs(axis @ np.array([np.cos(np.pi / 6), np.sin(np.pi / 6), 0.0])) > 0.99
    assert -X[2, 0] > 0.95  # approach straight down
    assert abs(X[:3, 2] @ axis) > 0.95  # pads along the long axis: fingers close across it
    assert not gripper_collides(X, scene.points)


def test_pair_search_limits_abs_dot_and_reuses_known_feasibility(box: PointCloud) -> None:
    cands = generate_candidates(box, FAST)
    best = select_grasp_pair(box, FAST, candidates=cands)
    known = {best.first.index: False, best.second.index: True}
    calls: list[np.ndarray] = []

    def feasible(X: np.ndarray) -> bool:
        calls.append(X)
        return True

    pair = select_grasp_pair(
        box, FAST, feasible=feasible, candidates=cands, max_abs_dot=0.05, known=known, max_checks=50
    )
    assert abs(pair.first.X_WG[:3, 0] @ pair.second.X_WG[:3, 0]) <= 0.05
    assert best.first.index not in (pair.first.index, pair.second.index)  # known infeasible
    for i in known:  # known candidates cost no call
        assert not any(np.allclose(X, cands.X_WG[i]) for X in calls)
    with pytest.raises(NoGraspError, match="checked"):
        select_grasp_pair(
            box, FAST, feasible=lambda X: False, candidates=cands, max_abs_dot=0.05, max_checks=5
        )


def test_stable_grasp_keeps_clear_of_the_support() -> None:
    # A flat 9 x 6 x 4 cm block on a table: fingers (70 mm) are longer than it is tall, so a top
    # grasp re-backed-off (centred) against the block alone would push its fingertips into the table.
    block = box_cloud((0.09, 0.06, 0.04), 0.004, make_pose(p=[0.0, 0.0, 0.02]))
    block = block.select(block.points[:, 2] > 1e-3)  # the bottom face is not seen
    g = np.arange(-0.12, 0.12 + 1e-9, 0.005)
    gx, gy = np.meshgrid(g, g, indexing="ij")
    table = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
    cands = generate_candidates(block, FAST, obstacles=table)
    top = replace(FAST, max_feasibility_checks=400)

    def from_above(X: np.ndarray) -> bool:
        return bool(X[2, 0] < -0.9)

    sel = select_stable_grasp(block, top, feasible=from_above, candidates=cands, obstacles=table)
    assert not gripper_collides(sel.grasp.X_WG, table)
    unaware = select_stable_grasp(block, top, feasible=from_above, candidates=cands)
    assert gripper_collides(unaware.grasp.X_WG, table)  # what the obstacles prevent


def test_stage_obstacles_cover_the_rim_and_leave_no_finger_sized_gap() -> None:
    from robot.perception import WorkspaceLayout
    from robot.procedure_steps import stage_obstacle_points

    lay = WorkspaceLayout(
        (0.55, 0.0), (0.16, 0.16, 0.12), (0.0, 0.5), (0.0, -0.5), (0.2, 0.3, 0.1), 0.02, (0.008, 0.006)
    )
    pts = stage_obstacle_points(lay, raise_m=0.005)
    assert pts[:, 2].min() == pytest.approx(0.125)  # the top, raised
    rim = pts[np.isclose(pts[:, 2], 0.12 + 0.008 + 0.005)]
    d = rim[:, :2] - np.array([0.55, 0.0])
    for axis in (0, 1):  # all four sides of the lip have points
        assert np.any(d[:, axis] > 0.074) and np.any(d[:, axis] < -0.074)
    # no hole a 12 mm finger could pass through anywhere on the top
    probe = np.stack(np.meshgrid(np.linspace(0.47, 0.63, 41), np.linspace(-0.08, 0.08, 41)), -1).reshape(
        -1, 2
    )
    gap = np.abs(probe[:, None, :] - pts[None, :, :2]).max(axis=2).min(axis=1)
    assert gap.max() < WSG50.finger_thickness_m / 2

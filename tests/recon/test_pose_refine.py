"""Multi-view keyframe refinement (recon.pose_refine): follows a slow slide in the hand, keeps steps, interpolates."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from recon.pose_refine import RefineConfig, _median_smooth, interpolate_corrections, polish, refine_keyframes
from robot.transforms import invert, pose_error, transform_points


def _box_surface(rng: np.random.Generator, n: int = 6000) -> tuple[np.ndarray, np.ndarray]:
    """Points and outward normals on a 60 x 40 x 30 mm box surface with a 20 mm notch (no symmetry)."""
    half = np.array([0.03, 0.02, 0.015])
    face = rng.integers(0, 6, n)
    ax, sign = face // 2, np.where(face % 2 == 0, 1.0, -1.0)
    p = rng.uniform(-1, 1, (n, 3)) * half
    p[np.arange(n), ax] = sign * half[ax]
    nrm = np.zeros((n, 3))
    nrm[np.arange(n), ax] = sign
    keep = ~((p[:, 0] > 0.01) & (p[:, 1] > 0.0) & (ax == 2) & (sign > 0))  # a missing patch on top
    return p[keep], nrm[keep]


def _scan(slide_m: float, k: int = 36, seed: int = 0):
    """Keyframes of the box turning in front of a camera while it slides ``slide_m`` along x in the hand."""
    rng = np.random.default_rng(seed)
    P_O, N_O = _box_surface(rng)
    priors, truth, pts = [], [], []
    for i in range(k):
        X_CG = np.eye(4)
        X_CG[:3, :3] = Rotation.from_euler("xz", [0.6, 2 * np.pi * i / k]).as_matrix()
        X_CG[:3, 3] = [0.0, 0.0, 0.5]
        D = np.eye(4)
        D[0, 3] = slide_m * i / (k - 1)  # the object slides in the hand
        truth.append(X_CG @ D)
        priors.append(X_CG)
        R = truth[-1][:3, :3]
        seen = (N_O @ R.T)[:, 2] < -0.2  # faces toward the camera
        p_C = transform_points(truth[-1], P_O[seen]) + rng.normal(0, 3e-4, (int(seen.sum()), 3))
        pts.append(p_C)
    return priors, truth, pts


def _offset_removed(X: list[np.ndarray], gt: list[np.ndarray]) -> float:
    """Mean translation error (m) after removing the mean offset."""
    D = np.stack([invert(a) @ b for a, b in zip(X, gt, strict=True)])
    T = np.eye(4)
    T[:3, 3] = D[:, :3, 3].mean(axis=0)
    return float(np.mean([pose_error(a @ T, b)[0] for a, b in zip(X, gt, strict=True)]))


def test_refinement_follows_a_slow_slide_the_prior_misses() -> None:
    priors, truth, pts = _scan(0.004)
    before = _offset_removed(priors, truth)
    # 36 keyframes: a window of 5 (the default 21 is for ~90 keyframes: 1.03 -> 0.69 mm here)
    X, fit, _ = refine_keyframes(priors, pts, [0] * len(priors), RefineConfig(smooth_window=5))
    after = _offset_removed(X, truth)
    assert before > 0.0009
    assert after < 0.6 * before, (before, after)  # 1.03 -> 0.57 mm
    assert min(fit) > 0.5


def test_refinement_keeps_a_held_object_where_the_prior_puts_it() -> None:
    priors, truth, pts = _scan(0.0)
    X, _, _ = refine_keyframes(priors, pts, [0] * len(priors), RefineConfig())
    assert _offset_removed(X, truth) < 3e-4


def test_median_keeps_a_step_and_drops_a_spike() -> None:
    V = np.zeros((20, 6))
    V[10:, 3] = 0.005  # a slip: a step
    V[4, 4] = 0.01  # one bad keyframe
    out = _median_smooth(V, [0] * 20, 5)
    assert abs(out[4, 4]) < 1e-12
    assert np.allclose(out[:9, 3], 0.0) and np.allclose(out[11:, 3], 0.005)
    # smoothing stays within a segment: two grasps are not mixed
    seg = [0] * 10 + [1] * 10
    assert np.allclose(_median_smooth(V, seg, 9)[10:, 3], 0.005)


def test_interpolation_between_keyframes_stays_in_its_segment() -> None:
    D0, D1 = np.eye(4), np.eye(4)
    D1[:3, 3] = [0.004, 0.0, 0.0]
    D2 = np.eye(4)
    D2[:3, 3] = [0.0, 0.01, 0.0]
    out = interpolate_corrections(9, [0, 4, 6], [D0, D1, D2], [0] * 6 + [1] * 3)
    assert np.allclose(out[2][:3, 3], [0.002, 0.0, 0.0])
    assert np.allclose(out[5][:3, 3], [0.004, 0.0, 0.0])  # past its segment's last keyframe
    assert np.allclose(out[8][:3, 3], [0.0, 0.01, 0.0])


def test_polish_recovers_a_small_misalignment() -> None:
    rng = np.random.default_rng(3)
    P, N = _box_surface(rng)
    T_true = np.eye(4)
    T_true[:3, :3] = Rotation.from_rotvec([0.0, 0.02, 0.01]).as_matrix()
    T_true[:3, 3] = [0.001, -0.0015, 0.0005]
    src = transform_points(invert(T_true), P) + rng.normal(0, 2e-4, P.shape)
    T, fit = polish(src, P, N, np.eye(4), RefineConfig(), (0.004, 0.003, 0.002))
    dt, da = pose_error(T, T_true)
    assert dt < 3e-4 and da < np.radians(0.2), (dt, np.degrees(da))
    assert fit > 0.9


def test_keyframes_registered_together_step_as_one_by_one() -> None:
    """:func:`_register_batch` (all keyframes in one query per iteration) gives each keyframe the
    steps and stops :func:`_register` gives it alone, a keyframe with too few points included."""
    from scipy.spatial import cKDTree

    from recon.pose_refine import _model, _register, _register_batch

    rng = np.random.default_rng(0)
    P, _n = _box_surface(rng, 8000)
    Q, N = _model([P], 0.002)
    tree, cfg, c = cKDTree(Q), RefineConfig(), Q.mean(axis=0)
    src = [P[rng.choice(len(P), 600)] + rng.normal(0, 3e-4, (600, 3)) for _ in range(12)]
    src[4] = src[4][:15]  # fewer than 20 inliers: stops at once
    xi0 = rng.normal(0, [0.01] * 3 + [0.002] * 3, (12, 6))
    xi_b, fit_b = _register_batch(src, xi0, c, Q, N, tree, 0.004, cfg)
    for i in range(12):
        xi, fit = _register(src[i], xi0[i], c, Q, N, tree, 0.004, cfg)
        np.testing.assert_allclose(xi_b[i], xi, atol=1e-12)
        assert fit_b[i] == pytest.approx(fit)

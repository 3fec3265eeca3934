"""Turn about a symmetry axis from colour (recon.color_refine): free direction, per-keyframe turns, turn to a target."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from recon.color_refine import (
    TurnConfig,
    _steady_creep,
    align_turn,
    free_direction,
    refine_turns,
    tangent_gradients,
)
from robot.transforms import invert, transform_points


def _cylinder(rng: np.random.Generator, n: int = 40000) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points, outward normals and a smooth intensity texture (0-1) on a 30 mm x 100 mm cylinder
    about O's z axis, its axis 5 mm off O's origin."""
    th = rng.uniform(0, 2 * np.pi, n)
    z = rng.uniform(-0.05, 0.05, n)
    P = np.stack([0.03 * np.cos(th) + 0.005, 0.03 * np.sin(th), z], 1)
    N = np.stack([np.cos(th), np.sin(th), np.zeros(n)], 1)
    inten = 0.5 + 0.25 * np.sin(12 * th + 3 * np.sin(60 * z)) + 0.15 * np.sin(90 * z)
    return P, N, inten


def _rgb(inten: np.ndarray) -> np.ndarray:
    return np.repeat(np.clip(inten * 255, 0, 255).astype(np.uint8)[:, None], 3, axis=1)


def _turn(a: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0, 0, a]).as_matrix()
    T[:3, 3] = T[:3, :3] @ [-0.005, 0, 0] + [0.005, 0, 0]  # about the cylinder's own axis
    return T


def test_free_direction_of_a_cylinder_is_its_axis() -> None:
    P, N, _ = _cylinder(np.random.default_rng(0))
    omega, v, ratio = free_direction(P, N, 0.02)
    assert ratio < 1e-3
    assert abs(abs(omega[2]) - 1.0) < 1e-3
    # the motion turns about the axis through (5 mm, 0): the axis point does not move
    assert np.linalg.norm(np.cross(omega, [0.005, 0, 0]) + v) < 1e-4


def test_tangent_gradients_match_the_texture() -> None:
    rng = np.random.default_rng(1)
    P, N, _ = _cylinder(rng, 20000)
    g = tangent_gradients(P, N, 10.0 * P[:, 2], 10)  # intensity 10 z: gradient (0, 0, 10)
    assert np.allclose(np.median(g, axis=0), [0, 0, 10], atol=0.3)
    assert np.abs(np.einsum("ij,ij->i", g, N)).max() < 1e-6


@pytest.mark.parametrize("creep", [False, True])
def test_refine_turns_follows_a_slow_turn_in_the_hand(creep: bool) -> None:
    rng = np.random.default_rng(2)
    P, N, inten = _cylinder(rng)
    k = 36
    drift = np.radians(np.linspace(0.0, 1.5, k))  # the object turns 1.5 degrees in the fingers
    priors, truth, pts, cols = [], [], [], []
    for i in range(k):
        X_CG = np.eye(4)
        X_CG[:3, :3] = Rotation.from_euler("xz", [np.pi / 2, 2 * np.pi * i / k]).as_matrix()
        X_CG[:3, 3] = [0, 0, 0.4]
        X = X_CG @ _turn(drift[i])
        seen = (N @ X[:3, :3].T)[:, 2] < -0.3
        priors.append(X_CG)
        truth.append(X)
        pts.append(transform_points(X, P[seen]) + rng.normal(0, 2e-4, (int(seen.sum()), 3)))
        cols.append(_rgb(inten[seen] + rng.normal(0, 0.02, int(seen.sum()))))
    out, info = refine_turns(priors, pts, cols, [0] * k, TurnConfig(creep=creep))
    assert info["applied"] == 1.0

    def turns(X: list[np.ndarray]) -> np.ndarray:
        a = np.array(
            [
                Rotation.from_matrix((invert(t) @ x)[:3, :3]).as_rotvec()[2]
                for t, x in zip(truth, X, strict=False)
            ]
        )
        return np.degrees(a - a.mean())  # up to the gauge: one turn of the whole model

    before, after = np.abs(turns(priors)).mean(), np.abs(turns(out)).mean()
    assert before > 0.35
    assert after < (0.2 if creep else 0.4) * before, (before, after)


def test_steady_creep_is_one_line_per_grasp_through_outliers() -> None:
    rng = np.random.default_rng(4)
    t = np.arange(60.0)
    seg = np.repeat([0, 1], 30)
    line = np.where(seg == 0, 0.001 + 2e-4 * t, -0.003 - 1e-4 * (t - 30))
    s = line + rng.normal(0, 2e-4, 60)
    s[[5, 17, 44]] += [0.02, -0.03, 0.025]  # keyframes whose colour match failed
    use = [i for i in range(60) if i != 50]
    fit = _steady_creep(s, seg, use)
    assert np.abs(fit - line).max() < 2e-4
    assert np.all(np.abs(np.diff(np.diff(fit[:30]))) < 1e-12)  # straight within a grasp


def test_refine_turns_leaves_a_constrained_object_alone() -> None:
    rng = np.random.default_rng(3)
    P = rng.uniform(-1, 1, (4000, 3)) * [0.03, 0.02, 0.01]
    ax = rng.integers(0, 3, 4000)
    P[np.arange(4000), ax] = np.sign(P[np.arange(4000), ax]) * np.array([0.03, 0.02, 0.01])[ax]
    X = [np.eye(4) for _ in range(5)]
    X_C = [transform_points(np.eye(4), P)] * 5
    out, info = refine_turns(X, X_C, [_rgb(np.full(4000, 0.5))] * 5, [0] * 5, TurnConfig())
    assert info["applied"] == 0.0 and info["ambiguity"] > 0.02
    assert all(np.array_equal(a, b) for a, b in zip(out, X, strict=False))


def test_align_turn_recovers_a_turn() -> None:
    rng = np.random.default_rng(4)
    P, _N, inten = _cylinder(rng)
    half = P[:, 1] > -0.01  # the tracked model saw most of it
    src = transform_points(_turn(np.radians(2.0)), P[half])
    E, info = align_turn(src, _rgb(inten[half]), P, _rgb(inten), TurnConfig())
    assert info["applied"] == 1.0
    a = np.degrees(Rotation.from_matrix(E[:3, :3]).as_rotvec()[2])
    assert abs(a + 2.0) < 0.15, info
    assert np.abs(transform_points(E, src) - P[half]).max() < 5e-4


def test_turn_steps_of_all_keyframes_at_once_match_one_by_one() -> None:
    """:func:`_turn_keyframes` (one tree query per iteration for every keyframe) takes the same
    Gauss-Newton steps and stops as :func:`_step` run per keyframe; a keyframe with too few points
    near the model keeps where it started; the group medians equal np.median's."""
    from scipy.spatial import cKDTree

    from recon.color_refine import _coloured_model, _gray, _group_median, _motion, _step, _turn_keyframes

    rng = np.random.default_rng(3)
    P, N, inten = _cylinder(rng, 20000)
    cfg = TurnConfig()
    M0, src, gray = [], [], []
    for i in range(8):
        X = np.eye(4)
        X[:3, :3] = Rotation.from_euler("xz", [np.pi / 2, 0.7 * i]).as_matrix()
        X[:3, 3] = [0, 0, 0.4]
        X = X @ _turn(np.radians(0.3 * (i - 4)))
        seen = (N @ X[:3, :3].T)[:, 2] < -0.3
        src.append(transform_points(X, P[seen][:1500]))
        gray.append(_gray(_rgb(inten[seen][:1500] + rng.normal(0, 0.02, min(1500, int(seen.sum()))))))
        M0.append(invert(X @ _turn(np.radians(0.3 * (4 - i)))))  # each placed with the turn undone wrongly
    Q, Nq, IQ = _coloured_model([transform_points(M, p) for M, p in zip(M0, src, strict=True)], gray, 0.0015)
    src[5] = src[5] + [0.0, 0.0, 0.5]  # moved far from the model: no points within reach
    omega, v, _ = free_direction(Q, Nq, 0.04)
    GQ = tangent_gradients(Q, Nq, IQ, cfg.neighbours)
    s0 = np.linspace(-0.002, 0.002, 8)
    got = _turn_keyframes(s0, M0, src, gray, omega, v, Q, GQ, IQ, cfg)
    tree = cKDTree(Q)
    want = s0.copy()
    for i in range(8):
        si = s0[i]
        for _ in range(cfg.iterations):
            ds = _step(
                transform_points(_motion(si, omega, v) @ M0[i], src[i]),
                gray[i],
                omega,
                v,
                Q,
                GQ,
                IQ,
                tree,
                cfg,
            )
            if ds is None:
                break
            si = float(np.clip(si + ds, -cfg.max_turn_rad, cfg.max_turn_rad))
            if abs(ds) < 1e-5:
                break
        want[i] = si
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    assert got[5] == s0[5] and np.any(got != s0)
    x, g = rng.normal(size=101), np.repeat([0, 2, 3], [50, 30, 21])
    np.testing.assert_array_equal(
        _group_median(x, g, 4), [np.median(x[g == 0]), 0.0, np.median(x[g == 2]), np.median(x[g == 3])]
    )

"""Inertial-parameter identification: regression, log-Cholesky consistency, recovery in the simulator."""

from __future__ import annotations

import numpy as np
import pytest

from recon.identification import (
    ExcitationConfig,
    excitation_trajectory,
    fit_inertial_parameters,
    identify_in_sim,
    log_cholesky_from_params,
    params_from_log_cholesky,
    pseudo_inertia,
    regressor,
)
from robot.sim.scripted_grasps import closes_on_material, rim_grasp


def _phi(m: float, c: np.ndarray, I_c: np.ndarray) -> np.ndarray:
    I = I_c + m * (c @ c * np.eye(3) - np.outer(c, c))
    return np.array([m, *(m * c), I[0, 0], I[0, 1], I[0, 2], I[1, 1], I[1, 2], I[2, 2]])


def test_regressor_matches_newton_euler_of_a_point_cloud_body() -> None:
    rng = np.random.default_rng(0)
    pts, masses = (
        rng.normal(scale=0.05, size=(50, 3)) + np.array([0.1, 0.0, 0.02]),
        rng.uniform(0.01, 0.02, 50),
    )
    m, c = masses.sum(), (masses[:, None] * pts).sum(0) / masses.sum()
    I_c = sum(
        mi * ((p - c) @ (p - c) * np.eye(3) - np.outer(p - c, p - c))
        for mi, p in zip(masses, pts, strict=True)
    )
    w, al, acc = rng.normal(size=(3, 20, 3))
    A = regressor(w, al, acc)
    got = A @ _phi(m, c, I_c)
    a_pts = (
        acc[:, None, :]
        + np.cross(al[:, None, :], pts)
        + np.cross(w[:, None, :], np.cross(w[:, None, :], pts))
    )
    f = (masses[None, :, None] * a_pts).sum(1)
    tau = (masses[None, :, None] * np.cross(pts, a_pts)).sum(1)
    np.testing.assert_allclose(got[:, :3], f, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(got[:, 3:], tau, rtol=1e-9, atol=1e-12)


def test_log_cholesky_round_trip_and_consistency() -> None:
    phi = _phi(0.3, np.array([0.01, -0.02, 0.1]), np.diag([1e-3, 2e-3, 2.5e-3]))
    np.testing.assert_allclose(
        params_from_log_cholesky(log_cholesky_from_params(phi)), phi, rtol=1e-9, atol=1e-14
    )
    rng = np.random.default_rng(1)
    for theta in rng.normal(size=(20, 10)):
        assert np.linalg.eigvalsh(pseudo_inertia(params_from_log_cholesky(theta))).min() > 0
    bad = phi.copy()
    bad[0] = -0.1  # negative mass: lifted to a consistent starting point
    assert (
        np.linalg.eigvalsh(pseudo_inertia(params_from_log_cholesky(log_cholesky_from_params(bad)))).min() > 0
    )


def test_constrained_fit_recovers_parameters_from_noisy_wrenches() -> None:
    rng = np.random.default_rng(2)
    phi = _phi(0.25, np.array([0.09, 0.003, -0.004]), np.diag([4e-4, 3e-4, 2e-4]))
    n = 400
    w, al = rng.normal(scale=1.0, size=(2, n, 3))
    acc = rng.normal(scale=2.0, size=(n, 3)) + np.array([9.81, 0.0, 0.0])
    A = regressor(w, al, acc)
    wrench = A @ phi + rng.normal(scale=[0.02] * 3 + [0.002] * 3, size=(n, 6))
    fit = fit_inertial_parameters(A, wrench)
    assert fit.phi[0] == pytest.approx(0.25, rel=0.01)
    np.testing.assert_allclose(fit.phi[1:4] / fit.phi[0], [0.09, 0.003, -0.004], atol=1e-3)
    props = fit.inertial()
    assert props.is_physical() and props.method == "identified"


def test_excitation_starts_and_ends_at_rest_within_limits() -> None:
    q0 = np.array([0, 0.5, 0, -1.1, 0, 1.9, 0.0])
    lo, hi = -np.full(7, 2.09), np.full(7, 2.09)
    _, q, qd = excitation_trajectory(q0, ExcitationConfig(), lo, hi)
    np.testing.assert_allclose(q[0], q0, atol=1e-12)
    np.testing.assert_allclose(q[-1], q0, atol=1e-6)
    assert np.all(q >= lo) and np.all(q <= hi) and np.abs(qd[0]).max() < 1e-3


def test_identification_in_the_simulator_recovers_mass_and_com() -> None:
    res = identify_in_sim("l_block")
    assert res.mass_error_pct < 2.0, res.mass_error_pct
    assert res.com_error_mm < 3.0, res.com_error_mm
    assert res.inertial_O.is_physical() and res.fit.n_samples > 1000


def test_rim_grasp_straddles_the_bowl_wall_where_a_centred_top_grasp_closes_on_nothing() -> None:
    from types import SimpleNamespace

    from robot.gripper import WSG50
    from robot.sim.demo_objects import demo_mesh
    from robot.transforms import make_pose

    bowl = SimpleNamespace(name="bowl", mesh=demo_mesh("bowl"))  # R 75 mm, wall 6 mm, 50 mm tall
    X_WO = make_pose(np.eye(3), np.array([0.55, 0.0, 0.1]))
    X_WG = rim_grasp(bowl, X_WO, WSG50, depth_m=0.02, azimuth_rad=np.pi)
    R = X_WG[:3, :3]
    np.testing.assert_allclose(R[:, 0], [0, 0, -1], atol=1e-12)  # top-down
    np.testing.assert_allclose(R[:, 1], [-1, 0, 0], atol=1e-12)  # closing axis radial
    centre = X_WG[:3, 3] - X_WO[:3, 3]
    assert 0.066 < -centre[0] < 0.075 and abs(centre[1]) < 1e-9  # on the wall's mid-radius
    tips_z = X_WG[2, 3] - WSG50.finger_length_m
    assert tips_z == pytest.approx(0.1 + 0.05 - 0.02, abs=1e-3)  # 20 mm below the rim
    p_W = np.asarray(bowl.mesh.vertices) + X_WO[:3, 3]
    assert closes_on_material(X_WG, p_W, WSG50)
    X_top = X_WG.copy()
    X_top[:2, 3] = X_WO[:2, 3]  # the same grasp over the bowl's centre: only the cavity between the pads
    assert not closes_on_material(X_top, p_W, WSG50)


def test_identification_in_the_simulator_holds_a_bowl_by_its_rim() -> None:
    res = identify_in_sim("bowl")  # 150 mm across: wider than the stroke, no top grasp
    assert res.grasp.startswith("rim_")
    assert res.mass_error_pct < 2.0, res.mass_error_pct
    assert res.com_error_mm < 3.0, res.com_error_mm
    assert res.inertial_O.is_physical() and res.fit.n_samples > 1000

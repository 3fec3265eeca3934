"""Inertial parameters identified from the robot: excitation, wrench regression, consistent least squares.

The robot holds the object and moves its wrist through an excitation trajectory; at
each sample it knows the gripper frame G's angular velocity ``omega``, angular
acceleration ``alpha`` and proper linear acceleration ``acc`` (acceleration of G's
origin minus gravity, what an accelerometer at G reads), all in G coordinates, and the
wrench ``(f, tau)`` the gripper applies to the object (at G's origin, G coordinates).
Newton-Euler makes the wrench linear in the 10 inertial parameters about G,
``phi = [m, m c_x, m c_y, m c_z, Ixx, Ixy, Ixz, Iyy, Iyz, Izz]`` (I about G's origin)::

    f   = m acc + (skew(alpha) + skew(omega)^2) (m c)
    tau = I alpha + omega x (I omega) - skew(acc) (m c)

:func:`fit_inertial_parameters` solves the least squares over the log-Cholesky factor of
the 4x4 pseudo-inertia ``J = [[0.5 tr(I) 1 - I, m c], [m c^T, m]] = U U^T`` (Rucker and
Wensing 2022), so every estimate is physically consistent (J positive definite). The
simulator part (:mod:`recon.identification_sim`) records such samples in MuJoCo.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

from recon.inertia import InertialProperties

F64 = NDArray[np.float64]


def skew(v: F64) -> F64:
    """Cross-product matrices (..., 3, 3) of vectors (..., 3): skew(a) @ b = a x b."""
    v = np.asarray(v, dtype=np.float64)
    z = np.zeros(v.shape[:-1])
    return np.stack(
        [
            np.stack([z, -v[..., 2], v[..., 1]], -1),
            np.stack([v[..., 2], z, -v[..., 0]], -1),
            np.stack([-v[..., 1], v[..., 0], z], -1),
        ],
        -2,
    )


def _inertia_map(v: F64) -> F64:
    """Matrices L (..., 3, 6) with I @ v = L @ [Ixx, Ixy, Ixz, Iyy, Iyz, Izz]."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    o = np.zeros_like(x)
    return np.stack(
        [
            np.stack([x, y, z, o, o, o], -1),
            np.stack([o, x, o, y, z, o], -1),
            np.stack([o, o, x, o, y, z], -1),
        ],
        -2,
    )


def regressor(omega: F64, alpha: F64, acc: F64) -> F64:
    """Regression matrices (N, 6, 10): rows [f; tau] (N, N m) of the wrench at G, columns phi."""
    n = len(omega)
    A = np.zeros((n, 6, 10))
    A[:, :3, 0] = acc
    A[:, :3, 1:4] = skew(alpha) + skew(omega) @ skew(omega)
    A[:, 3:, 1:4] = -skew(acc)
    A[:, 3:, 4:] = _inertia_map(alpha) + skew(omega) @ _inertia_map(omega)
    return A


def pseudo_inertia(phi: F64) -> F64:
    """The 4x4 pseudo-inertia J of parameters phi (about the reference frame's origin)."""
    m, h = phi[0], phi[1:4]
    Ixx, Ixy, Ixz, Iyy, Iyz, Izz = phi[4:]
    I = np.array([[Ixx, Ixy, Ixz], [Ixy, Iyy, Iyz], [Ixz, Iyz, Izz]])
    J = np.zeros((4, 4))
    J[:3, :3] = 0.5 * np.trace(I) * np.eye(3) - I
    J[:3, 3] = J[3, :3] = h
    J[3, 3] = m
    return J


def params_from_pseudo_inertia(J: F64) -> F64:
    """phi (10,) from a pseudo-inertia J (4x4)."""
    S = J[:3, :3]
    I = np.trace(S) * np.eye(3) - S
    return np.array([J[3, 3], *J[:3, 3], I[0, 0], I[0, 1], I[0, 2], I[1, 1], I[1, 2], I[2, 2]])


def _upper(theta: F64) -> F64:
    a, d1, d2, d3, s12, s23, s13, t1, t2, t3 = theta
    U = np.array(
        [[np.exp(d1), s12, s13, t1], [0, np.exp(d2), s23, t2], [0, 0, np.exp(d3), t3], [0, 0, 0, 1.0]]
    )
    return np.exp(a) * U


def params_from_log_cholesky(theta: F64) -> F64:
    """phi (10,) from the log-Cholesky parameters theta (10,): always physically consistent."""
    U = _upper(np.asarray(theta, dtype=np.float64))
    return params_from_pseudo_inertia(U @ U.T)


def log_cholesky_from_params(phi: F64, min_eig: float = 1e-9) -> F64:
    """theta (10,) of phi; a non positive-definite J is first lifted to eigenvalues >= ``min_eig`` x scale."""
    J = pseudo_inertia(np.asarray(phi, dtype=np.float64))
    w, V = np.linalg.eigh(J)
    floor = min_eig * max(float(np.abs(w).max()), 1e-12)
    J = (V * np.maximum(w, floor)) @ V.T
    P = np.eye(4)[::-1]
    L = np.linalg.cholesky(P @ J @ P)  # J = U U^T with U = P L P upper triangular
    U = P @ L @ P
    a = np.log(U[3, 3])
    Un = U / U[3, 3]
    return np.array(
        [a, np.log(Un[0, 0]), np.log(Un[1, 1]), np.log(Un[2, 2]), Un[0, 1], Un[1, 2], Un[0, 2], *Un[:3, 3]]
    )


@dataclass
class IdentificationFit:
    """A consistent least-squares fit of the 10 inertial parameters in frame G."""

    phi: F64
    """[m, m c, I about G's origin (xx, xy, xz, yy, yz, zz)] in G."""
    phi_unconstrained: F64
    """Ordinary least-squares solution (may be physically inconsistent)."""
    rms_force_n: float
    """Root-mean-square force residual."""
    rms_torque_nm: float
    """Root-mean-square torque residual."""
    n_samples: int
    """Samples used."""

    def inertial(self, X_GO: F64 | None = None) -> InertialProperties:
        """Mass, centre of mass and inertia about it, in G, or in O when ``X_GO`` (4x4) is given."""
        m, h = float(self.phi[0]), self.phi[1:4]
        c_G = h / m
        I_G = pseudo_inertia(self.phi)
        I_origin = np.trace(I_G[:3, :3]) * np.eye(3) - I_G[:3, :3]
        I_com = I_origin - m * (float(c_G @ c_G) * np.eye(3) - np.outer(c_G, c_G))
        if X_GO is None:
            return InertialProperties(m, c_G, I_com, method="identified", mass_source="identified")
        R_OG = X_GO[:3, :3].T
        c_O = R_OG @ (c_G - X_GO[:3, 3])
        return InertialProperties(
            m, c_O, R_OG @ I_com @ R_OG.T, method="identified", mass_source="identified"
        )


def fit_inertial_parameters(A: F64, w: F64) -> IdentificationFit:
    """Fit phi to wrenches ``w`` (N, 6) = ``A`` (N, 6, 10) phi with J = U U^T (log-Cholesky).

    Force and torque rows are weighted by their residual scale of the ordinary fit, so the
    newton and newton-metre rows count alike. Starts from the ordinary solution lifted to
    physical consistency.
    """
    A2, w2 = A.reshape(-1, 10), w.reshape(-1)
    phi0: F64 = np.asarray(np.linalg.lstsq(A2, w2, rcond=None)[0], dtype=np.float64)
    r0 = (A @ phi0 - w).reshape(-1, 6)
    sf = max(float(np.sqrt(np.mean(r0[:, :3] ** 2))), 1e-6)
    st = max(float(np.sqrt(np.mean(r0[:, 3:] ** 2))), 1e-8)
    scale = np.tile(np.array([1 / sf] * 3 + [1 / st] * 3), len(A))
    Aw, ww = A2 * scale[:, None], w2 * scale

    def residual(theta: F64) -> F64:
        return Aw @ params_from_log_cholesky(theta) - ww

    with np.errstate(over="ignore", invalid="ignore"):  # trial steps may overflow exp(); LM backs off
        sol = least_squares(residual, log_cholesky_from_params(phi0), method="lm", max_nfev=2000, xtol=1e-12)
    phi = params_from_log_cholesky(sol.x)
    r = (A @ phi - w).reshape(-1, 6)
    return IdentificationFit(
        phi=phi,
        phi_unconstrained=phi0,
        rms_force_n=float(np.sqrt(np.mean(r[:, :3] ** 2))),
        rms_torque_nm=float(np.sqrt(np.mean(r[:, 3:] ** 2))),
        n_samples=len(A),
    )


def identify_from_samples(
    omega: F64, alpha: F64, acc: F64, wrench: F64, lowpass_hz: float | None = None, sample_hz: float = 0.0
) -> IdentificationFit:
    """Fit from samples in G: (N, 3) angular velocity, angular and proper linear acceleration, (N, 6) [f, tau].

    ``lowpass_hz``: zero-phase 4th-order Butterworth filter of every signal first (needs ``sample_hz``),
    which removes the vibration of the object in a compliant grasp.
    """
    sig = [np.asarray(x, dtype=np.float64) for x in (omega, alpha, acc, wrench)]
    if lowpass_hz is not None and sample_hz > 2 * lowpass_hz and len(sig[0]) > 30:
        from scipy.signal import butter, filtfilt

        b, a = butter(4, lowpass_hz / (sample_hz / 2))
        sig = [filtfilt(b, a, x, axis=0) for x in sig]
    return fit_inertial_parameters(regressor(sig[0], sig[1], sig[2]), sig[3])


# ---------------------------------------------------------------- in the simulator


@dataclass
class ExcitationConfig:
    """Wrist excitation of a held object in the simulated cell (rad, Hz, s)."""

    duration_s: float = 12.0
    """Length of the excitation; it starts and ends at rest (a sin^2 window)."""
    amplitudes_rad: tuple[float, ...] = (0.0, 0.0, 0.0, 0.3, 1.0, 0.5, 1.5)
    """Amplitude per arm joint (base to wrist), shrunk to fit the joint range; large slow tilts
    make the centre of mass observable without torque saturation or slip in the grasp."""
    frequencies_hz: tuple[float, ...] = (0.0, 0.0, 0.0, 0.13, 0.11, 0.17, 0.19)
    """Base frequency per joint; a second harmonic at 2.3 x adds ``harmonic`` x the amplitude."""
    harmonic: float = 0.3
    """Relative amplitude of the second harmonic."""
    fast_amplitudes_rad: tuple[float, ...] = (0.0,) * 7
    """Amplitude per joint of an optional fast component (rotational inertia); off by default: in
    the twin it makes the object slip in the grasp and spoils the centre of mass."""
    fast_frequencies_hz: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 1.3, 1.1, 1.5)
    """Frequency per joint of the fast component."""
    settle_s: float = 0.5
    """Hold before the excitation."""
    subsample: int = 2
    """Keep every n-th physics step as a sample."""
    skip_s: float = 0.3
    """Samples from the first and last ``skip_s`` are dropped (transients)."""
    lowpass_hz: float | None = 2.0
    """Zero-phase low-pass cut-off applied to every signal before the fit (None: no filter)."""


def excitation_trajectory(
    q0: F64, cfg: ExcitationConfig, lower: F64, upper: F64, dt_s: float = 0.002
) -> tuple[F64, F64, F64]:
    """(times (T,), positions (T, 7), velocities (T, 7)) of the windowed multi-sine about ``q0`` (rad)."""
    t = np.arange(0.0, cfg.duration_s + 1e-12, dt_s)
    a, f = np.asarray(cfg.amplitudes_rad), np.asarray(cfg.frequencies_hz)
    win = np.sin(np.pi * t / cfg.duration_s)[:, None] ** 2
    w1, w2 = 2 * np.pi * f, 2 * np.pi * 2.3 * f
    s = np.sin(t[:, None] * w1) + cfg.harmonic * np.sin(t[:, None] * w2 + 1.0)
    a_fast = np.asarray(cfg.fast_amplitudes_rad)
    fast = a_fast * np.sin(t[:, None] * 2 * np.pi * np.asarray(cfg.fast_frequencies_hz) + 0.5)
    room = np.maximum(np.minimum(q0 - lower, upper - q0) - 0.05 - a_fast, 0.0)  # fit the joint range
    a = np.minimum(a, room / (1.0 + cfg.harmonic))
    q = q0 + win * (a * s + fast)
    return t, q, np.gradient(q, dt_s, axis=0)


def record_excitation(cell: object, object_name: str, cfg: ExcitationConfig) -> dict[str, F64]:
    """Run the excitation in a :class:`robot.sim.cell.SimCell` holding ``object_name``; samples in G.

    The wrench is the contact wrench the fingers apply to the object (MuJoCo ``cfrc_ext`` after
    ``mj_rnePostConstraint``), i.e. what a wrist force-torque sensor reads once the gripper's own
    dynamics are subtracted; the kinematics are the gripper site's (the robot's knowledge).
    Returns omega, alpha, acc (N, 3), wrench (N, 6), the true X_GO (N, 4, 4) for checks and
    ``sample_hz`` (a 0-d array).
    """
    import mujoco

    from robot.sim.scene import ARM_POS_ACTUATORS, ARM_VEL_ACTUATORS

    m, d = cell.model, cell.data  # type: ignore[attr-defined]
    cell.settle(cfg.settle_s)  # type: ignore[attr-defined]
    lower, upper = cell.joint_limits()  # type: ignore[attr-defined]
    t, q, qd = excitation_trajectory(cell.joint_positions(), cfg, lower, upper, float(m.opt.timestep))  # type: ignore[attr-defined]
    pos_ids = np.array([m.actuator(a).id for a in ARM_POS_ACTUATORS])
    vel_ids = np.array([m.actuator(a).id for a in ARM_VEL_ACTUATORS])
    sid, bid = m.site("gripper").id, m.body(object_name).id
    skip = int(cfg.skip_s / m.opt.timestep)
    out: dict[str, list[F64]] = {k: [] for k in ("omega", "alpha", "acc", "wrench", "X_GO")}
    vel, accel = np.zeros(6), np.zeros(6)
    for k in range(len(t)):
        d.ctrl[pos_ids], d.ctrl[vel_ids] = q[k], qd[k]
        mujoco.mj_step(m, d)
        if k < skip or k > len(t) - skip or k % cfg.subsample:
            continue
        mujoco.mj_rnePostConstraint(m, d)
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_SITE, sid, vel, 1)
        mujoco.mj_objectAcceleration(m, d, mujoco.mjtObj.mjOBJ_SITE, sid, accel, 1)  # includes -gravity
        R_WG, p_WG = d.site_xmat[sid].reshape(3, 3), d.site_xpos[sid]
        torque, force = d.cfrc_ext[bid, :3], d.cfrc_ext[bid, 3:]
        tau_G = torque + np.cross(d.subtree_com[m.body_rootid[bid]] - p_WG, force)
        X_WG, X_WO = np.eye(4), np.eye(4)
        X_WG[:3, :3], X_WG[:3, 3] = R_WG, p_WG
        X_WO[:3, :3], X_WO[:3, 3] = d.xmat[bid].reshape(3, 3), d.xpos[bid]
        out["omega"].append(vel[:3].copy())
        out["alpha"].append(accel[:3].copy())
        out["acc"].append(accel[3:].copy())
        out["wrench"].append(np.concatenate([R_WG.T @ force, R_WG.T @ tau_G]))
        out["X_GO"].append(np.linalg.inv(X_WG) @ X_WO)
    return {
        **{k: np.asarray(v) for k, v in out.items()},
        "sample_hz": np.array(1.0 / (m.opt.timestep * cfg.subsample)),
    }


@dataclass
class SimIdentification:
    """Inertial parameters identified in the simulator, with the truth to compare against."""

    fit: IdentificationFit
    """The least-squares fit in G."""
    inertial_O: InertialProperties
    """Identified properties in O (through the estimated grasp ``X_GO``)."""
    mass_error_pct: float
    """100 |m_id - m_true| / m_true."""
    com_error_mm: float
    """Distance between identified and true centre of mass, in G at mid-excitation (mm)."""
    inertia_error_pct: float
    """100 |I_id - I_true|_F / |I_true|_F of the inertia about the centre of mass (axes of G)."""
    true_mass_kg: float
    """The simulated object's mass."""
    wall_s: float
    """Wall time of pick + excitation + fit (s)."""
    grasp: str = "top"
    """The grasp that held the object: ``"top"`` (scripted top grasp) or ``"rim_<azimuth deg>"`` (:func:`robot.sim.scripted_grasps.rim_grasp`)."""


def identify_in_sim(
    source: str,
    mass_kg: float | None = None,
    density_kg_m3: float | None = None,
    excitation: ExcitationConfig | None = None,
    seed: int = 0,
    grasp_force_n: float = 60.0,
    rim_depth_m: float = 0.02,
) -> SimIdentification:
    """Pick ``source`` (demo name or mesh path, metres) in the twin, excite the wrist, identify phi.

    ``mass_kg``/``density_kg_m3`` set the simulated object's true mass (see prepare_object);
    ``grasp_force_n`` (N, at most the gripper's 80 N) limits slip in the grasp during the excitation.
    The object is picked with the scripted top grasp; when that is impossible (wider than the
    stroke) or would close on nothing, or the pick fails, with a rim grasp (:func:`robot.sim.scripted_grasps.rim_grasp`,
    fingertips ``rim_depth_m`` below the top) in the directions of
    :data:`robot.sim.scripted_grasps.RIM_AZIMUTHS_RAD`.
    """
    import time

    from robot.errors import GraspError, PlanningError
    from robot.sim.scripted_capture import ScriptedCapture, ScriptedCaptureConfig
    from robot.sim.scripted_grasps import scripted_grasp_plans

    t0 = time.perf_counter()
    cfg = excitation or ExcitationConfig()
    capture_cfg = ScriptedCaptureConfig(
        object_source=source,
        mass_kg=mass_kg,
        density_kg_m3=density_kg_m3,
        depth_noise=False,
        seed=seed,
        grasp_force_n=grasp_force_n,
    )
    failures: list[str] = []
    for kind, grasp in scripted_grasp_plans(rim_depth_m):
        try:
            cap = ScriptedCapture(capture_cfg, grasp=grasp)
        except (GraspError, PlanningError) as exc:
            failures.append(f"{kind}: {exc}")
            continue
        try:
            cap.pick()
            cap.to_display()
            samples = record_excitation(cap.cell, cap.asset.name, cfg)
            X_GO_est = cap.X_GO
            asset = cap.asset
            break
        except (GraspError, PlanningError) as exc:
            failures.append(f"{kind}: {exc}")
        finally:
            cap.close()
    else:
        raise GraspError(f"no grasp could hold {source} for the identification ({'; '.join(failures)})")
    fit = identify_from_samples(
        samples["omega"],
        samples["alpha"],
        samples["acc"],
        samples["wrench"],
        cfg.lowpass_hz,
        sample_hz=float(samples["sample_hz"]),
    )
    com_O = np.asarray(asset.metadata["com_O_m"], dtype=np.float64)
    X_GO_mid = samples["X_GO"][len(samples["X_GO"]) // 2]
    true_c_G = X_GO_mid[:3, :3] @ com_O + X_GO_mid[:3, 3]
    c_G = fit.phi[1:4] / fit.phi[0]
    R_GO = X_GO_mid[:3, :3]
    I_true = R_GO @ np.asarray(asset.metadata["inertia_com_kgm2"], dtype=np.float64) @ R_GO.T
    I_err = np.linalg.norm(fit.inertial().inertia_com_kgm2 - I_true) / np.linalg.norm(I_true)
    return SimIdentification(
        fit=fit,
        inertial_O=fit.inertial(X_GO_est),
        mass_error_pct=100.0 * abs(fit.phi[0] - asset.mass_kg) / asset.mass_kg,
        com_error_mm=1e3 * float(np.linalg.norm(c_G - true_c_G)),
        inertia_error_pct=100.0 * float(I_err),
        true_mass_kg=asset.mass_kg,
        wall_s=time.perf_counter() - t0,
        grasp=kind,
    )

"""Time parametrisation of joint paths: TOPP-RA with a synchronised trapezoidal fallback.

:func:`time_parametrize` turns waypoints (N, n) in rad into a
:class:`~robot.cell.JointTrajectory` at rest at both ends, sampled ``dt`` s apart
(the cell interpolates linearly between samples). Limits are per joint in rad/s and
rad/s^2.
"""

from __future__ import annotations

import itertools
import logging

import numpy as np
from numpy.typing import ArrayLike, NDArray

from robot.cell import JointTrajectory

__all__ = ["time_parametrize"]

_log = logging.getLogger(__name__)
Array = NDArray[np.float64]


def _trapezoid(q0: Array, q1: Array, vmax: Array, amax: Array, dt: float) -> tuple[Array, Array]:
    """Synchronised rest-to-rest trapezoid q0 -> q1: (times from 0, positions), <= dt apart."""
    d = np.abs(q1 - q0)
    with np.errstate(divide="ignore"):
        vs = float(np.min(np.where(d > 0, vmax / d, np.inf)))
        as_ = float(np.min(np.where(d > 0, amax / d, np.inf)))
    if not np.isfinite(vs):
        return np.zeros(1), q0[None].copy()
    if vs * vs / as_ >= 1.0:  # triangle profile
        ta = np.sqrt(1.0 / as_)
        T, vp = 2 * ta, as_ * ta
    else:
        ta, vp = vs / as_, vs
        T = 1.0 / vs + vs / as_
    t = np.linspace(0.0, T, int(np.ceil(T / dt)) + 1)
    s = np.where(
        t < ta,
        0.5 * as_ * t**2,
        np.where(t > T - ta, 1.0 - 0.5 * as_ * (T - t) ** 2, 0.5 * as_ * ta**2 + vp * (t - ta)),
    )
    return t, q0 + np.clip(s, 0.0, 1.0)[:, None] * (q1 - q0)


def _trapezoidal_trajectory(path: Array, vmax: Array, amax: Array, dt: float) -> JointTrajectory:
    times, pos = [np.zeros(1)], [path[:1]]
    t0 = 0.0
    for a, b in itertools.pairwise(path):
        t, q = _trapezoid(a, b, vmax, amax, dt)
        if len(t) > 1:
            times.append(t0 + t[1:])
            pos.append(q[1:])
            t0 += float(t[-1])
    return JointTrajectory(np.concatenate(times), np.vstack(pos))


def _densify(path: Array, max_seg_rad: float) -> Array:
    out = [path[:1]]
    for a, b in itertools.pairwise(path):
        n = max(1, int(np.ceil(np.max(np.abs(b - a)) / max_seg_rad)))
        out.append(a + np.linspace(0, 1, n + 1)[1:, None] * (b - a))
    return np.vstack(out)


def time_parametrize(
    path: ArrayLike,
    velocity_limits: ArrayLike,
    acceleration_limits: ArrayLike,
    dt: float = 0.005,
    *,
    method: str = "toppra",
    tolerance: float = 0.02,
) -> JointTrajectory:
    """Time-optimal trajectory through waypoints ``path`` (N, n) rad, at rest at both ends.

    ``method="toppra"`` fits a cubic spline through the (densified) waypoints and
    runs TOPP-RA with joint velocity (rad/s) and acceleration (rad/s^2) limits; if it
    fails or its samples exceed the limits by more than ``tolerance`` (fraction), or
    with ``method="trapezoidal"``, each segment gets a synchronised trapezoidal
    profile (stop at every waypoint, exactly on the polyline). Samples are <= ``dt`` s
    apart and the first/last sample equal the first/last waypoint.
    """
    P = np.atleast_2d(np.asarray(path, dtype=np.float64))
    vmax = np.asarray(velocity_limits, dtype=np.float64)
    amax = np.asarray(acceleration_limits, dtype=np.float64)
    if vmax.shape != (P.shape[1],) or amax.shape != (P.shape[1],) or np.any(vmax <= 0) or np.any(amax <= 0):
        raise ValueError(f"need {P.shape[1]} positive velocity and acceleration limits")
    keep = np.concatenate([[True], np.max(np.abs(np.diff(P, axis=0)), axis=1) > 1e-9])
    P = P[keep]
    if len(P) == 1:
        return JointTrajectory(np.zeros(1), P.copy())
    if method == "toppra":
        try:
            scale = 1.0
            for _ in range(3):  # derate by the observed overshoot (gridpoint discretisation) and retry
                traj = _toppra(P, vmax * scale, amax * scale, dt)
                ratio = _limit_ratio(traj, vmax, amax)
                if ratio <= 1.0 + tolerance:
                    return traj
                scale *= 0.995 / ratio
            _log.warning("toppra trajectory exceeds limits (x%.3f); using the trapezoidal fallback", ratio)
        except Exception as exc:  # toppra raises assorted errors on degenerate input
            _log.warning("toppra failed (%s); using the trapezoidal fallback", exc)
    elif method != "trapezoidal":
        raise ValueError(f"unknown time parametrisation method {method!r}")
    return _trapezoidal_trajectory(P, vmax, amax, dt)


def _toppra(P: Array, vmax: Array, amax: Array, dt: float) -> JointTrajectory:
    import toppra as ta
    import toppra.algorithm as algo
    import toppra.constraint as constraint

    ta.setup_logging("WARNING")
    D = _densify(P, 0.05)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(D, axis=0), axis=1))])
    spline = ta.SplineInterpolator(s / s[-1], D)
    cons = [
        constraint.JointVelocityConstraint(np.stack([-vmax, vmax], axis=1)),
        constraint.JointAccelerationConstraint(
            np.stack([-amax, amax], axis=1), discretization_scheme=constraint.DiscretizationType.Interpolation
        ),
    ]
    grid = np.linspace(0.0, 1.0, int(np.clip(10 * len(D), 500, 2000)))
    inst = algo.TOPPRA(cons, spline, gridpoints=grid, parametrizer="ParametrizeConstAccel")
    jt = inst.compute_trajectory(0.0, 0.0)
    if jt is None:
        raise RuntimeError("toppra found no feasible parametrisation")
    T = float(jt.duration)
    t = np.linspace(0.0, T, int(np.ceil(T / dt)) + 1)
    q = np.asarray(jt(t), dtype=np.float64)
    q[0], q[-1] = P[0], P[-1]
    return JointTrajectory(t, q)


def _limit_ratio(traj: JointTrajectory, vmax: Array, amax: Array) -> float:
    """Largest finite-difference velocity or acceleration of ``traj`` as a fraction of its limit."""
    t, q = traj.times_s, traj.positions_rad
    if len(t) < 3:
        return 0.0
    v = np.diff(q, axis=0) / np.diff(t)[:, None]
    a = np.diff(v, axis=0) / (0.5 * (t[2:] - t[:-2]))[:, None]
    return float(max(np.max(np.abs(v) / vmax), np.max(np.abs(a) / amax)))

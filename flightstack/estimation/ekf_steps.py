"""The estimator's two hot steps as generated C: the IMU-driven prediction and the mocap measurement update.

:class:`~flightstack.estimation.ekf.Estimator` runs one of these for every IMU sample and every mocap sample, and
again for each event it re-applies after a late mocap sample; in NumPy each costs a few dozen small array
operations. Here each is one CasADi expression, compiled once and cached like the controller
(:mod:`flightstack.control.codegen`), called with the filter's arrays:

- :func:`imu_step`: nominal state and error covariance advanced by one IMU interval (the input the average of its
  two samples; ``P' = F P F^T + Q dt``, the Kalman filter's predict with the error-state transition ``F``);
- :func:`mocap_update`: the residual of a mocap pose (position, attitude as a rotation vector), its two
  chi-square distances for the gate, and the corrected state and covariance (Kalman gain on ``S = H P H^T + R``,
  Joseph form, the error injected into the nominal state), all in one call; the caller keeps the correction only
  when the gate passes.

The conventions are the estimator's: nominal state ``[p, v, q, aux1, aux2]`` (16), error state ``[dp, dv, dtheta,
daux1, daux2]`` (15) with the attitude error a body-frame rotation, IMU input FLU ``[specific force, rates]``.
``tests/estimation/test_estimation.py`` holds both against filterpy's ``predict`` and ``update`` on the same matrices.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from flightstack import frames
from flightstack.control.codegen import build_function, source_digest
from flightstack.model.quadrotor import GRAVITY_M_S2

__all__ = ["imu_step", "load", "mocap_update"]

Array = NDArray[np.float64]

_N = 15
_SMALL_ANGLE_RAD = 1e-9


def _ca() -> Any:
    import casadi as ca

    return ca


def _skew(v: Any) -> Any:
    ca = _ca()
    return ca.vertcat(ca.horzcat(0, -v[2], v[1]), ca.horzcat(v[2], 0, -v[0]), ca.horzcat(-v[1], v[0], 0))


def _rotmat(q: Any) -> Any:
    ca = _ca()
    return ca.vertcat(*[ca.horzcat(*row) for row in frames.rotmat_rows(q)])


def _quat_multiply(a: Any, b: Any) -> Any:
    return _ca().vertcat(*frames.hamilton_parts(a, b))


def _quat_exp(rotvec: Any) -> Any:
    """Unit quaternion of a rotation vector (rad); first order below a tiny angle."""
    ca = _ca()
    angle = ca.norm_2(rotvec)
    small = angle < _SMALL_ANGLE_RAD
    safe = ca.if_else(small, 1.0, angle)
    exact = ca.vertcat(ca.cos(safe / 2), ca.sin(safe / 2) * rotvec / safe)
    return ca.if_else(small, ca.vertcat(1.0, 0.5 * rotvec), exact)


def _quat_log(q: Any) -> Any:
    """Rotation vector (rad, shortest) of a unit quaternion."""
    ca = _ca()
    q = ca.if_else(q[0] >= 0.0, q, -q)
    n = ca.norm_2(q[1:4])
    small = n < _SMALL_ANGLE_RAD
    safe = ca.if_else(small, 1.0, n)
    return ca.if_else(small, 2.0 * q[1:4], (2.0 * ca.atan2(n, q[0]) / safe) * q[1:4])


def _unit(q: Any) -> Any:
    return q / _ca().norm_2(q)


def _imu_step_function() -> Any:
    ca = _ca()
    x, cov = ca.SX.sym("x", 16), ca.SX.sym("cov", _N, _N)
    u0, u1, dt, q_rate = ca.SX.sym("u0", 6), ca.SX.sym("u1", 6), ca.SX.sym("dt"), ca.SX.sym("q_rate", _N)
    u = 0.5 * (u0 + u1)
    f = u[0:3] - x[13:16]
    w = u[3:6] - x[10:13]
    rot = _rotmat(x[6:10])
    acc = ca.mtimes(rot, f) - ca.vertcat(0.0, 0.0, GRAVITY_M_S2)
    q_new = _unit(_quat_multiply(x[6:10], _quat_exp(w * dt)))
    x_new = ca.vertcat(x[0:3] + x[3:6] * dt + 0.5 * acc * dt * dt, x[3:6] + acc * dt, q_new, x[10:16])
    eye3 = ca.SX.eye(3)
    fmat = ca.SX.eye(_N)
    fmat[0:3, 3:6] = eye3 * dt
    fmat[3:6, 6:9] = -ca.mtimes(rot, _skew(f)) * dt
    fmat[3:6, 12:15] = -rot * dt
    fmat[6:9, 6:9] = eye3 - _skew(w * dt)  # exp(-[w]x dt) to first order (|w dt| ~ 0.01 rad)
    fmat[6:9, 9:12] = -eye3 * dt
    cov_new = ca.mtimes([fmat, cov, fmat.T]) + ca.diag(q_rate * dt)
    return ca.Function("fs_ekf_imu_step", [x, cov, u0, u1, dt, q_rate], [x_new, cov_new])


def _mocap_update_function() -> Any:
    ca = _ca()
    x, cov = ca.SX.sym("x", 16), ca.SX.sym("cov", _N, _N)
    pos, q_meas, r_diag = ca.SX.sym("pos", 3), ca.SX.sym("q", 4), ca.SX.sym("r", 6)
    q = x[6:10]
    conj = ca.vertcat(q[0], -q[1], -q[2], -q[3])
    residual = ca.vertcat(pos - x[0:3], _quat_log(_quat_multiply(conj, q_meas)))
    h = ca.DM.zeros(6, _N)
    h[0:3, 0:3] = np.eye(3)
    h[3:6, 6:9] = np.eye(3)
    r = ca.diag(r_diag)
    s_mat = ca.mtimes([h, cov, h.T]) + r
    s_pos, s_att = s_mat[0:3, 0:3], s_mat[3:6, 3:6]
    d2_pos = ca.mtimes(residual[0:3].T, ca.solve(s_pos, residual[0:3]))
    d2_att = ca.mtimes(residual[3:6].T, ca.solve(s_att, residual[3:6]))
    gain = ca.mtimes(ca.mtimes(cov, h.T), ca.inv(s_mat))
    dx = ca.mtimes(gain, residual)
    i_kh = ca.SX.eye(_N) - ca.mtimes(gain, h)
    cov_new = ca.mtimes([i_kh, cov, i_kh.T]) + ca.mtimes([gain, r, gain.T])
    cov_new = 0.5 * (cov_new + cov_new.T)
    x_new = ca.vertcat(x[0:6] + dx[0:6], _unit(_quat_multiply(q, _quat_exp(dx[6:9]))), x[10:16] + dx[9:15])
    return ca.Function("fs_ekf_mocap_update", [x, cov, pos, q_meas, r_diag],
                       [x_new, cov_new, residual, ca.vertcat(d2_pos, d2_att)])


@functools.lru_cache(maxsize=1)
def _compiled() -> tuple[Callable[..., list[Array]], Callable[..., list[Array]]]:
    key = source_digest([Path(__file__).resolve(), Path(frames.__file__).resolve()])  # its formulas are in both
    imu, _ = build_function(_imu_step_function, key, "fs_ekf_imu_step",
                            [(16, 1), (_N, _N), (6, 1), (6, 1), (1, 1), (_N, 1)], [(16, 1), (_N, _N)])
    update, _ = build_function(_mocap_update_function, key, "fs_ekf_mocap_update",
                               [(16, 1), (_N, _N), (3, 1), (4, 1), (6, 1)], [(16, 1), (_N, _N), (6, 1), (2, 1)])
    return imu, update


def load() -> None:
    """Compile (first use on a machine) or load the generated steps now, so that no estimator step waits for the C
    compiler: a process calls it before its loop (:class:`~flightstack.estimation.ekf.Estimator` does, when built)."""
    _compiled()


def imu_step(x: Array, cov: Array, u_start: Array, u_end: Array, dt_s: float, q_rate: Array) -> tuple[Array, Array]:
    """One IMU interval of the error-state EKF.

    Parameters
    ----------
    x : ndarray, shape (16,)
        Nominal state ``[p, v, q, gyro bias, accel bias]``.
    cov : ndarray, shape (15, 15)
        Error covariance.
    u_start, u_end : ndarray, shape (6,)
        IMU input (FLU specific force, m/s^2, and rates, rad/s) at the interval's start and end.
    dt_s : float
        Interval, s (> 0).
    q_rate : ndarray, shape (15,)
        Process noise density of each error-state component (per second).

    Returns
    -------
    x : ndarray, shape (16,)
    cov : ndarray, shape (15, 15)
        New arrays.
    """
    fn = _compiled()[0]
    x_new, cov_new = fn(x, cov, u_start, u_end, dt_s, q_rate)
    return x_new[:, 0].copy(), cov_new.copy()


def mocap_update(x: Array, cov: Array, pos_enu_m: Array, q_wxyz: Array, r_diag: Array) -> tuple[
        Array, Array, Array, float, float]:
    """The mocap measurement update of the error-state EKF, with its gate distances.

    Parameters
    ----------
    x : ndarray, shape (16,)
        Nominal state predicted to the capture time.
    cov : ndarray, shape (15, 15)
        Its error covariance.
    pos_enu_m : ndarray, shape (3,)
        Measured position, ENU, m.
    q_wxyz : ndarray, shape (4,)
        Measured attitude (FLU -> ENU, unit).
    r_diag : ndarray, shape (6,)
        Measurement noise variances: position (m^2), attitude (rad^2).

    Returns
    -------
    x : ndarray, shape (16,)
        Corrected nominal state.
    cov : ndarray, shape (15, 15)
        Corrected covariance (symmetrized).
    residual : ndarray, shape (6,)
        Position and attitude (rotation vector) innovations.
    d2_pos, d2_att : float
        Their squared Mahalanobis distances on ``H P H^T + R`` (for the chi-square gate).
    """
    fn = _compiled()[1]
    x_new, cov_new, residual, d2 = fn(x, cov, pos_enu_m, q_wxyz, r_diag)
    return x_new[:, 0].copy(), cov_new.copy(), residual[:, 0].copy(), float(d2[0, 0]), float(d2[1, 0])

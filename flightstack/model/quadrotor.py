"""Rigid-body quadrotor: X-configuration motor allocation and dynamics.

State ``x = [p (3), v (3), q (4), omega (3)]`` (13): position and velocity in the ENU world frame (m, m/s), the
Hamilton attitude quaternion ``[w, x, y, z]`` body (FLU) to world, and the body angular velocity (FLU, rad/s). The
input is the four motor thrusts in newtons.

Motor order and placement follow PX4's quadrotor X airframe, so that "motor k" means the same thing in the
controller, the emulator and an actuator setpoint:

====  ===========  ==================  ============
k     PX4 motor    position (FLU)      spin (from above)
====  ===========  ==================  ============
0     1            front right (+a,-a)  counter-clockwise
1     2            rear left  (-a,+a)   counter-clockwise
2     3            front left (+a,+a)   clockwise
3     4            rear right (-a,-a)   clockwise
====  ===========  ==================  ============

with ``a = arm_length / sqrt(2)``. A counter-clockwise propeller's drag torque on the body points down (-z FLU), so the
yaw torque is ``c (-T0 - T1 + T2 + T3)`` with ``c`` the yaw-torque coefficient (m).

Two implementations share these definitions: :func:`casadi_dynamics` (symbolic, for the NMPC) and
:class:`QuadrotorPlant` (NumPy, batched over vehicles, with first-order motor lag, for the simulated world).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

if TYPE_CHECKING:
    from flightstack.config import VehicleConfig

Array = NDArray[np.float64]

GRAVITY_M_S2 = 9.81
STATE_SIZE = 13
INPUT_SIZE = 4

#: Motor positions in units of ``arm_length / sqrt(2)``, FLU body frame, PX4 quad-X order.
MOTOR_XY_UNIT = np.array([[1.0, -1.0], [-1.0, 1.0], [1.0, 1.0], [-1.0, -1.0]])
#: Yaw reaction torque sign of each motor (per newton, times the yaw-torque coefficient), FLU z.
MOTOR_YAW_SIGN = np.array([-1.0, -1.0, 1.0, 1.0])


def allocation_matrix(vehicle: VehicleConfig) -> Array:
    """Map motor thrusts to collective thrust and body torques.

    Parameters
    ----------
    vehicle : VehicleConfig
        Vehicle parameters (arm length, yaw-torque coefficient).

    Returns
    -------
    ndarray, shape (4, 4)
        ``[T (N), tau_x, tau_y, tau_z (N m, FLU)] = A @ thrusts_n``.
    """
    a = vehicle.arm_length_m / np.sqrt(2.0)
    x = MOTOR_XY_UNIT[:, 0] * a
    y = MOTOR_XY_UNIT[:, 1] * a
    return np.vstack([np.ones(4), y, -x, vehicle.yaw_torque_coefficient_m * MOTOR_YAW_SIGN])


def hover_thrust_n(vehicle: VehicleConfig) -> float:
    """Per-motor thrust that balances gravity (N)."""
    return vehicle.mass_kg * GRAVITY_M_S2 / 4.0


def hover_state(pos_enu_m: ArrayLike, yaw_rad: float = 0.0) -> Array:
    """State at rest at ``pos_enu_m`` with heading ``yaw_rad`` (ENU, about +z), shape (13,)."""
    x = np.zeros(STATE_SIZE)
    x[0:3] = np.asarray(pos_enu_m, dtype=float)
    x[6] = np.cos(yaw_rad / 2.0)
    x[9] = np.sin(yaw_rad / 2.0)
    return x


def casadi_dynamics(vehicle: VehicleConfig):
    """Continuous-time dynamics as a CasADi function ``f(x, u) -> xdot``.

    Parameters
    ----------
    vehicle : VehicleConfig
        Vehicle parameters.

    Returns
    -------
    casadi.Function
        ``f(x (13,), u (4,)) -> xdot (13,)``, SX-based. The quaternion derivative includes a small
        normalization term ``k (1 - |q|^2) q`` that keeps long rollouts on the unit sphere.
    """
    import casadi as ca

    x = ca.SX.sym("x", STATE_SIZE)
    u = ca.SX.sym("u", INPUT_SIZE)
    return ca.Function("quad_dynamics", [x, u], [_casadi_xdot(vehicle, x, u)], ["x", "u"], ["xdot"])


def _casadi_xdot(vehicle: VehicleConfig, x, u):
    import casadi as ca

    alloc = ca.DM(allocation_matrix(vehicle))
    inertia = np.asarray(vehicle.inertia_kg_m2, dtype=float)
    v = x[3:6]
    qw, qx, qy, qz = x[6], x[7], x[8], x[9]
    omega = x[10:13]
    wrench = ca.mtimes(alloc, u)
    thrust = wrench[0]
    torque = wrench[1:4]
    # Third column of the rotation matrix: body z axis in the world frame.
    body_z = ca.vertcat(2 * (qx * qz + qw * qy), 2 * (qy * qz - qw * qx), 1 - 2 * (qx * qx + qy * qy))
    acc = body_z * thrust / vehicle.mass_kg - ca.vertcat(0, 0, GRAVITY_M_S2)
    wx, wy, wz = omega[0], omega[1], omega[2]
    q_norm_err = 1.0 - (qw * qw + qx * qx + qy * qy + qz * qz)
    k_norm = 1.0
    qdot = 0.5 * ca.vertcat(
        -qx * wx - qy * wy - qz * wz,
        qw * wx + qy * wz - qz * wy,
        qw * wy - qx * wz + qz * wx,
        qw * wz + qx * wy - qy * wx,
    ) + k_norm * q_norm_err * x[6:10]
    j_omega = ca.vertcat(inertia[0] * wx, inertia[1] * wy, inertia[2] * wz)
    omega_dot = (torque - ca.cross(omega, j_omega)) / ca.DM(inertia)
    return ca.vertcat(v, acc, qdot, omega_dot)


def numpy_xdot(vehicle: VehicleConfig, state: Array, thrusts_n: Array) -> Array:
    """Continuous-time rigid-body dynamics in NumPy, batched.

    Parameters
    ----------
    vehicle : VehicleConfig
        Vehicle parameters (all vehicles of the batch share them).
    state : ndarray, shape (..., 13)
        States ``[p, v, q, omega]``.
    thrusts_n : ndarray, shape (..., 4)
        Motor thrusts acting on the body (after any motor lag), N.

    Returns
    -------
    ndarray, shape (..., 13)
        State derivative (without quaternion renormalization; the plant renormalizes after each step).
    """
    alloc_t, inertia, inv_mass = _rigid_body_constants(vehicle)
    wrench = thrusts_n @ alloc_t
    out = np.empty((*np.broadcast_shapes(state.shape[:-1], wrench.shape[:-1]), STATE_SIZE))
    w, x, y, z = state[..., 6], state[..., 7], state[..., 8], state[..., 9]
    wx, wy, wz = state[..., 10], state[..., 11], state[..., 12]
    out[..., 0:3] = state[..., 3:6]
    # Thrust along the body z axis, R e_z with R the body-to-world rotation of q.
    thrust_acc = wrench[..., 0] * inv_mass
    out[..., 3] = 2.0 * (x * z + w * y) * thrust_acc
    out[..., 4] = 2.0 * (y * z - w * x) * thrust_acc
    out[..., 5] = (1.0 - 2.0 * (x * x + y * y)) * thrust_acc - GRAVITY_M_S2
    # q_dot = 0.5 * q ⊗ [0, omega]
    out[..., 6] = 0.5 * (-x * wx - y * wy - z * wz)
    out[..., 7] = 0.5 * (w * wx + y * wz - z * wy)
    out[..., 8] = 0.5 * (w * wy - x * wz + z * wx)
    out[..., 9] = 0.5 * (w * wz + x * wy - y * wx)
    # omega_dot = J^-1 (tau - omega x J omega), J diagonal.
    jx, jy, jz = inertia[0] * wx, inertia[1] * wy, inertia[2] * wz
    out[..., 10] = (wrench[..., 1] - (wy * jz - wz * jy)) / inertia[0]
    out[..., 11] = (wrench[..., 2] - (wz * jx - wx * jz)) / inertia[1]
    out[..., 12] = (wrench[..., 3] - (wx * jy - wy * jx)) / inertia[2]
    return out


def rk4_step(vehicle: VehicleConfig, state: Array, thrusts_n: Array, dt_s: float, substeps: int = 4) -> Array:
    """One state ``(13,)`` advanced by ``dt_s`` under constant motor thrusts ``(4,)`` (RK4, no motor lag).

    The quaternion is renormalized at the end. Used to predict a replayed plan's first interval.
    """
    x = np.asarray(state, dtype=float).copy()
    u = np.asarray(thrusts_n, dtype=float)
    h = dt_s / substeps
    for _ in range(substeps):
        k1 = numpy_xdot(vehicle, x, u)
        k2 = numpy_xdot(vehicle, x + 0.5 * h * k1, u)
        k3 = numpy_xdot(vehicle, x + 0.5 * h * k2, u)
        k4 = numpy_xdot(vehicle, x + h * k3, u)
        x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    x[6:10] /= np.linalg.norm(x[6:10])
    return x


@functools.lru_cache(maxsize=32)
def _rigid_body_constants(vehicle: VehicleConfig) -> tuple[Array, Array, float]:
    """Transposed allocation matrix, principal inertia and inverse mass of a vehicle (computed once per vehicle)."""
    return allocation_matrix(vehicle).T.copy(), np.asarray(vehicle.inertia_kg_m2, dtype=float), 1.0 / vehicle.mass_kg


@dataclass
class QuadrotorPlant:
    """Batched NumPy plant: rigid bodies plus first-order motor lag, integrated with RK4.

    Parameters
    ----------
    vehicle : VehicleConfig
        Parameters shared by every vehicle of the batch.
    state : ndarray, shape (n, 13)
        Initial rigid-body states.
    thrusts_n : ndarray, shape (n, 4), optional
        Initial motor thrusts; default hover thrust.

    Notes
    -----
    Motor ``k`` follows ``dT_k/dt = (T_cmd_k - T_k) / tau`` with ``T_cmd`` clipped to the vehicle's thrust range
    (``tau = 0`` makes the motors instantaneous). The quaternion is renormalized after every step.
    """

    vehicle: VehicleConfig
    state: Array
    thrusts_n: Array | None = None

    def __post_init__(self) -> None:
        self.state = np.array(self.state, dtype=float).reshape(-1, STATE_SIZE)
        n = self.state.shape[0]
        if self.thrusts_n is None:
            self.thrusts_n = np.full((n, INPUT_SIZE), hover_thrust_n(self.vehicle))
        self.thrusts_n = np.array(self.thrusts_n, dtype=float).reshape(n, INPUT_SIZE)

    def clip_thrusts(self, thrusts_cmd_n: ArrayLike) -> Array:
        """Commanded thrusts clipped to the motor range; non-finite commands become the minimum thrust."""
        cmd = np.asarray(thrusts_cmd_n, dtype=float)
        cmd = np.where(np.isfinite(cmd), cmd, self.vehicle.motor_thrust_min_n)
        return np.clip(cmd, self.vehicle.motor_thrust_min_n, self.vehicle.motor_thrust_max_n)

    def step(self, thrusts_cmd_n: ArrayLike, dt_s: float) -> Array:
        """Advance every vehicle by ``dt_s`` under constant commanded thrusts.

        Parameters
        ----------
        thrusts_cmd_n : array_like, shape (n, 4)
            Commanded motor thrusts (N), held over the step.
        dt_s : float
            Step length (s); the world uses 1 ms or less.

        Returns
        -------
        ndarray, shape (n, 13)
            The new rigid-body states (also stored in ``self.state``).
        """
        cmd = self.clip_thrusts(thrusts_cmd_n).reshape(self.state.shape[0], INPUT_SIZE)
        tau = self.vehicle.motor_time_constant_s
        z = np.concatenate([self.state, self.thrusts_n], axis=1)

        def f(zz: Array) -> Array:
            thrusts = zz[:, STATE_SIZE:]
            dthrust = (cmd - thrusts) / tau if tau > 0 else np.zeros_like(thrusts)
            return np.concatenate([numpy_xdot(self.vehicle, zz[:, :STATE_SIZE], thrusts), dthrust], axis=1)

        if tau <= 0:
            z[:, STATE_SIZE:] = cmd
        k1 = f(z)
        k2 = f(z + 0.5 * dt_s * k1)
        k3 = f(z + 0.5 * dt_s * k2)
        k4 = f(z + dt_s * k3)
        z = z + dt_s / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        q = z[:, 6:10]
        z[:, 6:10] = q / np.linalg.norm(q, axis=1, keepdims=True)
        self.state = z[:, :STATE_SIZE]
        self.thrusts_n = self.clip_thrusts(z[:, STATE_SIZE:]) if tau > 0 else cmd
        return self.state

    def acceleration_enu_m_s2(self) -> Array:
        """Current linear accelerations of every vehicle (ENU, m/s^2), shape (n, 3)."""
        return numpy_xdot(self.vehicle, self.state, self.thrusts_n)[:, 3:6]

"""PX4-like flight control of the emulated autopilot: thrust curve, allocation, rate, attitude and position loops.

These are small stand-ins for PX4's ``mc_rate_control``, ``control_allocator``, ``mc_att_control`` and
``mc_pos_control``, with PX4's parameter names and units, written for the emulator (not ports of PX4 code):

- :class:`MotorModel`: PX4's relative thrust -> newtons through the curves of :mod:`flightstack.model.motors`.
- :class:`Mixer`: normalized collective + FRD torque -> per-motor relative thrust, PX4 quad-X order, with
  roll/pitch-before-yaw desaturation and motor saturation.
- :class:`RateController`: PID per FRD axis (``MC_*RATE_P/I/D/FF/K``, integrator limits).
- :func:`attitude_rates_frd`: quaternion attitude error -> body-rate setpoint (``MC_*_P``, ``MC_*RATE_MAX``).
- :func:`position_control`: position/velocity -> collective and attitude setpoint (``MPC_*``).

Inside, world vectors are ENU and body vectors FLU, except the rate loop, which works in FRD like PX4.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flightstack import frames
from flightstack.config import VehicleConfig
from flightstack.model.motors import thrust_for_rel_thrust
from flightstack.model.quadrotor import GRAVITY_M_S2, allocation_matrix

Array = NDArray[np.float64]

_FLU_TO_FRD = np.array([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class MotorModel:
    """The physical ESC + motor + propeller: output ``x`` -> thrust, with the vehicle's true curve factor.

    Attributes
    ----------
    thrust_min_n, thrust_max_n : float
        Thrust at ``x = 0`` and ``x = 1``, N.
    true_factor : float
        The real curve factor of the propulsion (``VehicleConfig.thrust_model_factor``); PX4's ``THR_MDL_FAC``
        may differ from it, which is what a mis-set parameter does on a real vehicle.
    """

    thrust_min_n: float
    thrust_max_n: float
    true_factor: float

    @classmethod
    def for_vehicle(cls, vehicle: VehicleConfig) -> MotorModel:
        """The motors of ``vehicle``."""
        return cls(vehicle.motor_thrust_min_n, vehicle.motor_thrust_max_n, vehicle.thrust_model_factor)

    def thrust_n(self, rel_thrust_cmd: ArrayLike, param_factor: float) -> Array:
        """Thrust each motor produces for the relative thrusts PX4 commands, N, shape (4,).

        Parameters
        ----------
        rel_thrust_cmd : array_like, shape (4,)
            Relative thrust commands in [0, 1] (after allocation).
        param_factor : float
            ``THR_MDL_FAC``: PX4 inverts this curve to get the outputs.
        """
        return thrust_for_rel_thrust(rel_thrust_cmd, param_factor=param_factor, true_factor=self.true_factor,
                                     thrust_min_n=self.thrust_min_n, thrust_max_n=self.thrust_max_n)


class Mixer:
    """Control allocation for the PX4 quad X: collective and normalized FRD torques -> motor relative thrusts.

    Parameters
    ----------
    vehicle : VehicleConfig
        Geometry and thrust range.

    Notes
    -----
    The torque columns are the pseudo-inverse of the FRD torque effectiveness, normalized so that a unit roll or
    pitch command moves each motor by ``1/sqrt(2)`` and a unit yaw command by 1 (PX4's normalization of a
    symmetric quad). Roll and pitch have priority: their spread is scaled into [0, 1] and the collective shifted to
    fit; yaw then gets what headroom remains.
    """

    def __init__(self, vehicle: VehicleConfig) -> None:
        span = vehicle.motor_thrust_max_n - vehicle.motor_thrust_min_n
        effectiveness = _FLU_TO_FRD[:, None] * allocation_matrix(vehicle)[1:4] * span  # (3, 4) N m per unit
        mix = np.linalg.pinv(effectiveness)  # (4, 3)
        n = mix.shape[0]
        scale = np.array([
            math.sqrt(float(np.sum(mix[:, 0] ** 2)) / (n / 2.0)),
            math.sqrt(float(np.sum(mix[:, 1] ** 2)) / (n / 2.0)),
            math.sqrt(float(np.sum(mix[:, 2] ** 2)) / n),
        ])
        self.mix = mix / scale  # (4, 3): relative thrust per unit normalized torque
        #: Physical FRD torque (N m) per unit normalized torque command, for reference and tests.
        self.torque_per_unit_n_m = np.diag(effectiveness @ self.mix)

    def allocate(self, collective: float, torque_frd: ArrayLike) -> tuple[Array, bool]:
        """Relative thrust of each motor.

        Parameters
        ----------
        collective : float
            Normalized collective thrust in [0, 1].
        torque_frd : array_like, shape (3,)
            Normalized roll, pitch, yaw torque commands (FRD), nominally in [-1, 1].

        Returns
        -------
        rel_thrust : ndarray, shape (4,)
            In [0, 1], PX4 motor order.
        saturated : bool
            Whether the torque could not be delivered in full (the rate integrators freeze).
        """
        tau = np.clip(np.nan_to_num(np.asarray(torque_frd, dtype=float)), -1.0, 1.0)
        c = float(np.clip(collective, 0.0, 1.0)) if math.isfinite(collective) else 0.0
        rp = self.mix[:, :2] @ tau[:2]
        saturated = False
        spread = float(rp.max() - rp.min())
        if spread > 1.0:
            rp /= spread
            saturated = True
        u = c + rp
        if u.max() > 1.0:
            u -= u.max() - 1.0
            saturated = True
        elif u.min() < 0.0:
            u -= u.min()
            saturated = True
        yaw = self.mix[:, 2] * tau[2]
        k = 1.0
        for ui, yi in zip(u, yaw, strict=True):
            if yi > 1e-12:
                k = min(k, (1.0 - ui) / yi)
            elif yi < -1e-12:
                k = min(k, -ui / yi)
        k = max(k, 0.0)
        if k < 1.0:
            saturated = True
        return np.clip(u + k * yaw, 0.0, 1.0), saturated


@dataclass(frozen=True)
class RateGains:
    """PX4 rate-loop gains per FRD axis (roll, pitch, yaw), each an array of shape (3,)."""

    p: Array
    i: Array
    d: Array
    ff: Array
    k: Array
    int_lim: Array


class RateController:
    """PID body-rate controller in FRD, output normalized torque (like PX4's ``mc_rate_control``).

    ``torque = K (P e + I_int - D d(omega)/dt) + FF omega_sp``, the integral of ``K I e`` bounded by the integrator
    limit and frozen while the mixer saturates or the vehicle is landed.
    """

    def __init__(self) -> None:
        self.integral = np.zeros(3)
        self._prev_rate: Array | None = None

    def reset(self) -> None:
        """Clear the integrators and the derivative memory."""
        self.integral[:] = 0.0
        self._prev_rate = None

    def update(self, rate_sp_frd: Array, rate_frd: Array, dt_s: float, gains: RateGains, *,
               freeze_integral: bool) -> Array:
        """One step of the loop.

        Parameters
        ----------
        rate_sp_frd, rate_frd : ndarray, shape (3,)
            Setpoint and measurement, FRD, rad/s.
        dt_s : float
            Step, s.
        gains : RateGains
        freeze_integral : bool
            Do not integrate this step (saturation, on the ground).

        Returns
        -------
        ndarray, shape (3,)
            Normalized torque command, FRD.
        """
        err = rate_sp_frd - rate_frd
        rate_dot = np.zeros(3) if self._prev_rate is None else (rate_frd - self._prev_rate) / dt_s
        self._prev_rate = rate_frd.copy()
        out = gains.k * (gains.p * err - gains.d * rate_dot) + self.integral + gains.ff * rate_sp_frd
        if not freeze_integral:
            self.integral = np.clip(self.integral + gains.k * gains.i * err * dt_s, -gains.int_lim, gains.int_lim)
        return out


def attitude_rates_frd(q_enu_flu: Array, q_sp_enu_flu: Array, gains_rpy: Array, rate_max_rad_s: Array,
                       yaw_rate_ff_frd: float = 0.0) -> Array:
    """Body-rate setpoint that turns the attitude towards the setpoint (quaternion error, P control).

    Parameters
    ----------
    q_enu_flu, q_sp_enu_flu : ndarray, shape (4,)
        Current and desired attitude, FLU -> ENU.
    gains_rpy : ndarray, shape (3,)
        ``MC_ROLL_P``, ``MC_PITCH_P``, ``MC_YAW_P``, 1/s.
    rate_max_rad_s : ndarray, shape (3,)
        Rate limits per axis, rad/s.
    yaw_rate_ff_frd : float
        Yaw-rate feed-forward (FRD), rad/s.

    Returns
    -------
    ndarray, shape (3,)
        Rate setpoint, FRD, rad/s.
    """
    q_err = frames.quat_multiply(frames.quat_conjugate(q_enu_flu), q_sp_enu_flu)  # body-frame error
    if q_err[0] < 0.0:
        q_err = -q_err
    rates_flu = 2.0 * gains_rpy * q_err[1:4]
    rates_frd = frames.flu_to_frd(rates_flu)
    rates_frd[2] += yaw_rate_ff_frd
    return np.clip(rates_frd, -rate_max_rad_s, rate_max_rad_s)


@dataclass(frozen=True)
class PositionGains:
    """Position-loop settings (PX4 ``MPC_*`` in SI units)."""

    pos_p: Array  # (3,) 1/s, [xy, xy, z]
    vel_p: Array  # (3,) 1/s
    vel_max_xy_m_s: float
    vel_max_up_m_s: float
    vel_max_down_m_s: float
    tilt_max_rad: float
    hover_thrust: float


def position_control(pos_enu_m: Array, vel_enu_m_s: Array, pos_sp_enu_m: Array | None,
                     vel_ff_enu_m_s: Array | None, acc_ff_enu_m_s2: Array | None, yaw_sp_enu_rad: float,
                     gains: PositionGains) -> tuple[float, Array]:
    """Cascaded P position / P velocity control to a collective and an attitude setpoint.

    Parameters
    ----------
    pos_enu_m, vel_enu_m_s : ndarray, shape (3,)
        Estimated position and velocity, ENU.
    pos_sp_enu_m : ndarray, shape (3,) or None
        Position setpoint (``None``: velocity control only).
    vel_ff_enu_m_s, acc_ff_enu_m_s2 : ndarray, shape (3,) or None
        Velocity setpoint / feed-forward and acceleration feed-forward, ENU.
    yaw_sp_enu_rad : float
        Heading setpoint, ENU (about +z from east).
    gains : PositionGains

    Returns
    -------
    collective : float
        Normalized collective in [0, 1].
    q_sp_enu_flu : ndarray, shape (4,)
        Attitude setpoint, FLU -> ENU.
    """
    vel_sp = np.zeros(3) if vel_ff_enu_m_s is None else np.array(vel_ff_enu_m_s, dtype=float)
    if pos_sp_enu_m is not None:
        vel_sp = vel_sp + gains.pos_p * (pos_sp_enu_m - pos_enu_m)
    speed_xy = math.hypot(vel_sp[0], vel_sp[1])
    if speed_xy > gains.vel_max_xy_m_s:
        vel_sp[0:2] *= gains.vel_max_xy_m_s / speed_xy
    vel_sp[2] = float(np.clip(vel_sp[2], -gains.vel_max_down_m_s, gains.vel_max_up_m_s))
    acc_sp = gains.vel_p * (vel_sp - vel_enu_m_s)
    if acc_ff_enu_m_s2 is not None:
        acc_sp = acc_sp + acc_ff_enu_m_s2
    # Thrust vector in units of normalized collective (hover_thrust balances g).
    thrust = gains.hover_thrust * (acc_sp + np.array([0.0, 0.0, GRAVITY_M_S2])) / GRAVITY_M_S2
    thrust[2] = max(thrust[2], 0.1 * gains.hover_thrust)
    horizontal = math.hypot(thrust[0], thrust[1])
    max_horizontal = thrust[2] * math.tan(gains.tilt_max_rad)
    if horizontal > max_horizontal:
        thrust[0:2] *= max_horizontal / horizontal
    collective = float(np.clip(np.linalg.norm(thrust), 0.0, 1.0))
    body_z = thrust / np.linalg.norm(thrust)
    heading = np.array([math.cos(yaw_sp_enu_rad), math.sin(yaw_sp_enu_rad), 0.0])
    body_y = np.cross(body_z, heading)
    body_y /= np.linalg.norm(body_y)
    body_x = np.cross(body_y, body_z)
    q_sp = frames.rotmat_to_quat(np.column_stack([body_x, body_y, body_z]))
    return collective, q_sp

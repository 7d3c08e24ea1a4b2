"""What the emulated PX4 reports, in NED/FRD: pure functions from the true ENU/FLU state to MAVLink messages.

The conversions go through :mod:`flightstack.frames` only. Each ``*_message`` function returns a pymavlink
message object built with a :class:`~flightstack.comms.mavlink.MavlinkCodec`'s encoder, ready for
``codec.encode``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from flightstack import frames
from flightstack.comms.mavlink import MavlinkCodec, mav
from flightstack.model.quadrotor import GRAVITY_M_S2

Array = NDArray[np.float64]

#: Earth magnetic field at the PX4 SITL default home (Zurich), NED, gauss (approximate).
MAG_FIELD_NED_GAUSS = np.array([0.21, 0.01, 0.43])
_SEA_LEVEL_PA = 101325.0


@dataclass(frozen=True)
class ImuNoise:
    """Standard deviations of the simulated sensors (white noise per sample).

    Attributes
    ----------
    accel_m_s2, gyro_rad_s, mag_gauss, baro_pa : float
    """

    accel_m_s2: float = 0.05
    gyro_rad_s: float = 0.005
    mag_gauss: float = 0.003
    baro_pa: float = 3.0


def position_velocity_ned(state: Array) -> tuple[Array, Array]:
    """Position (m) and velocity (m/s) in NED of a state ``[p, v, q, omega]`` (ENU/FLU), each shape (3,)."""
    return frames.enu_to_ned(state[0:3]), frames.enu_to_ned(state[3:6])


def attitude_ned_frd(state: Array) -> tuple[Array, Array, Array]:
    """Attitude as PX4 reports it.

    Parameters
    ----------
    state : ndarray, shape (13,)
        ENU/FLU state.

    Returns
    -------
    q_ned_frd : ndarray, shape (4,)
        FRD -> NED quaternion ``[w, x, y, z]``.
    euler_ned_rad : ndarray, shape (3,)
        Roll, pitch, yaw of that quaternion (yaw clockwise from north).
    rates_frd_rad_s : ndarray, shape (3,)
        Body rates, FRD.
    """
    q = frames.quat_enu_flu_to_ned_frd(state[6:10])
    return q, frames.quat_to_euler(q), frames.flu_to_frd(state[10:13])


def specific_force_frd(state: Array, acc_enu_m_s2: Array) -> Array:
    """What an accelerometer measures (acceleration minus gravity) in FRD, m/s^2, shape (3,)."""
    rot = frames.quat_to_rotmat(state[6:10])  # FLU -> ENU
    f_flu = rot.T @ (np.asarray(acc_enu_m_s2, dtype=float) + np.array([0.0, 0.0, GRAVITY_M_S2]))
    return frames.flu_to_frd(f_flu)


def pressure_pa(altitude_amsl_m: float) -> float:
    """International standard atmosphere pressure at an altitude, Pa."""
    return _SEA_LEVEL_PA * (1.0 - 2.25577e-5 * altitude_amsl_m) ** 5.25588


def local_position_ned_message(codec: MavlinkCodec, t_s: float, state: Array) -> Any:
    """``LOCAL_POSITION_NED`` (#32)."""
    p, v = position_velocity_ned(state)
    return codec.mav.local_position_ned_encode(_ms(t_s), *map(float, p), *map(float, v))


def attitude_message(codec: MavlinkCodec, t_s: float, state: Array) -> Any:
    """``ATTITUDE`` (#30): roll, pitch, yaw (NED) and FRD rates."""
    _, euler, rates = attitude_ned_frd(state)
    return codec.mav.attitude_encode(_ms(t_s), *map(float, euler), *map(float, rates))


def attitude_quaternion_message(codec: MavlinkCodec, t_s: float, state: Array) -> Any:
    """``ATTITUDE_QUATERNION`` (#31): FRD -> NED quaternion and FRD rates."""
    q, _, rates = attitude_ned_frd(state)
    return codec.mav.attitude_quaternion_encode(_ms(t_s), *map(float, q), *map(float, rates))


def odometry_message(codec: MavlinkCodec, t_s: float, state: Array) -> Any:
    """``ODOMETRY`` (#331) as PX4 sends it: pose in LOCAL_NED, velocity in BODY_FRD, estimator AUTOPILOT."""
    p, v_ned = position_velocity_ned(state)
    q, _, rates = attitude_ned_frd(state)
    v_frd = frames.quat_to_rotmat(q).T @ v_ned
    unknown_cov = [math.nan] + [0.0] * 20
    return codec.mav.odometry_encode(
        _us(t_s), mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_BODY_FRD, *map(float, p), [float(c) for c in q],
        *map(float, v_frd), *map(float, rates), unknown_cov, unknown_cov, 0, mav.MAV_ESTIMATOR_TYPE_AUTOPILOT, 100)


def highres_imu_message(codec: MavlinkCodec, t_s: float, state: Array, acc_enu_m_s2: Array, altitude_amsl_m: float,
                        noise: ImuNoise, rng: np.random.Generator) -> Any:
    """``HIGHRES_IMU`` (#105): accelerometer, gyroscope, magnetometer and barometer in FRD with white noise."""
    white = rng.standard_normal(10)  # one draw per sample: accelerometer, gyroscope, magnetometer (3 each), baro
    accel = specific_force_frd(state, acc_enu_m_s2) + noise.accel_m_s2 * white[0:3]
    gyro = frames.flu_to_frd(state[10:13]) + noise.gyro_rad_s * white[3:6]
    q = frames.quat_enu_flu_to_ned_frd(state[6:10])
    mag = frames.quat_to_rotmat(q).T @ MAG_FIELD_NED_GAUSS + noise.mag_gauss * white[6:9]
    pressure = pressure_pa(altitude_amsl_m) + noise.baro_pa * float(white[9])
    fields = 0x1BFF  # acc, gyro, mag (bits 0-8), abs pressure (9), pressure alt (11), temperature (12)
    return codec.mav.highres_imu_encode(_us(t_s), *map(float, accel), *map(float, gyro), *map(float, mag),
                                        pressure / 100.0, 0.0, float(altitude_amsl_m), 25.0, fields)


def _ms(t_s: float) -> int:
    return int(max(0.0, t_s) * 1000.0) & 0xFFFFFFFF


def _us(t_s: float) -> int:
    return int(max(0.0, t_s) * 1e6)

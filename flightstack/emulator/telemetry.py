"""What the emulated PX4 reports, in NED/FRD: pure functions from the true ENU/FLU state to MAVLink messages.

The conversions go through :mod:`flightstack.frames` only. Each ``*_message`` function returns a pymavlink
message object built with a :class:`~flightstack.comms.mavlink.MavlinkCodec`'s encoder, ready for
``codec.encode``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from flightstack import frames
from flightstack.comms.mavlink import UNKNOWN_COVARIANCE, MavlinkCodec, mav
from flightstack.model.quadrotor import GRAVITY_M_S2

Array = NDArray[np.float64]

#: Earth magnetic field at the PX4 SITL default home (Zurich), NED, gauss (approximate).
MAG_FIELD_NED_GAUSS = np.array([0.21, 0.01, 0.43])
_SEA_LEVEL_PA = 101325.0


def next_due_s(due_s: float, interval_s: float, now_s: float) -> float:
    """When a stream sent (or a frame taken) at ``now_s`` for its instant ``due_s`` is due next, s: the first
    instant ``due_s + k interval_s`` (``k >= 1``) after ``now_s``, so that a stream whose instants a longer batch
    skipped resumes on its own grid, never off it; infinite for a stream switched off (``interval_s`` infinite)."""
    if not math.isfinite(interval_s):
        return math.inf
    skipped = max(0, math.floor((now_s - due_s) / interval_s + 1e-9))
    return due_s + (skipped + 1) * interval_s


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


class Px4View(NamedTuple):
    """One true state as PX4 reports it (plain floats: the messages of one tick are built from one view).

    Attributes
    ----------
    pos_ned_m, vel_ned_m_s : tuple of 3 float
        Position (m) and velocity (m/s), NED.
    q_ned_frd : tuple of 4 float
        FRD -> NED quaternion ``[w, x, y, z]`` (``w >= 0``).
    euler_ned_rad : tuple of 3 float
        Roll, pitch, yaw of that quaternion (yaw clockwise from north).
    rates_frd_rad_s : tuple of 3 float
        Body rates, FRD.
    q_enu_flu : tuple of 4 float
        The state's own FLU -> ENU quaternion.
    """

    pos_ned_m: tuple[float, ...]
    vel_ned_m_s: tuple[float, ...]
    q_ned_frd: tuple[float, ...]
    euler_ned_rad: tuple[float, ...]
    rates_frd_rad_s: tuple[float, ...]
    q_enu_flu: tuple[float, ...]


def px4_view(state: Array) -> Px4View:
    """The NED/FRD view of a state ``[p, v, q, omega]`` (ENU/FLU), shape (13,)."""
    pos, vel, q, rates = frames.state_enu_flu_to_ned_frd(state)
    return Px4View(pos, vel, q, frames.euler_of_quat(q), rates, tuple(state[6:10].tolist()))


def specific_force_frd(state: Array, acc_enu_m_s2: Array) -> Array:
    """What an accelerometer measures (acceleration minus gravity) in FRD, m/s^2, shape (3,)."""
    return np.array(_specific_force_frd(state[6:10], acc_enu_m_s2))


def _specific_force_frd(q_enu_flu: Any, acc_enu_m_s2: Array) -> tuple[float, float, float]:
    ax, ay, az = acc_enu_m_s2.tolist()
    fx, fy, fz = frames.quat_rotate_inverse(q_enu_flu, (ax, ay, az + GRAVITY_M_S2))
    return fx, -fy, -fz  # FLU -> FRD


def pressure_pa(altitude_amsl_m: float) -> float:
    """International standard atmosphere pressure at an altitude, Pa."""
    return _SEA_LEVEL_PA * (1.0 - 2.25577e-5 * altitude_amsl_m) ** 5.25588


def local_position_ned_message(codec: MavlinkCodec, t_s: float, view: Px4View) -> Any:
    """``LOCAL_POSITION_NED`` (#32)."""
    return codec.mav.local_position_ned_encode(_ms(t_s), *view.pos_ned_m, *view.vel_ned_m_s)


def attitude_message(codec: MavlinkCodec, t_s: float, view: Px4View) -> Any:
    """``ATTITUDE`` (#30): roll, pitch, yaw (NED) and FRD rates."""
    return codec.mav.attitude_encode(_ms(t_s), *view.euler_ned_rad, *view.rates_frd_rad_s)


def attitude_quaternion_message(codec: MavlinkCodec, t_s: float, view: Px4View) -> Any:
    """``ATTITUDE_QUATERNION`` (#31): FRD -> NED quaternion and FRD rates."""
    return codec.mav.attitude_quaternion_encode(_ms(t_s), *view.q_ned_frd, *view.rates_frd_rad_s)


def odometry_message(codec: MavlinkCodec, t_s: float, view: Px4View) -> Any:
    """``ODOMETRY`` (#331) as PX4 sends it: pose in LOCAL_NED, velocity in BODY_FRD, estimator AUTOPILOT."""
    v_frd = frames.quat_rotate_inverse(view.q_ned_frd, view.vel_ned_m_s)
    return codec.mav.odometry_encode(
        _us(t_s), mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_BODY_FRD, *view.pos_ned_m, list(view.q_ned_frd), *v_frd,
        *view.rates_frd_rad_s, UNKNOWN_COVARIANCE, UNKNOWN_COVARIANCE, 0, mav.MAV_ESTIMATOR_TYPE_AUTOPILOT, 100)


def highres_imu_message(codec: MavlinkCodec, t_s: float, view: Px4View, acc_enu_m_s2: Array, altitude_amsl_m: float,
                        noise: ImuNoise, rng: np.random.Generator) -> Any:
    """``HIGHRES_IMU`` (#105): accelerometer, gyroscope, magnetometer and barometer in FRD with white noise."""
    white = rng.standard_normal(10).tolist()  # one draw per sample: accelerometer, gyroscope, magnetometer, baro
    fx, fy, fz = _specific_force_frd(view.q_enu_flu, acc_enu_m_s2)
    p, q, r = view.rates_frd_rad_s
    mx, my, mz = frames.quat_rotate_inverse(view.q_ned_frd, MAG_FIELD_NED_GAUSS)
    na, ng, nm = noise.accel_m_s2, noise.gyro_rad_s, noise.mag_gauss
    pressure = pressure_pa(altitude_amsl_m) + noise.baro_pa * white[9]
    fields = 0x1BFF  # acc, gyro, mag (bits 0-8), abs pressure (9), pressure alt (11), temperature (12)
    return codec.mav.highres_imu_encode(_us(t_s), fx + na * white[0], fy + na * white[1], fz + na * white[2],
                                        p + ng * white[3], q + ng * white[4], r + ng * white[5],
                                        mx + nm * white[6], my + nm * white[7], mz + nm * white[8],
                                        pressure / 100.0, 0.0, float(altitude_amsl_m), 25.0, fields)


def _ms(t_s: float) -> int:
    return int(max(0.0, t_s) * 1000.0) & 0xFFFFFFFF


def _us(t_s: float) -> int:
    return int(max(0.0, t_s) * 1e6)

"""What PX4 makes of an offboard setpoint message: the :class:`~flightstack.emulator.autopilot.Setpoint` it flies,
or why it drops the message.

Each function takes one decoded message (MAVLink frames: NED world, FRD body) and returns either a setpoint in the
autopilot's frames (ENU/FLU, through :mod:`flightstack.frames`) or a :class:`Dropped` naming the counter it goes to;
checking the target ids and counting are the vehicle's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from flightstack import frames
from flightstack.comms.mavlink import mav
from flightstack.emulator import telemetry
from flightstack.emulator.autopilot import (
    KIND_ACTUATOR,
    KIND_ATTITUDE,
    KIND_BODY_RATE,
    KIND_POSITION,
    KIND_VELOCITY,
    Setpoint,
)

__all__ = ["Dropped", "actuator_target_setpoint", "attitude_target_setpoint", "position_target_setpoint"]

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Dropped:
    """A setpoint message PX4 would not fly.

    Attributes
    ----------
    counter : str
        The vehicle counter it is counted in.
    warning : str
        Said once per ``warning_key`` in the log (empty: nothing said).
    warning_key : str
    """

    counter: str
    warning: str = ""
    warning_key: str = ""


def attitude_target_setpoint(msg: Any, now_s: float, *, thrust_used: bool) -> Setpoint | Dropped:
    """``SET_ATTITUDE_TARGET``: body rates (FRD) or an attitude (FRD -> NED) with a collective thrust.

    Parameters
    ----------
    msg : pymavlink message
    now_s : float
        World time of its arrival, s.
    thrust_used : bool
        Whether the vehicle type takes the thrust field (multicopters); otherwise the thrust is 0.

    Returns
    -------
    Setpoint or Dropped
        ``setpoints_empty`` when the mask ignores both rates and attitude, ``setpoints_invalid`` when a used field
        is not finite (or the quaternion is far from unit length).
    """
    mask = int(msg.type_mask)
    use_attitude = not mask & 128
    use_rates = not mask & 1 and not mask & 2
    if not (use_attitude or use_rates):
        return Dropped("setpoints_empty")
    thrust = float(msg.thrust) if not mask & 64 and thrust_used else 0.0
    yaw_rate = 0.0 if mask & 4 else float(msg.body_yaw_rate)
    rates = np.array([msg.body_roll_rate, msg.body_pitch_rate, yaw_rate], dtype=float)
    if not math.isfinite(thrust):
        return Dropped("setpoints_invalid")
    thrust = min(max(thrust, 0.0), 1.0)
    if use_attitude:
        q = np.array(msg.q, dtype=float)
        norm = float(np.linalg.norm(q)) if np.isfinite(q).all() else 0.0
        if norm < 0.5 or not math.isfinite(rates[2]):
            return Dropped("setpoints_invalid")
        return Setpoint(KIND_ATTITUDE, now_s, rates_frd=np.array([0.0, 0.0, rates[2]]), thrust=thrust,
                        q_enu_flu=frames.quat_ned_frd_to_enu_flu(q / norm))
    if not np.isfinite(rates).all():
        return Dropped("setpoints_invalid")
    return Setpoint(KIND_BODY_RATE, now_s, rates_frd=rates, thrust=thrust)


def position_target_setpoint(msg: Any, now_s: float, state: Array) -> Setpoint | Dropped:
    """``SET_POSITION_TARGET_LOCAL_NED``: position, velocity and acceleration (each used unless masked), heading.

    Parameters
    ----------
    msg : pymavlink message
    now_s : float
        World time of its arrival, s.
    state : ndarray, shape (13,)
        The vehicle's state (ENU/FLU): its heading turns ``MAV_FRAME_BODY_NED`` vectors into the local frame.

    Returns
    -------
    Setpoint or Dropped
        ``setpoints_rejected_frame`` for frames other than LOCAL_NED and BODY_NED or a FORCE_SET mask (with a
        warning), ``setpoints_empty`` when every vector is masked, ``setpoints_invalid`` when a used one is not
        finite.
    """
    mask = int(msg.type_mask)
    frame = int(msg.coordinate_frame)
    if frame not in (mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_BODY_NED) or mask & 512:
        return Dropped("setpoints_rejected_frame", f"SET_POSITION_TARGET_LOCAL_NED frame {frame} / mask {mask} "
                       "rejected (PX4 takes LOCAL_NED and BODY_NED, no FORCE_SET)", f"frame{frame}")
    use_pos = not mask & 0b111 and frame == mav.MAV_FRAME_LOCAL_NED
    use_vel = not mask & 0b111000
    use_acc = not mask & 0b111000000
    pos = np.array([msg.x, msg.y, msg.z], dtype=float)
    vel = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
    acc = np.array([msg.afx, msg.afy, msg.afz], dtype=float)
    used = [v for v, ok in ((pos, use_pos), (vel, use_vel), (acc, use_acc)) if ok]
    if not used:
        return Dropped("setpoints_empty")
    if not all(np.isfinite(v).all() for v in used):
        return Dropped("setpoints_invalid")
    if frame == mav.MAV_FRAME_BODY_NED:
        yaw_ned = telemetry.px4_view(state).euler_ned_rad[2]
        c, s = math.cos(yaw_ned), math.sin(yaw_ned)
        vel = np.array([c * vel[0] - s * vel[1], s * vel[0] + c * vel[1], vel[2]])
        q_ned = frames.quat_enu_flu_to_ned_frd(state[6:10])
        acc = frames.quat_to_rotmat(q_ned) @ acc
    yaw = None if mask & 1024 or not math.isfinite(msg.yaw) else float(frames.yaw_enu_to_ned(msg.yaw))
    yaw_rate = None if mask & 2048 or not math.isfinite(msg.yaw_rate) else -float(msg.yaw_rate)
    return Setpoint(KIND_POSITION if use_pos else KIND_VELOCITY, now_s,
                    pos_enu_m=frames.ned_to_enu(pos) if use_pos else None,
                    vel_enu_m_s=frames.ned_to_enu(vel) if use_vel else None,
                    acc_enu_m_s2=frames.ned_to_enu(acc) if use_acc else None,
                    yaw_enu_rad=yaw, yaw_rate_enu_rad_s=yaw_rate)


def actuator_target_setpoint(msg: Any, now_s: float) -> Setpoint:
    """``SET_ACTUATOR_CONTROL_TARGET`` group 0: the first four controls as relative motor thrusts (non-finite ones
    as 0, all clipped to [0, 1])."""
    controls = np.array(msg.controls[0:4], dtype=float)
    return Setpoint(KIND_ACTUATOR, now_s, rel_thrust=np.clip(np.nan_to_num(controls), 0.0, 1.0))

"""The autopilot's status messages, from its flight logic (not from the rigid body, see
:mod:`flightstack.emulator.telemetry`): HEARTBEAT, SYS_STATUS, HOME_POSITION and AUTOPILOT_VERSION, as PX4 sends
them. Each function returns a pymavlink message built with a codec's encoder, ready for ``codec.encode``."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from flightstack import frames
from flightstack.comms.mavlink import MavlinkCodec, mav, px4_custom_mode
from flightstack.emulator.autopilot import Autopilot

__all__ = ["GlobalOrigin", "autopilot_version_message", "heartbeat_message", "home_position_message",
           "sys_status_message"]

_SENSORS_ALWAYS = (mav.MAV_SYS_STATUS_SENSOR_3D_GYRO | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                   | mav.MAV_SYS_STATUS_SENSOR_3D_MAG | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
                   | mav.MAV_SYS_STATUS_AHRS | mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)
_CAPABILITIES = (mav.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                 | mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                 | mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                 | mav.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                 | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED | mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
_FLIGHT_SW_VERSION = 1 << 24 | 15 << 16 | 0 << 8 | 255  # reports PX4 v1.15.0 (official)


@dataclass(frozen=True)
class GlobalOrigin:
    """Where the local frame's origin is on Earth (for HOME_POSITION), PX4 SITL's default home.

    Attributes
    ----------
    lat_deg, lon_deg, alt_amsl_m : float
    """

    lat_deg: float = 47.397742
    lon_deg: float = 8.545594
    alt_amsl_m: float = 488.0


def heartbeat_message(codec: MavlinkCodec, autopilot: Autopilot, mav_type: int) -> Any:
    """The HEARTBEAT PX4 sends: armed flag, mode (``custom_mode``) and system state of ``autopilot``."""
    ap = autopilot
    base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_STABILIZE_ENABLED
    if ap.mode[0] == 4:
        base |= mav.MAV_MODE_FLAG_AUTO_ENABLED | mav.MAV_MODE_FLAG_GUIDED_ENABLED
    if ap.armed:
        base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
    if ap.terminated:
        status = mav.MAV_STATE_FLIGHT_TERMINATION
    elif not ap.armed:
        status = mav.MAV_STATE_STANDBY
    else:
        status = mav.MAV_STATE_CRITICAL if ap.failsafe else mav.MAV_STATE_ACTIVE
    return codec.mav.heartbeat_encode(mav_type, mav.MAV_AUTOPILOT_PX4, base, px4_custom_mode(*ap.mode), status, 3)


def sys_status_message(codec: MavlinkCodec, autopilot: Autopilot, now_s: float, vision_timeout_s: float) -> Any:
    """SYS_STATUS at world time ``now_s``: the sensors present and healthy (vision while it arrives, healthy while
    it was fused within ``vision_timeout_s``; GPS unless vision is required) and the pre-arm check."""
    ap = autopilot
    present = _SENSORS_ALWAYS
    healthy = _SENSORS_ALWAYS
    if not ap.require_vision:
        present |= mav.MAV_SYS_STATUS_SENSOR_GPS
        healthy |= mav.MAV_SYS_STATUS_SENSOR_GPS
    if now_s - ap.vision.last_received_s < 1.0:
        present |= mav.MAV_SYS_STATUS_SENSOR_VISION_POSITION
        if now_s - ap.vision.last_fused_s <= vision_timeout_s:
            healthy |= mav.MAV_SYS_STATUS_SENSOR_VISION_POSITION
    present |= mav.MAV_SYS_STATUS_PREARM_CHECK
    if ap.armed or ap.can_arm(now_s)[0]:
        healthy |= mav.MAV_SYS_STATUS_PREARM_CHECK
    return codec.mav.sys_status_encode(present, present, healthy, 200, 16200, -1, 100, 0, 0, 0, 0, 0, 0)


def home_position_message(codec: MavlinkCodec, autopilot: Autopilot, origin: GlobalOrigin, now_s: float) -> Any:
    """HOME_POSITION: the autopilot's home (local NED and, from ``origin``, global) with its heading."""
    ap = autopilot
    p_ned = frames.enu_to_ned(ap.home_enu_m)
    lat = origin.lat_deg + float(p_ned[0]) / 6378137.0 * 180.0 / math.pi
    lon = origin.lon_deg + float(p_ned[1]) / (6378137.0 * math.cos(math.radians(origin.lat_deg))) * 180.0 / math.pi
    alt = origin.alt_amsl_m - float(p_ned[2])
    q = frames.quat_enu_flu_to_ned_frd(frames.quat_from_euler(0.0, 0.0, ap.home_yaw_rad))
    return codec.mav.home_position_encode(int(lat * 1e7), int(lon * 1e7), int(alt * 1000), *map(float, p_ned),
                                          [float(c) for c in q], 0.0, 0.0, 0.0, int(now_s * 1e6))


def autopilot_version_message(codec: MavlinkCodec, system_id: int) -> Any:
    """AUTOPILOT_VERSION: PX4 v1.15.0's capabilities (MAVLink 2, offboard setpoints, bytewise parameters)."""
    return codec.mav.autopilot_version_encode(
        _CAPABILITIES, _FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, system_id)

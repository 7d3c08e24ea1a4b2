"""The NMPC's motor thrusts as PX4 offboard setpoints, and the mocap pose as PX4 vision input.

Two setpoint kinds (see ``notes/px4_mavlink_facts.md`` section 1):

- **Attitude rate + collective thrust** (``SET_ATTITUDE_TARGET``, ``type_mask = 128``: attitude ignored, body
  rates and thrust used), what current PX4 accepts over MAVLink. PX4's rate controller sits between the setpoint
  and the motors, so the four thrusts cannot be sent as such: the body-rate setpoint is the NMPC's *predicted*
  angular velocity a short ``lookahead_s`` ahead (the plan's thrusts are constant over its first interval, so the
  body rate is linear in time there and is interpolated between nodes 0 and 1), converted FLU -> FRD; the
  collective is the relative thrust that makes the mean motor thrust what the NMPC asked for.
- While the NMPC's braking fallback flies (its plan has no body rates), an **attitude + thrust** setpoint
  (``SET_ATTITUDE_TARGET``, ``type_mask = 7``) hands PX4's attitude controller the fallback's attitude
  (:func:`setpoint_thrusts`). In actuator mode no attitude controller sits behind the setpoint: the fallback's own
  per-motor thrusts, which carry its attitude controller's torques, go to the motors.
- **Actuator** (``SET_ACTUATOR_CONTROL_TARGET``, group 0, controls 0..3 in PX4 motor order): one relative
  thrust per motor, for autopilots that still accept it (PX4 <= v1.13; the emulator with ``--legacy-actuator``).

Relative thrust from newtons goes through :func:`flightstack.model.motors.rel_thrust_for_thrust`: PX4 inverts its
``THR_MDL_FAC`` curve, the propulsion follows the vehicle's true curve (the vehicle file's
``thrust_model_factor``) and ``motor_thrust_max_n``; the autopilot's ``THR_MDL_FAC`` is read from it at start-up,
so a mismatch between the two is compensated (and reported by the bridge).

Vision input: each mocap pose goes to PX4 as ``ODOMETRY`` with ``estimator_type = VISION`` (routed to
``vehicle_visual_odometry``, which EKF2 fuses; ``ATT_POS_MOCAP`` and ``estimator_type = MOCAP`` are not fused),
pose in ``MAV_FRAME_LOCAL_NED``, FRD -> NED quaternion, velocity unknown (NaN).
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flightstack import frames
from flightstack.comms.mavlink import UNKNOWN_COVARIANCE, MavlinkCodec, mav
from flightstack.config import ConfigError, VehicleConfig
from flightstack.model.motors import rel_thrust_for_thrust

__all__ = [
    "ATTITUDE_TYPE_MASK",
    "RATE_TYPE_MASK",
    "SETPOINT_MODES",
    "SetpointConverter",
    "actuator_message",
    "attitude_message",
    "attitude_rate_message",
    "body_rates_frd",
    "setpoint_thrusts",
    "vision_odometry_message",
]

Array = NDArray[np.float64]

#: ``SET_ATTITUDE_TARGET`` type mask of a body-rate setpoint: attitude ignored (bit 128); rates and thrust used.
RATE_TYPE_MASK = 128
#: ``SET_ATTITUDE_TARGET`` type mask of an attitude setpoint: the three body rates ignored (bits 1, 2, 4).
ATTITUDE_TYPE_MASK = 7
#: The setpoint kinds the bridge can send.
SETPOINT_MODES = ("rate", "actuator")


def body_rates_frd(predicted_states: ArrayLike, node_dt_s: float, lookahead_s: float) -> Array:
    """Body-rate setpoint (FRD, rad/s) from the NMPC's plan.

    Parameters
    ----------
    predicted_states : array_like, shape (N + 1, 13)
        The plan (node 0 is the measured state), ENU/FLU.
    node_dt_s : float
        Time between nodes, s.
    lookahead_s : float
        How far ahead of node 0 the rate is taken, s (clipped to ``[0, node_dt_s]``).

    Returns
    -------
    ndarray, shape (3,)
        ``omega`` at ``lookahead_s``, FRD.
    """
    plan = np.asarray(predicted_states, dtype=float)
    w = min(max(lookahead_s / node_dt_s, 0.0), 1.0) if node_dt_s > 0 else 0.0
    omega_flu = (1.0 - w) * plan[0, 10:13] + w * plan[1, 10:13]
    return frames.flu_to_frd(omega_flu)


@dataclass(frozen=True)
class SetpointConverter:
    """Motor thrusts (N) -> PX4 relative thrusts for one vehicle and autopilot.

    Attributes
    ----------
    vehicle : VehicleConfig
        Motor thrust range and true thrust-curve factor.
    param_factor : float
        The autopilot's ``THR_MDL_FAC``.
    """

    vehicle: VehicleConfig
    param_factor: float

    def __post_init__(self) -> None:
        if not (isinstance(self.param_factor, (int, float)) and 0.0 <= self.param_factor <= 1.0):
            raise ConfigError("out of range", key_path="THR_MDL_FAC", value=self.param_factor, allowed="0..1")

    def _rel(self, thrust_n: ArrayLike) -> Array | float:
        v = self.vehicle
        return rel_thrust_for_thrust(thrust_n, param_factor=self.param_factor, true_factor=v.thrust_model_factor,
                                     thrust_min_n=v.motor_thrust_min_n, thrust_max_n=v.motor_thrust_max_n)

    def collective(self, thrusts_n: ArrayLike) -> float:
        """Normalized collective thrust in [0, 1] whose per-motor share gives the mean of ``thrusts_n`` (4,)."""
        values = np.asarray(thrusts_n, dtype=float).reshape(-1).tolist()
        # NaN counts as 0 N and an infinite thrust as the largest finite one (np.nan_to_num), in plain floats: this
        # runs once per setpoint.
        total_n = 0.0
        for t in values:  # in order, as NumPy sums a few numbers (the builtin sum compensates from Python 3.12 on)
            total_n += 0.0 if t != t else min(max(t, -sys.float_info.max), sys.float_info.max)
        return float(self._rel(total_n / len(values)))

    def motor_commands(self, thrusts_n: ArrayLike) -> Array:
        """Relative thrust command per motor in [0, 1], PX4 motor order, shape (4,)."""
        return self._rel(np.nan_to_num(np.asarray(thrusts_n, dtype=float).reshape(4), nan=0.0))


def setpoint_thrusts(thrusts_n: ArrayLike, attitude_target_wxyz: ArrayLike | None, collective_n: float | None,
                     setpoint_mode: str) -> tuple[Array, Array | None]:
    """What a control output becomes for the setpoint: the per-motor thrusts and, if any, an attitude setpoint.

    Parameters
    ----------
    thrusts_n : array_like, shape (4,)
        The controller's motor thrusts, N (PX4 motor order).
    attitude_target_wxyz : array_like, shape (4,), or None
        The braking fallback's attitude target (FLU -> ENU), ``None`` for an NMPC plan.
    collective_n : float or None
        The total thrust that goes with the attitude target, N.
    setpoint_mode : str
        ``"rate"`` or ``"actuator"`` (:data:`SETPOINT_MODES`).

    Returns
    -------
    thrusts_n : ndarray, shape (4,)
        In rate mode with an attitude target, an even split of ``collective_n`` (the attitude setpoint's collective
        thrust, unclipped by the motor limits); otherwise ``thrusts_n``.
    attitude_wxyz : ndarray, shape (4,), or None
        The attitude for an attitude setpoint (rate mode only).
    """
    thrusts = np.asarray(thrusts_n, dtype=float).reshape(4)
    if setpoint_mode == "rate" and attitude_target_wxyz is not None and collective_n is not None:
        return np.full(4, float(collective_n) / 4.0), np.asarray(attitude_target_wxyz, dtype=float).reshape(4)
    return thrusts, None


def attitude_rate_message(codec: MavlinkCodec, *, time_boot_ms: int, target_system: int, rates_frd_rad_s: ArrayLike,
                          thrust: float) -> Any:
    """``SET_ATTITUDE_TARGET`` with body rates (FRD, rad/s) and a normalized collective thrust in [0, 1]."""
    r = np.asarray(rates_frd_rad_s, dtype=float)
    return codec.mav.set_attitude_target_encode(int(time_boot_ms) & 0xFFFFFFFF, int(target_system), 1,
                                                RATE_TYPE_MASK, [1.0, 0.0, 0.0, 0.0], float(r[0]), float(r[1]),
                                                float(r[2]), min(max(float(thrust), 0.0), 1.0))


def attitude_message(codec: MavlinkCodec, *, time_boot_ms: int, target_system: int, q_enu_flu_wxyz: ArrayLike,
                     thrust: float) -> Any:
    """``SET_ATTITUDE_TARGET`` with an attitude (given FLU -> ENU, sent FRD -> NED) and a normalized thrust.

    Used while the NMPC's braking fallback flies: its plan has no body rates to follow, PX4's attitude controller
    steers to the fallback's attitude instead.
    """
    q = frames.quat_enu_flu_to_ned_frd(q_enu_flu_wxyz)
    return codec.mav.set_attitude_target_encode(int(time_boot_ms) & 0xFFFFFFFF, int(target_system), 1,
                                                ATTITUDE_TYPE_MASK, [float(c) for c in q], 0.0, 0.0, 0.0,
                                                min(max(float(thrust), 0.0), 1.0))


def actuator_message(codec: MavlinkCodec, *, time_usec: int, target_system: int, motor_commands: ArrayLike) -> Any:
    """``SET_ACTUATOR_CONTROL_TARGET`` group 0 with the four motors' relative thrusts (controls 0..3)."""
    u = np.clip(np.asarray(motor_commands, dtype=float).reshape(4), 0.0, 1.0)
    controls = [float(c) for c in u] + [0.0] * 4
    return codec.mav.set_actuator_control_target_encode(int(time_usec), 0, int(target_system), 1, controls)


def vision_odometry_message(codec: MavlinkCodec, *, time_usec: int, pos_enu_m: ArrayLike, q_enu_flu_wxyz: ArrayLike,
                            pos_std_m: float, angle_std_rad: float, reset_counter: int = 0) -> Any:
    """``ODOMETRY`` (vision estimator type) with a mocap pose converted to NED/FRD for PX4's EKF2.

    Parameters
    ----------
    codec : MavlinkCodec
    time_usec : int
        Capture time of the pose, us.
    pos_enu_m : array_like, shape (3,)
    q_enu_flu_wxyz : array_like, shape (4,)
    pos_std_m, angle_std_rad : float
        1-sigma of the pose, put on the covariance diagonals (EKF2 uses them as lower-bounded by its parameters).
    reset_counter : int
        Incremented when the pose jumps (a re-initialized mocap track).
    """
    p = frames.enu_to_ned(pos_enu_m)
    q = frames.quat_enu_flu_to_ned_frd(q_enu_flu_wxyz)
    pose_cov = [0.0] * 21
    pv, av = pos_std_m ** 2, angle_std_rad ** 2
    # Upper-triangular 6x6 row-major: the diagonal entries are at indices 0, 6, 11, 15, 18, 20.
    for index, value in zip((0, 6, 11, 15, 18, 20), (pv, pv, pv, av, av, av), strict=True):
        pose_cov[index] = value
    nan3 = (math.nan, math.nan, math.nan)
    return codec.mav.odometry_encode(int(time_usec), mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_BODY_FRD,
                                     float(p[0]), float(p[1]), float(p[2]), [float(c) for c in q], *nan3, *nan3,
                                     pose_cov, UNKNOWN_COVARIANCE, int(reset_counter) & 0xFF,
                                     mav.MAV_ESTIMATOR_TYPE_VISION, 100)

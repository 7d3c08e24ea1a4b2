"""The emulated PX4 commander, navigator and estimator status of one vehicle, with no sockets.

:class:`Autopilot` decides what PX4 would decide (arming, modes, offboard availability and loss, auto-disarm,
landed state, whether a vision sample is fused) and turns the active setpoint into motor thrusts through the
controllers of :mod:`flightstack.emulator.control`. :mod:`flightstack.emulator.vehicle` translates MAVLink to
the calls here; keeping the logic free of MAVLink makes it testable on its own.

Conventions: internal vectors are ENU/FLU (SI); setpoints arrive already converted from NED/FRD by the vehicle
(through :mod:`flightstack.frames`), except body-rate setpoints, which stay FRD as PX4's rate loop uses them.
Modes are PX4 ``(main_mode, sub_mode)`` pairs. Times are world (simulated) seconds.

Simplifications, all documented where they act: the estimator is the truth (plus telemetry noise elsewhere) while
it is valid; manual modes are refused (no RC); the mission mode is refused (no mission); Return flies home at the
current altitude and lands.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from flightstack import frames
from flightstack.comms.mavlink import (
    PX4_AUTO_LAND,
    PX4_AUTO_LOITER,
    PX4_AUTO_RTL,
    PX4_AUTO_TAKEOFF,
    PX4_MAIN_AUTO,
    PX4_MAIN_OFFBOARD,
    mav,
)
from flightstack.config import VehicleConfig
from flightstack.emulator.control import (
    RATE_LOOP_STATE_SIZE,
    PositionGains,
    compiled_rate_loop,
    inner_command,
    position_control,
    rate_loop_params,
)
from flightstack.emulator.params import ParameterStore

Array = NDArray[np.float64]
Mode = tuple[int, int]

log = logging.getLogger(__name__)

MODE_OFFBOARD: Mode = (PX4_MAIN_OFFBOARD, 0)
MODE_HOLD: Mode = (PX4_MAIN_AUTO, PX4_AUTO_LOITER)
MODE_TAKEOFF: Mode = (PX4_MAIN_AUTO, PX4_AUTO_TAKEOFF)
MODE_LAND: Mode = (PX4_MAIN_AUTO, PX4_AUTO_LAND)
MODE_RTL: Mode = (PX4_MAIN_AUTO, PX4_AUTO_RTL)
#: Modes this emulator can fly (the manual ones need RC, which it does not have).
SUPPORTED_MODES = (MODE_OFFBOARD, MODE_HOLD, MODE_TAKEOFF, MODE_LAND, MODE_RTL)
MODE_NAMES = {MODE_OFFBOARD: "OFFBOARD", MODE_HOLD: "AUTO.LOITER", MODE_TAKEOFF: "AUTO.TAKEOFF",
              MODE_LAND: "AUTO.LAND", MODE_RTL: "AUTO.RTL"}

#: PX4's force-arm/disarm magic number in ``MAV_CMD_COMPONENT_ARM_DISARM`` param2.
FORCE_MAGIC = 21196

RESULT_ACCEPTED = mav.MAV_RESULT_ACCEPTED
RESULT_TEMPORARILY_REJECTED = mav.MAV_RESULT_TEMPORARILY_REJECTED
RESULT_DENIED = mav.MAV_RESULT_DENIED
RESULT_UNSUPPORTED = mav.MAV_RESULT_UNSUPPORTED

# Offboard setpoint kinds, like the flags of PX4's offboard_control_mode.
KIND_BODY_RATE = "body_rate"
KIND_ATTITUDE = "attitude"
KIND_POSITION = "position"
KIND_VELOCITY = "velocity"
KIND_ACTUATOR = "actuator"

#: The flight logic and the position loop run every 5th physics step (200 Hz at 1 kHz): in
#: :meth:`Autopilot.step`, and in the emulator once per batch of physics steps (:mod:`flightstack.emulator.physics`).
OUTER_LOOP_DIVIDER = 5
_TAKEOFF_REACHED_M = 0.15
_RTL_REACHED_M = 0.3
_GROUND_EFFECT_ALT_M = 0.02  # a takeoff counts once the vehicle is this far above its contact height


@dataclass
class Setpoint:
    """The last offboard setpoint accepted (whatever the mode).

    Attributes
    ----------
    kind : str
        ``body_rate``, ``attitude``, ``position``, ``velocity`` or ``actuator``.
    t_s : float
        When it arrived (world time).
    rates_frd : ndarray, shape (3,)
        Body-rate setpoint (FRD, rad/s); attitude kind: yaw-rate feed-forward in ``[2]``.
    thrust : float
        Normalized collective thrust, [0, 1].
    q_enu_flu : ndarray, shape (4,) or None
        Attitude setpoint.
    pos_enu_m, vel_enu_m_s, acc_enu_m_s2 : ndarray, shape (3,) or None
        Local setpoints (ENU).
    yaw_enu_rad, yaw_rate_enu_rad_s : float or None
        Heading setpoint / heading rate (ENU).
    rel_thrust : ndarray, shape (4,) or None
        Legacy actuator setpoint: relative thrust per motor.
    """

    kind: str
    t_s: float
    rates_frd: Array = field(default_factory=lambda: np.zeros(3))
    thrust: float = 0.0
    q_enu_flu: Array | None = None
    pos_enu_m: Array | None = None
    vel_enu_m_s: Array | None = None
    acc_enu_m_s2: Array | None = None
    yaw_enu_rad: float | None = None
    yaw_rate_enu_rad_s: float | None = None
    rel_thrust: Array | None = None


@dataclass
class VisionStatus:
    """External-vision input as EKF2 sees it.

    Attributes
    ----------
    last_received_s, last_fused_s : float
        World times of the last vision message of a fusable kind and of the last fused sample (``-inf``: never).
    received, fused : int
        Counters.
    rejected : Counter
        Rejections by reason (``'frame'``, ``'estimator_type'``, ``'mocap_topic'``, ``'innovation'``, ...).
    """

    last_received_s: float = -math.inf
    last_fused_s: float = -math.inf
    received: int = 0
    fused: int = 0
    rejected: Counter[str] = field(default_factory=Counter)


class Autopilot:
    """PX4-like flight logic of one vehicle.

    Parameters
    ----------
    vehicle : VehicleConfig
        The airframe (for the mixer and the motors; the control loops see only parameters).
    params : ParameterStore
        The vehicle's parameters (read every time they matter; call :meth:`params_changed` after a set).
    home_enu_m : array_like, shape (3,)
        Initial home (where it sits on the ground).
    home_yaw_rad : float
        Initial heading, ENU.
    plant_dt_s : float
        Physics step (the rate loop runs once per step).
    """

    def __init__(self, vehicle: VehicleConfig, params: ParameterStore, *, home_enu_m: Array, home_yaw_rad: float,
                 plant_dt_s: float) -> None:
        self.vehicle = vehicle
        self.params = params
        self.plant_dt_s = float(plant_dt_s)
        #: The rate loop's memory (integrators, previous rate, saturation; :mod:`flightstack.emulator.control`).
        self.rate_memory = np.zeros(RATE_LOOP_STATE_SIZE)
        #: What the flight logic commands the rate loop until the next :meth:`update`.
        self.command = inner_command(armed=False, actuator=False, rate_sp_frd=np.zeros(3), collective=0.0,
                                     rel_thrust=np.zeros(4), landed=True)
        self.armed = False
        self.terminated = False
        self.mode: Mode = MODE_HOLD
        self.failsafe = False
        #: Incremented on every arm, disarm and mode change (the vehicle sends a heartbeat when it changes).
        self.version = 0
        self.landed = True
        self.has_taken_off = False
        self.home_enu_m = np.array(home_enu_m, dtype=float)
        self.home_yaw_rad = float(home_yaw_rad)
        self.setpoint: Setpoint | None = None
        self.vision = VisionStatus()
        #: Operator messages (severity, text) for STATUSTEXT, drained by the vehicle.
        self.messages: list[tuple[int, str]] = []
        self.state = np.zeros(13)
        self.state[6] = 1.0
        self._arm_time_s = -math.inf
        self._landed_since_s = 0.0
        self._contact_z_m = float(self.home_enu_m[2])
        self._mode_target_enu_m = self.home_enu_m.copy()
        self._mode_yaw_rad = self.home_yaw_rad
        self._rate_sp_frd = np.zeros(3)
        self._collective = 0.0
        self._q_sp: Array | None = None  # attitude setpoint of the outer loops (None: rates commanded directly)
        self._yaw_rate_ff_frd = 0.0
        self._last_outer_s: float | None = None
        self._step_count = 0
        self.params_changed()

    # ------------------------------------------------------------------ parameters
    def params_changed(self) -> None:
        """Re-read the gains after a parameter was set."""
        p = self.params
        #: The rate loop's parameter vector (``THR_MDL_FAC`` and the ``MC_*RATE_*`` gains).
        self.rate_params = rate_loop_params(p)
        xy_p, z_p = p["MPC_XY_P"], p["MPC_Z_P"]
        xy_v, z_v = p["MPC_XY_VEL_P_ACC"], p["MPC_Z_VEL_P_ACC"]
        self._pos_gains = PositionGains(
            pos_p=np.array([xy_p, xy_p, z_p]), vel_p=np.array([xy_v, xy_v, z_v]),
            vel_max_xy_m_s=p["MPC_XY_VEL_MAX"], vel_max_up_m_s=p["MPC_Z_VEL_MAX_UP"],
            vel_max_down_m_s=p["MPC_Z_VEL_MAX_DN"], tilt_max_rad=math.radians(p["MPC_TILTMAX_AIR"]),
            hover_thrust=p["MPC_THR_HOVER"])

    @property
    def require_vision(self) -> bool:
        """Whether the position estimate comes only from fused vision (``EMU_REQ_VISION``)."""
        return self.params["EMU_REQ_VISION"] >= 0.5

    # ------------------------------------------------------------------ status
    def say(self, severity: int, text: str) -> None:
        """Queue an operator message (STATUSTEXT) and log it."""
        self.messages.append((severity, text[:50]))
        log.info("autopilot: %s", text)

    def position_valid(self, now_s: float) -> bool:
        """Whether the estimator has a valid local position now."""
        if not self.require_vision:
            return True
        return now_s - self.vision.last_fused_s <= self.params["EMU_EV_TOUT"]

    def offboard_available(self, now_s: float) -> bool:
        """PX4's offboard check: a setpoint stream fresher than ``COM_OF_LOSS_T`` whose needs are met."""
        sp = self.setpoint
        if sp is None or not now_s < sp.t_s + self.params["COM_OF_LOSS_T"]:
            return False
        if sp.kind in (KIND_POSITION, KIND_VELOCITY):
            return self.position_valid(now_s)
        return True

    def landed_state(self) -> int:
        """``MAV_LANDED_STATE``: on ground, taking off, in air or landing."""
        if self.landed:
            return mav.MAV_LANDED_STATE_ON_GROUND
        if self.mode == MODE_TAKEOFF:
            return mav.MAV_LANDED_STATE_TAKEOFF
        if self.mode == MODE_LAND:
            return mav.MAV_LANDED_STATE_LANDING
        return mav.MAV_LANDED_STATE_IN_AIR

    def can_arm(self, now_s: float) -> tuple[bool, str]:
        """Pre-arm checks: ``(ok, reason)``."""
        if self.terminated:
            return False, "flight terminated"
        if not self.position_valid(now_s):
            return False, "no valid position estimate"
        if self.mode in (MODE_LAND, MODE_RTL):
            return False, f"not armable in {MODE_NAMES[self.mode]}"
        if self.mode == MODE_OFFBOARD and not self.offboard_available(now_s):
            return False, "offboard signal lost"
        return True, ""

    # ------------------------------------------------------------------ transitions
    def _bump(self) -> None:
        self.version += 1

    def _set_mode(self, mode: Mode, now_s: float, *, failsafe: bool = False) -> None:
        pos = self.state[0:3]
        if mode == MODE_TAKEOFF:
            alt = self.params["MIS_TAKEOFF_ALT"]
            self._mode_target_enu_m = np.array([pos[0], pos[1], self.home_enu_m[2] + alt])
        else:
            self._mode_target_enu_m = pos.copy()
        self._mode_yaw_rad = float(frames.quat_to_euler(self.state[6:10])[2])
        if mode != self.mode or failsafe != self.failsafe:
            log.info("mode %s -> %s%s at t=%.3f s", MODE_NAMES.get(self.mode, self.mode), MODE_NAMES.get(mode, mode),
                     " (failsafe)" if failsafe else "", now_s)
        self.mode = mode
        self.failsafe = failsafe
        self._bump()

    def _arm(self, now_s: float) -> None:
        self.armed = True
        self.has_taken_off = False
        self._arm_time_s = now_s
        self.home_enu_m = self.state[0:3].copy()
        self.home_yaw_rad = float(frames.quat_to_euler(self.state[6:10])[2])
        self.rate_memory[:] = 0.0
        self._bump()
        self.say(mav.MAV_SEVERITY_INFO, "Armed")

    def _disarm(self, reason: str) -> None:
        self.armed = False
        self.failsafe = False
        self.rate_memory[:] = 0.0
        self._bump()
        self.say(mav.MAV_SEVERITY_INFO, f"Disarmed ({reason})")

    def arm_disarm(self, param1: float, param2: float, now_s: float) -> int:
        """``MAV_CMD_COMPONENT_ARM_DISARM`` with PX4's semantics; returns the ``MAV_RESULT``.

        ``param1`` (rounded) 1 arms and 0 disarms, anything else is denied; ``param2 == 21196`` forces (skips the
        checks), whatever ``param1`` says, so a forced command with ``param1 = 0`` is a forced disarm (kill).
        """
        if not math.isfinite(param1) or round(param1) not in (0, 1):
            return RESULT_DENIED
        forced = math.isfinite(param2) and round(param2) == FORCE_MAGIC
        if round(param1) == 1:
            if self.armed:
                return RESULT_ACCEPTED
            ok, reason = self.can_arm(now_s)
            if not ok and not forced:
                self.say(mav.MAV_SEVERITY_CRITICAL, f"Arming denied: {reason}")
                return RESULT_TEMPORARILY_REJECTED
            self._arm(now_s)
            return RESULT_ACCEPTED
        if not self.armed:
            return RESULT_ACCEPTED
        if not self.landed and not forced:
            self.say(mav.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed")
            return RESULT_TEMPORARILY_REJECTED
        self._disarm("forced" if forced else "command")
        return RESULT_ACCEPTED

    def request_mode(self, main_mode: int, sub_mode: int, now_s: float) -> int:
        """A mode change (``MAV_CMD_DO_SET_MODE`` / ``SET_MODE``); returns the ``MAV_RESULT``."""
        mode = (int(main_mode), int(sub_mode) if main_mode == PX4_MAIN_AUTO else 0)
        if mode not in SUPPORTED_MODES:
            if 1 <= main_mode <= 8 and main_mode != PX4_MAIN_AUTO:
                self.say(mav.MAV_SEVERITY_CRITICAL, "Switching denied: no manual control input")
                return RESULT_TEMPORARILY_REJECTED
            return RESULT_DENIED
        if mode == MODE_OFFBOARD and not self.offboard_available(now_s):
            self.say(mav.MAV_SEVERITY_CRITICAL, "Switching to Offboard denied: no setpoint stream")
            return RESULT_TEMPORARILY_REJECTED
        if mode in (MODE_HOLD, MODE_TAKEOFF, MODE_RTL) and not self.position_valid(now_s):
            self.say(mav.MAV_SEVERITY_CRITICAL, "Switching denied: no valid position estimate")
            return RESULT_TEMPORARILY_REJECTED
        if mode == MODE_TAKEOFF and not self.armed:
            return RESULT_TEMPORARILY_REJECTED
        if mode != self.mode or self.failsafe:
            self._set_mode(mode, now_s)
        return RESULT_ACCEPTED

    def takeoff(self, altitude_amsl_m: float, home_amsl_m: float, now_s: float) -> int:
        """``MAV_CMD_NAV_TAKEOFF``: climb to ``altitude_amsl_m`` (NaN: ``MIS_TAKEOFF_ALT`` above home), then hold."""
        if not self.armed:
            self.say(mav.MAV_SEVERITY_CRITICAL, "Takeoff denied: disarmed")
            return RESULT_TEMPORARILY_REJECTED
        if not self.position_valid(now_s):
            return RESULT_TEMPORARILY_REJECTED
        self._set_mode(MODE_TAKEOFF, now_s)
        if math.isfinite(altitude_amsl_m):
            self._mode_target_enu_m[2] = self.home_enu_m[2] + max(0.5, altitude_amsl_m - home_amsl_m)
        return RESULT_ACCEPTED

    def land(self, now_s: float) -> int:
        """``MAV_CMD_NAV_LAND``: descend where it is and disarm after touch-down."""
        self._set_mode(MODE_LAND, now_s)
        return RESULT_ACCEPTED

    def return_to_launch(self, now_s: float) -> int:
        """``MAV_CMD_NAV_RETURN_TO_LAUNCH``."""
        return self.request_mode(PX4_MAIN_AUTO, PX4_AUTO_RTL, now_s)

    def terminate(self, now_s: float) -> int:
        """``MAV_CMD_DO_FLIGHTTERMINATION``: motors off for good (until the emulator restarts)."""
        self.terminated = True
        if self.armed:
            self._disarm("flight termination")
        self._bump()
        return RESULT_ACCEPTED

    # ------------------------------------------------------------------ inputs
    def set_setpoint(self, setpoint: Setpoint) -> None:
        """Record an accepted offboard setpoint (proof of life; it acts only in OFFBOARD).

        Body-rate and actuator setpoints reach the rate loop at once, as PX4's rate loop takes the newest one on
        its next cycle; the others act through the outer loops at the next :meth:`update`.
        """
        self.setpoint = setpoint
        self._command_direct_setpoint()

    def _command_direct_setpoint(self) -> bool:
        """In OFFBOARD, armed, with a body-rate or actuator setpoint: command it to the rate loop (bypassing the
        outer loops); returns whether it did."""
        sp = self.setpoint
        if sp is None or not self.armed or self.mode != MODE_OFFBOARD:
            return False
        if sp.kind == KIND_ACTUATOR and sp.rel_thrust is not None:
            self.command = inner_command(armed=True, actuator=True, rate_sp_frd=np.zeros(3), collective=0.0,
                                         rel_thrust=sp.rel_thrust, landed=self.landed)
            return True
        if sp.kind == KIND_BODY_RATE:
            self._q_sp = None
            self._rate_sp_frd = sp.rates_frd
            self._collective = sp.thrust
            self.command = inner_command(armed=True, actuator=False, rate_sp_frd=sp.rates_frd, collective=sp.thrust,
                                         rel_thrust=np.zeros(4), landed=self.landed)
            return True
        return False

    def vision_sample(self, now_s: float, pos_ned_m: Array | None, yaw_ned_rad: float | None,
                      pos_std_m: float | None) -> bool:
        """A vision pose routed to EKF2 (``vehicle_visual_odometry``); returns whether it was fused.

        EKF2 fuses it when the innovation (measurement minus the filter's prediction, here the true pose) lies
        within ``EKF2_EVP_GATE`` standard deviations (``max(EKF2_EVP_NOISE, reported std)``) on every axis, and
        the heading within the same number of ``EKF2_EVA_NOISE`` when yaw fusion is on (``EKF2_EV_CTRL`` bit 3). A
        sample in the wrong frame (ENU sent as NED, say) therefore fails here as its innovations would on PX4.
        """
        status = self.vision
        status.received += 1
        status.last_received_s = now_s
        ctrl = int(self.params["EKF2_EV_CTRL"])
        if pos_ned_m is None or not np.isfinite(pos_ned_m).all() or not ctrl & 0b11:
            status.rejected["no_position"] += 1
            return False
        gate = self.params["EKF2_EVP_GATE"]
        std = max(self.params["EKF2_EVP_NOISE"], pos_std_m if pos_std_m is not None and math.isfinite(pos_std_m)
                  else 0.0)
        true_ned = frames.enu_to_ned(self.state[0:3])
        innovation = np.abs(np.asarray(pos_ned_m, dtype=float) - true_ned)
        checked = np.array([ctrl & 1, ctrl & 1, ctrl & 2], dtype=bool)
        if np.any(innovation[checked] > gate * std):
            status.rejected["innovation"] += 1
            return False
        if ctrl & 0b1000 and yaw_ned_rad is not None and math.isfinite(yaw_ned_rad):
            true_yaw_ned = float(frames.yaw_enu_to_ned(frames.quat_to_euler(self.state[6:10])[2]))
            err = math.remainder(yaw_ned_rad - true_yaw_ned, 2.0 * math.pi)
            if abs(err) > gate * self.params["EKF2_EVA_NOISE"]:
                status.rejected["yaw_innovation"] += 1
                return False
        status.fused += 1
        status.last_fused_s = now_s
        return True

    # ------------------------------------------------------------------ stepping
    def update(self, now_s: float, state: Array, on_ground: bool) -> Array:
        """Run the flight logic and the position loop once; sets :attr:`command` for the rate loop (which runs the
        attitude loop at every plant step).

        Called once per outer-loop period (the emulator: once per batch of physics steps).

        Parameters
        ----------
        now_s : float
            World time, s.
        state : ndarray, shape (13,)
            True rigid-body state (ENU/FLU).
        on_ground : bool
            Whether the vehicle rests on the floor (ground contact).

        Returns
        -------
        ndarray, shape (INNER_COMMAND_SIZE,)
            :attr:`command` (see :func:`flightstack.emulator.control.inner_command`).
        """
        self.state = state
        self._update_landed(now_s, on_ground)
        self._check_failsafes(now_s)
        self._auto_disarm(now_s)
        if not self._command_direct_setpoint():
            if self.armed:
                self._outer_loops(now_s)
            self.command = inner_command(armed=self.armed, actuator=False, rate_sp_frd=self._rate_sp_frd,
                                         collective=self._collective, rel_thrust=np.zeros(4), landed=self.landed,
                                         q_sp_enu_flu=self._q_sp, yaw_rate_ff_frd=self._yaw_rate_ff_frd)
        return self.command

    def step(self, now_s: float, state: Array, on_ground: bool) -> Array:
        """One physics step of the autopilot alone, for a plant outside the emulator (tests, tools).

        :meth:`update` every :data:`OUTER_LOOP_DIVIDER` steps, then one step of the generated rate loop (the
        parameters are those of :meth:`update`).

        Returns
        -------
        ndarray, shape (4,)
            Motor thrust commands, N (PX4 motor order).
        """
        if self._step_count % OUTER_LOOP_DIVIDER == 0:
            self.update(now_s, state, on_ground)
        self._step_count += 1
        rate_loop = compiled_rate_loop(self.vehicle, self.plant_dt_s)
        thrust, memory = rate_loop(self.rate_memory, self.command, state, self.rate_params)
        self.rate_memory = memory.reshape(-1).copy()
        return thrust.reshape(-1).copy()

    def _update_landed(self, now_s: float, on_ground: bool) -> None:
        z = float(self.state[2])
        if on_ground:
            self._contact_z_m = z
            if not self.landed:
                self.landed = True
                self._landed_since_s = now_s
                self._bump()
        elif self.landed and z > self._contact_z_m + _GROUND_EFFECT_ALT_M:
            self.landed = False
            if self.armed:
                self.has_taken_off = True
            self._bump()

    def _check_failsafes(self, now_s: float) -> None:
        if self.mode == MODE_OFFBOARD and not self.offboard_available(now_s):
            if not self.armed:
                self._set_mode(MODE_HOLD, now_s)
                return
            action = int(self.params["COM_OBL_RC_ACT"])
            self.say(mav.MAV_SEVERITY_CRITICAL, "Failsafe: offboard signal lost")
            if action == 4:
                self._set_mode(MODE_LAND, now_s, failsafe=True)
            elif action == 3 and self.position_valid(now_s):
                self._set_mode(MODE_RTL, now_s, failsafe=True)
            elif action in (6, 7):
                self._set_mode(MODE_HOLD, now_s, failsafe=True)
                self._disarm("offboard loss action")
            elif self.position_valid(now_s):
                self._set_mode(MODE_HOLD, now_s, failsafe=True)
            else:
                self._set_mode(MODE_LAND, now_s, failsafe=True)
        if self.armed and self.mode in (MODE_HOLD, MODE_TAKEOFF, MODE_RTL) and not self.position_valid(now_s):
            self.say(mav.MAV_SEVERITY_CRITICAL, "Failsafe: position estimate lost, landing")
            self._set_mode(MODE_LAND, now_s, failsafe=True)

    def _auto_disarm(self, now_s: float) -> None:
        if not self.armed:
            return
        land_t = self.params["COM_DISARM_LAND"]
        preflight_t = self.params["COM_DISARM_PRFLT"]
        if self.landed and (self.has_taken_off or self.mode == MODE_LAND) and land_t >= 0.0 \
                and now_s - self._landed_since_s >= land_t and now_s - self._arm_time_s >= land_t:
            self._disarm("landed")
            if self.mode in (MODE_LAND, MODE_RTL):
                self._set_mode(MODE_HOLD, now_s)
        elif not self.has_taken_off and preflight_t > 0.0 and now_s - self._arm_time_s >= preflight_t:
            self._disarm("no takeoff")

    def _outer_loops(self, now_s: float) -> None:
        """Position control of the active mode: sets the attitude setpoint (the attitude loop runs in the rate
        loop, at every plant step) and the collective."""
        state = self.state
        pos, vel = state[0:3], state[3:6]
        sp = self.setpoint
        target = self._mode_target_enu_m
        idle = False
        period_s = self.plant_dt_s * OUTER_LOOP_DIVIDER if self._last_outer_s is None else now_s - self._last_outer_s
        self._last_outer_s = now_s
        self._yaw_rate_ff_frd = 0.0
        if self.mode == MODE_OFFBOARD and sp is not None:
            if sp.kind == KIND_ATTITUDE and sp.q_enu_flu is not None:
                self._q_sp, self._yaw_rate_ff_frd = sp.q_enu_flu, float(sp.rates_frd[2])
                self._collective = sp.thrust
                return
            yaw = sp.yaw_enu_rad if sp.yaw_enu_rad is not None else self._mode_yaw_rad
            if sp.yaw_enu_rad is None and sp.yaw_rate_enu_rad_s is not None:
                self._mode_yaw_rad += sp.yaw_rate_enu_rad_s * period_s
                yaw = self._mode_yaw_rad
            collective, q_sp = position_control(pos, vel, sp.pos_enu_m, sp.vel_enu_m_s, sp.acc_enu_m_s2, yaw,
                                                self._pos_gains)
            idle = self.landed and collective < self._pos_gains.hover_thrust
        elif self.mode == MODE_TAKEOFF:
            remaining_m = float(target[2] - pos[2])
            if remaining_m <= _TAKEOFF_REACHED_M:
                self._set_mode(MODE_HOLD, now_s)
                self._mode_target_enu_m = target.copy()
                collective, q_sp = position_control(pos, vel, target, None, None, self._mode_yaw_rad,
                                                    self._pos_gains)
            else:
                # Climb at MPC_TKO_SPEED, slowing down over the last metre; hold the horizontal position.
                climb = min(self.params["MPC_TKO_SPEED"], 0.3 + remaining_m * self._pos_gains.pos_p[2])
                pos_sp = np.array([target[0], target[1], pos[2]])
                collective, q_sp = position_control(pos, vel, pos_sp, np.array([0.0, 0.0, climb]), None,
                                                    self._mode_yaw_rad, self._pos_gains)
        elif self.mode == MODE_LAND:
            kp = self._pos_gains.pos_p[0]
            vel_ff = np.array([0.0, 0.0, -self.params["MPC_LAND_SPEED"]])
            if self.position_valid(now_s):
                vel_ff[0:2] = kp * (target[0:2] - pos[0:2])
            collective, q_sp = position_control(pos, vel, None, vel_ff, None, self._mode_yaw_rad, self._pos_gains)
            idle = self.landed
        elif self.mode == MODE_RTL:
            home_above = np.array([self.home_enu_m[0], self.home_enu_m[1], max(pos[2], self.home_enu_m[2] + 1.0)])
            if np.linalg.norm(home_above[0:2] - pos[0:2]) < _RTL_REACHED_M:
                self._set_mode(MODE_LAND, now_s, failsafe=self.failsafe)
                self._mode_target_enu_m = home_above
            collective, q_sp = position_control(pos, vel, home_above, None, None, self._mode_yaw_rad,
                                                self._pos_gains)
        else:  # HOLD
            collective, q_sp = position_control(pos, vel, target, None, None, self._mode_yaw_rad, self._pos_gains)
            idle = self.landed
        if idle:
            self._q_sp, self._rate_sp_frd, self._collective = None, np.zeros(3), 0.0
            return
        self._q_sp = q_sp
        self._collective = collective

"""The companion side of the PX4 link: autopilot status, commands with acknowledgement, parameters, heartbeats.

:class:`Px4Link` owns one :class:`~flightstack.comms.mavlink.MavlinkLink` to the autopilot. It

- sends the companion's HEARTBEAT (``MAV_TYPE_ONBOARD_CONTROLLER``) at 1 Hz;
- follows the autopilot's HEARTBEAT (armed flag, PX4 main/sub mode, system status), EXTENDED_SYS_STATE (landed
  state), STATUSTEXT (logged) and the IMU (HIGHRES_IMU, handed to a callback);
- sends ``COMMAND_LONG`` s one at a time per command id, retransmitting like MAVSDK (0.5 s timeout, 3 retries)
  until acknowledged, and reports the result to the caller;
- reads parameters (``PARAM_REQUEST_READ`` with retries, PX4's byte-wise encoding);
- asks for the message rates the estimator needs (``SET_MESSAGE_INTERVAL``);
- in lockstep with the emulator (:meth:`poll_tick`, :meth:`answer_tick`), takes its clock from the emulator's tick
  requests: a ``TIMESYNC`` with ``tc1 = 0`` whose ``ts1`` is the tick's time (Unix ns), answered with ``ts1``
  echoed once the tick's setpoint is out.

It never sends a forced disarm (``param2 = 21196``) and has no method that could.

Times are seconds on the caller's clock (``time.time()`` in the onboard process).
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from flightstack.comms.mavlink import (
    MavlinkLink,
    mav,
    nan_params,
    param_from_wire,
    param_id_text,
    px4_mode_parts,
)

__all__ = ["AutopilotStatus", "CommandResult", "Px4Link"]

_MAX_HELD = 10_000  # lockstep: messages held for the next tick at most

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

#: Seconds without an acknowledgement before a command is sent again, and how often (MAVSDK's values).
COMMAND_TIMEOUT_S = 0.5
COMMAND_RETRIES = 3
PARAM_TIMEOUT_S = 0.5
PARAM_RETRIES = 5
HEARTBEAT_PERIOD_S = 1.0
#: How fast the IMU clock offset may creep up (clock drift), s/s, and the backward jump that restarts it, s
#: (see :meth:`Px4Link._imu_time_s`).
IMU_CLOCK_DRIFT = 1e-3
IMU_CLOCK_RESET_S = 1.0
#: Most parameters kept in ``AutopilotStatus.params`` (PX4 has about 1500): PARAM_VALUEs of further names are
#: dropped (counted ``params_dropped``), so that a flood of them cannot grow the table without bound.
MAX_PARAMS = 4096

_NOT_AUTOPILOT_TYPES = frozenset({mav.MAV_TYPE_GCS, mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_TYPE_GIMBAL,
                                  mav.MAV_TYPE_ADSB, mav.MAV_TYPE_CAMERA})
_STATUSTEXT_LEVELS = {mav.MAV_SEVERITY_EMERGENCY: logging.ERROR, mav.MAV_SEVERITY_ALERT: logging.ERROR,
                      mav.MAV_SEVERITY_CRITICAL: logging.ERROR, mav.MAV_SEVERITY_ERROR: logging.ERROR,
                      mav.MAV_SEVERITY_WARNING: logging.WARNING}


@dataclass
class AutopilotStatus:
    """What the companion knows of its autopilot.

    Attributes
    ----------
    system_id : int or None
        The autopilot's MAVLink system id (``None`` until its first heartbeat).
    last_heartbeat_s : float
        Arrival time of its last heartbeat (``-inf`` before the first).
    last_message_s : float
        Arrival time of its last message of any kind, heartbeats included (``-inf`` before the first heartbeat):
        what :meth:`connected` judges the link by, so that a few lost heartbeats on a lossy link with its telemetry
        flowing are not a lost link.
    armed : bool
    main_mode, sub_mode : int
        PX4 mode (``custom_mode`` layout).
    system_status : int
        ``MAV_STATE``.
    landed_state : int
        ``MAV_LANDED_STATE`` (0 undefined until EXTENDED_SYS_STATE arrives).
    params : dict of str to float
        Parameters read so far.
    last_imu_s : float
        Arrival time of the last HIGHRES_IMU.
    """

    system_id: int | None = None
    last_heartbeat_s: float = -math.inf
    last_message_s: float = -math.inf
    armed: bool = False
    main_mode: int = 0
    sub_mode: int = 0
    system_status: int = 0
    landed_state: int = 0
    params: dict[str, float] = field(default_factory=dict)
    last_imu_s: float = -math.inf

    @property
    def mode(self) -> tuple[int, int]:
        """``(main_mode, sub_mode)``."""
        return self.main_mode, self.sub_mode

    def connected(self, now_s: float, timeout_s: float) -> bool:
        """Whether a message of the autopilot (any kind, once its first heartbeat is in) arrived within
        ``timeout_s``."""
        return now_s - self.last_message_s <= timeout_s


@dataclass(frozen=True)
class CommandResult:
    """The outcome of one command: ``result`` is a ``MAV_RESULT`` or ``None`` when no acknowledgement came."""

    command: int
    result: int | None
    attempts: int

    @property
    def accepted(self) -> bool:
        """Whether the autopilot accepted it."""
        return self.result == mav.MAV_RESULT_ACCEPTED


@dataclass
class _Pending:
    command: int
    params: list[float]
    sent_s: float
    attempts: int
    on_result: Callable[[CommandResult], None] | None


@dataclass
class _ParamRequest:
    name: str
    sent_s: float
    attempts: int


class Px4Link:
    """Status, commands and parameters over one MAVLink link to a PX4 autopilot.

    Parameters
    ----------
    link : MavlinkLink
        The open link (its codec's ids are the companion's: the vehicle's system id, component 191).
    target_system : int or None
        The autopilot's system id; ``None`` takes the first autopilot heartbeat seen.
    on_imu : callable, optional
        Called as ``on_imu(t_s, accel_frd_m_s2, gyro_frd_rad_s)`` for every HIGHRES_IMU.
    """

    def __init__(self, link: MavlinkLink, *, target_system: int | None = None,
                 on_imu: Callable[[float, Array, Array], None] | None = None) -> None:
        self.link = link
        self.codec = link.codec
        self.target_system = target_system
        self.status = AutopilotStatus()
        self.on_imu = on_imu
        self.counters: Counter[str] = Counter()
        self._pending: dict[int, _Pending] = {}
        self._params: dict[str, _ParamRequest] = {}
        self._next_heartbeat_s = -math.inf
        self._boot_s: float | None = None
        self._imu_offset_s: float | None = None
        self._imu_offset_at_s = 0.0
        self._held: list[Any] = []  # lockstep: messages read before the next tick request
        self._tick_ns = 0  # lockstep: the last tick's time, Unix ns

    # ------------------------------------------------------------------ receiving
    def poll(self, now_s: float) -> None:
        """Read everything waiting on the link and update the status (never blocks, never raises)."""
        self._handle_all(self._receive(), now_s)

    def poll_tick(self) -> float | None:
        """Lockstep: read the link; once a tick request has arrived, handle every message read since the previous
        tick at the tick's time and return that time (Unix s); until then hold them and return ``None``."""
        self._held.extend(self._receive())
        if len(self._held) > _MAX_HELD:  # no tick for a long time: keep the newest
            self.counters["held_dropped"] += len(self._held) - _MAX_HELD
            del self._held[:-_MAX_HELD]
        ticks = [int(m.ts1) for m in self._held if m.get_type() == "TIMESYNC" and int(m.tc1) == 0
                 and m.get_srcComponent() == mav.MAV_COMP_ID_AUTOPILOT1 and int(m.ts1) > self._tick_ns]
        if not ticks:
            return None
        self._tick_ns = max(ticks)
        held, self._held = self._held, []
        now_s = self._tick_ns * 1e-9
        self._handle_all(held, now_s)
        return now_s

    def answer_tick(self) -> None:
        """Lockstep: tell the emulator that the last tick (:meth:`poll_tick`) is done."""
        self.link.send(self.codec.mav.timesync_encode(self._tick_ns, self._tick_ns))

    def _receive(self) -> list[Any]:
        result = self.link.receive()
        self.counters["bad_packets"] += result.bad
        self.counters["unknown_packets"] += result.unknown
        return result.messages

    def _handle_all(self, messages: list[Any], now_s: float) -> None:
        for msg in messages:
            try:
                self._handle(msg, now_s)
            except Exception as exc:  # a message with absurd field values must not stop the loop
                self.counters["handler_errors"] += 1
                log.warning("PX4 link: cannot handle %s: %s", msg.get_type(), exc)

    def _from_autopilot(self, msg: Any) -> bool:
        src = msg.get_srcSystem()
        return self.status.system_id is not None and src == self.status.system_id \
            and msg.get_srcComponent() == mav.MAV_COMP_ID_AUTOPILOT1

    def _handle(self, msg: Any, now_s: float) -> None:
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            self._on_heartbeat(msg, now_s)
            return
        if not self._from_autopilot(msg):
            self.counters["foreign_messages"] += 1
            return
        self.status.last_message_s = now_s
        if kind == "HIGHRES_IMU":
            self.status.last_imu_s = now_s
            if self.on_imu is not None:
                accel = np.array([msg.xacc, msg.yacc, msg.zacc], dtype=float)
                gyro = np.array([msg.xgyro, msg.ygyro, msg.zgyro], dtype=float)
                self.on_imu(self._imu_time_s(int(msg.time_usec), now_s), accel, gyro)
        elif kind == "COMMAND_ACK":
            self._on_ack(msg)
        elif kind == "EXTENDED_SYS_STATE":
            self.status.landed_state = int(msg.landed_state)
        elif kind == "PARAM_VALUE":
            name = param_id_text(msg.param_id)
            if name not in self.status.params and len(self.status.params) >= MAX_PARAMS:
                self.counters["params_dropped"] += 1
                return
            value = param_from_wire(float(msg.param_value), int(msg.param_type))
            self.status.params[name] = value
            if self._params.pop(name, None) is not None:
                log.info("PX4 parameter %s = %g", name, value)
        elif kind == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode("ascii", "replace")
            log.log(_STATUSTEXT_LEVELS.get(int(msg.severity), logging.INFO), "PX4: %s", text.rstrip("\x00"))

    def _imu_time_s(self, time_usec: int, arrival_s: float) -> float:
        """An IMU sample's time on our clock: the autopilot's ``time_usec`` plus the smallest arrival-minus-stamp
        offset seen (the least-delayed sample), allowed to creep up by ``IMU_CLOCK_DRIFT`` per second.

        Samples read in one batch then keep their spacing and order instead of sharing the batch's arrival time,
        and a late batch (a busy link, a stalled simulator) keeps its true times. The offset falls at once when a
        sample arrives sooner than any before (the autopilot's clock jumped forward); a jump back by more than
        ``IMU_CLOCK_RESET_S`` (a reboot) restarts it.
        """
        offset = arrival_s - time_usec * 1e-6
        best = self._imu_offset_s
        if best is None or offset - best > IMU_CLOCK_RESET_S:
            best = offset
        else:
            best = min(offset, best + IMU_CLOCK_DRIFT * max(0.0, arrival_s - self._imu_offset_at_s))
        self._imu_offset_s, self._imu_offset_at_s = best, arrival_s
        return min(time_usec * 1e-6 + best, arrival_s)

    def _on_heartbeat(self, msg: Any, now_s: float) -> None:
        if msg.get_srcComponent() != mav.MAV_COMP_ID_AUTOPILOT1 or int(msg.type) in _NOT_AUTOPILOT_TYPES \
                or int(msg.autopilot) == mav.MAV_AUTOPILOT_INVALID:
            return
        src = msg.get_srcSystem()
        if self.target_system is not None and src != self.target_system:
            self.counters["other_autopilots"] += 1
            return
        st = self.status
        if st.system_id is None:
            st.system_id = src
            log.info("autopilot found: system %d (autopilot type %d, vehicle type %d)", src, msg.autopilot, msg.type)
        elif src != st.system_id:
            self.counters["other_autopilots"] += 1
            return
        armed = bool(int(msg.base_mode) & mav.MAV_MODE_FLAG_SAFETY_ARMED)
        mode = px4_mode_parts(int(msg.custom_mode)) if int(msg.base_mode) & 1 else (0, 0)
        if armed != st.armed or mode != st.mode or int(msg.system_status) != st.system_status:
            log.info("autopilot: %s, mode %d.%d, status %d", "armed" if armed else "disarmed", *mode,
                     int(msg.system_status))
        if now_s - st.last_heartbeat_s > 3.0 * HEARTBEAT_PERIOD_S and st.last_heartbeat_s > -math.inf:
            log.warning("autopilot heartbeats are back after %.1f s", now_s - st.last_heartbeat_s)
        st.armed, (st.main_mode, st.sub_mode), st.system_status = armed, mode, int(msg.system_status)
        st.last_heartbeat_s = st.last_message_s = now_s

    def _on_ack(self, msg: Any) -> None:
        if int(msg.target_system) not in (0, self.codec.system_id):
            return
        pending = self._pending.get(int(msg.command))
        if pending is None:
            self.counters["unexpected_acks"] += 1
            return
        if int(msg.result) == mav.MAV_RESULT_IN_PROGRESS:
            pending.sent_s += 3.0  # PX4 is working on it: wait longer before retransmitting
            return
        del self._pending[pending.command]
        result = CommandResult(pending.command, int(msg.result), pending.attempts)
        if not result.accepted:
            log.warning("autopilot refused command %d (result %d)", pending.command, result.result)
        if pending.on_result is not None:
            pending.on_result(result)

    # ------------------------------------------------------------------ sending
    def tick(self, now_s: float) -> None:
        """Heartbeat when due; retransmit unacknowledged commands and parameter requests."""
        if now_s >= self._next_heartbeat_s:
            self._next_heartbeat_s = now_s + HEARTBEAT_PERIOD_S
            self.link.send(self.codec.mav.heartbeat_encode(mav.MAV_TYPE_ONBOARD_CONTROLLER,
                                                           mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE))
        for pending in list(self._pending.values()):
            if now_s - pending.sent_s < COMMAND_TIMEOUT_S:
                continue
            if pending.attempts > COMMAND_RETRIES:
                del self._pending[pending.command]
                log.warning("command %d: no acknowledgement after %d attempts", pending.command, pending.attempts)
                if pending.on_result is not None:
                    pending.on_result(CommandResult(pending.command, None, pending.attempts))
                continue
            self._send_command(pending, now_s)
        for request in list(self._params.values()):
            if now_s - request.sent_s < PARAM_TIMEOUT_S:
                continue
            if request.attempts >= PARAM_RETRIES:
                del self._params[request.name]
                log.warning("PX4 parameter %s: no answer after %d requests", request.name, request.attempts)
                continue
            self._send_param_request(request, now_s)

    def send(self, msg: Any) -> None:
        """Send a message to the autopilot."""
        self.link.send(msg)

    def time_boot_ms(self, now_s: float) -> int:
        """Milliseconds since this link was first used (the ``time_boot_ms`` of our setpoints)."""
        if self._boot_s is None:
            self._boot_s = now_s
        return int((now_s - self._boot_s) * 1e3)

    def command(self, command: int, params: list[float], now_s: float,
                on_result: Callable[[CommandResult], None] | None = None) -> bool:
        """Send ``COMMAND_LONG`` ``command`` with seven ``params``; ``False`` if the same command is still pending.

        The result (accepted, refused, or no acknowledgement after the retries) is passed to ``on_result``.
        """
        if self.status.system_id is None:
            return False
        if command in self._pending:
            return False
        if command == mav.MAV_CMD_COMPONENT_ARM_DISARM and round(params[1]) == 21196 and params[0] < 0.5:
            raise ValueError("the flight stack never sends a forced disarm")
        pending = _Pending(command, [float(p) for p in params], now_s, 0, on_result)
        self._pending[command] = pending
        self._send_command(pending, now_s)
        return True

    def pending(self, command: int) -> bool:
        """Whether ``command`` awaits its acknowledgement."""
        return command in self._pending

    def _send_command(self, pending: _Pending, now_s: float) -> None:
        assert self.status.system_id is not None
        self.link.send(self.codec.mav.command_long_encode(self.status.system_id, mav.MAV_COMP_ID_AUTOPILOT1,
                                                          pending.command, min(pending.attempts, 255),
                                                          *pending.params))
        pending.attempts += 1
        pending.sent_s = now_s

    def set_mode(self, main_mode: int, sub_mode: int, now_s: float,
                 on_result: Callable[[CommandResult], None] | None = None) -> bool:
        """``MAV_CMD_DO_SET_MODE`` to a PX4 main/sub mode."""
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        return self.command(mav.MAV_CMD_DO_SET_MODE, nan_params(base, main_mode, sub_mode), now_s, on_result)

    def arm(self, now_s: float, on_result: Callable[[CommandResult], None] | None = None) -> bool:
        """Arm (never forced)."""
        return self.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, nan_params(1.0, 0.0), now_s, on_result)

    def disarm(self, now_s: float, on_result: Callable[[CommandResult], None] | None = None) -> bool:
        """Disarm, not forced: PX4 refuses it in flight, which is the point."""
        return self.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, nan_params(0.0, 0.0), now_s, on_result)

    def request_param(self, name: str, now_s: float) -> None:
        """Ask for a parameter; its value appears in ``status.params`` when it arrives."""
        if name in self._params or self.status.system_id is None:
            return
        request = _ParamRequest(name, now_s, 0)
        self._params[name] = request
        self._send_param_request(request, now_s)

    def _send_param_request(self, request: _ParamRequest, now_s: float) -> None:
        assert self.status.system_id is not None
        self.link.send(self.codec.mav.param_request_read_encode(self.status.system_id, mav.MAV_COMP_ID_AUTOPILOT1,
                                                                request.name.encode("ascii"), -1))
        request.attempts += 1
        request.sent_s = now_s

    def set_message_rate(self, message_id: int, rate_hz: float, now_s: float) -> bool:
        """``MAV_CMD_SET_MESSAGE_INTERVAL`` for one message (rate in Hz)."""
        interval_us = 1e6 / rate_hz if rate_hz > 0 else -1.0
        return self.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, nan_params(message_id, interval_us, 0.0), now_s)

    def in_mode(self, main_mode: int, sub_mode: int = 0) -> bool:
        """Whether the autopilot's last heartbeat showed this mode."""
        return self.status.mode == (main_mode, sub_mode)

    def close(self) -> None:
        """Close the link."""
        self.link.close()


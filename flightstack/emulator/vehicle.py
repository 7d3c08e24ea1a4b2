"""One emulated PX4 vehicle on MAVLink: its links, the messages it answers and the telemetry it streams.

An :class:`EmulatedVehicle` owns two MAVLink links like a PX4 SITL instance (system id ``k + 1``, component 1):

- the API/offboard link (``onboard`` mode rates), sending to ``host:14540+k`` by default;
- the ground-station link (``normal`` mode rates), sending to ``host:14550``.

Each link talks first (heartbeats to its configured remote), answers every request to the address it came from and
keeps streaming to the addresses it has heard from in the last few seconds. Incoming packets are decoded one
datagram at a time by the adapter; malformed, truncated and unknown packets are counted and dropped, and an
exception in any handler is counted and logged, never raised into the emulator loop. Both directions are written
to one ``.tlog`` per link.

The flight logic lives in :class:`~flightstack.emulator.autopilot.Autopilot`; this module only translates
between MAVLink (NED/FRD) and it (ENU/FLU) through :mod:`flightstack.frames`.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from flightstack import frames
from flightstack.comms.mavlink import (
    PARAM_TYPE_FLOAT,
    PARAM_TYPE_INT32,
    MavlinkCodec,
    TlogWriter,
    UdpEndpoint,
    mav,
    param_from_wire,
    param_id_text,
    px4_mode_parts,
)
from flightstack.emulator import telemetry
from flightstack.emulator.autopilot import (
    MODE_OFFBOARD,
    RESULT_ACCEPTED,
    RESULT_DENIED,
    RESULT_UNSUPPORTED,
    Autopilot,
    Setpoint,
)
from flightstack.emulator.mocap import MocapPublisher
from flightstack.emulator.params import (
    ParameterError,
    ParameterStore,
    param_error_message,
    param_read_reply,
    param_value_message,
)
from flightstack.emulator.setpoints import (
    Dropped,
    actuator_target_setpoint,
    attitude_target_setpoint,
    position_target_setpoint,
)
from flightstack.emulator.status import (
    GlobalOrigin,
    autopilot_version_message,
    heartbeat_message,
    home_position_message,
    sys_status_message,
)
from flightstack.emulator.telemetry import ImuNoise

Array = NDArray[np.float64]

log = logging.getLogger(__name__)

#: Streams of a PX4 ``onboard`` link (what a companion computer sees), Hz.
API_LINK_RATES_HZ: dict[str, float] = {
    "HEARTBEAT": 1.0, "SYS_STATUS": 5.0, "EXTENDED_SYS_STATE": 5.0, "ATTITUDE": 100.0, "ATTITUDE_QUATERNION": 50.0,
    "LOCAL_POSITION_NED": 30.0, "ODOMETRY": 30.0, "HIGHRES_IMU": 50.0, "HOME_POSITION": 0.5, "TIMESYNC": 10.0,
}
#: Streams of a PX4 ``normal`` link (the ground station's), Hz: PX4's defaults for that mode.
GCS_LINK_RATES_HZ: dict[str, float] = {
    "HEARTBEAT": 1.0, "SYS_STATUS": 1.0, "EXTENDED_SYS_STATE": 1.0, "ATTITUDE": 15.0, "ATTITUDE_QUATERNION": 10.0,
    "LOCAL_POSITION_NED": 1.0, "ODOMETRY": 0.0, "HIGHRES_IMU": 0.0, "HOME_POSITION": 0.5, "TIMESYNC": 0.0,
}
#: Message names that can be streamed or requested once, by message id.
STREAM_IDS: dict[int, str] = {getattr(mav, f"MAVLINK_MSG_ID_{name}"): name for name in API_LINK_RATES_HZ}

PEER_TIMEOUT_S = 5.0  # stop streaming to an address not heard from for this long (the configured remote stays)
_QUAD_TYPES = frozenset({mav.MAV_TYPE_QUADROTOR, mav.MAV_TYPE_HEXAROTOR, mav.MAV_TYPE_OCTOROTOR,
                         mav.MAV_TYPE_TRICOPTER, mav.MAV_TYPE_HELICOPTER, mav.MAV_TYPE_COAXIAL})
_INT32_NAN_BITS = 0x7FF80000


@dataclass
class Link:
    """One MAVLink link of a vehicle: a socket, its configured remote, the peers heard and the stream schedule.

    Attributes
    ----------
    name : str
        ``'api'`` or ``'gcs'``.
    endpoint : UdpEndpoint
    remote : tuple of (str, int)
        Where it talks first.
    intervals_s : dict
        Current interval of each stream (``inf`` = off).
    tlog : TlogWriter or None
    """

    name: str
    endpoint: UdpEndpoint
    remote: tuple[str, int]
    default_rates_hz: dict[str, float]
    tlog: TlogWriter | None = None
    peers: dict[tuple[str, int], float] = field(default_factory=dict)
    intervals_s: dict[str, float] = field(default_factory=dict)
    next_due_s: dict[str, float] = field(default_factory=dict)
    next_due_min_s: float = math.inf  # at most the soonest of next_due_s (nothing is due before it)
    sent: int = 0

    def __post_init__(self) -> None:
        for name, rate in self.default_rates_hz.items():
            self.set_rate(name, rate, 0.0)

    def set_rate(self, name: str, rate_hz: float, now_s: float) -> None:
        """Stream ``name`` at ``rate_hz`` (0: off)."""
        self.intervals_s[name] = 1.0 / rate_hz if rate_hz > 0.0 else math.inf
        self.next_due_s[name] = now_s if rate_hz > 0.0 else math.inf  # a stream switched off sends nothing more
        self.next_due_min_s = min(self.next_due_min_s, self.next_due_s[name])

    def set_interval(self, message_id: float, interval_us: float, now_s: float) -> bool:
        """``MAV_CMD_SET_MESSAGE_INTERVAL``: stream message ``message_id`` every ``interval_us`` (-1: off, 0: the
        link's default rate, at most 1 kHz); ``False`` for a message that is not a stream or a non-finite value."""
        if not (math.isfinite(message_id) and math.isfinite(interval_us)) or int(message_id) not in STREAM_IDS:
            return False
        name = STREAM_IDS[int(message_id)]
        if interval_us < -0.5:
            self.set_rate(name, 0.0, now_s)
        elif interval_us < 0.5:
            self.set_rate(name, self.default_rates_hz.get(name, 0.0), now_s)
        else:
            self.set_rate(name, min(1e6 / interval_us, 1000.0), now_s)
        return True

    def destinations(self, now_s: float) -> list[tuple[str, int]]:
        """The configured remote and every peer heard from recently."""
        out = [self.remote]
        for addr, heard in list(self.peers.items()):
            if now_s - heard > PEER_TIMEOUT_S:
                del self.peers[addr]
            elif addr != self.remote:
                out.append(addr)
        return out


class EmulatedVehicle:
    """One PX4-like vehicle: MAVLink links in front of an :class:`Autopilot`.

    Parameters
    ----------
    index : int
        Position in the mission (``k``; system id ``k + 1`` unless ``MAV_SYS_ID`` says otherwise).
    name : str
        Vehicle name (``'v<id>'``), for logs.
    autopilot : Autopilot
    params : ParameterStore
    links : list of Link
        Its MAVLink links.
    mocap : MocapPublisher or None
        Its mocap stream.
    origin : GlobalOrigin
    imu_noise : ImuNoise
    rng : numpy.random.Generator
        Sensor noise source.
    """

    def __init__(self, index: int, name: str, autopilot: Autopilot, params: ParameterStore, links: list[Link], *,
                 mocap: MocapPublisher | None, origin: GlobalOrigin, imu_noise: ImuNoise,
                 rng: np.random.Generator) -> None:
        self.index = index
        self.name = name
        self.autopilot = autopilot
        self.params = params
        self.links = links
        self.mocap = mocap
        self.origin = origin
        self.imu_noise = imu_noise
        self.rng = rng
        self.system_id = int(params["MAV_SYS_ID"])
        self.component_id = int(params["MAV_COMP_ID"])
        self.codec = MavlinkCodec(self.system_id, self.component_id)
        self.counters: Counter[str] = Counter()
        self.state = np.zeros(13)
        self.state[6] = 1.0
        self.dv_enu_m_s = np.zeros(3)
        self._imu_dv_enu_m_s: Array | None = None  # dv_enu_m_s and the time at the last HIGHRES_IMU
        self._imu_t_s = 0.0
        self.now_s = 0.0
        #: Wall-clock seconds the simulation has given up (slipped) so far: added to the time stamps of the
        #: telemetry so that the autopilot's clock, like a real one, never falls behind the wall clock.
        self.slipped_s = 0.0
        self._hb_version = -1
        self._warned: set[str] = set()
        #: Fault injection (:meth:`reboot`): the autopilot is booting until this world time (silent, motors off),
        #: and its clock counts from this world time.
        self.booting_until_s = -math.inf
        self.boot_world_s = 0.0
        #: Lockstep: the tick last requested from the companion and the last one it answered (stamp clock, ns).
        self.tick_request_ns: int | None = None
        self.tick_replied_ns: int | None = None
        self.tick_answers = 0
        self._handlers = {
            "HEARTBEAT": self._on_heartbeat,
            "COMMAND_LONG": self._on_command,
            "COMMAND_INT": self._on_command,
            "SET_MODE": self._on_set_mode,
            "SET_ATTITUDE_TARGET": self._on_set_attitude_target,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_set_position_target,
            "SET_ACTUATOR_CONTROL_TARGET": self._on_set_actuator_target,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "TIMESYNC": self._on_timesync,
            "PING": self._on_ping,
            "MISSION_REQUEST_LIST": self._on_mission_request_list,
            "VISION_POSITION_ESTIMATE": self._on_vision_position_estimate,
            "ODOMETRY": self._on_odometry,
            "ATT_POS_MOCAP": self._on_att_pos_mocap,
        }

    # ------------------------------------------------------------------ receive
    def handle_datagram(self, link: Link, data: bytes, addr: tuple[str, int], now_s: float) -> None:
        """Decode one datagram that arrived on ``link`` from ``addr`` and act on every message in it."""
        self.now_s = now_s
        if link.tlog is not None:
            link.tlog.write(data)
        if now_s < self.booting_until_s:
            self.counters["rx_while_booting"] += 1
            return
        result = self.codec.decode(data)
        self.counters["rx_datagrams"] += 1
        self.counters["rx_bad"] += result.bad
        self.counters["rx_unknown"] += result.unknown
        self.counters["rx_truncated"] += result.truncated
        if result.messages:
            link.peers[addr] = now_s
        for msg in result.messages:
            self.counters["rx_messages"] += 1
            handler = self._handlers.get(msg.get_type())
            if handler is None:
                self.counters["rx_unhandled"] += 1
                continue
            try:
                handler(link, addr, msg)
            except Exception as exc:  # nothing a client sends may stop the loop
                self.counters["handler_errors"] += 1
                self._warn_once(f"handler:{msg.get_type()}", f"{self.name}: error handling {msg.get_type()}: {exc!r}")

    def _for_me(self, msg: Any, *, allow_broadcast_system: bool) -> bool:
        target_system = getattr(msg, "target_system", 0)
        target_component = getattr(msg, "target_component", 0)
        system_ok = target_system == self.system_id or (allow_broadcast_system and target_system == 0)
        if not system_ok or target_component not in (0, self.component_id):
            self.counters["rx_not_for_me"] += 1
            return False
        return True

    def _warn_once(self, key: str, text: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            log.warning(text)

    def _on_heartbeat(self, link: Link, addr: tuple[str, int], msg: Any) -> None:
        self.counters[f"heartbeats_{link.name}"] += 1

    # ------------------------------------------------------------------ commands
    def _on_command(self, link: Link, addr: tuple[str, int], msg: Any) -> None:
        command = int(msg.command)
        broadcast_ok = command in (mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, mav.MAV_CMD_REQUEST_PROTOCOL_VERSION)
        if not self._for_me(msg, allow_broadcast_system=broadcast_ok):
            return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if src == (self.system_id, self.component_id):
            return
        if msg.get_type() == "COMMAND_INT":
            if msg.x == _INT32_NAN_BITS or msg.y == _INT32_NAN_BITS:
                self._ack(link, addr, src, command, RESULT_DENIED)
                return
            params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.x * 1e-7, msg.y * 1e-7, msg.z]
        else:
            params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
            if any(math.isfinite(p) and abs(p) >= 2.147e9 for p in params[4:6]):
                self._ack(link, addr, src, command, RESULT_DENIED)
                return
        self.counters["commands"] += 1
        result = self._run_command(link, addr, command, [float(p) for p in params])
        self._ack(link, addr, src, command, result)

    def _run_command(self, link: Link, addr: tuple[str, int], command: int, p: list[float]) -> int:
        ap = self.autopilot
        now = self.now_s
        if command == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            return ap.arm_disarm(p[0], p[1], now)
        if command == mav.MAV_CMD_DO_SET_MODE:
            if not math.isfinite(p[0]) or not int(p[0]) & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return RESULT_DENIED
            main = int(p[1]) if math.isfinite(p[1]) else 0
            sub = int(p[2]) if math.isfinite(p[2]) else 0
            return ap.request_mode(main, sub, now)
        if command == mav.MAV_CMD_NAV_TAKEOFF:
            return ap.takeoff(p[6], self.origin.alt_amsl_m, now)
        if command == mav.MAV_CMD_NAV_LAND:
            return ap.land(now)
        if command == mav.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return ap.return_to_launch(now)
        if command == mav.MAV_CMD_NAV_LOITER_UNLIM:
            return ap.request_mode(4, 3, now)
        if command == mav.MAV_CMD_DO_FLIGHTTERMINATION:
            return ap.terminate(now) if math.isfinite(p[0]) and p[0] > 0.5 else RESULT_ACCEPTED
        if command == mav.MAV_CMD_REQUEST_MESSAGE:
            return self._request_message(link, addr, p[0])
        if command == mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._send_to(link, addr, autopilot_version_message(self.codec, self.system_id))
            return RESULT_ACCEPTED
        if command == mav.MAV_CMD_REQUEST_PROTOCOL_VERSION:
            return RESULT_UNSUPPORTED
        if command == mav.MAV_CMD_GET_HOME_POSITION:
            self._send_to(link, addr, home_position_message(self.codec, self.autopilot, self.origin, self.now_s))
            return RESULT_ACCEPTED
        if command == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            return RESULT_ACCEPTED if link.set_interval(p[0], p[1], self.now_s) else RESULT_DENIED
        self.counters["commands_unsupported"] += 1
        return RESULT_UNSUPPORTED

    def _request_message(self, link: Link, addr: tuple[str, int], msg_id_f: float) -> int:
        if not math.isfinite(msg_id_f):
            return RESULT_DENIED
        msg_id = int(msg_id_f)
        if msg_id == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            msg = autopilot_version_message(self.codec, self.system_id)
        elif msg_id in STREAM_IDS and STREAM_IDS[msg_id] != "TIMESYNC":
            msg = self._build(STREAM_IDS[msg_id], telemetry.px4_view(self.state))
        else:
            return RESULT_DENIED
        if msg is None:
            return RESULT_DENIED
        self._send_to(link, addr, msg)
        return RESULT_ACCEPTED

    def _ack(self, link: Link, addr: tuple[str, int], src: tuple[int, int], command: int, result: int) -> None:
        self._send_to(link, addr, self.codec.mav.command_ack_encode(command, result, 0, 0, src[0], src[1]))

    def _on_set_mode(self, link: Link, addr: tuple[str, int], msg: Any) -> None:
        if msg.target_system != self.system_id:
            self.counters["rx_not_for_me"] += 1
            return
        if not msg.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            result = RESULT_DENIED
        else:
            main, sub = px4_mode_parts(msg.custom_mode)
            result = self.autopilot.request_mode(main, sub, self.now_s)
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        self._ack(link, addr, src, mav.MAV_CMD_DO_SET_MODE, result)

    # ------------------------------------------------------------------ setpoints
    def _on_set_attitude_target(self, link: Link, addr: tuple[str, int], msg: Any) -> None:
        if self._for_me(msg, allow_broadcast_system=True):
            self._take_setpoint(attitude_target_setpoint(msg, self.now_s,
                                                         thrust_used=int(self.params["MAV_TYPE"]) in _QUAD_TYPES))

    def _on_set_position_target(self, link: Link, addr: tuple[str, int], msg: Any) -> None:
        if self._for_me(msg, allow_broadcast_system=True):
            self._take_setpoint(position_target_setpoint(msg, self.now_s, self.state))

    def _on_set_actuator_target(self, link: Link, addr: tuple[str, int], msg: Any) -> None:
        if self.params["EMU_LEGACY_ACT"] < 0.5:
            self.counters["actuator_targets_ignored"] += 1
            self._warn_once("actuator", f"{self.name}: SET_ACTUATOR_CONTROL_TARGET ignored, as PX4 >= v1.14 does "
                                        "(set EMU_LEGACY_ACT = 1 to emulate older PX4)")
            return
        if self._for_me(msg, allow_broadcast_system=True) and msg.group_mlx == 0:
            self._take_setpoint(actuator_target_setpoint(msg, self.now_s))

    def _take_setpoint(self, setpoint: Setpoint | Dropped) -> None:
        """Hand a setpoint to the autopilot, or count (and say once) why it was dropped."""
        if isinstance(setpoint, Dropped):
            self.counters[setpoint.counter] += 1
            if setpoint.warning:
                self._warn_once(setpoint.warning_key, f"{self.name}: {setpoint.warning}")
            return
        self.counters["setpoints"] += 1
        self.autopilot.set_setpoint(setpoint)

    # ------------------------------------------------------------------ vision
    def _on_vision_position_estimate(self, link: Link, addr: tuple[str, int], msg: Any) -> None:
        self.counters["vision_messages"] += 1
        pos = np.array([msg.x, msg.y, msg.z], dtype=float)
        cov0 = float(msg.covariance[0]) if msg.covariance else math.nan
        std = math.sqrt(cov0) if math.isfinite(cov0) and cov0 > 0 else None
        self.autopilot.vision_sample(self.now_s, pos, float(msg.yaw), std)

    def _on_odometry(self, link: Link, addr: tuple[str, int], msg: Any) -> None:
        self.counters["vision_messages"] += 1
        status = self.autopilot.vision
        est = int(msg.estimator_type)
        if est == mav.MAV_ESTIMATOR_TYPE_MOCAP:
            status.rejected["mocap_topic"] += 1  # vehicle_mocap_odometry: EKF2 does not subscribe to it
            return
        if est not in (mav.MAV_ESTIMATOR_TYPE_UNKNOWN, mav.MAV_ESTIMATOR_TYPE_NAIVE, mav.MAV_ESTIMATOR_TYPE_VISION,
                       mav.MAV_ESTIMATOR_TYPE_VIO):
            status.rejected["estimator_type"] += 1
            self._warn_once(f"odom_est{est}", f"{self.name}: ODOMETRY: estimator_type {est} unsupported")
            return
        p = np.array([msg.x, msg.y, msg.z], dtype=float)
        frame = int(msg.frame_id)
        if frame in (mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_LOCAL_FRD):
            pos_ned = p
        elif frame == mav.MAV_FRAME_LOCAL_ENU:
            pos_ned = frames.enu_to_ned(p)
        elif frame == mav.MAV_FRAME_LOCAL_FLU:
            pos_ned = frames.flu_to_frd(p)
        else:
            status.rejected["frame"] += 1
            self._warn_once(f"odom_frame{frame}", f"{self.name}: ODOMETRY: frame_id {frame} unsupported")
            return
        q = np.array(msg.q, dtype=float)
        yaw = None
        if np.isfinite(q).all() and np.linalg.norm(q) > 0.5:
            yaw = float(frames.quat_to_euler(q / np.linalg.norm(q))[2])  # q is copied as given (body -> local)
        cov0 = float(msg.pose_covariance[0]) if msg.pose_covariance else math.nan
        use_cov = est != mav.MAV_ESTIMATOR_TYPE_NAIVE and math.isfinite(cov0) and cov0 > 0
        self.autopilot.vision_sample(self.now_s, pos_ned, yaw, math.sqrt(cov0) if use_cov else None)

    def _on_att_pos_mocap(self, link: Link, addr: tuple[str, int], msg: Any) -> None:
        self.counters["vision_messages"] += 1
        self.autopilot.vision.rejected["mocap_topic"] += 1  # vehicle_mocap_odometry: EKF2 ignores it

    # ------------------------------------------------------------------ parameters
    def _on_param_request_list(self, link: Link, addr: tuple[str, int], msg: Any) -> None:
        if not self._for_me(msg, allow_broadcast_system=False):
            return
        for i in range(len(self.params)):
            self._send_to(link, addr, param_value_message(self.codec, self.params, i))

    def _on_param_request_read(self, link: Link, addr: tuple[str, int], msg: Any) -> None:
        if self._for_me(msg, allow_broadcast_system=False):
            self._send_to(link, addr, param_read_reply(self.codec, self.params, msg))

    def _on_param_set(self, link: Link, addr: tuple[str, int], msg: Any) -> None:
        if not self._for_me(msg, allow_broadcast_system=False):
            return
        name = param_id_text(msg.param_id)
        if name not in self.params:
            error = param_error_message(self.codec, msg, name, -1, mav.MAV_PARAM_ERROR_DOES_NOT_EXIST)
            self._send_to(link, addr, error)
            return
        kind = PARAM_TYPE_INT32 if int(msg.param_type) == PARAM_TYPE_INT32 else PARAM_TYPE_FLOAT
        value = param_from_wire(float(msg.param_value), kind)
        try:
            self.params.set(name, value)
        except ParameterError as exc:
            log.warning("%s: PARAM_SET refused: %s", self.name, exc)
            self._send_to(link, addr, param_error_message(self.codec, msg, name, self.params.index(name),
                                                          mav.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE))
            return
        self.autopilot.params_changed()
        log.info("%s: parameter %s = %g", self.name, name, self.params[name])
        reply = param_value_message(self.codec, self.params, self.params.index(name))
        for other in self.links:
            self._send_all(other, reply)
        if addr not in link.destinations(self.now_s):
            self._send_to(link, addr, reply)

    # ------------------------------------------------------------------ small protocols
    def _on_timesync(self, link: Link, addr: tuple[str, int], msg: Any) -> None:
        if msg.tc1 == 0:
            self._send_to(link, addr, self.codec.mav.timesync_encode(int(self.now_s * 1e9), int(msg.ts1)))
        elif self.tick_request_ns is not None and 0 < int(msg.ts1) <= self.tick_request_ns:
            self.tick_replied_ns = int(msg.ts1)  # lockstep: the companion is done with that tick
            self.tick_answers += 1

    def request_tick(self, stamp_ns: int) -> None:
        """Lockstep: ask the companion on the API link to compute the tick stamped ``stamp_ns``.

        The request is a ``TIMESYNC`` with ``tc1 = 0`` and ``ts1`` the tick's time on the stamp clock (Unix ns); the
        companion answers, once its setpoint for the tick is sent, with ``ts1`` echoed and ``tc1`` non-zero.
        """
        self.tick_request_ns = int(stamp_ns)
        self._send_all(self.links[0], self.codec.mav.timesync_encode(0, self.tick_request_ns))

    def _on_ping(self, link: Link, addr: tuple[str, int], msg: Any) -> None:
        if msg.target_system == 0 and msg.target_component == 0:
            self._send_to(link, addr, self.codec.mav.ping_encode(msg.time_usec, msg.seq, msg.get_srcSystem(),
                                                                 msg.get_srcComponent()))

    def _on_mission_request_list(self, link: Link, addr: tuple[str, int], msg: Any) -> None:
        if self._for_me(msg, allow_broadcast_system=False):
            self._send_to(link, addr, self.codec.mav.mission_count_encode(
                msg.get_srcSystem(), msg.get_srcComponent(), 0, getattr(msg, "mission_type", 0)))

    # ------------------------------------------------------------------ send
    def _send_to(self, link: Link, addr: tuple[str, int], msg: Any) -> None:
        packet = self.codec.encode(msg)
        link.endpoint.send(packet, addr)
        link.sent += 1
        if link.tlog is not None:
            link.tlog.write(packet)

    def _send_all(self, link: Link, msg: Any) -> None:
        packet = self.codec.encode(msg)
        for addr in link.destinations(self.now_s):
            link.endpoint.send(packet, addr)
            link.sent += 1
        if link.tlog is not None:
            link.tlog.write(packet)

    # ------------------------------------------------------------------ telemetry
    def heartbeat(self) -> Any:
        """The HEARTBEAT PX4 would send now."""
        return heartbeat_message(self.codec, self.autopilot, int(self.params["MAV_TYPE"]))

    def _build(self, name: str, view: telemetry.Px4View) -> Any | None:
        """The message ``name`` as of now (the state seen through ``view``), or ``None`` if PX4 would not send it
        (e.g. no position estimate)."""
        t, state, codec = self.now_s, self.state, self.codec
        # The autopilot's clock counts from its boot and keeps running while the simulation slips.
        stamp_s = t - self.boot_world_s + self.slipped_s
        if name == "HEARTBEAT":
            return self.heartbeat()
        if name == "SYS_STATUS":
            return sys_status_message(self.codec, self.autopilot, self.now_s, self.params["EMU_EV_TOUT"])
        if name == "EXTENDED_SYS_STATE":
            return codec.mav.extended_sys_state_encode(mav.MAV_VTOL_STATE_UNDEFINED, self.autopilot.landed_state())
        if name == "ATTITUDE":
            return telemetry.attitude_message(codec, stamp_s, view)
        if name == "ATTITUDE_QUATERNION":
            return telemetry.attitude_quaternion_message(codec, stamp_s, view)
        if name == "HIGHRES_IMU":
            alt = self.origin.alt_amsl_m + float(state[2])
            return telemetry.highres_imu_message(codec, stamp_s, view, self._imu_acceleration(), alt, self.imu_noise,
                                                 self.rng)
        if name == "HOME_POSITION":
            return home_position_message(self.codec, self.autopilot, self.origin, self.now_s)
        if name == "TIMESYNC":
            return codec.mav.timesync_encode(0, int(stamp_s * 1e9))
        if not self.autopilot.position_valid(t):
            return None
        if name == "LOCAL_POSITION_NED":
            return telemetry.local_position_ned_message(codec, stamp_s, view)
        if name == "ODOMETRY":
            return telemetry.odometry_message(codec, stamp_s, view)
        return None

    def _imu_acceleration(self) -> Array:
        """The mean acceleration (ENU) since the last HIGHRES_IMU, as an IMU integrates it: floor contacts, which
        last a plant step, are in it however seldom the samples are."""
        dv, t = self.dv_enu_m_s, self.now_s
        last, self._imu_dv_enu_m_s = self._imu_dv_enu_m_s, dv.copy()
        last_t, self._imu_t_s = self._imu_t_s, t
        if last is None or t - last_t <= 0.0:
            return np.zeros(3)
        return (dv - last) / (t - last_t)

    def tick(self, now_s: float, state: Array, dv_enu_m_s: Array) -> None:
        """Send what is due at world time ``now_s``: an immediate heartbeat after a state change, the streams,
        queued STATUSTEXTs and the mocap frames.

        Parameters
        ----------
        now_s : float
            World time, s.
        state : ndarray, shape (13,)
            True state (ENU/FLU).
        dv_enu_m_s : ndarray, shape (3,)
            The vehicle's integrated velocity change so far (ENU; ``VehiclePhysics.dv_enu_m_s``), for the
            accelerometer.
        """
        self.now_s = now_s
        self.state = state
        self.dv_enu_m_s = dv_enu_m_s
        if now_s < self.booting_until_s:  # a booting autopilot says nothing; the lab's mocap goes on
            if self.mocap is not None:
                self.mocap.tick(now_s, state)
            return
        ap = self.autopilot
        if ap.version != self._hb_version:
            self._hb_version = ap.version
            hb = self.heartbeat()
            for link in self.links:
                self._send_all(link, hb)
                link.next_due_s["HEARTBEAT"] = now_s + link.intervals_s["HEARTBEAT"]
        while ap.messages:
            severity, text = ap.messages.pop(0)
            msg = self.codec.mav.statustext_encode(severity, text.encode("ascii", errors="replace"))
            for link in self.links:
                self._send_all(link, msg)
        built: dict[str, Any] = {}  # a message due on both links is built once (the state is the same)
        view: telemetry.Px4View | None = None  # the state as PX4 reports it, once per tick
        for link in self.links:
            if now_s + 1e-9 < link.next_due_min_s:
                continue
            for name, due in link.next_due_s.items():
                if now_s + 1e-9 >= due:
                    interval = link.intervals_s[name]
                    link.next_due_s[name] = telemetry.next_due_s(due, interval, now_s)
                    if name not in built:
                        view = view or telemetry.px4_view(state)
                        built[name] = self._build(name, view)
                    if built[name] is not None:
                        self._send_all(link, built[name])
            link.next_due_min_s = min(link.next_due_s.values(), default=math.inf)
        if self.mocap is not None:
            self.mocap.tick(now_s, state)

    def reboot(self, now_s: float, boot_s: float) -> None:
        """Fault injection: the autopilot restarts now, as after a watchdog reset or a brown-out.

        For ``boot_s`` it sends nothing, ignores every datagram (counted ``rx_while_booting``) and its motors are
        off (in flight the vehicle falls); then it is back with the parameters it had, disarmed, in hold, with no
        setpoint, no fused vision, the default stream rates and its clock (``time_boot_ms``, ``time_usec``)
        restarted. The mocap stream, the lab's, is not affected.

        Parameters
        ----------
        now_s : float
            World time, s.
        boot_s : float
            Boot time, s.
        """
        old = self.autopilot
        yaw = float(frames.quat_to_euler(self.state[6:10])[2])
        self.autopilot = Autopilot(old.vehicle, self.params, home_enu_m=self.state[0:3].copy(), home_yaw_rad=yaw,
                                   plant_dt_s=old.plant_dt_s)
        self.autopilot.state = self.state.copy()
        self.booting_until_s = self.boot_world_s = now_s + boot_s
        for link in self.links:
            link.peers.clear()
            link.intervals_s.clear()
            link.next_due_s.clear()
            for name, rate in link.default_rates_hz.items():
                link.set_rate(name, rate, self.booting_until_s)
        self.counters["reboots"] += 1
        log.warning("%s: autopilot reboot at world time %.3f s (back after %.1f s)", self.name, now_s, boot_s)

    def close(self) -> None:
        """Close the sockets and the logs."""
        for link in self.links:
            link.endpoint.close()
            if link.tlog is not None:
                link.tlog.close()
        if self.mocap is not None:
            self.mocap.endpoint.close()
            if self.mocap.tlog is not None:
                self.mocap.tlog.close()


__all__ = ["API_LINK_RATES_HZ", "GCS_LINK_RATES_HZ", "MODE_OFFBOARD", "EmulatedVehicle", "Link"]

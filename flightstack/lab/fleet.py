"""The fleet console (``flightstack fleet``): every vehicle's status at a glance and team-wide commands.

It runs on the ground PC and talks to each vehicle's PX4 **directly** over the ground-station MAVLink link (the link
QGroundControl would use), not through the onboard processes, so its commands work when those are dead. One UDP
socket listens on the ground port (14550 by default); the vehicles' GCS links send there (on a VOXL2
``voxl-mavlink-server`` forwards PX4's GCS traffic to a ground station that sends it heartbeats; check on your
vehicle), and the messages are told apart by their source system id (``vehicle id + 1``). Each vehicle gets a
:class:`~flightstack.bridge.px4.Px4Link` over that shared socket: heartbeat status, ``EXTENDED_SYS_STATE`` and
acknowledged ``COMMAND_LONG`` s retransmitted like MAVSDK (0.5 s timeout, 3 retries). The console sends its own
``MAV_TYPE_GCS`` heartbeat at 1 Hz to every vehicle (to the address it was last heard from, else to the
companion's GCS port), so PX4 sees a ground station; the companion heartbeat ``Px4Link`` would send is not
forwarded.

Commands (each returns one :class:`CommandReport` per vehicle):

- :meth:`Fleet.start_mission`: the team start of vehicles flown with ``flightstack onboard --start operator``
  (they hover at their mission starts, phase ``ready``, until it comes): one signed ``MAV_CMD_MISSION_START``
  carrying the instant at which every vehicle starts its mission reference, sent on the neighbour channel (to the
  multicast group, or with ``peers`` to every companion's neighbour address; never to PX4), repeated until every
  vehicle has answered that it flies the mission (:mod:`flightstack.comms.team_start`);
- :meth:`Fleet.hold_all`: AUTO.LOITER (Hold) for every armed vehicle;
- :meth:`Fleet.land_all`: AUTO.LAND for every armed vehicle (also the emergency action of ``q`` and Ctrl-C);
- :meth:`Fleet.disarm_landed`: a normal disarm (never forced) of the armed vehicles that report being on the
  ground (``EXTENDED_SYS_STATE``); a vehicle in the air is refused with a message.

With its keyring (``console.keys`` of the site's key folder) the console also listens to the signed neighbour
channel (multicast transport only: with ``peers`` the ground PC is not one of the peers) for each vehicle's phase,
estimator quality and broadcast rate (the onboard loop sends one state per control step), and the distances between
the vehicles: the closest neighbour and the barrier margin, distance minus the required ``d_s + r_i + r_j``. The
team start needs the keyring too; its answers come back to the console's own socket on both transports.

The table and the live keyboard console are in :mod:`flightstack.lab.console`. Times are ``time.time()`` seconds.
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from flightstack.bridge.px4 import COMMAND_RETRIES, COMMAND_TIMEOUT_S, CommandResult, Px4Link
from flightstack.comms.keys import CONSOLE_KEYRING, DEFAULT_CONSOLE_SYSTEM_ID, Keyring, keyring_file, load_keyring
from flightstack.comms.mavlink import (
    PORT_GCS,
    PX4_AUTO_LAND,
    PX4_AUTO_LOITER,
    PX4_MAIN_AUTO,
    DecodeResult,
    MavlinkCodec,
    UdpEndpoint,
    mav,
)
from flightstack.comms.neighbour_wire import MAX_VEHICLE_ID, NeighbourState
from flightstack.comms.neighbours import NeighbourChannel, NeighbourChannelConfig
from flightstack.comms.team_start import MAX_LEAD_S, STALE_AFTER_S, START_COMMAND, StartAck, decode_ack, encode_start
from flightstack.config import ConfigError
from flightstack.lab.site import SiteConfig

__all__ = ["ACTIONS", "CommandReport", "Fleet", "FleetConfig", "VehicleRow"]

log = logging.getLogger(__name__)

#: Team commands of the console: name -> :class:`Fleet` method.
ACTIONS = ("start", "hold", "land", "disarm")
#: Default ground-station port (PX4's GCS link and QGroundControl).
GCS_PORT = PORT_GCS
#: Heartbeats older than this mark a vehicle lost, s (MAVSDK's connection timeout).
LINK_TIMEOUT_S = 3.0
#: Neighbour states older than this are not shown, s.
NEIGHBOUR_STALE_S = 1.0
#: Window of the broadcast-rate estimate, s.
RATE_WINDOW_S = 2.0
_HEARTBEAT_PERIOD_S = 1.0
#: Longest wait for one command's outcome: the first send and every retry time out, plus a margin, s.
_COMMAND_WAIT_S = COMMAND_TIMEOUT_S * (COMMAND_RETRIES + 2)
_POLL_PERIOD_S = 0.02
#: The team start's instant is this far ahead of the command, s: room for repetitions before it.
START_LEAD_S = 1.0
#: Repetition period of the team start, s.
START_RETRY_S = 0.1
#: How long after the start instant (and its stale limit) the console waits for the answers ``mission``, s.
START_CONFIRM_S = 1.0
_MODE_NAMES = {(1, 0): "MANUAL", (2, 0): "ALTCTL", (3, 0): "POSCTL", (4, 1): "READY", (4, 2): "TAKEOFF",
               (4, 3): "HOLD", (4, 4): "MISSION", (4, 5): "RTL", (4, 6): "LAND", (5, 0): "ACRO", (6, 0): "OFFBOARD",
               (7, 0): "STABILIZED"}
_LANDED_NAMES = {mav.MAV_LANDED_STATE_UNDEFINED: "-", mav.MAV_LANDED_STATE_ON_GROUND: "ground",
                 mav.MAV_LANDED_STATE_IN_AIR: "air", mav.MAV_LANDED_STATE_TAKEOFF: "takeoff",
                 mav.MAV_LANDED_STATE_LANDING: "landing"}
_POSITION_SENSORS = (mav.MAV_SYS_STATUS_SENSOR_VISION_POSITION | mav.MAV_SYS_STATUS_SENSOR_GPS
                     | mav.MAV_SYS_STATUS_SENSOR_OPTICAL_FLOW)
_UNKNOWN_VOLTAGE_MV = 65535


@dataclass(frozen=True)
class FleetConfig:
    """Where the console listens and whom it expects.

    Attributes
    ----------
    vehicle_ids : tuple of int
        Mission ids of the vehicles (PX4 system id ``id + 1``).
    listen : tuple of (str, int)
        Local address of the ground-station socket (the vehicles' GCS links send here).
    remotes : dict of int to (str, int)
        Where to send heartbeats to a vehicle not heard from yet (its companion's GCS port); vehicles without an
        entry are waited for.
    neighbours : NeighbourChannelConfig or None
        The neighbour channel to listen to (``None``: no neighbour columns).
    keyring : Keyring or None
        The console's keys (needed with ``neighbours`` and ``start_to``); its system id is ``gcs_system_id``.
    start_to : tuple of (str, int)
        Where the team start is sent: the neighbour channel's multicast group, or every companion's neighbour
        address (``peers``); empty: no team start.
    safety_distance_m : float
        ``d_s`` between quadrotors, m (surface to surface; the paper's 0.4 m).
    gcs_system_id : int
        MAVLink system id of the console (not QGroundControl's 255, so both can command the same vehicles).

    Raises
    ------
    ConfigError
        On an invalid value.
    """

    vehicle_ids: tuple[int, ...]
    listen: tuple[str, int] = ("0.0.0.0", GCS_PORT)
    remotes: dict[int, tuple[str, int]] = field(default_factory=dict)
    neighbours: NeighbourChannelConfig | None = None
    keyring: Keyring | None = field(default=None, repr=False)
    start_to: tuple[tuple[str, int], ...] = ()
    safety_distance_m: float = 0.4
    gcs_system_id: int = DEFAULT_CONSOLE_SYSTEM_ID

    def __post_init__(self) -> None:
        ids = tuple(int(i) for i in self.vehicle_ids)
        if not ids or len(set(ids)) != len(ids) or not all(0 <= i <= MAX_VEHICLE_ID - 1 for i in ids):
            raise ConfigError("not a list of distinct vehicle ids", key_path="vehicle_ids", value=self.vehicle_ids,
                              allowed=f"one or more distinct integers 0..{MAX_VEHICLE_ID - 1}")
        object.__setattr__(self, "vehicle_ids", ids)
        if not 0 <= int(self.listen[1]) <= 65535:
            raise ConfigError("not a UDP port", key_path="listen", value=self.listen, allowed="0..65535")
        if not (math.isfinite(self.safety_distance_m) and self.safety_distance_m >= 0.0):
            raise ConfigError("not a distance", key_path="safety_distance_m", value=self.safety_distance_m,
                              allowed="a finite distance >= 0 m")
        if not 1 <= self.gcs_system_id <= 255 or self.gcs_system_id - 1 in ids:
            raise ConfigError("not a free MAVLink system id", key_path="gcs_system_id", value=self.gcs_system_id,
                              allowed="1..255, not a vehicle's id + 1")
        if self.neighbours is not None and self.keyring is None:
            raise ConfigError("the neighbour channel needs the console's keyring", key_path="keyring",
                              allowed=f"{CONSOLE_KEYRING} of the site's neighbours.key_dir")
        if self.keyring is not None and self.keyring.system_id != self.gcs_system_id:
            raise ConfigError("the keyring is not the console's", key_path="keyring.system_id",
                              value=self.keyring.system_id, allowed=f"{self.gcs_system_id} (gcs_system_id)")
        start_to = tuple((str(host), int(port)) for host, port in self.start_to)
        object.__setattr__(self, "start_to", start_to)
        if start_to and self.keyring is None:
            raise ConfigError("the team start is signed: it needs the console's keyring", key_path="keyring",
                              allowed=f"{CONSOLE_KEYRING} of the site's neighbours.key_dir")
        for i, (host, port) in enumerate(start_to):
            if not host or not 1 <= port <= 65535:
                raise ConfigError("not an address", key_path=f"start_to[{i}]", value=(host, port),
                                  allowed="(host, port 1..65535)")

    @classmethod
    def from_site(cls, site: SiteConfig, *, gcs_port: int = GCS_PORT, listen_host: str | None = None,
                  companion_gcs_port: int = GCS_PORT, safety_distance_m: float = 0.4) -> FleetConfig:
        """The console of a lab: every vehicle of the site, the ground address, the multicast neighbour channel,
        the team start to the multicast group or to every companion's neighbour address (``peers``).

        Parameters
        ----------
        site : SiteConfig
        gcs_port : int
            Ground port the vehicles' GCS links send to.
        listen_host : str, optional
            Address to bind; default ``site.ground.address``.
        companion_gcs_port : int
            Port on each companion that accepts a ground station (voxl-mavlink-server: 14550).
        safety_distance_m : float
            ``d_s``, m (the mission's ``controller.safety_distance_quad_m``).

        Returns
        -------
        FleetConfig

        Raises
        ------
        ConfigError
            If the key file cannot be read or a value is invalid.
        """
        channel = site.neighbours
        neighbours, keyring, start_to = None, None, ()
        if channel is not None:
            keyring = load_keyring(keyring_file(channel.key_dir, None))
            if channel.transport == "mcast":
                neighbours = NeighbourChannelConfig(transport="mcast", group=channel.group, port=channel.port,
                                                    iface=site.ground.address)
                start_to = ((channel.group, channel.port),)
            else:
                log.warning("neighbour channel transport %r: the ground PC is not a peer, no phases or distances "
                            "shown (the team start goes to every companion)", channel.transport)
                start_to = tuple((v.companion, v.neighbour_port or channel.port) for v in site.vehicles)
        return cls(vehicle_ids=tuple(v.id for v in site.vehicles),
                   listen=(listen_host or site.ground.address, gcs_port),
                   remotes={v.id: (v.companion, companion_gcs_port) for v in site.vehicles},
                   neighbours=neighbours, keyring=keyring, start_to=start_to, safety_distance_m=safety_distance_m,
                   gcs_system_id=keyring.system_id if keyring is not None else DEFAULT_CONSOLE_SYSTEM_ID)


@dataclass(frozen=True)
class VehicleRow:
    """One vehicle's line of the table (``None``: not known).

    Attributes
    ----------
    vehicle_id : int
    connected : bool
        A heartbeat arrived within :data:`LINK_TIMEOUT_S`.
    mode : str
        PX4 mode name (``HOLD``, ``OFFBOARD``, ``LAND``, ...), ``-`` before the first heartbeat.
    armed : bool
    landed_state : int
        ``MAV_LANDED_STATE``.
    battery_pct : float or None
        Remaining charge, %.
    battery_v : float or None
        Battery voltage, V.
    position_ok : bool or None
        SYS_STATUS: a position sensor (vision, GPS or flow) present and healthy.
    quality : int or None
        The estimator quality the onboard process broadcasts (-1 failed .. 100).
    phase : str or None
        The onboard process's phase.
    rate_hz : float or None
        Rate of its neighbour broadcasts (one per control step), Hz.
    closest_m : float or None
        Distance to the closest other vehicle, m.
    margin_m : float or None
        Smallest ``distance - (d_s + r_i + r_j)`` over the other vehicles, m (negative: inside the barrier).
    """

    vehicle_id: int
    connected: bool
    mode: str
    armed: bool
    landed_state: int
    battery_pct: float | None
    battery_v: float | None
    position_ok: bool | None
    quality: int | None
    phase: str | None
    rate_hz: float | None
    closest_m: float | None
    margin_m: float | None

    @property
    def on_ground(self) -> bool:
        """Whether PX4 reports the vehicle on the ground."""
        return self.landed_state == mav.MAV_LANDED_STATE_ON_GROUND

    @property
    def landed_name(self) -> str:
        """PX4's landed state as a word (``ground``, ``air``, ``takeoff``, ``landing``; ``?`` if unknown)."""
        return _LANDED_NAMES.get(self.landed_state, "?")


@dataclass(frozen=True)
class CommandReport:
    """What one team command did to one vehicle.

    Attributes
    ----------
    vehicle_id : int
    action : str
        One of :data:`ACTIONS`.
    sent : bool
        Whether a command was sent.
    result : CommandResult or None
        Its acknowledgement (``result.result is None``: none came after the retries); for ``start``, the vehicle's
        last answer and how often the start was sent.
    message : str
        Human-readable outcome.
    phase : str or None
        For ``start``: the vehicle's phase in its last answer (else as its neighbour state says, if known).
    """

    vehicle_id: int
    action: str
    sent: bool
    result: CommandResult | None
    message: str
    phase: str | None = None

    @property
    def accepted(self) -> bool:
        """Whether the vehicle accepted the command (``start``: and answered that it flies the mission)."""
        accepted = self.result is not None and self.result.accepted
        return accepted and self.phase == "mission" if self.action == "start" else accepted


class _RoutedLink:
    """The part of the shared ground socket that belongs to one vehicle, shaped like a ``MavlinkLink``."""

    def __init__(self, endpoint: UdpEndpoint, codec: MavlinkCodec, remote: tuple[str, int] | None) -> None:
        self.endpoint = endpoint
        self.codec = codec
        self.address = remote
        self.inbox = DecodeResult()

    def receive(self) -> DecodeResult:
        inbox, self.inbox = self.inbox, DecodeResult()
        return inbox

    def send(self, msg: Any) -> bytes:
        packet = b""
        if msg.get_type() == "HEARTBEAT":  # Px4Link's companion heartbeat: the fleet sends a GCS one instead
            return packet
        packet = self.codec.encode(msg)
        if self.address is not None:
            self.endpoint.send(packet, self.address)
        return packet

    def close(self) -> None:
        """The socket is the fleet's."""


@dataclass
class _Vehicle:
    vehicle_id: int
    link: _RoutedLink
    px4: Px4Link
    battery_pct: float | None = None
    battery_v: float | None = None
    battery_status_seen: bool = False
    position_ok: bool | None = None
    state: NeighbourState | None = None
    state_times: deque[float] = field(default_factory=lambda: deque(maxlen=512))
    start_ack: StartAck | None = None


class Fleet:
    """Status and team commands of every vehicle over the ground-station link.

    Parameters
    ----------
    config : FleetConfig

    Raises
    ------
    MavlinkError
        If the ground socket or the neighbour socket cannot be opened.
    """

    def __init__(self, config: FleetConfig) -> None:
        self.config = config
        self.codec = MavlinkCodec(config.gcs_system_id, mav.MAV_COMP_ID_MISSIONPLANNER)
        self.endpoint = UdpEndpoint(*config.listen)
        self.vehicles: dict[int, _Vehicle] = {}
        for vid in config.vehicle_ids:
            link = _RoutedLink(self.endpoint, self.codec, config.remotes.get(vid))
            self.vehicles[vid] = _Vehicle(vid, link, Px4Link(link, target_system=vid + 1))  # type: ignore[arg-type]
        self.channel: NeighbourChannel | None = None
        self.commander: NeighbourChannel | None = None
        try:
            if config.neighbours is not None:
                assert config.keyring is not None  # checked by the config
                self.channel = NeighbourChannel(config.neighbours, config.gcs_system_id - 1, config.keyring)
            if config.start_to:
                assert config.keyring is not None  # checked by the config
                # The console's own socket: it sends the team start and receives the answers (sent back to it).
                self.commander = NeighbourChannel(
                    NeighbourChannelConfig(transport="peers", bind=(config.listen[0], 0), peers=config.start_to),
                    config.gcs_system_id - 1, config.keyring, component_id=mav.MAV_COMP_ID_MISSIONPLANNER)
        except Exception:
            self.close()
            raise
        self.foreign = 0
        self._next_heartbeat_s = -math.inf

    @property
    def address(self) -> tuple[str, int]:
        """The local address of the ground socket."""
        return self.endpoint.address

    # ------------------------------------------------------------------ status
    def poll(self, now_s: float | None = None) -> None:
        """Read everything waiting (never blocks), send the GCS heartbeat when due, retransmit pending commands."""
        now_s = time.time() if now_s is None else now_s
        for data, addr in self.endpoint.receive():
            result = self.codec.decode(data)
            for msg in result.messages:
                vehicle = self.vehicles.get(msg.get_srcSystem() - 1)
                if vehicle is None:
                    self.foreign += 1
                    continue
                if msg.get_srcComponent() == mav.MAV_COMP_ID_AUTOPILOT1:
                    vehicle.link.address = addr
                    self._note(vehicle, msg)
                vehicle.link.inbox.messages.append(msg)
        for vehicle in self.vehicles.values():
            vehicle.px4.poll(now_s)
            vehicle.px4.tick(now_s)
        if now_s >= self._next_heartbeat_s:
            self._next_heartbeat_s = now_s + _HEARTBEAT_PERIOD_S
            heartbeat = self.codec.encode(self.codec.mav.heartbeat_encode(
                mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE))
            for vehicle in self.vehicles.values():
                if vehicle.link.address is not None:
                    self.endpoint.send(heartbeat, vehicle.link.address)
        if self.channel is not None:
            for state in self.channel.poll(now_s):
                vehicle = self.vehicles.get(state.vehicle_id)
                if vehicle is not None and (vehicle.state is None or state.t_s > vehicle.state.t_s):
                    vehicle.state = state
                    vehicle.state_times.append(state.t_s)
            self.channel.take_commands()  # answers to the start come to the commander's socket
        if self.commander is not None:
            self.commander.poll(now_s)
            for msg, _ in self.commander.take_commands():
                ack = decode_ack(msg)
                vehicle = self.vehicles.get(ack.vehicle_id) if ack is not None else None
                if vehicle is not None:
                    vehicle.start_ack = ack

    @staticmethod
    def _note(vehicle: _Vehicle, msg: Any) -> None:
        """Keep what the table needs and ``Px4Link`` does not follow: battery and position health."""
        kind = msg.get_type()
        if kind == "BATTERY_STATUS" and int(msg.id) == 0:
            vehicle.battery_status_seen = True
            cells = [int(v) for v in msg.voltages if int(v) != _UNKNOWN_VOLTAGE_MV]
            vehicle.battery_v = sum(cells) * 1e-3 if cells else None
            vehicle.battery_pct = float(msg.battery_remaining) if int(msg.battery_remaining) >= 0 else None
        elif kind == "SYS_STATUS":
            present = int(msg.onboard_control_sensors_present) & _POSITION_SENSORS
            healthy = int(msg.onboard_control_sensors_health) & present
            vehicle.position_ok = bool(healthy) if present else False
            if not vehicle.battery_status_seen:
                mv = int(msg.voltage_battery)
                vehicle.battery_v = mv * 1e-3 if mv not in (0, _UNKNOWN_VOLTAGE_MV) else None
                vehicle.battery_pct = float(msg.battery_remaining) if int(msg.battery_remaining) >= 0 else None

    def rows(self, now_s: float | None = None) -> list[VehicleRow]:
        """The table: one row per vehicle, in id order."""
        now_s = time.time() if now_s is None else now_s
        fresh = {vid: v.state for vid, v in self.vehicles.items()
                 if v.state is not None and now_s - v.state.t_s <= NEIGHBOUR_STALE_S
                 and bool(np.isfinite(v.state.pos_enu_m).all())}
        rows = []
        for vid in sorted(self.vehicles):
            vehicle = self.vehicles[vid]
            st = vehicle.px4.status
            heard = st.last_heartbeat_s > -math.inf
            state = fresh.get(vid)
            closest, margin = self._distances(vid, fresh)
            rows.append(VehicleRow(
                vehicle_id=vid, connected=st.connected(now_s, LINK_TIMEOUT_S),
                mode=_MODE_NAMES.get(st.mode, f"{st.main_mode}.{st.sub_mode}") if heard else "-",
                armed=st.armed, landed_state=st.landed_state, battery_pct=vehicle.battery_pct,
                battery_v=vehicle.battery_v, position_ok=vehicle.position_ok,
                quality=state.quality if state is not None else None,
                phase=state.phase.value if state is not None else None,
                rate_hz=self._rate(vehicle, now_s) if state is not None else None,
                closest_m=closest, margin_m=margin))
        return rows

    def _distances(self, vid: int, fresh: dict[int, NeighbourState]) -> tuple[float | None, float | None]:
        own = fresh.get(vid)
        if own is None:
            return None, None
        closest, margin = math.inf, math.inf
        for other_id, other in fresh.items():
            if other_id == vid:
                continue
            distance = float(np.linalg.norm(other.pos_enu_m - own.pos_enu_m))
            closest = min(closest, distance)
            margin = min(margin, distance - (self.config.safety_distance_m + own.radius_m + other.radius_m))
        return (closest, margin) if math.isfinite(closest) else (None, None)

    @staticmethod
    def _rate(vehicle: _Vehicle, now_s: float) -> float | None:
        times = [t for t in vehicle.state_times if now_s - t <= RATE_WINDOW_S]
        if len(times) < 2 or times[-1] <= times[0]:
            return None
        return (len(times) - 1) / (times[-1] - times[0])

    # ------------------------------------------------------------------ commands
    def start_mission(self, *, lead_s: float = START_LEAD_S) -> list[CommandReport]:
        """The team start: every vehicle hovering ready (``--start operator``) starts its mission reference at the
        same instant, ``lead_s`` from now; waits for the answers.

        The signed start goes to every address of ``config.start_to`` and is repeated every
        :data:`START_RETRY_S` until every vehicle has answered that it flies the mission, or has refused, or
        until :data:`START_CONFIRM_S` after the instant's stale limit.

        Parameters
        ----------
        lead_s : float
            How far ahead the start instant is, s (0 < lead_s <= :data:`~flightstack.comms.team_start.MAX_LEAD_S`).

        Returns
        -------
        list of CommandReport
            One per vehicle, in id order; ``accepted`` when it flies the mission.
        """
        if not 0.0 < lead_s <= MAX_LEAD_S:
            raise ConfigError("out of range", key_path="lead_s", value=lead_s,
                              allowed=f"0 < lead_s <= {MAX_LEAD_S:g} s")
        if self.commander is None:
            return [CommandReport(vid, "start", False, None, "not sent: no team start without the neighbour channel's "
                                                              "key (the site's neighbours section)")
                    for vid in sorted(self.vehicles)]
        self.poll()  # answers to an earlier start are not answers to this one
        for vehicle in self.vehicles.values():
            vehicle.start_ack = None
        now_s = time.time()
        start_s = now_s + lead_s
        deadline = start_s + STALE_AFTER_S + START_CONFIRM_S
        attempts, next_send_s = 0, now_s
        log.info("team start at %.3f (in %.2f s) to %s", start_s, lead_s,
                 ", ".join(f"{h}:{p}" for h, p in self.config.start_to))
        while now_s < deadline and not all(_start_settled(v.start_ack) for v in self.vehicles.values()):
            if now_s >= next_send_s:
                msg = encode_start(self.commander.codec, start_s, attempt=attempts)
                for destination in self.commander.destinations:
                    self.commander.send_message(msg, destination, now_s)
                attempts += 1
                next_send_s = now_s + START_RETRY_S
            time.sleep(_POLL_PERIOD_S)
            self.poll()
            now_s = time.time()
        reports = [self._start_report(vehicle, start_s, attempts) for _, vehicle in sorted(self.vehicles.items())]
        for report in reports:
            log.info("start vehicle %d: %s", report.vehicle_id, report.message)
        return reports

    @staticmethod
    def _start_report(vehicle: _Vehicle, start_s: float, attempts: int) -> CommandReport:
        ack = vehicle.start_ack
        if ack is None:
            phase = vehicle.state.phase.value if vehicle.state is not None else None
            return CommandReport(vehicle.vehicle_id, "start", True, CommandResult(START_COMMAND, None, attempts),
                                 "no answer" + (f" (its neighbour state says phase {phase})" if phase else ""), phase)
        phase = ack.phase.value
        if ack.started:
            message = f"started: mission clock from {start_s:.3f}" if ack.holds(start_s) else \
                "already flying the mission (started by an earlier start)"
        elif ack.result == mav.MAV_RESULT_ACCEPTED:
            message = f"accepted, but still in phase {phase} when the console stopped waiting"
        elif ack.result == mav.MAV_RESULT_TEMPORARILY_REJECTED:
            message = f"refused: not ready (phase {phase})"
        elif ack.result == mav.MAV_RESULT_UNSUPPORTED:
            message = "refused: it starts by itself (onboard --start auto)"
        elif ack.phase.value == "ready":
            message = "refused: the start instant is stale or too far ahead on its clock (check the clocks)"
        else:
            message = f"refused: past its start (phase {phase})"
        return CommandReport(vehicle.vehicle_id, "start", True, CommandResult(START_COMMAND, ack.result, attempts),
                             message, phase)

    def hold_all(self) -> list[CommandReport]:
        """AUTO.LOITER (Hold) for every armed vehicle; waits for the acknowledgements."""
        return self._run("hold", lambda v: self._needs_armed(v),
                         lambda px4, now, done: px4.set_mode(PX4_MAIN_AUTO, PX4_AUTO_LOITER, now, done))

    def land_all(self) -> list[CommandReport]:
        """AUTO.LAND for every armed vehicle (the emergency action); waits for the acknowledgements."""
        return self._run("land", lambda v: self._needs_armed(v),
                         lambda px4, now, done: px4.set_mode(PX4_MAIN_AUTO, PX4_AUTO_LAND, now, done))

    def disarm_landed(self) -> list[CommandReport]:
        """A normal disarm (never forced) of every armed vehicle that reports being on the ground.

        Vehicles in the air (or whose landed state is unknown) are refused with a message, not commanded.
        """
        def refuse(vehicle: _Vehicle) -> str | None:
            reason = self._needs_armed(vehicle)
            if reason is None and vehicle.px4.status.landed_state != mav.MAV_LANDED_STATE_ON_GROUND:
                state = _LANDED_NAMES.get(vehicle.px4.status.landed_state, str(vehicle.px4.status.landed_state))
                reason = f"refused: not on the ground (landed state {state})"
            return reason

        return self._run("disarm", refuse, lambda px4, now, done: px4.disarm(now, done))

    @staticmethod
    def _needs_armed(vehicle: _Vehicle) -> str | None:
        st = vehicle.px4.status
        if st.last_heartbeat_s == -math.inf:
            return "not sent: no heartbeat from this vehicle"
        if not st.armed:
            return "nothing to do: disarmed"
        return None

    def _run(self, action: str, refuse: Callable[[_Vehicle], str | None],
             send: Callable[[Px4Link, float, Callable[[CommandResult], None]], bool]) -> list[CommandReport]:
        self.poll()
        results: dict[int, CommandResult] = {}
        reports: dict[int, CommandReport] = {}
        waiting: list[int] = []
        now_s = time.time()
        for vid, vehicle in sorted(self.vehicles.items()):
            reason = refuse(vehicle)
            if reason is None and not send(vehicle.px4, now_s, lambda r, vid=vid: results.__setitem__(vid, r)):
                reason = "not sent: a previous command of the same kind is still pending"
            if reason is not None:
                reports[vid] = CommandReport(vid, action, False, None, reason)
            else:
                waiting.append(vid)
        deadline = now_s + _COMMAND_WAIT_S
        while any(vid not in results for vid in waiting) and time.time() < deadline:
            time.sleep(_POLL_PERIOD_S)
            self.poll()
        for vid in waiting:
            result = results.get(vid)
            if result is None or result.result is None:
                message = "no acknowledgement"
            elif result.accepted:
                message = "accepted"
            else:
                message = f"refused by PX4 ({_result_name(result.result)})"
            reports[vid] = CommandReport(vid, action, True, result, message)
            log.info("%s vehicle %d: %s", action, vid, message)
        return [reports[vid] for vid in sorted(reports)]

    def command(self, action: str) -> list[CommandReport]:
        """Run a team command by name (:data:`ACTIONS`)."""
        if action not in ACTIONS:
            raise ConfigError("unknown fleet command", key_path="command", value=action, allowed=", ".join(ACTIONS))
        return {"start": self.start_mission, "hold": self.hold_all, "land": self.land_all,
                "disarm": self.disarm_landed}[action]()

    def wait_for_vehicles(self, timeout_s: float, *, settle_s: float = 0.0) -> list[int]:
        """Poll until every vehicle has been heard from or ``timeout_s`` has passed, then ``settle_s`` more (for
        the 1 Hz status messages).

        Returns
        -------
        list of int
            The ids of the vehicles not heard from.
        """
        now_s = time.time()
        deadline, settled = now_s + timeout_s, math.inf
        while now_s < min(deadline, settled):
            self.poll(now_s)
            if settled == math.inf and all(v.px4.status.last_heartbeat_s > -math.inf for v in self.vehicles.values()):
                settled = now_s + settle_s
            time.sleep(_POLL_PERIOD_S)
            now_s = time.time()
        self.poll()
        return [vid for vid, v in sorted(self.vehicles.items()) if v.px4.status.last_heartbeat_s == -math.inf]

    def close(self) -> None:
        """Close the sockets."""
        self.endpoint.close()
        for channel in (self.channel, self.commander):
            if channel is not None:
                channel.close()

    def __enter__(self) -> Fleet:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _start_settled(ack: StartAck | None) -> bool:
    """Whether a vehicle's answer to the team start is final: it flies the mission, or refused for good."""
    return ack is not None and (ack.started or ack.result in (mav.MAV_RESULT_DENIED, mav.MAV_RESULT_UNSUPPORTED))


def _result_name(result: int) -> str:
    entry = mav.enums["MAV_RESULT"].get(result)
    return entry.name if entry is not None else str(result)

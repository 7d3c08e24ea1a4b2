"""The observation window of a preflight: the links the onboard process will use, opened as the site configures
them and watched for a while (:class:`Watch`), and what was seen on them (:class:`Seen`)."""

from __future__ import annotations

import logging
import math
import selectors
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from flightstack import frames
from flightstack.bridge.px4 import Px4Link
from flightstack.bridge.setpoints import vision_odometry_message
from flightstack.comms.keys import keyring_file, load_keyring
from flightstack.comms.mavlink import DecodeResult, MavlinkCodec, MavlinkError, MavlinkLink, mav, nan_params
from flightstack.comms.neighbour_wire import NeighbourState, Phase
from flightstack.comms.neighbours import NeighbourChannel, NeighbourChannelConfig
from flightstack.config import ConfigError
from flightstack.estimation.config import EstimatorConfig
from flightstack.estimation.mocap import MocapSample, MocapSource, MocapSourceError, open_mocap_source
from flightstack.lab.site import SiteConfig, mocap_source_spec, neighbour_spec

__all__ = ["Seen", "Watch"]

log = logging.getLogger(__name__)

_PARAMS = ("COM_OF_LOSS_T", "COM_OBL_RC_ACT", "EKF2_EV_CTRL", "EKF2_HGT_REF", "THR_MDL_FAC")
_VISION_RATE_HZ = 50.0
_PROBE_RATE_HZ = 10.0
_NOT_AUTOPILOT_TYPES = frozenset({mav.MAV_TYPE_GCS, mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_TYPE_GIMBAL,
                                  mav.MAV_TYPE_ADSB, mav.MAV_TYPE_CAMERA})


class _TapLink(MavlinkLink):
    """A :class:`MavlinkLink` that also keeps every message received, for the checks to read."""

    def __init__(self, connection: str, codec: MavlinkCodec) -> None:
        super().__init__(connection, codec)
        self.messages: list[Any] = []

    def receive(self, max_reads: int = 64) -> DecodeResult:
        result = super().receive(max_reads)
        self.messages.extend(result.messages)
        return result


@dataclass
class Seen:
    """What the observation window collected."""

    start_s: float = 0.0
    end_s: float = 0.0
    px4_error: str | None = None
    heartbeats: dict[int, Any] = field(default_factory=dict)
    version: int | None = None
    sys_status: Any = None
    local_positions: list[tuple[float, np.ndarray]] = field(default_factory=list)
    mocap_error: str | None = None
    mocap_stamped: bool = False
    samples: list[MocapSample] = field(default_factory=list)
    vision_sent: int = 0
    neighbour_error: str | None = None
    neighbour_spec: str | None = None
    neighbour_counters: Counter[str] = field(default_factory=Counter)
    heard: Counter[int] = field(default_factory=Counter)
    probes_back: int | None = None
    params: dict[str, float] = field(default_factory=dict)
    armed: bool = False
    system_id: int | None = None


class Watch:
    """Opens the links, runs the observation window, closes the links."""

    def __init__(self, site: SiteConfig, vehicle_id: int, team_ids: Sequence[int], skip: Sequence[str],
                 radius_m: float | None) -> None:
        self.site = site
        self.radius_m = radius_m
        self.vehicle = site.vehicle(vehicle_id)
        self.vehicle_id = vehicle_id
        self.seen = Seen()
        self.selector = selectors.DefaultSelector()
        self.px4: Px4Link | None = None
        self.tap: _TapLink | None = None
        self.mocap: MocapSource | None = None
        self.channel: NeighbourChannel | None = None
        self.listener: NeighbourChannel | None = None
        self.estimator = EstimatorConfig()
        try:
            self._open(team_ids, skip)
        except BaseException:
            self.close()
            raise

    def _register(self, source: Any) -> None:
        try:
            self.selector.register(source.fileno(), selectors.EVENT_READ)
        except (OSError, ValueError, TypeError):
            pass  # read on every pass anyway

    def _open(self, team_ids: Sequence[int], skip: Sequence[str]) -> None:
        seen, site, vehicle = self.seen, self.site, self.vehicle
        codec = MavlinkCodec(self.vehicle_id + 1, mav.MAV_COMP_ID_ONBOARD_COMPUTER)
        try:
            self.tap = _TapLink(vehicle.px4, codec)
            self.px4 = Px4Link(self.tap)
            self._register(self.tap)
        except MavlinkError as exc:
            seen.px4_error = str(exc)
        spec = mocap_source_spec(site, self.vehicle_id)
        try:
            self.mocap = open_mocap_source(spec, body=vehicle.body, latency_s=site.mocap.latency_s,
                                           backend_options=site.mocap.options)
            self._register(self.mocap)
        except MocapSourceError as exc:
            seen.mocap_error = str(exc)
        seen.mocap_stamped = site.mocap.kind == "relay"  # relayed poses carry capture stamps
        seen.neighbour_spec = neighbour_spec(site, self.vehicle_id, team_ids)
        if seen.neighbour_spec is None or "neighbours" in skip:
            return
        assert site.neighbours is not None  # neighbour_spec
        try:
            keyring = load_keyring(keyring_file(site.neighbours.key_dir, self.vehicle_id))
            config = NeighbourChannelConfig.parse(seen.neighbour_spec, own_id=self.vehicle_id)
            self.channel = NeighbourChannel(config, own_id=self.vehicle_id, keyring=keyring)
            if self.radius_m is None:  # no mission: the size receivers assume for a vehicle that sends none
                self.radius_m = config.default_radius_m
            self._register(self.channel)
            if config.transport == "mcast":  # a second member of the group hears the own probes
                self.listener = NeighbourChannel(config, own_id=self.vehicle_id, keyring=keyring)
                self._register(self.listener)
                seen.probes_back = 0
        except (ConfigError, MavlinkError) as exc:
            seen.neighbour_error = str(exc)

    def run(self, duration_s: float) -> Seen:
        seen = self.seen
        seen.start_s = start = time.time()
        deadline = start + duration_s
        requested = False
        next_vision = next_probe = start
        last_sent_capture = -math.inf
        while True:
            now = time.time()
            if now >= deadline:
                break
            self.selector.select(min(0.01, deadline - now))
            now = time.time()
            self._read(now)
            if self.channel is not None and now >= next_probe:
                next_probe = now + 1.0 / _PROBE_RATE_HZ
                self._send_probe(now)
            if self.px4 is None:
                continue
            self.px4.tick(now)
            status = self.px4.status
            if status.system_id is None:
                continue
            if not requested:
                requested = True
                for name in _PARAMS:
                    self.px4.request_param(name, now)
                self.px4.command(mav.MAV_CMD_REQUEST_MESSAGE, nan_params(mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION), now)
            if seen.samples and not status.armed and now >= next_vision \
                    and seen.samples[-1].t_capture_s > last_sent_capture:
                next_vision = now + 1.0 / _VISION_RATE_HZ
                last_sent_capture = self._send_vision(seen.samples[-1])
        seen.end_s = time.time()
        if self.px4 is not None:
            seen.params = dict(self.px4.status.params)
            seen.armed = self.px4.status.armed
            seen.system_id = self.px4.status.system_id
        if self.channel is not None:
            seen.neighbour_counters = Counter(self.channel.counters)
        return seen

    def _read(self, now: float) -> None:
        seen = self.seen
        if self.px4 is not None and self.tap is not None:
            self.px4.poll(now)
            for msg in self.tap.messages:
                self._message(msg, now)
            self.tap.messages.clear()
        if self.mocap is not None:
            seen.samples.extend(self.mocap.poll())
        if self.channel is not None:
            for state in self.channel.poll(now):
                seen.heard[state.vehicle_id] += 1
        if self.listener is not None and seen.probes_back is not None:
            self.listener.poll(now)
            seen.probes_back = self.listener.counters["own"]  # our datagrams, delivered back by the group

    def _message(self, msg: Any, now: float) -> None:
        seen = self.seen
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            if msg.get_srcComponent() == mav.MAV_COMP_ID_AUTOPILOT1 and int(msg.type) not in _NOT_AUTOPILOT_TYPES \
                    and int(msg.autopilot) != mav.MAV_AUTOPILOT_INVALID:
                seen.heartbeats[msg.get_srcSystem()] = msg
            return
        assert self.px4 is not None
        if msg.get_srcSystem() != self.px4.status.system_id:
            return
        if kind == "AUTOPILOT_VERSION":
            seen.version = int(msg.flight_sw_version)
        elif kind == "SYS_STATUS":
            seen.sys_status = msg
        elif kind == "LOCAL_POSITION_NED":
            seen.local_positions.append((now, frames.ned_to_enu(np.array([msg.x, msg.y, msg.z], dtype=float))))

    def _send_vision(self, sample: MocapSample) -> float:
        assert self.px4 is not None
        est = self.estimator
        self.px4.send(vision_odometry_message(
            self.px4.codec, time_usec=round(sample.t_capture_s * 1e6), pos_enu_m=sample.pos_enu_m,
            q_enu_flu_wxyz=sample.q_enu_flu_wxyz, pos_std_m=max(est.mocap_pos_std_m, 1e-3),
            angle_std_rad=max(est.mocap_att_std_rad, 1e-3)))
        self.seen.vision_sent += 1
        return sample.t_capture_s

    def _send_probe(self, now: float) -> None:
        assert self.channel is not None
        samples = self.seen.samples
        fresh = bool(samples) and now - samples[-1].t_arrival_s < 0.5
        pos = samples[-1].pos_enu_m if fresh else np.full(3, math.nan)
        assert self.radius_m is not None  # set with the channel
        self.channel.send(NeighbourState(vehicle_id=self.vehicle_id, t_s=now, pos_enu_m=pos, vel_enu_m_s=np.zeros(3),
                                         radius_m=self.radius_m, quality=100 if fresh else -1, phase=Phase.IDLE), now)

    def close(self) -> None:
        for item in (self.px4, self.mocap, self.channel, self.listener):
            if item is not None:
                try:
                    item.close()
                except OSError as exc:
                    log.debug("close %r: %s", item, exc)
        self.selector.close()

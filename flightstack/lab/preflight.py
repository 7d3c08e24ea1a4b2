"""``flightstack preflight --site SITE --vehicle ID [--mission M] [--json]``: is this vehicle ready to fly here?

Run on the vehicle's companion, with the vehicle on the floor, disarmed, and the onboard process not running.
For ``duration_s`` (the site's ``preflight.duration_s``) :func:`run_preflight` watches the links the onboard
process will use, exactly as the site configures them (:mod:`flightstack.lab.site`):

- the PX4 link (:class:`~flightstack.bridge.px4.Px4Link`, the same ids as the onboard process): heartbeats,
  ``AUTOPILOT_VERSION`` (asked with ``MAV_CMD_REQUEST_MESSAGE``), the parameters the stack relies on
  (``PARAM_REQUEST_READ``), ``SYS_STATUS`` and ``LOCAL_POSITION_NED``;
- the mocap source: every pose of the vehicle's rigid body, with its capture and arrival times;
- PX4's vision input: each mocap pose is sent to PX4 as vision ``ODOMETRY`` at up to 50 Hz, as the onboard process
  does (:func:`~flightstack.bridge.setpoints.vision_odometry_message`);
- the neighbour channel (team missions): the vehicle's state (phase ``idle``) is broadcast signed at 10 Hz, and
  what arrives is verified; with multicast a second socket on the group checks that the own probe comes back.

Then each check is judged (:data:`CHECKS`); every result says what was seen and, when it fails, how to fix it:

``autopilot``
    A PX4 heartbeat arrived, from system id ``vehicle id + 1`` (what the onboard process talks to), disarmed.
``version``
    ``AUTOPILOT_VERSION`` answers with PX4 v1.14 or newer (``EKF2_EV_CTRL``, vision ``ODOMETRY`` routing and the
    rate setpoints the stack sends).
``COM_OF_LOSS_T``
    The offboard-loss timeout is in ``(0, offboard_loss_max_s]``: PX4 reacts quickly when the stack stops.
``COM_OBL_RC_ACT``
    The offboard-loss action is one the site accepts (land or hold in a mocap lab).
``EKF2_EV_CTRL``
    External-vision fusion includes horizontal and vertical position (and yaw if the site requires it).
``EKF2_HGT_REF``
    The height reference is vision (3); skipped when the autopilot has no such parameter.
``THR_MDL_FAC``
    PX4's thrust-curve factor matches the vehicle file's ``thrust_model_factor`` within 0.02 (needs the mission).
``mocap``
    Poses of the body arrive at ``mocap_min_rate_hz`` or more, and the vehicle stands level (a tilt above
    ``max_tilt_rad`` means a wrong up axis or rigid-body definition).
``mocap_latency``
    Relayed poses (capture stamps): median arrival minus capture at most ``mocap_max_latency_s``.
``vision``
    PX4 fuses the vision input: ``SYS_STATUS`` does not report the vision sensor unhealthy, and
    ``LOCAL_POSITION_NED`` (second half of the window) follows the mocap position within ``vision_max_error_m``.
``neighbours``
    Signed packets of other vehicles are accepted (or, with no other vehicle on, the own probe came back through
    the multicast group). Packets that fail signature verification mean a different key somewhere: "wrong signing
    key". Signing timestamps outside the accepted window mean unsynchronized clocks.
``clock``
    Relayed poses: the 5th percentile of (arrival - capture stamp) minus ``clock.expected_latency_s`` is within
    ``clock.max_offset_s``: the companion's clock agrees with the ground PC's.
``cpu``
    :func:`cpu_headroom`: a few hundred steps of the mission's NMPC for this vehicle, with ``cpu_neighbours``
    quadrotors in range and the mission's obstacles; the p99 step time is at most ``cpu_max_fraction`` of the
    control period.

A check whose input is missing (no autopilot, no mocap poses) is ``skip`` with the reason; the root cause is the
failing check. :attr:`PreflightReport.ok` (exit status 0) means no check failed.
"""

from __future__ import annotations

import logging
import math
import selectors
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from flightstack import frames
from flightstack.bridge.px4 import Px4Link
from flightstack.bridge.setpoints import vision_odometry_message
from flightstack.comms.mavlink import DecodeResult, MavlinkCodec, MavlinkError, MavlinkLink, mav, nan_params
from flightstack.comms.neighbour_wire import MAX_VEHICLE_ID, NeighbourState, Phase
from flightstack.comms.neighbours import NeighbourChannel, NeighbourChannelConfig, load_signing_key
from flightstack.config import ConfigError, MissionConfig
from flightstack.estimation.config import EstimatorConfig
from flightstack.estimation.mocap import MocapSample, MocapSource, MocapSourceError, open_mocap_source
from flightstack.lab.site import OFFBOARD_LOSS_ACTIONS, SiteConfig, mocap_source_spec, neighbour_spec

__all__ = ["CHECKS", "CheckResult", "PreflightReport", "cpu_check", "cpu_headroom", "format_report", "run_preflight"]

log = logging.getLogger(__name__)

#: The checks, in report order.
CHECKS = ("autopilot", "version", "COM_OF_LOSS_T", "COM_OBL_RC_ACT", "EKF2_EV_CTRL", "EKF2_HGT_REF", "THR_MDL_FAC",
          "mocap", "mocap_latency", "vision", "neighbours", "clock", "cpu")
_PARAMS = ("COM_OF_LOSS_T", "COM_OBL_RC_ACT", "EKF2_EV_CTRL", "EKF2_HGT_REF", "THR_MDL_FAC")
#: Oldest PX4 the stack supports (EKF2_EV_CTRL, vision ODOMETRY routing).
MIN_PX4_VERSION = (1, 14)
_THRUST_FACTOR_TOLERANCE = 0.02
_VISION_RATE_HZ = 50.0
_PROBE_RATE_HZ = 10.0
_EKF2_HGT_REF_VISION = 3
_NOT_AUTOPILOT_TYPES = frozenset({mav.MAV_TYPE_GCS, mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_TYPE_GIMBAL,
                                  mav.MAV_TYPE_ADSB, mav.MAV_TYPE_CAMERA})
#: Verifier verdicts that mean "signed with another key" and "clocks apart".
_KEY_VERDICTS = ("bad_signature",)
_CLOCK_VERDICTS = ("too_old", "future", "future_state")


@dataclass(frozen=True)
class CheckResult:
    """One preflight item.

    Attributes
    ----------
    name : str
        One of :data:`CHECKS`.
    status : str
        ``"pass"``, ``"fail"`` or ``"skip"`` (does not apply, or its input is missing).
    detail : str
        What was seen.
    fix : str
        What to do when it failed.
    data : dict
        The measured numbers.
    """

    name: str
    status: str
    detail: str
    fix: str = ""
    data: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class PreflightReport:
    """All results of one preflight.

    Attributes
    ----------
    site : str
    vehicle_id : int
    mission : str or None
    results : tuple of CheckResult
    """

    site: str
    vehicle_id: int
    mission: str | None
    results: tuple[CheckResult, ...]

    @property
    def ok(self) -> bool:
        """Whether no check failed."""
        return not self.failed

    @property
    def failed(self) -> list[str]:
        """Names of the failed checks."""
        return [r.name for r in self.results if r.status == "fail"]

    def result(self, name: str) -> CheckResult:
        """The result of check ``name``."""
        return next(r for r in self.results if r.name == name)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {"ok": self.ok, "site": self.site, "vehicle_id": self.vehicle_id, "mission": self.mission,
                "failed": self.failed, "checks": [asdict(r) for r in self.results]}


def format_report(report: PreflightReport) -> str:
    """The report as aligned text lines: ``PASS name: detail`` and an indented ``fix:`` line for failures."""
    lines = [f"preflight of vehicle {report.vehicle_id} in site {report.site!r}"
             + (f" for mission {report.mission!r}" if report.mission else "")]
    width = max(len(name) for name in CHECKS)
    for r in report.results:
        lines.append(f"  {r.status.upper():4} {r.name:<{width}}  {r.detail}")
        if r.status == "fail" and r.fix:
            lines.append(f"       {'':<{width}}  fix: {r.fix}")
    lines.append("all checks passed" if report.ok else f"FAILED: {', '.join(report.failed)}")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------------------------------
# Watching the links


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
class _Seen:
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


class _Watch:
    """Opens the links, runs the observation window, closes the links."""

    def __init__(self, site: SiteConfig, vehicle_id: int, team_ids: Sequence[int], skip: Sequence[str],
                 radius_m: float | None) -> None:
        self.site = site
        self.radius_m = radius_m
        self.vehicle = site.vehicle(vehicle_id)
        self.vehicle_id = vehicle_id
        self.seen = _Seen()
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
            key = load_signing_key(site.neighbours.key_file)
            config = NeighbourChannelConfig.parse(seen.neighbour_spec, own_id=self.vehicle_id)
            self.channel = NeighbourChannel(config, own_id=self.vehicle_id, key=key)
            if self.radius_m is None:  # no mission: the size receivers assume for a vehicle that sends none
                self.radius_m = config.default_radius_m
            self._register(self.channel)
            if config.transport == "mcast":  # a second member of the group hears the own probes
                self.listener = NeighbourChannel(config, own_id=MAX_VEHICLE_ID, key=key)
                self._register(self.listener)
                seen.probes_back = 0
        except (ConfigError, MavlinkError) as exc:
            seen.neighbour_error = str(exc)

    def run(self, duration_s: float) -> _Seen:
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
            seen.probes_back += sum(1 for s in self.listener.poll(now) if s.vehicle_id == self.vehicle_id)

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


# --------------------------------------------------------------------------------------------------------------------
# Judging


def _skip(name: str, why: str) -> CheckResult:
    return CheckResult(name, "skip", why)


class _Judge:
    """Turns what was seen into the check results."""

    def __init__(self, site: SiteConfig, vehicle_id: int, mission: MissionConfig | None, seen: _Seen) -> None:
        self.site = site
        self.vehicle = site.vehicle(vehicle_id)
        self.vehicle_id = vehicle_id
        self.mission = mission
        self.seen = seen
        self.limits = site.preflight
        self.window_s = max(seen.end_s - seen.start_s, 1e-9)

    # ---------------------------------------------------------------- autopilot
    def autopilot(self) -> CheckResult:
        seen, v = self.seen, self.vehicle
        expected = self.vehicle_id + 1
        fix_link = (f"check vehicles[id {v.id}].px4 = {v.px4!r} in the site, that PX4 is powered and its MAVLink "
                    "instance is in Onboard mode (on a VOXL2: that voxl-mavlink-server runs)")
        if seen.px4_error is not None:
            return CheckResult("autopilot", "fail", seen.px4_error, fix_link)
        if not seen.heartbeats:
            return CheckResult("autopilot", "fail", f"no PX4 heartbeat on {v.px4} in {self.window_s:.1f} s", fix_link)
        if expected not in seen.heartbeats:
            found = sorted(seen.heartbeats)
            return CheckResult("autopilot", "fail", f"the autopilot is system {found[0]}, the stack expects "
                               f"{expected} (vehicle id + 1)", f"param set MAV_SYS_ID {expected}, then reboot PX4",
                               {"system_ids": found})
        hb = seen.heartbeats[expected]
        if int(hb.autopilot) != mav.MAV_AUTOPILOT_PX4:
            return CheckResult("autopilot", "fail", f"the autopilot is not PX4 (MAV_AUTOPILOT {int(hb.autopilot)})",
                               "the stack drives PX4 only")
        if seen.armed:
            return CheckResult("autopilot", "fail", "the vehicle is armed", "preflight is for a vehicle on the "
                               "floor: land and disarm first")
        return CheckResult("autopilot", "pass", f"PX4 system {expected}, disarmed", data={"system_id": expected})

    def _no_autopilot(self, name: str) -> CheckResult | None:
        if self.seen.system_id is None or self.vehicle_id + 1 not in self.seen.heartbeats:
            return _skip(name, "not checked: no autopilot (see autopilot)")
        return None

    def version(self) -> CheckResult:
        skipped = self._no_autopilot("version")
        if skipped is not None:
            return skipped
        word = self.seen.version
        if word is None:
            return CheckResult("version", "fail", "no AUTOPILOT_VERSION answer to MAV_CMD_REQUEST_MESSAGE",
                               "update PX4 (v1.14 or newer answers it); check that the link passes commands")
        major, minor, patch = word >> 24 & 0xFF, word >> 16 & 0xFF, word >> 8 & 0xFF
        text = f"PX4 v{major}.{minor}.{patch}"
        data = {"version": [major, minor, patch]}
        if (major, minor) < MIN_PX4_VERSION:
            return CheckResult("version", "fail", f"{text} is older than v{MIN_PX4_VERSION[0]}.{MIN_PX4_VERSION[1]}",
                               "update PX4: the stack needs EKF2_EV_CTRL and ODOMETRY vision routing (v1.14+)", data)
        return CheckResult("version", "pass", text, data=data)

    # ---------------------------------------------------------------- parameters
    def _param(self, name: str) -> tuple[float | None, CheckResult | None]:
        skipped = self._no_autopilot(name)
        if skipped is not None:
            return None, skipped
        value = self.seen.params.get(name)
        if value is None:
            return None, CheckResult(name, "fail", f"PX4 did not answer the request for {name}",
                                     "check that the link passes parameter traffic (and the PX4 version)")
        return value, None

    def offboard_loss_timeout(self) -> CheckResult:
        value, early = self._param("COM_OF_LOSS_T")
        if early is not None:
            return early
        assert value is not None
        limit = self.limits.offboard_loss_max_s
        data = {"value": value, "max": limit}
        if not 0.0 < value <= limit:
            return CheckResult("COM_OF_LOSS_T", "fail", f"offboard loss timeout {value:g} s (allowed: above 0, at most "
                               f"{limit:g} s)", f"param set COM_OF_LOSS_T {min(0.5, limit):g}", data)
        return CheckResult("COM_OF_LOSS_T", "pass", f"offboard loss timeout {value:g} s", data=data)

    def offboard_loss_action(self) -> CheckResult:
        value, early = self._param("COM_OBL_RC_ACT")
        if early is not None:
            return early
        assert value is not None
        allowed = self.limits.offboard_loss_actions
        names = {code: name for name, code in OFFBOARD_LOSS_ACTIONS.items()}
        action = names.get(round(value), f"unknown ({value:g})")
        data = {"value": value, "action": action, "allowed": list(allowed)}
        if action not in allowed:
            best = allowed[0]
            return CheckResult("COM_OBL_RC_ACT", "fail", f"offboard loss action is {action} ({value:g}); the site "
                               f"accepts {', '.join(allowed)}",
                               f"param set COM_OBL_RC_ACT {OFFBOARD_LOSS_ACTIONS[best]} ({best})", data)
        return CheckResult("COM_OBL_RC_ACT", "pass", f"offboard loss action {action} ({value:g})", data=data)

    def vision_control(self) -> CheckResult:
        value, early = self._param("EKF2_EV_CTRL")
        if early is not None:
            return early
        assert value is not None
        bits = round(value)
        need = 0b1011 if self.limits.require_vision_yaw else 0b0011
        data = {"value": bits, "required_bits": need}
        parts = [name for bit, name in ((1, "horizontal position"), (2, "vertical position"), (4, "velocity"),
                                        (8, "yaw")) if bits & bit]
        fused = ", ".join(parts) or "nothing"
        if bits & need != need:
            return CheckResult("EKF2_EV_CTRL", "fail", f"EKF2 fuses {fused} from vision ({bits})",
                               f"param set EKF2_EV_CTRL {bits | need | 0b1000} (position and yaw), then reboot PX4",
                               data)
        return CheckResult("EKF2_EV_CTRL", "pass", f"EKF2 fuses {fused} from vision ({bits})", data=data)

    def height_reference(self) -> CheckResult:
        skipped = self._no_autopilot("EKF2_HGT_REF")
        if skipped is not None:
            return skipped
        value = self.seen.params.get("EKF2_HGT_REF")
        if value is None:
            return _skip("EKF2_HGT_REF", "not reported by this autopilot")
        data = {"value": value}
        if round(value) != _EKF2_HGT_REF_VISION:
            return CheckResult("EKF2_HGT_REF", "fail", f"EKF2 height reference is {value:g}, not vision (3)",
                               "param set EKF2_HGT_REF 3, then reboot PX4", data)
        return CheckResult("EKF2_HGT_REF", "pass", "EKF2 height reference is vision (3)", data=data)

    def thrust_curve(self) -> CheckResult:
        if self.mission is None:
            return _skip("THR_MDL_FAC", "not checked: give --mission (the vehicle file holds the thrust curve)")
        value, early = self._param("THR_MDL_FAC")
        if early is not None:
            return early
        assert value is not None
        vehicle = self.mission.vehicle_by_id(self.vehicle_id).vehicle
        expected = vehicle.thrust_model_factor
        data = {"value": value, "vehicle_file": expected, "tolerance": _THRUST_FACTOR_TOLERANCE}
        if abs(value - expected) > _THRUST_FACTOR_TOLERANCE:
            where = vehicle.source or vehicle.name
            return CheckResult("THR_MDL_FAC", "fail", f"PX4 THR_MDL_FAC = {value:.3g}, the vehicle file says "
                               f"{expected:.3g}", f"param set THR_MDL_FAC {expected:g}, or correct thrust_model_factor "
                               f"in {where} from a thrust-stand fit", data)
        return CheckResult("THR_MDL_FAC", "pass", f"THR_MDL_FAC = {value:.3g} (vehicle file {expected:.3g})", data=data)

    # ---------------------------------------------------------------- mocap
    def _mocap_fix(self) -> str:
        v, mocap = self.vehicle, self.site.mocap
        if mocap.kind == "relay":
            return (f"start the relay on the ground PC (flightstack mocap-relay --site ...); check that rigid body "
                    f"{v.body!r} is tracked, that the relay sends to {v.companion}:{v.mocap_port} and that no "
                    "firewall drops it")
        return f"check that rigid body {v.body!r} is tracked and named so, and mocap.host = {mocap.host!r}"

    def mocap(self) -> CheckResult:
        seen, limits = self.seen, self.limits
        if seen.mocap_error is not None:
            fix = "another process holds the port: stop it (is the onboard process running?)" \
                if "in use" in seen.mocap_error else self._mocap_fix()
            return CheckResult("mocap", "fail", seen.mocap_error, fix)
        samples = seen.samples
        if not samples:
            return CheckResult("mocap", "fail", f"no pose of body {self.vehicle.body!r} in {self.window_s:.1f} s",
                               self._mocap_fix())
        t = np.array([s.t_capture_s for s in samples])
        span = float(t[-1] - t[0])
        rate = (len(samples) - 1) / span if span > 0 else 0.0
        last = samples[-1]
        rot = frames.quat_to_rotmat(last.q_enu_flu_wxyz)
        tilt = float(math.acos(min(1.0, max(-1.0, rot[2, 2]))))
        data = {"samples": len(samples), "rate_hz": rate, "pos_enu_m": last.pos_enu_m.tolist(), "tilt_rad": tilt}
        where = f"at ({', '.join(f'{c:.2f}' for c in last.pos_enu_m)}) m"
        if rate < limits.mocap_min_rate_hz:
            return CheckResult("mocap", "fail", f"{rate:.1f} Hz of poses (at least {limits.mocap_min_rate_hz:g} Hz "
                               "needed)", "raise the mocap frame rate; check Wi-Fi load and that the body is tracked "
                               "in every frame", data)
        if tilt > limits.max_tilt_rad:
            return CheckResult("mocap", "fail", f"the vehicle on the floor looks tilted by {math.degrees(tilt):.0f} "
                               f"deg {where}", "check mocap.up_axis in the site and that the rigid body was defined "
                               "with the vehicle level, facing the mocap +x axis", data)
        return CheckResult("mocap", "pass", f"{rate:.0f} Hz of poses, level, {where}", data=data)

    def _stamps(self, name: str) -> tuple[np.ndarray | None, CheckResult | None]:
        seen = self.seen
        if not seen.mocap_stamped:
            return None, _skip(name, "not measurable: the motioncapture library gives no capture timestamps")
        if not seen.samples:
            return None, _skip(name, "not checked: no mocap poses (see mocap)")
        return np.array([s.t_arrival_s - s.t_capture_s for s in seen.samples]), None

    def _clock_offset(self, delays: np.ndarray) -> float:
        """This clock minus the mocap clock: the least-delayed poses' delay minus the expected latency, s."""
        return float(np.percentile(delays, 5)) - self.site.clock.expected_latency_s

    def mocap_latency(self) -> CheckResult:
        delays, early = self._stamps("mocap_latency")
        if early is not None:
            return early
        assert delays is not None
        if abs(self._clock_offset(delays)) > self.site.clock.max_offset_s:
            return _skip("mocap_latency", "not measurable while the clocks disagree (see clock)")
        median = float(np.median(delays))
        limit = self.limits.mocap_max_latency_s
        data = {"median_s": median, "p95_s": float(np.percentile(delays, 95)), "max_s": limit}
        if median > limit:
            return CheckResult("mocap_latency", "fail", f"poses arrive {median * 1e3:.1f} ms after capture (median; at "
                               f"most {limit * 1e3:.0f} ms)", "check the Wi-Fi link (signal, load) and the ground PC's "
                               "load", data)
        return CheckResult("mocap_latency", "pass", f"median capture-to-arrival {median * 1e3:.1f} ms", data=data)

    def clock(self) -> CheckResult:
        delays, early = self._stamps("clock")
        if early is not None:
            return early
        assert delays is not None
        cfg = self.site.clock
        offset = self._clock_offset(delays)
        data = {"offset_s": offset, "max_offset_s": cfg.max_offset_s, "expected_latency_s": cfg.expected_latency_s}
        text = f"clock offset to the mocap clock about {offset * 1e3:+.1f} ms"
        if abs(offset) > cfg.max_offset_s:
            ahead = "ahead of" if offset > 0 else "behind"
            return CheckResult("clock", "fail", f"{text} (at most {cfg.max_offset_s * 1e3:.0f} ms): this clock is "
                               f"{ahead} the ground PC's", "synchronize the companion to the ground PC with chrony "
                               "(chronyc tracking; chronyc makestep); if the network is slow, measure "
                               "clock.expected_latency_s", data)
        return CheckResult("clock", "pass", text, data=data)

    # ---------------------------------------------------------------- vision
    def vision(self) -> CheckResult:
        skipped = self._no_autopilot("vision")
        if skipped is not None:
            return skipped
        seen = self.seen
        if seen.armed:
            return _skip("vision", "not checked: the vehicle is armed")
        if not seen.samples:
            return _skip("vision", "not checked: no mocap poses to send (see mocap)")
        data: dict[str, Any] = {"vision_sent": seen.vision_sent, "local_positions": len(seen.local_positions)}
        unhealthy = False
        if seen.sys_status is not None:
            bit = mav.MAV_SYS_STATUS_SENSOR_VISION_POSITION
            present = bool(int(seen.sys_status.onboard_control_sensors_present) & bit)
            unhealthy = present and not int(seen.sys_status.onboard_control_sensors_health) & bit
            data["sys_status_vision"] = "unhealthy" if unhealthy else ("healthy" if present else "not reported")
        ev_ctrl = seen.params.get("EKF2_EV_CTRL")
        fix = ("PX4 does not fuse the vision input: " + (
            "set EKF2_EV_CTRL (see that check)" if ev_ctrl is not None and not round(ev_ctrl) & 0b11 else
            "check the frames (the mocap world must be ENU, mocap.up_axis, x east) and EKF2_EV_DELAY"))
        mid = seen.start_s + 0.5 * (seen.end_s - seen.start_s)
        late = [(t, p) for t, p in seen.local_positions if t >= mid]
        if not late:
            detail = "PX4 sent no LOCAL_POSITION_NED while receiving vision: it has no position estimate"
            return CheckResult("vision", "fail", detail + (" (SYS_STATUS: vision unhealthy)" if unhealthy else ""),
                               fix, data)
        arrivals = np.array([s.t_arrival_s for s in seen.samples])
        errors = []
        for t, pos in late:
            k = int(np.searchsorted(arrivals, t, side="right")) - 1
            if k >= 0:
                errors.append(float(np.linalg.norm(pos - seen.samples[k].pos_enu_m)))
        error = float(np.median(errors)) if errors else math.inf
        data["median_error_m"] = error
        limit = self.limits.vision_max_error_m
        if unhealthy or error > limit:
            why = "SYS_STATUS reports the vision sensor unhealthy; " if unhealthy else ""
            return CheckResult("vision", "fail", f"{why}PX4's local position is {error:.3f} m from the mocap position "
                               f"(at most {limit:g} m)", fix, data)
        return CheckResult("vision", "pass", f"PX4 fuses the vision input: local position within {error * 1e3:.0f} mm "
                           "of the mocap", data=data)

    # ---------------------------------------------------------------- neighbours
    def neighbours(self, skip: Sequence[str]) -> CheckResult:
        seen = self.seen
        if seen.neighbour_spec is None:
            return _skip("neighbours", "the vehicle flies alone")
        if "neighbours" in skip:
            return _skip("neighbours", "skipped on request")
        key_file = self.site.neighbours.key_file if self.site.neighbours is not None else None
        if seen.neighbour_error is not None:
            return CheckResult("neighbours", "fail", seen.neighbour_error,
                               f"check the neighbours section of the site and the key file {key_file}")
        counters = seen.neighbour_counters
        bad_key = sum(counters[k] for k in _KEY_VERDICTS)
        clock = sum(counters[k] for k in _CLOCK_VERDICTS)
        heard = sorted(seen.heard)
        data = {"spec": seen.neighbour_spec, "heard": heard, "probes_back": seen.probes_back,
                "counters": dict(counters)}
        if bad_key:
            return CheckResult("neighbours", "fail", f"wrong signing key: {bad_key} packets failed signature "
                               f"verification (another vehicle signs with a different key)",
                               f"copy the same team key file ({key_file}) to every companion", data)
        if clock:
            return CheckResult("neighbours", "fail", f"{clock} correctly signed packets have timestamps outside the "
                               "accepted window: the vehicles' clocks disagree", "synchronize every companion with "
                               "chrony to the ground PC", data)
        if heard:
            return CheckResult("neighbours", "pass", f"signed states of vehicles {heard} accepted", data=data)
        if seen.probes_back:
            return CheckResult("neighbours", "pass", f"own signed probe came back through the group ({seen.probes_back}"
                               " packets); no other vehicle heard yet (run preflight on them too)", data=data)
        return CheckResult("neighbours", "fail", f"nothing heard on {seen.neighbour_spec}",
                           "check the neighbours section (group/port, peers' addresses), that multicast passes the "
                           "access point, and that the other vehicles' companions are on", data)


# --------------------------------------------------------------------------------------------------------------------
# CPU headroom


def cpu_headroom(mission: MissionConfig, vehicle_id: int, *, steps: int = 300, neighbours: int = 3,
                 timer: Callable[[], float] = time.perf_counter) -> dict[str, Any]:
    """Time ``steps`` closed-loop steps of the vehicle's NMPC as the onboard process would run it.

    The vehicle flies its mission reference from its start (a simulated plant closes the loop); ``neighbours``
    quadrotors ride along on a ring just outside the required distance around its reference (so their barrier
    constraints are in range every step), plus the mission's obstacles.

    Parameters
    ----------
    mission : MissionConfig
    vehicle_id : int
    steps : int
        Timed control steps.
    neighbours : int
        Quadrotors on the ring.
    timer : callable
        Clock read before and after every step, s (``time.perf_counter``).

    Returns
    -------
    dict
        ``period_ms`` (control period), ``median_ms``, ``p99_ms``, ``max_ms`` of the step times, ``steps``,
        ``statuses`` (solver status counts).
    """
    from flightstack.control.nmpc import Other
    from flightstack.control.reference import MinimumJerkReference
    from flightstack.mission import make_controller
    from flightstack.model.quadrotor import QuadrotorPlant, hover_state

    entry = mission.vehicle_by_id(vehicle_id)
    ctrl = mission.controller
    nmpc = make_controller(entry, mission)
    ref_cfg = mission.reference
    reference = MinimumJerkReference(entry.start_m, entry.goal_m, peak_speed_m_s=mission.peak_speed_m_s,
                                     a_max_m_s2=ctrl.a_max_m_s2, legs=ref_cfg.legs, hover_s=ref_cfg.hover_s)
    plant = QuadrotorPlant(entry.vehicle, hover_state(entry.start_m, entry.yaw_rad)[None, :])
    ring_m = ctrl.safety_distance_quad_m + 2.0 * entry.vehicle.radius_m + 0.3
    offsets = [ring_m * np.array([math.cos(a), math.sin(a), 0.1 * (-1) ** k])
               for k, a in enumerate(2.0 * math.pi * np.arange(neighbours) / max(neighbours, 1))]
    period_s = 1.0 / ctrl.rate_hz
    plant_steps = mission.plant_steps_per_control
    times_ms: list[float] = []
    statuses: Counter[str] = Counter()
    for k in range(steps):
        t = k * period_s
        ref_pos, ref_vel, _ = reference.sample(t)
        others = [Other(ref_pos[0] + offset, ref_vel[0].copy(), entry.vehicle.radius_m, True, f"ring{i}")
                  for i, offset in enumerate(offsets)]
        others += [Other(np.asarray(o.position_at(t), dtype=float), np.asarray(o.velocity_at(t), dtype=float),
                         float(o.radius_m), False, o.name) for o in mission.obstacles]
        tic = timer()
        out = nmpc.step(t, plant.state[0], reference, others)
        times_ms.append((timer() - tic) * 1e3)
        statuses[out.status] += 1
        for _ in range(plant_steps):
            plant.step(out.thrusts_n[None, :], mission.plant_dt_s)
    a = np.asarray(times_ms)
    return {"period_ms": period_s * 1e3, "median_ms": float(np.median(a)), "p99_ms": float(np.percentile(a, 99)),
            "max_ms": float(np.max(a)), "steps": steps, "neighbours": neighbours, "statuses": dict(statuses)}


def cpu_check(site: SiteConfig, vehicle_id: int, mission: MissionConfig | None,
              timer: Callable[[], float] = time.perf_counter) -> CheckResult:
    """The ``cpu`` check: :func:`cpu_headroom` with the site's settings, judged against its budget."""
    if mission is None:
        return _skip("cpu", "not checked: give --mission (the controller and its rate come from it)")
    limits = site.preflight
    data = cpu_headroom(mission, vehicle_id, steps=limits.cpu_steps, neighbours=limits.cpu_neighbours, timer=timer)
    budget = limits.cpu_max_fraction * data["period_ms"]
    data["budget_ms"] = budget
    text = (f"NMPC step p99 {data['p99_ms']:.2f} ms (median {data['median_ms']:.2f} ms) of a {data['period_ms']:.1f} "
            f"ms control period with {data['neighbours']} neighbours")
    if data["p99_ms"] > budget:
        return CheckResult("cpu", "fail", f"{text}: above the {budget:.1f} ms budget", "stop other processes on the "
                           "companion, run the onboard process with real-time priority (flightstack "
                           "install-service), set the CPU governor to performance, or lower controller.rate_hz", data)
    return CheckResult("cpu", "pass", f"{text}, within {budget:.1f} ms", data=data)


# --------------------------------------------------------------------------------------------------------------------
# Entry point


def run_preflight(site: SiteConfig, vehicle_id: int, mission: MissionConfig | None = None, *,
                  skip: Sequence[str] = (), duration_s: float | None = None,
                  cpu_timer: Callable[[], float] = time.perf_counter) -> PreflightReport:
    """Watch the vehicle's links for a while, then judge every check.

    Parameters
    ----------
    site : SiteConfig
    vehicle_id : int
    mission : MissionConfig, optional
        Needed for ``THR_MDL_FAC`` and ``cpu``; its team decides the neighbour channel (default: every vehicle of
        the site).
    skip : sequence of str
        Checks not to run (``"cpu"``, ``"neighbours"``).
    duration_s : float, optional
        Observation window, s (default ``site.preflight.duration_s``).
    cpu_timer : callable
        Clock of the CPU check.

    Returns
    -------
    PreflightReport

    Raises
    ------
    ConfigError
        If the vehicle is not in the site (or the mission), a check name is unknown, or the site cannot serve the
        mission.
    """
    unknown = sorted(set(skip) - set(CHECKS))
    if unknown:
        raise ConfigError("unknown check", key_path="skip", value=unknown[0], allowed=", ".join(CHECKS))
    if mission is not None:
        try:
            mission.vehicle_by_id(vehicle_id)
        except KeyError as exc:
            raise ConfigError(f"mission {mission.name!r} has no vehicle {vehicle_id}", key_path="vehicle",
                              allowed=f"one of {[e.id for e in mission.vehicles]}") from exc
    team = [e.id for e in mission.vehicles] if mission is not None else [v.id for v in site.vehicles]
    window = site.preflight.duration_s if duration_s is None else float(duration_s)
    radius = mission.vehicle_by_id(vehicle_id).vehicle.radius_m if mission is not None else None
    watch = _Watch(site, vehicle_id, team, skip, radius)
    try:
        seen = watch.run(window)
    finally:
        watch.close()
    judge = _Judge(site, vehicle_id, mission, seen)
    results = {
        "autopilot": judge.autopilot(), "version": judge.version(), "COM_OF_LOSS_T": judge.offboard_loss_timeout(),
        "COM_OBL_RC_ACT": judge.offboard_loss_action(), "EKF2_EV_CTRL": judge.vision_control(),
        "EKF2_HGT_REF": judge.height_reference(), "THR_MDL_FAC": judge.thrust_curve(), "mocap": judge.mocap(),
        "mocap_latency": judge.mocap_latency(), "vision": judge.vision(), "neighbours": judge.neighbours(skip),
        "clock": judge.clock(),
    }
    results["cpu"] = _skip("cpu", "skipped on request") if "cpu" in skip else \
        cpu_check(site, vehicle_id, mission, cpu_timer)
    ordered = tuple(results[name] if name not in skip or name in ("cpu", "neighbours")
                    else _skip(name, "skipped on request") for name in CHECKS)
    report = PreflightReport(site.name, vehicle_id, mission.name if mission is not None else None, ordered)
    for r in report.results:
        log.info("preflight %s: %s %s", r.name, r.status, r.detail)
    return report

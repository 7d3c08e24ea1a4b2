"""The fleet console against the emulator over real UDP: status rows, land/hold/disarm for the whole team, and the
team start of real onboard processes flown with ``--start operator``."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from team_keys import CONSOLE, KEY, ring
from team_keys import TEAM as KEYRINGS

from flightstack import frames
from flightstack.bridge.px4 import CommandResult, Px4Link
from flightstack.comms.keys import keyring_file, write_keyring
from flightstack.comms.mavlink import PX4_MAIN_OFFBOARD, MavlinkCodec, MavlinkLink, UdpEndpoint, mav, nan_params
from flightstack.comms.neighbour_wire import NeighbourState, Phase, seal
from flightstack.comms.neighbours import NeighbourChannel, NeighbourChannelConfig
from flightstack.comms.signing import SigningCodec
from flightstack.comms.team_start import STALE_AFTER_S, StartListener, decode_ack, decode_start, encode_start
from flightstack.config import ConfigError, load_mission, load_vehicle
from flightstack.emulator.config import EmulatorConfig, line_mission
from flightstack.emulator.testing import HOST, EmulatorHandle, free_udp_port, running_emulator
from flightstack.lab.console import format_reports, format_table
from flightstack.lab.fleet import ACTIONS, START_LEAD_S, Fleet, FleetConfig, VehicleRow
from flightstack.lab.site import onboard_argv, site_from_dict
from flightstack.mission import make_controller
from flightstack.onboard import OnboardConfig

VEHICLE = load_vehicle(Path(__file__).resolve().parents[2] / "vehicles" / "voxl2_quad.yaml")
N = 3
HOVER_M = 1.0
# Short climbs; no auto-disarm of the vehicle armed on the ground while the test looks at it.
EMULATOR = EmulatorConfig(param_overrides={"MIS_TAKEOFF_ALT": HOVER_M, "COM_DISARM_PRFLT": -1.0})
WAIT_S = 30.0
OTHER_KEY = bytes(range(101, 133))
ROOT = Path(__file__).resolve().parents[2]


def _until(what: str, condition: Callable[[], bool], poll: Callable[[], None], timeout_s: float = WAIT_S) -> None:
    deadline = time.time() + timeout_s
    while not condition():
        if time.time() > deadline:
            pytest.fail(f"timed out waiting for {what}")
        poll()
        time.sleep(0.02)


class _Companions:
    """A stand-in for the onboard processes: one Px4Link per vehicle on its API link, commands waited for."""

    def __init__(self, handle: EmulatorHandle) -> None:
        self.links = []
        for k, vehicle in enumerate(handle.emulator.vehicles):
            host, port = vehicle.links[0].endpoint.address
            link = MavlinkLink(f"udpout:{host}:{port}", MavlinkCodec(k + 1, mav.MAV_COMP_ID_ONBOARD_COMPUTER))
            self.links.append(Px4Link(link, target_system=k + 1))
        _until("the API links", lambda: all(p.status.system_id is not None for p in self.links), self.poll)

    def poll(self) -> None:
        for px4 in self.links:
            px4.poll(time.time())
            px4.tick(time.time())

    def run(self, k: int, send: Callable[[Px4Link, float, Callable[[CommandResult], None]], bool]) -> CommandResult:
        out: list[CommandResult] = []
        assert send(self.links[k], time.time(), out.append)
        _until("an acknowledgement", lambda: bool(out), self.poll)
        return out[0]

    def close(self) -> None:
        for px4 in self.links:
            px4.close()


class _SetpointStreamer(threading.Thread):
    """Streams position setpoints at 20 Hz to every vehicle's API link, like a running onboard process."""

    def __init__(self, handle: EmulatorHandle) -> None:
        super().__init__(daemon=True)
        self.targets = [v.links[0].endpoint.address for v in handle.emulator.vehicles]
        self.goals_enu_m = [np.array([*v.autopilot.state[0:2], HOVER_M]) for v in handle.emulator.vehicles]
        self.endpoint = UdpEndpoint(HOST, 0)
        self.codec = MavlinkCodec(200, mav.MAV_COMP_ID_ONBOARD_COMPUTER)
        self.stop = threading.Event()

    def run(self) -> None:
        mask = 0b110111111000  # position only, no yaw
        while not self.stop.wait(0.05):
            for k, (target, goal) in enumerate(zip(self.targets, self.goals_enu_m, strict=True)):
                ned = frames.enu_to_ned(goal)
                msg = self.codec.mav.set_position_target_local_ned_encode(
                    0, k + 1, 1, mav.MAV_FRAME_LOCAL_NED, mask, *map(float, ned), 0, 0, 0, 0, 0, 0, 0, 0)
                self.endpoint.send(self.codec.encode(msg), target)

    def close(self) -> None:
        self.stop.set()
        self.join()
        self.endpoint.close()


@dataclass
class _Lab:
    handle: EmulatorHandle
    fleet: Fleet
    companions: _Companions


@pytest.fixture
def lab(tmp_path: Path) -> Iterator[_Lab]:
    with running_emulator(line_mission(N, VEHICLE), tmp_path / "emulator", EMULATOR) as handle:
        fleet = Fleet(FleetConfig(vehicle_ids=tuple(range(N)), listen=(HOST, handle.gcs_port)))
        companions = _Companions(handle)
        try:
            assert fleet.wait_for_vehicles(WAIT_S) == []
            yield _Lab(handle, fleet, companions)
        finally:
            companions.close()
            fleet.close()


def _row(fleet: Fleet, k: int) -> VehicleRow:
    return fleet.rows()[k]


def test_rows_commands_and_land_all_without_onboard_processes(lab: _Lab) -> None:
    fleet, companions = lab.fleet, lab.companions
    _until("SYS_STATUS and EXTENDED_SYS_STATE", lambda: all(r.battery_pct is not None and r.on_ground
                                                            for r in fleet.rows()), fleet.poll)
    rows = fleet.rows()
    assert [r.vehicle_id for r in rows] == list(range(N))
    assert all(r.connected and r.mode == "HOLD" and not r.armed and r.position_ok for r in rows)
    assert all(r.phase is None and r.closest_m is None for r in rows)  # no neighbour channel
    table = format_table(rows)
    assert table.count("HOLD") == N and "100%" in table and "16.2V" in table

    # vehicle 0 armed on the ground, vehicle 1 hovering in the autopilot's own hold, vehicle 2 disarmed
    assert companions.run(0, lambda p, now, done: p.arm(now, done)).accepted
    assert companions.run(1, lambda p, now, done: p.arm(now, done)).accepted
    takeoff = companions.run(1, lambda p, now, done: p.command(mav.MAV_CMD_NAV_TAKEOFF, nan_params(), now, done))
    assert takeoff.accepted
    vehicles = lab.handle.emulator.vehicles
    _until("vehicle 1 hovering", lambda: _row(fleet, 1).mode == "HOLD" and _row(fleet, 1).landed_state
           == mav.MAV_LANDED_STATE_IN_AIR and vehicles[1].autopilot.state[2] > 0.8 * HOVER_M, fleet.poll)
    assert [r.armed for r in fleet.rows()] == [True, True, False]

    reports = fleet.disarm_landed()
    assert [r.vehicle_id for r in reports] == list(range(N))
    assert reports[0].sent and reports[0].accepted
    assert not reports[1].sent and "not on the ground" in reports[1].message
    assert not reports[2].sent and "disarmed" in reports[2].message
    _until("vehicle 0 disarmed", lambda: not _row(fleet, 0).armed, fleet.poll)
    assert _row(fleet, 1).armed and _row(fleet, 1).landed_state == mav.MAV_LANDED_STATE_IN_AIR
    assert "vehicle 1: refused" in format_reports(reports)

    # nothing commands vehicle 1 but its autopilot: the fleet lands it over the ground-station link alone
    reports = fleet.land_all()
    assert [(r.sent, r.accepted) for r in reports] == [(False, False), (True, True), (False, False)]
    _until("vehicle 1 landing", lambda: _row(fleet, 1).mode == "LAND", fleet.poll)
    _until("vehicle 1 landed and disarmed", lambda: not _row(fleet, 1).armed and _row(fleet, 1).on_ground,
           fleet.poll)
    assert vehicles[1].autopilot.state[2] < 0.1
    assert fleet.foreign == 0


def test_hold_and_land_all_while_the_companions_keep_streaming(lab: _Lab) -> None:
    fleet, companions = lab.fleet, lab.companions
    streamer = _SetpointStreamer(lab.handle)
    streamer.start()
    try:
        time.sleep(0.3)  # the stream must exist before OFFBOARD is accepted
        for k in range(N):
            assert companions.run(k, lambda p, now, done: p.arm(now, done)).accepted
            assert companions.run(k, lambda p, now, done: p.set_mode(PX4_MAIN_OFFBOARD, 0, now, done)).accepted
        vehicles = lab.handle.emulator.vehicles
        _until("every vehicle flying offboard", lambda: all(
            r.mode == "OFFBOARD" and r.armed and v.autopilot.state[2] > 0.8 * HOVER_M
            for r, v in zip(fleet.rows(), vehicles, strict=True)), fleet.poll)

        reports = fleet.hold_all()
        assert all(r.sent and r.accepted for r in reports), format_reports(reports)
        _until("every vehicle in hold", lambda: all(r.mode == "HOLD" for r in fleet.rows()), fleet.poll)

        reports = fleet.land_all()
        assert all(r.sent and r.accepted for r in reports), format_reports(reports)
        _until("every vehicle landed and disarmed", lambda: all(not r.armed and r.on_ground for r in fleet.rows()),
               fleet.poll)
        assert all(v.autopilot.state[2] < 0.1 for v in vehicles)
        assert all(not r.sent for r in fleet.disarm_landed())  # nothing left to disarm
    finally:
        streamer.close()


def test_neighbour_columns_phase_distance_and_margin() -> None:
    config = FleetConfig(vehicle_ids=(0, 1, 2), listen=(HOST, 0),
                         neighbours=NeighbourChannelConfig(transport="peers", bind=(HOST, 0)),
                         keyring=KEYRINGS[CONSOLE], safety_distance_m=0.4)
    with Fleet(config) as fleet:
        assert fleet.channel is not None
        senders = [NeighbourChannel(NeighbourChannelConfig(transport="peers", bind=(HOST, 0),
                                                           peers=(fleet.channel.address,), link_id=k), k, ring(k))
                   for k in range(2)]
        try:
            t0 = time.time()
            for i in range(5):
                for k, sender in enumerate(senders):
                    sender.send(NeighbourState(k, t0 + 0.02 * i, [1.0 * k, 0.0, 1.0], [0.0, 0.0, 0.0], 0.2,
                                               quality=100 - 50 * k, phase="mission" if k == 0 else "hold"))
            _until("the neighbour states", lambda: all(fleet.rows(t0 + 0.1)[k].phase is not None for k in range(2)),
                   lambda: fleet.poll(t0 + 0.1))
        finally:
            for sender in senders:
                sender.close()
        rows = fleet.rows(t0 + 0.1)
    assert [(r.phase, r.quality) for r in rows] == [("mission", 100), ("hold", 50), (None, None)]
    for r in rows[:2]:
        assert r.closest_m == pytest.approx(1.0)
        assert r.margin_m == pytest.approx(1.0 - (0.4 + 0.2 + 0.2))
        assert r.rate_hz == pytest.approx(50.0, rel=1e-3)  # times travel in microseconds
    assert rows[2].closest_m is None and rows[2].margin_m is None and rows[2].mode == "-"
    table = format_table(rows).splitlines()
    assert "mission" in table[1] and "+0.20" in table[1] and "q50" in table[2]


def test_config_from_site_and_errors(tmp_path: Path) -> None:
    (tmp_path / "keys").mkdir()
    write_keyring(keyring_file(tmp_path / "keys", None), KEYRINGS[CONSOLE])
    data = {"name": "lab", "ground": {"address": "127.0.0.1"}, "mocap": {"kind": "relay"},
            "neighbours": {"transport": "mcast", "key_dir": "keys"},
            "vehicles": [{"id": 0, "body": "a", "companion": "192.168.10.20", "px4": "udpout:127.0.0.1:14550"},
                         {"id": 2, "body": "b", "companion": "192.168.10.22", "px4": "/dev/ttyS1,921600"}]}
    config = FleetConfig.from_site(site_from_dict(data, base_dir=tmp_path), gcs_port=0)
    assert config.vehicle_ids == (0, 2) and config.listen == ("127.0.0.1", 0)
    assert config.keyring == KEYRINGS[CONSOLE] and config.gcs_system_id == CONSOLE
    assert config.remotes == {0: ("192.168.10.20", 14550), 2: ("192.168.10.22", 14550)}
    assert config.neighbours is not None and config.neighbours.iface == "127.0.0.1"
    assert config.start_to == (("239.255.145.51", 14700),)  # the team start goes to the multicast group
    peers = site_from_dict({**data, "neighbours": {"transport": "peers", "key_dir": "keys"}}, base_dir=tmp_path)
    assert FleetConfig.from_site(peers).neighbours is None
    assert FleetConfig.from_site(peers).start_to == (("192.168.10.20", 14700), ("192.168.10.22", 14700))
    assert FleetConfig.from_site(peers).keyring == KEYRINGS[CONSOLE]
    with pytest.raises(ConfigError, match="team start is signed"):
        FleetConfig(vehicle_ids=(0,), start_to=(("239.255.145.51", 14700),))
    with pytest.raises(ConfigError, match="vehicle_ids"):
        FleetConfig(vehicle_ids=(1, 1))
    with pytest.raises(ConfigError, match="gcs_system_id"):
        FleetConfig(vehicle_ids=(249,))
    with pytest.raises(ConfigError, match="keyring"):
        FleetConfig(vehicle_ids=(0,), neighbours=NeighbourChannelConfig(transport="peers", bind=(HOST, 0)))
    with pytest.raises(ConfigError, match="not the console's"):
        FleetConfig(vehicle_ids=(0,), keyring=ring(1))
    (tmp_path / "keys" / "console.keys").unlink()
    with pytest.raises(ConfigError, match="cannot read the keyring"):
        FleetConfig.from_site(peers)


# --------------------------------------------------------------------------------------------------------------------
# The team start


def _roundtrip(codec: MavlinkCodec, msg: object) -> object:
    """``msg`` as a receiver decodes it (with its sender's ids)."""
    (decoded,) = codec.decode(codec.encode(msg)).messages
    return decoded


def test_team_start_wire_format_and_the_vehicle_rules() -> None:
    console = MavlinkCodec(250, mav.MAV_COMP_ID_MISSIONPLANNER)
    vehicle = MavlinkCodec(2, mav.MAV_COMP_ID_ONBOARD_COMPUTER)
    now = 1_767_225_600.25  # 2026-01-01 00:00:00.25 UTC
    start = now + 1.000123
    msg = _roundtrip(console, encode_start(console, start, attempt=3))
    assert (msg.command, msg.confirmation, msg.target_system) == (mav.MAV_CMD_MISSION_START, 3, 0)
    assert decode_start(msg) == pytest.approx(start, abs=1e-6)  # to the microsecond, through float32 fields
    assert round(decode_start(msg) * 1e6) == round(start * 1e6)

    listener = StartListener(1)
    taking_off = listener.handle(msg, now, Phase.TAKEOFF)
    assert taking_off is not None and taking_off.result == mav.MAV_RESULT_TEMPORARILY_REJECTED
    assert listener.scheduled_unix_s is None
    scheduled = listener.handle(msg, now, Phase.READY)
    assert scheduled is not None and scheduled.result == mav.MAV_RESULT_ACCEPTED
    assert listener.scheduled_unix_s == decode_start(msg)
    assert listener.handle(msg, now + 0.5, Phase.READY) == scheduled  # a repetition changes nothing
    ack = decode_ack(_roundtrip(vehicle, scheduled.message(vehicle, msg)))
    assert ack is not None and (ack.vehicle_id, ack.phase, ack.holds(start), ack.started) == (1, Phase.READY, True,
                                                                                              False)
    stale = _roundtrip(console, encode_start(console, now - STALE_AFTER_S - 0.05))
    far = _roundtrip(console, encode_start(console, now + 31.0))
    for late in (stale, far):
        answer = listener.handle(late, now, Phase.READY)
        assert answer is not None and answer.result == mav.MAV_RESULT_DENIED
    assert listener.scheduled_unix_s == decode_start(msg)  # refused starts do not touch the scheduled one
    in_mission = listener.handle(far, now, Phase.MISSION, mission_t0_unix_s=start)
    assert in_mission is not None and in_mission.result == mav.MAV_RESULT_ACCEPTED
    mission_ack = decode_ack(_roundtrip(vehicle, in_mission.message(vehicle, far)))
    assert mission_ack is not None and mission_ack.started and mission_ack.holds(start)
    landing = listener.handle(msg, now, Phase.LANDING)
    assert landing is not None and landing.result == mav.MAV_RESULT_DENIED

    for_other = _roundtrip(console, encode_start(console, start, target_system=3))
    malformed = _roundtrip(console, console.mav.command_long_encode(0, 0, mav.MAV_CMD_MISSION_START, 0, 0, 0, 0, 0,
                                                                    0.5, 1.0, 2.0))
    not_a_start = _roundtrip(console, console.mav.command_long_encode(0, 0, mav.MAV_CMD_DO_SET_MODE, 0, 1, 0, 0, 0,
                                                                      0, 0, 0))
    assert [listener.handle(m, now, Phase.READY) for m in (for_other, malformed, not_a_start)] == [None] * 3
    assert decode_start(malformed) is None
    assert dict(listener.counters) == {"starts": 7, "not_ready": 1, "accepted": 3, "refused": 3, "other_target": 1,
                                       "malformed": 1}
    auto = StartListener(1, mode="auto").handle(msg, now, Phase.READY)
    assert auto is not None and auto.result == mav.MAV_RESULT_UNSUPPORTED


def test_team_start_is_authenticated_and_replays_are_dropped_on_the_receive_path() -> None:
    """The onboard receive path: the neighbour channel verifies, then hands the commands over."""
    with NeighbourChannel(NeighbourChannelConfig(transport="peers", bind=(HOST, 0)), 0, ring(0)) as channel:
        sender = UdpEndpoint(HOST, 0)
        now = time.time()
        console = SigningCodec(CONSOLE, mav.MAV_COMP_ID_MISSIONPLANNER, KEY)
        start = encode_start(console, now + 1.0)
        datagram = seal(console, KEYRINGS[CONSOLE], console.encode(start, now), now)
        forged = SigningCodec(CONSOLE, mav.MAV_COMP_ID_MISSIONPLANNER, OTHER_KEY).encode(start, now)
        unsigned = MavlinkCodec(CONSOLE, mav.MAV_COMP_ID_MISSIONPLANNER).encode(start)
        untagged = console.encode(start, now)  # the team's key, but not the console's pair key
        stale = seal(console, KEYRINGS[CONSOLE], console.encode(encode_start(console, now - 1.0), now), now)
        try:
            for data in (datagram, datagram, forged, unsigned, untagged, stale):
                sender.send(data, channel.address)
            _until("six datagrams", lambda: channel.counters["rx"] == 6, lambda: channel.poll())
        finally:
            sender.close()
        commands = channel.take_commands()
        counters = channel.counters
    assert (counters["bad_signature"], counters["unsigned"], counters["untagged"], counters["commands"]) == \
        (1, 1, 1, 2)
    assert counters["replayed"] == 4  # the start and its three TUNNELs of tags
    assert channel.take_commands() == []
    listener = StartListener(0)
    answers = [listener.handle(msg, now, Phase.READY) for msg, _ in commands]
    assert [a.result for a in answers if a is not None] == [mav.MAV_RESULT_ACCEPTED, mav.MAV_RESULT_DENIED]
    assert listener.scheduled_unix_s == pytest.approx(now + 1.0, abs=1e-6)


class _Companion(threading.Thread):
    """A vehicle's side of the team start on a ``peers`` channel, as the onboard process runs it: answers every start
    and flies the mission from the scheduled instant. ``ready_after_first_start_s``: still climbing until that long
    after the first start arrived; ``silent``: never answers (a dead onboard process)."""

    def __init__(self, vehicle_id: int, *, mode: str = "operator", ready_after_first_start_s: float = 0.0,
                 silent: bool = False) -> None:
        super().__init__(daemon=True)
        self.channel = NeighbourChannel(NeighbourChannelConfig(transport="peers", bind=(HOST, 0)), vehicle_id,
                                        ring(vehicle_id))
        self.listener = StartListener(vehicle_id, mode=mode)
        self.ready_after_s = ready_after_first_start_s
        self.silent = silent
        self.phase = Phase.READY if ready_after_first_start_s == 0.0 else Phase.TAKEOFF
        self.mission_t0: float | None = None
        self.first_start_s: float | None = None
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.wait(0.005):
            now = time.time()
            self.channel.poll(now)
            for msg, sender in self.channel.take_commands():
                self.first_start_s = self.first_start_s or now
                answer = self.listener.handle(msg, now, self.phase, self.mission_t0)
                if answer is not None and not self.silent:
                    self.channel.send_message(answer.message(self.channel.codec, msg), sender, now)
            if self.phase is Phase.TAKEOFF and self.first_start_s and now >= self.first_start_s + self.ready_after_s:
                self.phase = Phase.READY
            start = self.listener.scheduled_unix_s
            if self.phase is Phase.READY and start is not None and now >= start:
                self.phase, self.mission_t0 = Phase.MISSION, start

    def close(self) -> None:
        self.stop.set()
        self.join()
        self.channel.close()


def test_start_mission_over_peers_reaches_every_companion_and_reports_each() -> None:
    companions = [_Companion(0), _Companion(1, ready_after_first_start_s=0.15), _Companion(2, mode="auto"),
                  _Companion(3, silent=True)]
    for companion in companions:
        companion.start()
    config = FleetConfig(vehicle_ids=(0, 1, 2, 3), listen=(HOST, 0), keyring=KEYRINGS[CONSOLE],
                         start_to=tuple(c.channel.address for c in companions))
    try:
        with Fleet(config) as fleet:
            before = time.time()
            reports = fleet.start_mission(lead_s=0.5)
            after = time.time()
    finally:
        for companion in companions:
            companion.close()
    print(format_reports(reports))
    assert [r.vehicle_id for r in reports] == [0, 1, 2, 3]
    assert [r.accepted for r in reports] == [True, True, False, False]
    assert reports[0].message.startswith("started") and reports[1].message.startswith("started")
    assert "starts by itself" in reports[2].message and reports[3].message == "no answer"
    assert [r.phase for r in reports] == ["mission", "mission", "ready", None]
    # one instant for the team, the commanded one; vehicle 1 was climbing at the first copies and took a later one
    t0 = companions[0].mission_t0
    assert t0 is not None and t0 == companions[1].mission_t0 and before + 0.5 <= t0 <= after
    assert companions[1].listener.counters["not_ready"] >= 1 and companions[1].listener.counters["accepted"] >= 1
    assert companions[0].listener.counters["starts"] > 1  # repeated until every answer said "mission" ...
    assert companions[0].listener.counters["starts"] == companions[0].listener.counters["accepted"]  # ... idempotent
    attempts = reports[3].result.attempts
    assert attempts > 10 and attempts - 1 <= companions[3].listener.counters["starts"] <= attempts  # to the deadline
    assert companions[2].phase is Phase.READY and companions[3].mission_t0 == t0  # silent, but it started too


def test_start_without_a_key_is_not_sent_and_the_console_knows_the_key() -> None:
    with Fleet(FleetConfig(vehicle_ids=(0, 1), listen=(HOST, 0))) as fleet:
        reports = fleet.command("start")
    assert [(r.action, r.sent, r.accepted) for r in reports] == [("start", False, False)] * 2
    assert "no team start" in reports[0].message
    assert ACTIONS == ("start", "hold", "land", "disarm")


def test_operator_start_settings_of_the_onboard_process_and_the_site(tmp_path: Path) -> None:
    two_swap = load_mission(ROOT / "missions" / "two_swap.yaml")
    base = {"mission": two_swap, "vehicle_id": 0, "px4": "udpin:0.0.0.0:14540", "mocap": "udp:0.0.0.0:14640",
            "out_dir": tmp_path}
    team = {**base, "neighbours": "mcast:239.255.145.51:14700", "key_file": tmp_path / "team.key"}
    assert OnboardConfig(**team).start == "auto"  # what flightstack fly uses: unchanged
    assert OnboardConfig(**team, start="operator").start == "operator"
    for bad in ({**team, "start": "pilot"}, {**team, "start": "operator", "start_at_unix_s": 1.8e9}):
        with pytest.raises(ConfigError, match="start"):
            OnboardConfig(**bad)
    site = site_from_dict({"name": "lab", "ground": {"address": "10.0.0.2", "start": "operator"},
                           "mocap": {"kind": "relay"}, "neighbours": {"transport": "mcast", "key_dir": "/k"},
                           "vehicles": [{"id": 0, "body": "a", "companion": "10.0.0.20", "px4": "udpin:0.0.0.0:1"},
                                        {"id": 1, "body": "b", "companion": "10.0.0.21", "px4": "udpin:0.0.0.0:1"}]})
    assert onboard_argv(site, 0, mission_path="m.yaml", team_ids=[0, 1])[-2:] == ["--start", "operator"]
    assert "--start" not in onboard_argv(site, 0, mission_path="m.yaml", team_ids=[0])  # alone: no channel


TEAM = [([-0.6, -0.9, 1.0], [0.6, -0.9, 1.0]), ([0.6, 0.9, 1.2], [-0.6, 0.9, 1.2])]
GROUP = "239.255.145.52"


def _team_mission(path: Path, n: int) -> Path:
    lines = [f"name: {path.stem}", "duration_s: 30", f"vehicle_file: {ROOT / 'vehicles' / 'voxl2_quad.yaml'}",
             "arena: {min_m: [-4, -3, 0], max_m: [4, 3, 3]}",
             "controller: {detection_range_quad_m: auto, detection_range_obstacle_m: auto}",
             "reference: {legs: 1, hover_s: 1.0, peak_speed_m_s: 0.4}", "vehicles:"]
    lines += [f"  - {{id: {k}, start_m: {start}, goal_m: {goal}}}" for k, (start, goal) in enumerate(TEAM[:n])]
    path.write_text("\n".join(lines) + "\n")
    return path


def _free_ports(n: int) -> int:
    """The first of ``n`` consecutive UDP ports that are free now on ``HOST``."""
    while True:
        base = free_udp_port()
        if base + n <= 65535 and all(_port_free(base + k) for k in range(1, n)):
            return base


def _port_free(port: int) -> bool:
    try:
        UdpEndpoint(HOST, port).close()
    except OSError:
        return False
    return True


def _popen(argv: list[str], folder: Path) -> subprocess.Popen[bytes]:
    folder.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    with (folder / "console.log").open("wb") as console:
        return subprocess.Popen([sys.executable, "-m", "flightstack", *argv], stdout=console, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, env=env, start_new_session=True)


def _stop(processes: list[subprocess.Popen[bytes]]) -> None:
    for process in processes:
        if process.poll() is None:
            process.send_signal(signal.SIGINT)
    for process in processes:
        try:
            process.wait(timeout=20.0)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(timeout=5.0)


@contextmanager
def _operator_team(tmp_path: Path, n: int, *extra: str) -> Iterator[tuple[Fleet, list[subprocess.Popen[bytes]]]]:
    """``n`` real ``flightstack onboard --start operator`` processes on a multicast neighbour channel, the emulator
    process in its mocap-lab setup (as ``flightstack fly`` runs them), and a fleet console on its ground-station
    link and the neighbour channel; every process is stopped (SIGINT) at the end."""
    mission_path = _team_mission(tmp_path / "team.yaml", n)
    mission = load_mission(mission_path)
    make_controller(mission.vehicles[0], mission)  # the compiled controller is cached before the processes load it
    (tmp_path / "keys").mkdir()
    for k in range(n):
        write_keyring(keyring_file(tmp_path / "keys", k), ring(k))
    api, mocap, gcs, channel = _free_ports(n), _free_ports(n), free_udp_port(), free_udp_port()
    config = FleetConfig(vehicle_ids=tuple(range(n)), listen=(HOST, gcs), keyring=KEYRINGS[CONSOLE],
                         start_to=((GROUP, channel),),
                         neighbours=NeighbourChannelConfig(transport="mcast", group=GROUP, port=channel, iface=HOST))
    onboard: list[subprocess.Popen[bytes]] = []
    emulator: list[subprocess.Popen[bytes]] = []
    with Fleet(config) as fleet:
        try:
            for k in range(n):
                folder = tmp_path / f"vehicle{k}"
                onboard.append(_popen(["onboard", "--mission", str(mission_path), "--vehicle", str(k),
                                       "--px4", f"udpin:{HOST}:{api + k}", "--mocap", f"udp:{HOST}:{mocap + k}",
                                       "--neighbours", f"mcast:{GROUP}:{channel},iface={HOST}",
                                       "--key-file", str(keyring_file(tmp_path / "keys", k)), "--start", "operator",
                                       "--out", str(folder),
                                       "--time-limit", "150", *extra], folder))
            # the emulator starts once the onboard processes have loaded (as flightstack fly does it)
            _until("the onboard processes loaded", lambda: all(
                (tmp_path / f"vehicle{k}" / f"vehicle_{k}.csv").exists() for k in range(n)), lambda: None, 60.0)
            emulator.append(_popen(["emulate", str(mission_path), "--require-vision", "--host", HOST,
                                    "--api-port", str(api), "--gcs-port", str(gcs), "--api-local-port", "0",
                                    "--gcs-local-port", "0", "--mocap-port", str(mocap),
                                    "--out", str(tmp_path / "emulator")], tmp_path / "emulator"))
            yield fleet, onboard
        finally:
            _stop(onboard)
            _stop(emulator)


def _summary(tmp_path: Path, k: int) -> dict:
    return json.loads((tmp_path / f"vehicle{k}" / "onboard.json").read_text())


@pytest.mark.slow
def test_operator_start_of_real_onboard_processes_on_the_emulator(tmp_path: Path) -> None:
    """Two ``flightstack onboard --start operator`` processes fly the emulator: they climb, hover ready without
    starting, start together on ``start_mission()`` and report it; then the fleet lands them."""
    with _operator_team(tmp_path, 2) as (fleet, _):
        _until("both vehicles ready", lambda: [r.phase for r in fleet.rows()] == ["ready", "ready"], fleet.poll,
               timeout_s=120.0)
        # both ready: with --start auto they would start now; with the operator start they keep hovering
        hover_until, phases = time.time() + 2.0, set()
        while time.time() < hover_until:
            fleet.poll()
            phases.update(r.phase for r in fleet.rows())
            time.sleep(0.02)
        assert phases == {"ready"}
        for k, vehicle in fleet.vehicles.items():  # where each says it hovers: at its mission start
            assert vehicle.state is not None
            assert np.linalg.norm(vehicle.state.pos_enu_m - np.array(TEAM[k][0])) < 0.3  # goal_tolerance_m
        before = time.time()
        reports = fleet.start_mission()
        after = time.time()
        print(format_reports(reports))
        assert all(r.sent and r.accepted and r.phase == "mission" for r in reports), format_reports(reports)
        assert all(r.message.startswith("started: mission clock from") for r in reports)
        _until("both vehicles in their mission", lambda: [r.phase for r in fleet.rows()] == ["mission"] * 2,
               fleet.poll)
        again = fleet.start_mission()  # idempotent: nothing changes for vehicles already flying
        assert all(r.accepted and r.message.startswith("already flying") for r in again), format_reports(again)
        reports = fleet.land_all()
        assert all(r.sent and r.accepted for r in reports), format_reports(reports)
        _until("both vehicles landed and disarmed", lambda: all(not r.armed and r.on_ground for r in fleet.rows()),
               fleet.poll, 60.0)
    summaries = [_summary(tmp_path, k) for k in range(2)]
    t0s = [s["mission_t0_unix_s"] for s in summaries]
    assert t0s[0] == t0s[1] and before + START_LEAD_S <= t0s[0] <= after  # one instant, the commanded one
    for summary in summaries:
        phases = [p["phase"] for p in summary["phases"]]
        assert phases[:3] == ["takeoff", "ready", "mission"], phases
        assert summary["start"] == "operator" and summary["start_counters"]["accepted"] >= 2
        assert summary["start_counters"].get("refused", 0) == 0


@pytest.mark.slow
def test_a_ready_vehicle_without_a_team_start_lands_after_its_wait(tmp_path: Path) -> None:
    with _operator_team(tmp_path, 1, "--start-wait", "2") as (fleet, processes):
        _until("the onboard process ends", lambda: processes[0].poll() is not None, fleet.poll, 120.0)
        assert processes[0].returncode == 0
    summary = _summary(tmp_path, 0)
    assert [p["phase"] for p in summary["phases"]] == ["takeoff", "ready", "descend", "landing", "landed"]
    assert summary["mission_t0_unix_s"] is None and summary["exit_reason"] == "landed"

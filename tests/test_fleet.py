"""The fleet console against the emulator over real UDP: status rows, land/hold/disarm for the whole team."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from flightstack import frames
from flightstack.bridge.px4 import CommandResult, Px4Link
from flightstack.comms.mavlink import (
    PX4_MAIN_OFFBOARD,
    MavlinkCodec,
    MavlinkLink,
    UdpEndpoint,
    mav,
    nan_params,
)
from flightstack.comms.neighbours import NeighbourChannel, NeighbourChannelConfig, NeighbourState
from flightstack.config import ConfigError, load_vehicle
from flightstack.emulator.emulator import EmulatorConfig, line_mission
from flightstack.emulator.testing import HOST, EmulatorHandle, running_emulator
from flightstack.lab.fleet import Fleet, FleetConfig, VehicleRow, format_reports, format_table
from flightstack.lab.site import site_from_dict

VEHICLE = load_vehicle(Path(__file__).resolve().parents[1] / "vehicles" / "voxl2_quad.yaml")
N = 3
HOVER_M = 1.0
# Short climbs; no auto-disarm of the vehicle armed on the ground while the test looks at it.
EMULATOR = EmulatorConfig(param_overrides={"MIS_TAKEOFF_ALT": HOVER_M, "COM_DISARM_PRFLT": -1.0})
WAIT_S = 30.0
KEY = bytes(range(32))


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
                         neighbours=NeighbourChannelConfig(transport="peers", bind=(HOST, 0)), key=KEY,
                         safety_distance_m=0.4)
    with Fleet(config) as fleet:
        assert fleet.channel is not None
        senders = [NeighbourChannel(NeighbourChannelConfig(transport="peers", bind=(HOST, 0),
                                                           peers=(fleet.channel.address,), link_id=k), k, KEY)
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
    (tmp_path / "team.key").write_text(KEY.hex() + "\n")
    (tmp_path / "team.key").chmod(0o600)
    data = {"name": "lab", "ground": {"address": "127.0.0.1"}, "mocap": {"kind": "relay"},
            "neighbours": {"transport": "mcast", "key_file": "team.key"},
            "vehicles": [{"id": 0, "body": "a", "companion": "192.168.10.20", "px4": "udpout:127.0.0.1:14550"},
                         {"id": 2, "body": "b", "companion": "192.168.10.22", "px4": "/dev/ttyS1,921600"}]}
    config = FleetConfig.from_site(site_from_dict(data, base_dir=tmp_path), gcs_port=0)
    assert config.vehicle_ids == (0, 2) and config.listen == ("127.0.0.1", 0) and config.key == KEY
    assert config.remotes == {0: ("192.168.10.20", 14550), 2: ("192.168.10.22", 14550)}
    assert config.neighbours is not None and config.neighbours.iface == "127.0.0.1"
    peers = site_from_dict({**data, "neighbours": {"transport": "peers", "key_file": "team.key"}}, base_dir=tmp_path)
    assert FleetConfig.from_site(peers).neighbours is None
    with pytest.raises(ConfigError, match="vehicle_ids"):
        FleetConfig(vehicle_ids=(1, 1))
    with pytest.raises(ConfigError, match="gcs_system_id"):
        FleetConfig(vehicle_ids=(249,))
    with pytest.raises(ConfigError, match="key"):
        FleetConfig(vehicle_ids=(0,), neighbours=NeighbourChannelConfig(transport="peers", bind=(HOST, 0)))

"""The fuzz targets: one harness per parser that takes bytes from the network, wired as it runs in the stack, with
the checks every example must pass (:data:`TARGETS`)."""

from __future__ import annotations

import abc
import hashlib
import math
import selectors
import socket
import tempfile
import time
from collections import Counter
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from hypothesis import strategies as st
from hypothesis.strategies import SearchStrategy

from flightstack.bridge.px4 import MAX_PARAMS, Px4Link
from flightstack.comms.keys import make_team
from flightstack.comms.mavlink import (
    MOCAP_COMPONENT_ID,
    MOCAP_SYSTEM_ID,
    MavlinkCodec,
    MavlinkLink,
    encode_mocap_pose,
    mav,
)
from flightstack.comms.neighbour_table import NeighbourTable
from flightstack.comms.neighbour_wire import COMPONENT_ID, NeighbourState, encode_state, seal
from flightstack.comms.neighbours import NeighbourChannel, NeighbourChannelConfig
from flightstack.comms.signing import SigningCodec, split_packets
from flightstack.config import load_vehicle
from flightstack.emulator.config import EmulatorConfig, line_mission
from flightstack.emulator.emulator import Emulator
from flightstack.emulator.testing import free_udp_port
from flightstack.errors import FlightstackError
from flightstack.estimation.mocap import UdpMocapSource
from flightstack.fuzz.inputs import Input, build_message, example_lists, garbage_datagrams, message

__all__ = ["TARGETS", "FuzzCheckError", "Harness"]


_HOST = "127.0.0.1"
_DEFAULT_VEHICLE = Path(__file__).resolve().parents[2] / "vehicles" / "voxl2_quad.yaml"
_GUARD_S = 10.0  # longest wait for datagrams that must arrive on the loopback (a hang guard)
_MAX_COUNTER_KINDS = 80  # a counter table with more kinds than this is growing from input
_FORGER_KEY = hashlib.sha256(b"flightstack fuzz forger key").digest()


class FuzzCheckError(FlightstackError, AssertionError):
    """A check of a fuzz target failed."""


def _check(condition: bool, text: str) -> None:
    if not condition:
        raise FuzzCheckError(text)


def _check_counters(counters: Mapping[str, int], what: str) -> None:
    _check(len(counters) <= _MAX_COUNTER_KINDS, f"{what} counters grew to {len(counters)} kinds")


def _udp_socket() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    sock.bind((_HOST, 0))
    sock.setblocking(False)
    return sock


def _drain(sock: socket.socket) -> int:
    """Read and drop everything waiting on ``sock``; the number of datagrams."""
    count = 0
    while True:
        try:
            sock.recv(65535)
        except (BlockingIOError, InterruptedError):
            return count
        except OSError:  # ICMP errors of earlier sends
            continue
        count += 1


def _wait(fileno: int, step: Callable[[], None], done: Callable[[], bool], what: str) -> None:
    """Call ``step()`` whenever ``fileno`` is readable, until ``done()``."""
    deadline = time.monotonic() + _GUARD_S
    with selectors.DefaultSelector() as sel:
        sel.register(fileno, selectors.EVENT_READ)
        while not done():
            if time.monotonic() > deadline:
                raise FuzzCheckError(f"{what} did not arrive within {_GUARD_S:g} s")
            sel.select(0.05)
            step()


class Harness(abc.ABC):
    """One fuzz target: its entry point set up once, fed examples, checked after each.

    Attributes
    ----------
    stats : Counter
        ``examples``, ``datagrams`` and ``markers`` fed so far.
    """

    #: The target's name (a key of :data:`TARGETS`).
    name = ""

    def __init__(self) -> None:
        self.stats: Counter[str] = Counter()

    @abc.abstractmethod
    def examples(self) -> SearchStrategy[list[Input]]:
        """The strategy of this target's examples."""

    @abc.abstractmethod
    def feed(self, example: list[Input]) -> None:
        """Deliver one example and check the target; raises :class:`FuzzCheckError`."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release sockets and files."""


class EmulatorHarness(Harness):
    """The emulated PX4's MAVLink input, in process: :meth:`EmulatedVehicle.handle_datagram` on its API link."""

    name = "emulator"

    def __init__(self) -> None:
        super().__init__()
        self._dir = tempfile.TemporaryDirectory(prefix="flightstack-fuzz-")
        self.sink = _udp_socket()  # the client's address: replies and telemetry go here
        port = self.sink.getsockname()[1]
        config = EmulatorConfig(api_remote_base_port=port, gcs_remote_port=port, api_local_base_port=0,
                                gcs_local_base_port=0, mocap_base_port=0, tlogs=False)
        self.emulator = Emulator(line_mission(1, load_vehicle(_DEFAULT_VEHICLE)), config, run_dir=self._dir.name)
        self.vehicle = self.emulator.vehicles[0]
        self.link = self.vehicle.links[0]
        self.peer = (_HOST, port)
        self.client = MavlinkCodec(255, mav.MAV_COMP_ID_MISSIONPLANNER)
        self.now_s = 0.0
        self.param_count = len(self.vehicle.params)
        sysid = self.vehicle.system_id
        targets = {"target_system": st.sampled_from([sysid, sysid, sysid, 0, 2, 255]),
                   "target_component": st.sampled_from([1, 1, 0, 190])}
        commands = st.one_of(st.sampled_from([400, 176, 22, 21, 20, 246, 511, 512, 520, 17, 300, 0, 65535]),
                             st.integers(0, 65535))
        params = self.vehicle.params
        names = [params.value_at(i)[0].name.encode() for i in range(len(params))]
        param_ids = st.one_of(st.binary(max_size=16), st.sampled_from(names))
        kinds = ["command_long", "command_int", "set_mode", "set_attitude_target", "set_position_target_local_ned",
                 "set_actuator_control_target", "param_request_list", "param_request_read", "param_set",
                 "timesync", "ping", "mission_request_list", "vision_position_estimate", "odometry",
                 "att_pos_mocap", "heartbeat", "request_data_stream", "manual_control"]
        overrides = {**targets, "command": commands, "param_id": param_ids}
        setpoints = st.one_of(*(message(k, overrides) for k in ("set_attitude_target", "set_position_target_local_ned",
                                                                 "set_actuator_control_target")))
        # "offboard": a hostile setpoint, then OFFBOARD mode and arming asked for properly, so that the flight logic
        # flies hostile setpoints (at random they almost never get that far).
        self._hostile = st.one_of(st.tuples(st.just("hostile"), st.one_of(*(message(k, overrides) for k in kinds))),
                                  st.tuples(st.just("offboard"), setpoints))
        m = self.client.mav
        nan = math.nan
        self._valid = [self.client.encode(msg) for msg in (
            m.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0),
            m.command_long_encode(sysid, 1, 400, 0, 1, nan, nan, nan, nan, nan, nan),
            m.set_attitude_target_encode(0, sysid, 1, 0, [1, 0, 0, 0], 0.1, 0.2, 0.3, 0.5),
            m.param_request_read_encode(sysid, 1, b"MAV_SYS_ID", -1),
            m.timesync_encode(0, 5))]

    def examples(self) -> SearchStrategy[list[Input]]:
        return example_lists(garbage_datagrams(self._valid), self._hostile)

    def _datagrams(self, item: Input) -> list[tuple[bytes, bool]]:
        """The datagrams of one input, each with whether it is a marker."""
        kind, m, sysid = item[0], self.client.mav, self.vehicle.system_id
        if kind == "garbage":
            return [(item[1], False)]
        if kind == "hostile":
            return [(self.client.encode(build_message(item[1])), False)]
        if kind == "offboard":
            nan = math.nan
            return [(self.client.encode(msg), False) for msg in (
                build_message(item[1]),
                m.command_long_encode(sysid, 1, mav.MAV_CMD_DO_SET_MODE, 0, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                      6, 0, nan, nan, nan, nan),
                m.command_long_encode(sysid, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, nan, nan, nan, nan, nan),
                build_message(item[1]))]
        heartbeat = m.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        return [(self.client.encode(heartbeat) + item[1], True)]

    def feed(self, example: list[Input]) -> None:
        vehicle = self.vehicle
        expected = 0
        before = vehicle.counters["heartbeats_api"]
        for data, is_marker in (d for item in example for d in self._datagrams(item)):
            self.now_s += 1e-3
            booting = self.now_s < getattr(vehicle, "booting_until_s", -math.inf)
            vehicle.handle_datagram(self.link, data, self.peer, self.now_s)
            expected += is_marker and not booting
            self.stats["datagrams"] += 1
            self.stats["markers"] += is_marker
        vehicle.tick(self.now_s, vehicle.state, np.zeros(3))
        motors = vehicle.autopilot.step(self.now_s, vehicle.state, True)
        _drain(self.sink)
        self.stats["examples"] += 1
        c = vehicle.counters
        _check(c["handler_errors"] == 0, f"{c['handler_errors']} handler errors (see the log)")
        _check(c["heartbeats_api"] - before >= expected,
               f"{expected} heartbeats sent, {c['heartbeats_api'] - before} handled")
        _check(bool(np.isfinite(motors).all()), f"non-finite motor commands {motors}")
        _check(len(self.link.peers) <= 1, f"{len(self.link.peers)} peers from one address")
        _check(len(vehicle.params) == self.param_count, f"parameter count changed to {len(vehicle.params)}")
        _check_counters(c, "vehicle")

    def close(self) -> None:
        self.emulator.close()
        self.sink.close()
        self._dir.cleanup()


class Px4Harness(Harness):
    """The onboard process's PX4 link: a listening ``MavlinkLink`` and :class:`Px4Link` fed by a fake autopilot."""

    name = "px4"

    def __init__(self) -> None:
        super().__init__()
        self.autopilot = _udp_socket()
        port = free_udp_port(_HOST)
        self.link = MavlinkLink(f"udpin:{_HOST}:{port}", MavlinkCodec(2, mav.MAV_COMP_ID_ONBOARD_COMPUTER))
        self.address = (_HOST, port)
        self.imu: list[tuple[float, float]] = []  # (sample time, arrival time)
        self._arrival_s = 0.0
        self.px4 = Px4Link(self.link, target_system=1, on_imu=self._on_imu)
        self._codecs: dict[tuple[int, int], MavlinkCodec] = {}
        self._sent_bytes = 0
        self._send(self._codec(1, 1).encode(self._heartbeat()))
        self._settle("the first heartbeat")
        if self.px4.status.system_id != 1:
            raise RuntimeError("the PX4 link did not take the fake autopilot's heartbeat")
        overrides = {"target_system": st.sampled_from([2, 2, 0, 1, 255]),
                     "param_id": st.one_of(st.binary(max_size=16), st.sampled_from([b"THR_MDL_FAC", b"MAV_SYS_ID"]))}
        kinds = ["heartbeat", "command_ack", "extended_sys_state", "param_value", "statustext", "highres_imu",
                 "attitude_quaternion", "sys_status", "timesync", "command_long", "odometry"]
        sources = st.sampled_from([(1, 1), (1, 1), (1, 1), (1, 0), (2, 1), (42, 1), (1, 191)])
        self._hostile = st.tuples(st.just("hostile"), sources, st.one_of(*(message(k, overrides) for k in kinds)))
        self._valid = [self._codec(1, 1).encode(msg) for msg in (self._heartbeat(), self._imu_message())]

    def _codec(self, sysid: int, compid: int) -> MavlinkCodec:
        if (sysid, compid) not in self._codecs:
            self._codecs[(sysid, compid)] = MavlinkCodec(sysid, compid)
        return self._codecs[(sysid, compid)]

    @staticmethod
    def _heartbeat() -> Any:
        return mav.MAVLink_heartbeat_message(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 0, 0, mav.MAV_STATE_STANDBY,
                                             3)

    def _imu_message(self) -> Any:
        return mav.MAVLink_highres_imu_message(round(time.monotonic() * 1e6), 0.1, 0.2, -9.8, 0.01, 0.02, 0.03,
                                               0.2, 0.0, 0.0, 0.0, 0.0, 0.0, 0x3F, 0)

    def _on_imu(self, t_s: float, accel: Any, gyro: Any) -> None:
        self.imu.append((t_s, self._arrival_s))

    def _poll(self) -> None:
        self._arrival_s = time.time()
        self.px4.poll(self._arrival_s)

    def _send(self, data: bytes) -> None:
        self.autopilot.sendto(data, self.address)
        self._sent_bytes += len(data)

    def _settle(self, what: str) -> None:
        _wait(self.link.fileno(), self._poll, lambda: self.link.rx_bytes >= self._sent_bytes, what)

    def examples(self) -> SearchStrategy[list[Input]]:
        return example_lists(garbage_datagrams(self._valid), self._hostile)

    def _datagram(self, item: Input) -> bytes:
        if item[0] == "garbage":
            return bytes(item[1])
        if item[0] == "hostile":
            return self._codec(*item[1]).encode(build_message(item[2]))
        return self._codec(1, 1).encode(self._imu_message()) + item[1]

    def feed(self, example: list[Input]) -> None:
        imu_before = len(self.imu)
        datagrams = [self._datagram(item) for item in example]  # all built before any is sent
        markers = sum(item[0] == "marker" for item in example)
        for data in datagrams:
            self._send(data)
            self.stats["datagrams"] += 1
        self.stats["markers"] += markers
        self._settle("the example's datagrams")
        self.px4.tick(time.time())
        _drain(self.autopilot)
        self.stats["examples"] += 1
        px4, c = self.px4, self.px4.counters
        _check(c["handler_errors"] == 0, f"{c['handler_errors']} handler errors (see the log)")
        _check(len(self.imu) - imu_before >= markers, f"{markers} IMU samples sent, {len(self.imu) - imu_before} "
                                                      "delivered")
        _check(all(math.isfinite(t) and t <= arrival for t, arrival in self.imu[imu_before:]),
               "an IMU sample time is not finite or after its arrival")
        _check(px4.status.system_id == 1, f"the autopilot changed to system {px4.status.system_id}")
        _check(len(px4.status.params) <= MAX_PARAMS, f"{len(px4.status.params)} parameters kept")
        _check(len(self.link._port.clients) <= MavlinkLink.MAX_UDP_PEERS,
               f"{len(self.link._port.clients)} UDP peers")
        _check_counters(c, "PX4 link")
        del self.imu[:-1]

    def close(self) -> None:
        self.px4.close()
        self.autopilot.close()


class NeighbourHarness(Harness):
    """The neighbour channel's receive path and the neighbour table, over loopback UDP."""

    name = "neighbours"

    #: The marker stream: vehicle 1 (system id 2), link 0; hostile key holders use other system ids.
    MARKER_SYSID = 2

    def __init__(self) -> None:
        super().__init__()
        config = NeighbourChannelConfig.parse(f"peers:{_HOST}:9,bind={_HOST}:0", 0)
        team = make_team([0, self.MARKER_SYSID - 1])
        self._marker_keyring = team[self.MARKER_SYSID]
        self._key = self._marker_keyring.link_key  # the team's signing key: key holders sign with it
        self.channel = NeighbourChannel(config, 0, team[1])
        self.table = NeighbourTable(own_id=0, v_max_m_s=1.5)
        self.sender = _udp_socket()
        self._signers: dict[tuple[bytes, int, int, int], SigningCodec] = {}
        self._last_us = 0
        self.sent: list[bytes] = []  # marker datagrams, for replays
        now = time.time()
        self._valid = split_packets(self._marker(self._state(now), now))[0]
        key_holders = st.tuples(st.integers(1, 255).filter(lambda s: s != self.MARKER_SYSID),
                                st.sampled_from([COMPONENT_ID, COMPONENT_ID, 1, 0]), st.integers(0, 255))
        # Forgers aim at the marker stream half the time: a forged packet must never lock out its real sender.
        streams = st.one_of(st.just((self.MARKER_SYSID, COMPONENT_ID, 0)),
                            st.tuples(st.integers(1, 255), st.sampled_from([COMPONENT_ID, 1]), st.integers(0, 255)))
        forgers = st.tuples(streams, st.one_of(st.floats(0.0, 1e6), st.sampled_from([0.0, 4.9, 5.1, 86400.0])))
        frames = {"frame_id": st.sampled_from([mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_LOCAL_NED, 0, 12, 255]),
                  "child_frame_id": st.sampled_from([mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_LOCAL_NED, 0, 255]),
                  "name": st.sampled_from([b"FS_NBR", b"FS_NBR", b"", b"FS_NBR\xff"]),
                  "time_usec": st.one_of(st.integers(0, 2**64 - 1), st.just(-1))}
        kinds = st.one_of(*(message(k, frames) for k in ("odometry", "debug_vect", "command_long", "command_ack",
                                                         "heartbeat")))
        self._hostile = st.one_of(st.tuples(st.just("signed"), key_holders, kinds),
                                  st.tuples(st.just("forged"), forgers, kinds),
                                  st.tuples(st.just("replay"), st.integers(0, 1000)))

    def _signer(self, key: bytes, sysid: int, compid: int, link_id: int) -> SigningCodec:
        index = (key, sysid, compid, link_id)
        if index not in self._signers:
            self._signers[index] = SigningCodec(sysid, compid, key, link_id=link_id)
        return self._signers[index]

    def _marker(self, state: NeighbourState, now: float) -> bytes:
        codec = self._signer(self._key, self.MARKER_SYSID, COMPONENT_ID, 0)
        return seal(codec, self._marker_keyring, encode_state(codec, state, now), now)

    def _state(self, t_s: float) -> NeighbourState:
        return NeighbourState(vehicle_id=self.MARKER_SYSID - 1, t_s=t_s, pos_enu_m=(1.0, 2.0, 1.5),
                              vel_enu_m_s=(0.3, 0.0, 0.0), radius_m=0.2)

    def examples(self) -> SearchStrategy[list[Input]]:
        return example_lists(garbage_datagrams(self._valid), self._hostile)

    def _datagram(self, item: Input, now: float) -> tuple[bytes, int | None]:
        kind = item[0]
        if kind == "garbage":
            return item[1], None
        if kind == "replay":
            return (self.sent[item[1] % len(self.sent)] if self.sent else b""), None
        if kind in ("signed", "forged"):
            key, ahead_s = (self._key, 0.0) if kind == "signed" else (_FORGER_KEY, item[1][1])
            sysid, compid, link_id = item[1] if kind == "signed" else item[1][0]
            msg = build_message(item[2], time_usec=round(now * 1e6))
            return self._signer(key, sysid, compid, link_id).encode(msg, now + ahead_s), None
        t_us = self._last_us = max(round(now * 1e6), self._last_us + 1)  # the wire's resolution
        datagram = self._marker(self._state(t_us * 1e-6), now)
        self.sent = [*self.sent[-99:], datagram]
        return datagram + item[1], t_us

    def feed(self, example: list[Input]) -> None:
        chan = self.channel
        datagrams = [self._datagram(item, time.time()) for item in example]  # all built before any is sent
        markers = [marker_us for _, marker_us in datagrams if marker_us is not None]
        target = chan.counters["rx"] + len(datagrams)
        for data, _ in datagrams:
            self.sender.sendto(data, chan.address)
            self.stats["datagrams"] += 1
        self.stats["markers"] += len(markers)
        delivered: list[int] = []

        def step() -> None:
            now = time.time()
            for state in chan.poll(now_s=now):
                kept = self.table.update(state, now)
                if state.vehicle_id == self.MARKER_SYSID - 1:
                    _check(kept, f"the table refused the state of {state.t_s:.6f}: {self.table.counters}")
                    delivered.append(round(state.t_s * 1e6))

        _wait(chan.fileno(), step, lambda: chan.counters["rx"] >= target, "the example's datagrams")
        self.stats["examples"] += 1
        _check(delivered == markers, f"marker states sent {markers} (us), delivered {delivered}; counters "
                                     f"{dict(chan.counters)}")
        _check(chan.verifier.stream_count <= chan.config.max_streams, "stream table over its size")
        _check(len(self.table) <= self.table.max_neighbours, "neighbour table over its size")
        _check(len(getattr(chan, "commands", ())) <= 64, "more than 64 commands kept")
        for other in self.table.others(time.time()):
            _check(bool(np.isfinite(other.pos_enu_m).all() and np.isfinite(other.vel_enu_m_s).all()
                        and math.isfinite(other.radius_m) and other.radius_m >= 0.0),
                   f"neighbour {other.ident} handed to the controller with non-finite values")
        _check_counters(chan.counters, "channel")
        _check_counters(self.table.counters, "table")

    def close(self) -> None:
        self.channel.close()
        self.sender.close()


class MocapHarness(Harness):
    """The onboard process's UDP mocap input: :class:`UdpMocapSource` fed ``ATT_POS_MOCAP`` and worse."""

    name = "mocap"

    _MARKER_US = 1_000_000_000  # marker capture times start here (us), one apart

    def __init__(self) -> None:
        super().__init__()
        self.source = UdpMocapSource(_HOST, 0, body="fuzz")
        self.sender = _udp_socket()
        self.codec = MavlinkCodec(MOCAP_SYSTEM_ID, MOCAP_COMPONENT_ID)
        self._marker_us = self._MARKER_US
        kinds = ["att_pos_mocap", "att_pos_mocap", "att_pos_mocap", "vision_position_estimate", "odometry",
                 "heartbeat"]
        self._hostile = st.tuples(st.just("hostile"), st.one_of(*(message(k) for k in kinds)))
        self._valid = [self._pose(self._MARKER_US)]

    def _pose(self, time_usec: int) -> bytes:
        return encode_mocap_pose(self.codec, time_usec, (0.5, -0.25, 1.0), (0.9238795, 0.0, 0.0, 0.3826834))

    def examples(self) -> SearchStrategy[list[Input]]:
        return example_lists(garbage_datagrams(self._valid), self._hostile)

    def _datagram(self, item: Input, markers: set[int]) -> bytes:
        if item[0] == "garbage":
            return bytes(item[1])
        if item[0] == "hostile":
            return self.codec.encode(build_message(item[1]))
        self._marker_us += 1
        markers.add(self._marker_us)
        return self._pose(self._marker_us) + item[1]

    def feed(self, example: list[Input]) -> None:
        markers: set[int] = set()
        datagrams = [self._datagram(item, markers) for item in example]  # all built before any is sent
        for data in datagrams:
            self.sender.sendto(data, self.source.address)
            self.stats["datagrams"] += 1
        self.stats["markers"] += len(markers)
        self._marker_us += 1
        sentinel = self._marker_us
        self.sender.sendto(self._pose(sentinel), self.source.address)
        seen: set[int] = set()
        samples = []

        def step() -> None:
            for sample in self.source.poll():
                samples.append(sample)
                seen.add(round(sample.t_capture_s * 1e6))

        _wait(self.source.fileno(), step, lambda: sentinel in seen, "the sentinel pose")
        self.stats["examples"] += 1
        _check(markers <= seen, f"marker poses {sorted(markers - seen)} not delivered")
        for s in samples:
            _check(bool(np.isfinite(s.pos_enu_m).all() and math.isfinite(s.t_capture_s)),
                   f"non-finite sample {s}")
            _check(abs(float(np.linalg.norm(s.q_enu_flu_wxyz)) - 1.0) < 1e-6, f"non-unit quaternion {s}")
        _check_counters(self.source.counters, "mocap source")

    def close(self) -> None:
        self.source.close()
        self.sender.close()


#: The fuzz targets by name.
TARGETS: dict[str, type[Harness]] = {h.name: h for h in (EmulatorHarness, Px4Harness, NeighbourHarness,
                                                          MocapHarness)}

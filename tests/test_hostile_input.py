"""Hostile input, beyond what test_neighbours, test_signing and test_config check: floods of forged neighbour packets
from many ids and link ids, lock-out attempts with future timestamps, captured sessions replayed, datagrams cut at
every length, signed packets with absurd values, floods of senders and parameters on the PX4 link, and mission and
vehicle files that are alias bombs, deeply nested, huge, full of control characters or ask for Python objects."""

import math
import random
import selectors
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from team_keys import KEY, TEAM, ring, sealed

from flightstack.bridge.px4 import MAX_PARAMS, Px4Link
from flightstack.cli import main
from flightstack.comms.mavlink import MavlinkCodec, MavlinkLink, mav, param_to_wire
from flightstack.comms.neighbour_table import NeighbourTable
from flightstack.comms.neighbour_wire import COMPONENT_ID, NeighbourState, encode_state, seal
from flightstack.comms.neighbours import NeighbourChannel, NeighbourChannelConfig
from flightstack.comms.signing import SigningCodec, split_packets
from flightstack.config import MAX_FILE_BYTES, ConfigError, load_mission, load_vehicle
from flightstack.emulator.testing import free_udp_port

REPO_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_VEHICLE = REPO_ROOT / "vehicles" / "voxl2_quad.yaml"
OTHER_KEY = bytes(range(101, 133))
HOST = "127.0.0.1"
GUARD_S = 10.0  # how long to wait for datagrams that must arrive (a guard against a hang, not a timing check)


def _state(vehicle_id: int = 1, t_s: float = 0.0, pos=(1.0, 2.0, 3.0), **kwargs) -> NeighbourState:
    return NeighbourState(vehicle_id=vehicle_id, t_s=t_s, pos_enu_m=pos, vel_enu_m_s=(0.1, 0.0, 0.0), radius_m=0.2,
                          **kwargs)


def _channel(**options) -> NeighbourChannel:
    return NeighbourChannel(NeighbourChannelConfig.parse(f"peers:{HOST}:9,bind={HOST}:0", 0, **options), 0,
                            ring(0))


@pytest.fixture
def receiver():
    """Vehicle 0's neighbour channel on an ephemeral port, sending nowhere."""
    with _channel() as chan:
        yield chan


@pytest.fixture
def attacker():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        yield sock


def _deliver(chan: NeighbourChannel, sock: socket.socket, datagrams, now_s: float) -> list[NeighbourState]:
    """Send ``datagrams`` to ``chan`` in batches of 100 and poll until every one has been read."""
    datagrams = list(datagrams)
    states: list[NeighbourState] = []
    with selectors.DefaultSelector() as sel:
        sel.register(chan, selectors.EVENT_READ)
        for start in range(0, len(datagrams), 100):
            batch = datagrams[start:start + 100]
            target = chan.counters["rx"] + len(batch)
            for datagram in batch:
                sock.sendto(datagram, chan.address)
            deadline = time.monotonic() + GUARD_S
            while chan.counters["rx"] < target:
                assert time.monotonic() < deadline, "datagrams lost on the loopback"
                sel.select(0.1)
                states.extend(chan.poll(now_s=now_s))
    return states


def _forged_signature(packet: bytes, rng: random.Random) -> bytes:
    """A signed-looking packet: the signature of ``packet`` replaced by random bytes."""
    return packet[:-6] + bytes(rng.randrange(256) for _ in range(6))


# --------------------------------------------------------------------------------------------------------------------
# Neighbour channel


def test_flood_of_forged_packets_from_many_ids_and_links_leaves_no_state(receiver, attacker):
    """Without the team's keys a flood can neither fill the stream table nor the neighbour table, nor lock anybody
    out: 5000 datagrams from 250 system ids x 20 link ids, half with a wrong key, half with random signature bytes,
    all with timestamps a day ahead."""
    rng = random.Random(3)
    now = time.time()
    table = NeighbourTable(own_id=0, v_max_m_s=1.5)
    flood = []
    for link_id in range(20):
        for sysid in range(2, 252):
            key = OTHER_KEY if sysid % 2 else KEY
            codec = SigningCodec(sysid, COMPONENT_ID, key, link_id=link_id)
            datagram = seal(codec, TEAM[sysid], encode_state(codec, _state(sysid - 1, now), now + 86400.0),
                            now + 86400.0) if sysid in TEAM else encode_state(codec, _state(sysid - 1, now),
                                                                                now + 86400.0)
            if key is KEY:
                datagram = b"".join(_forged_signature(p, rng) for p in split_packets(datagram)[0])
            flood.append(datagram)
    for state in _deliver(receiver, attacker, flood, now):
        table.update(state, now)
    c = receiver.counters
    packets = sum(len(split_packets(d)[0]) for d in flood)
    assert c["bad_signature"] == packets and c["accepted"] == 0
    assert receiver.verifier.stream_count == 0 and len(table) == 0
    # Every real sender is still heard, on the links and ids the flood used.
    real = [sealed(SigningCodec(sysid, COMPONENT_ID, KEY, link_id=link_id), _state(sysid - 1, now), now)
            for link_id in (0, 19) for sysid in (2, 40)]
    assert len(_deliver(receiver, attacker, real, now)) == 4


def test_forged_future_packets_on_every_link_id_do_not_lock_out_the_real_sender(receiver, attacker):
    now = time.time()
    forged = [encode_state(SigningCodec(2, COMPONENT_ID, OTHER_KEY, link_id=link_id), _state(1, now),
                           now + 3600.0) for link_id in range(256)]
    real = SigningCodec(2, COMPONENT_ID, KEY)
    states = _deliver(receiver, attacker, [sealed(real, _state(1, now), now), *forged,
                                           sealed(real, _state(1, now + 0.01), now + 0.01)], now + 0.02)
    assert [s.t_s for s in states] == pytest.approx([now, now + 0.01], abs=1e-6)
    assert receiver.verifier.stream_timestamp(0, 2, COMPONENT_ID) is not None


def test_a_correctly_signed_timestamp_ahead_locks_its_stream_at_most_for_the_tolerance(attacker):
    """A member whose clock runs ahead: beyond ``future_tolerance_s`` its packets are dropped and change nothing;
    within it they are accepted and its stream's older packets count as replays, until the local clock catches up."""
    with _channel(future_tolerance_s=2.0) as chan:
        now = time.time()
        codec = SigningCodec(2, COMPONENT_ID, KEY)
        assert _deliver(chan, attacker, [sealed(codec, _state(1, now), now + 3.0)], now) == []
        assert chan.counters["future"] == 5 and chan.verifier.stream_count == 0
        ahead = SigningCodec(2, COMPONENT_ID, KEY)
        assert len(_deliver(chan, attacker, [sealed(ahead, _state(1, now + 1.9), now + 1.9)], now)) == 1
        behind = SigningCodec(2, COMPONENT_ID, KEY)
        assert _deliver(chan, attacker, [sealed(behind, _state(1, now + 0.5), now + 0.5)], now + 0.5) == []
        assert chan.counters["replayed"] == 5
        assert len(_deliver(chan, attacker, [sealed(behind, _state(1, now + 2.0), now + 2.0)], now + 2.0)) == 1


def test_a_captured_session_replayed_is_dropped_now_and_after_a_restart(receiver, attacker):
    now = time.time()
    codec = SigningCodec(2, COMPONENT_ID, KEY)
    capture = [sealed(codec, _state(1, now + 0.01 * i), now + 0.01 * i) for i in range(20)]
    assert len(_deliver(receiver, attacker, capture, now + 0.2)) == 20
    assert _deliver(receiver, attacker, capture[::-1] + capture, now + 0.2) == []
    assert receiver.counters["replayed"] == 2 * 5 * 20
    # A receiver that starts more than its window for new streams (0.25 s) later has no stream state, and still
    # takes none of it.
    with _channel() as restarted:
        assert _deliver(restarted, attacker, capture, now + 1.6) == []
        assert restarted.counters["too_old"] == 5 * 20 and restarted.verifier.stream_count == 0


def test_a_datagram_cut_at_every_length_never_yields_a_partial_packet(receiver, attacker):
    now = time.time()
    datagram = sealed(SigningCodec(2, COMPONENT_ID, KEY), _state(1, now), now)
    packets = split_packets(datagram)[0]
    boundaries = np.cumsum([len(p) for p in packets])[:-1]  # cuts there leave whole packets
    covered = int(boundaries[2])  # the state's two packets and the first TUNNEL, which holds our tag
    states = _deliver(receiver, attacker, [datagram[:cut] for cut in range(len(datagram))], now)
    # Only cuts that keep the first TUNNEL whole give a state, and the first of them is the only fresh one; cuts
    # before it leave the state's packets untagged, and so are the later ones that bring a whole second TUNNEL
    # (fresh, but without our tag): they change nothing.
    assert len(states) == 1 and states[0].radius_m == pytest.approx(0.2)
    c = receiver.counters
    assert c["authenticated"] == 1
    assert c["untagged"] == (covered - len(packets[0])) + (len(datagram) - int(boundaries[3]))
    assert c["malformed"] == len(datagram) - len(boundaries)  # every cut but those at packet boundaries


def test_oversized_datagrams_are_dropped_unread(receiver, attacker):
    now = time.time()
    good = sealed(SigningCodec(2, COMPONENT_ID, KEY), _state(1, now), now)
    big = good * (receiver.config.max_datagram_bytes // len(good) + 1)
    assert _deliver(receiver, attacker, [big, bytes(65507)], now) == []
    assert receiver.counters["oversized"] == 2 and receiver.counters["bad_signature"] == 0
    assert receiver.verifier.stream_count == 0


def test_one_poll_reads_a_bounded_batch(attacker):
    """CPU per poll is bounded: at most ``max_datagrams_per_poll`` datagrams of at most ``max_datagram_bytes``."""
    with _channel(max_datagrams_per_poll=16) as chan:
        junk = [bytes([0xFD]) + bytes(60) for _ in range(100)]
        for datagram in junk:
            attacker.sendto(datagram, chan.address)
        reads = []
        with selectors.DefaultSelector() as sel:
            sel.register(chan, selectors.EVENT_READ)
            deadline = time.monotonic() + GUARD_S
            while chan.counters["rx"] < len(junk):
                assert time.monotonic() < deadline
                sel.select(0.1)
                before = chan.counters["rx"]
                chan.poll()
                reads.append(chan.counters["rx"] - before)
    assert max(reads) == 16 and sum(reads) == len(junk)


def test_signed_absurd_values_never_reach_the_controller_as_non_finite_numbers(receiver, attacker):
    """A key holder with a broken estimator: NaN and inf fields, quality and radius out of range, a time in the
    year 586524. Nothing raises; impossible states are dropped, failed estimates are held like silent neighbours."""
    now = time.time()
    table = NeighbourTable(own_id=0, v_max_m_s=1.5)
    codec = SigningCodec(2, COMPONENT_ID, KEY)
    datagrams = [sealed(codec, _state(1, now - 0.01), now)]  # a good state first
    nan, inf = math.nan, math.inf
    fields = [((nan, 0.0, 0.0), 100, 0.2), ((inf, -inf, 1.0), 100, 0.2), ((1.0, 1.0, 1.0), 127, 0.2),
              ((1.0, 1.0, 1.0), -128, 0.2), ((1.0, 1.0, 1.0), 100, nan), ((1.0, 1.0, 1.0), 100, -1.0),
              ((3e38, -3e38, 3e38), 100, 0.2)]
    for k, (pos_ned, quality, radius) in enumerate(fields):
        time_usec = round((now + 1e-3 * k) * 1e6)
        odometry = codec.mav.odometry_encode(time_usec, mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_LOCAL_NED, *pos_ned,
                                             [nan, 0, 0, 0], nan, inf, 0.0, nan, nan, nan, [nan] * 21, [inf] * 21, 0,
                                             mav.MAV_ESTIMATOR_TYPE_VISION, quality)
        companion = codec.mav.debug_vect_encode(b"FS_NBR", time_usec, radius, nan, inf)
        datagrams.append(seal(codec, ring(1), codec.encode(odometry, now) + codec.encode(companion, now), now))
    late = codec.mav.odometry_encode(2**64 - 1, mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_LOCAL_NED, 0, 0, 0,
                                     [1, 0, 0, 0], 0, 0, 0, 0, 0, 0, [nan] * 21, [nan] * 21, 0, 0, 100)
    datagrams.append(seal(codec, ring(1), codec.encode(late, now), now))
    for state in _deliver(receiver, attacker, datagrams, now):
        table.update(state, now + 0.1)
    c = receiver.counters
    assert c["authenticated"] == 2 + len(fields) and c["bad_state"] == 4 and c["state_time_mismatch"] == 1
    assert table.counters["accepted"] == 4 and table.counters["failed"] == 3
    (other,) = table.others(now + 0.1)  # held from its good state
    assert np.all(np.isfinite(other.pos_enu_m)) and np.all(np.isfinite(other.vel_enu_m_s))
    assert math.isfinite(other.radius_m) and other.radius_m >= 0.2


# --------------------------------------------------------------------------------------------------------------------
# PX4 link


def _px4_link(port: int) -> MavlinkLink:
    return MavlinkLink(f"udpin:{HOST}:{port}", MavlinkCodec(2, mav.MAV_COMP_ID_ONBOARD_COMPUTER))


def _until(step, done, what: str) -> None:
    """Call ``step()`` until ``done()``."""
    deadline = time.monotonic() + GUARD_S
    while not done():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        step()
        time.sleep(0.001)


def test_senders_of_garbage_never_become_peers_of_a_listening_px4_link():
    """pymavlink sends every packet of a ``udpin`` link to every address it ever heard from; a flood of senders
    would multiply every setpoint. Only senders of MAVLink count, and only the most recent few."""
    port = free_udp_port()
    link = _px4_link(port)
    autopilot = MavlinkCodec(1, mav.MAV_COMP_ID_AUTOPILOT1)
    heartbeat = autopilot.encode(autopilot.mav.heartbeat_encode(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 0, 0, 0))
    rng = random.Random(5)
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(220)]
    try:
        for k, sock in enumerate(socks):
            sock.setblocking(False)
            sock.sendto(heartbeat if k % 11 == 0 else rng.randbytes(40), (HOST, port))
            if k % 50 == 49:
                link.receive()
        _until(link.receive, lambda: link.rx_bytes == 200 * 40 + 20 * len(heartbeat), "the flood")
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as real:
            real.bind((HOST, 0))
            real.settimeout(GUARD_S)
            real.sendto(heartbeat, (HOST, port))
            _until(link.receive, lambda: real.getsockname() in link._port.clients, "the real autopilot")
            assert len(link._port.clients) == MavlinkLink.MAX_UDP_PEERS
            assert link.ignored_senders == 200 + 21 - MavlinkLink.MAX_UDP_PEERS
            link.send(MavlinkCodec(2, 191).mav.heartbeat_encode(mav.MAV_TYPE_ONBOARD_CONTROLLER,
                                                                mav.MAV_AUTOPILOT_INVALID, 0, 0, 0))
            assert real.recv(65535)[0] == 0xFD
        got = 0
        for sock in socks:
            try:
                sock.recv(65535)
                got += 1
            except BlockingIOError:
                pass
        assert got == MavlinkLink.MAX_UDP_PEERS - 1  # the most recent senders of MAVLink besides the real one
    finally:
        for sock in socks:
            sock.close()
        link.close()


def test_a_flood_of_parameter_values_is_bounded():
    port = free_udp_port()
    px4 = Px4Link(_px4_link(port), target_system=1)
    autopilot = MavlinkCodec(1, mav.MAV_COMP_ID_AUTOPILOT1)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.sendto(autopilot.encode(autopilot.mav.heartbeat_encode(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4,
                                                                    0, 0, 0)), (HOST, port))
        _until(lambda: px4.poll(time.time()), lambda: px4.status.system_id == 1, "the heartbeat")
        total = MAX_PARAMS + 500
        for start in range(0, total, 40):  # 40 PARAM_VALUEs per datagram
            sock.sendto(b"".join(autopilot.encode(autopilot.mav.param_value_encode(
                f"P{i:07d}".encode(), param_to_wire(i, mav.MAV_PARAM_TYPE_INT32), mav.MAV_PARAM_TYPE_INT32, total, i))
                for i in range(start, min(total, start + 40))), (HOST, port))
            if start % 800 == 0:
                px4.poll(time.time())
        _until(lambda: px4.poll(time.time()),
               lambda: len(px4.status.params) + px4.counters["params_dropped"] == total, "the parameters")
    assert len(px4.status.params) == MAX_PARAMS and px4.counters["params_dropped"] == 500
    assert px4.status.params["P0000007"] == 7.0
    px4.close()


# --------------------------------------------------------------------------------------------------------------------
# Mission and vehicle files


def _mission_text(vehicle_file: str = "quad.yaml", **raw: str) -> str:
    """A valid mission file; ``raw`` replaces the values of some top-level keys by YAML text."""
    data = {
        "name": "test", "duration_s": 10, "vehicle_file": vehicle_file,
        "arena": {"min_m": [-5, -5, 0], "max_m": [5, 5, 4]},
        "controller": {"detection_range_quad_m": 4.0, "detection_range_obstacle_m": "inf"},
        "vehicles": [{"id": 0, "start_m": [-3, 0, 1.5], "goal_m": [3, 0, 1.5]},
                     {"id": 1, "start_m": [3, 1, 1.5], "goal_m": [-3, 1, 1.5]}],
    }
    text = yaml.safe_dump({key: f"@{key}@" if key in raw else value for key, value in data.items()},
                          sort_keys=False)
    for key, snippet in raw.items():
        text = text.replace(f"'@{key}@'", snippet)
    return text


def _alias_bomb(levels: int = 9) -> str:
    """A flow list whose repr() would hold 9**levels strings (a 'billion laughs' for 9)."""
    parts = ['&l0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    parts += [f"&l{k} [{', '.join([f'*l{k - 1}'] * 9)}]" for k in range(1, levels)]
    return f"[{', '.join(parts)}]"


@pytest.fixture
def folder(tmp_path: Path) -> Path:
    (tmp_path / "quad.yaml").write_bytes(DEFAULT_VEHICLE.read_bytes())
    return tmp_path


def _hostile_missions(folder: Path) -> dict[str, tuple[Path, str]]:
    """Hostile mission files and a phrase their error must contain. The alias bombs here are small (9**6 strings)
    so that a regression shows as a slow test, not a hung one; the full one runs in a process with a timeout."""
    base = _mission_text()
    marker = folder / "executed"
    files = {
        "alias bomb": (_mission_text(name=_alias_bomb(6)), "name: wrong type: list, not text"),
        "alias bomb as a section": (_mission_text(arena=_alias_bomb(6)), "arena: wrong type: list, not a mapping"),
        "deep lists": ("name: " + "[" * 100_000 + "]" * 100_000 + "\n", "nested too deeply"),
        "deep mappings": ("name: " + "{a: " * 50_000 + "1" + "}" * 50_000 + "\n", "nested too deeply"),
        "os.system": (f'name: !!python/object/apply:os.system ["touch {marker}"]\n', "YAML tag not allowed"),
        "subprocess": (f"name: !!python/object/apply:subprocess.check_output [[touch, {marker}]]\n",
                       "YAML tag not allowed"),
        "python/name": ("name: !!python/name:os.system\n", "YAML tag not allowed"),
        "python/module": ("name: !!python/module:os\n", "YAML tag not allowed"),
        "object/new": ("name: !!python/object/new:os.system [ls]\n", "YAML tag not allowed"),
        "local tag": ("name: !include /etc/passwd\n", "YAML tag not allowed"),
        "control character": ("name: a\x00b\nduration_s: 1\n", "character #x0000 not allowed at line 1"),
        "escape": ("duration_s: 1\nname: \x1b[2J\n", "character #x001b not allowed at line 2"),
        "two documents": (base + "---\n" + base, "expected a single document"),
        "unhashable key": ("{[1]: 2}\n", "unhashable key"),
    }
    out = {}
    for i, (label, (text, phrase)) in enumerate(files.items()):
        path = folder / f"hostile{i}.yaml"
        path.write_text(text)
        out[label] = (path, phrase)
    return out


def test_hostile_mission_files_fail_with_one_line_config_errors(folder):
    for label, (path, phrase) in _hostile_missions(folder).items():
        with pytest.raises(ConfigError) as info:
            load_mission(path)
        message = str(info.value)
        assert phrase in message and path.name in message, label
        assert "\n" not in message and len(message) < 600, label
    assert not (folder / "executed").exists()


def test_huge_file_is_refused_after_reading_one_mebibyte(folder):
    huge = folder / "huge.yaml"
    with huge.open("wb") as stream:
        stream.truncate(50 << 20)  # 50 MiB, sparse
    with pytest.raises(ConfigError, match=r"huge\.yaml: file too large \(52428800 bytes\)"):
        load_mission(huge)
    binary = folder / "binary.yaml"
    binary.write_bytes(random.Random(1).randbytes(MAX_FILE_BYTES // 4))
    with pytest.raises(ConfigError, match=r"binary\.yaml: not UTF-8 text"):
        load_mission(binary)


def test_hostile_vehicle_file_is_named_in_the_error(folder):
    (folder / "evil.yaml").write_text(f"mass_kg: !!python/object/apply:os.system [\"touch {folder / 'executed'}\"]\n")
    with pytest.raises(ConfigError, match=r"evil\.yaml: YAML tag not allowed"):
        load_vehicle(folder / "evil.yaml")
    mission = folder / "mission.yaml"
    mission.write_text(_mission_text("evil.yaml"))
    with pytest.raises(ConfigError, match=r"evil\.yaml: YAML tag not allowed") as info:
        load_mission(mission)
    assert "\n" not in str(info.value) and not (folder / "executed").exists()
    vehicle = [line for line in DEFAULT_VEHICLE.read_text().splitlines() if not line.startswith("name:")]
    (folder / "bomb.yaml").write_text("\n".join([f"name: {_alias_bomb(6)}", *vehicle, ""]))
    with pytest.raises(ConfigError, match=r"bomb\.yaml: name: wrong type: list, not text"):
        load_vehicle(folder / "bomb.yaml")


def test_sim_command_prints_one_line_for_each_hostile_file(folder, capsys):
    for label, (path, phrase) in _hostile_missions(folder).items():
        assert main(["sim", str(path), "--no-progress"]) == 2, label
        err = capsys.readouterr().err
        assert err.startswith("flightstack sim: ") and err.count("\n") == 1 and phrase in err, label
        assert "Traceback" not in err


def test_sim_command_on_a_billion_laughs_exits_with_a_message_in_a_real_process(folder):
    """Before the bounded repr of ConfigError, this hung building the error message."""
    path = folder / "bomb.yaml"
    path.write_text(_mission_text(name=_alias_bomb()))
    result = subprocess.run([sys.executable, "-m", "flightstack.cli", "sim", str(path), "--no-progress"],
                            cwd=REPO_ROOT, capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and result.stdout == ""
    assert result.stderr.count("\n") == 1 and "bomb.yaml: name: wrong type: list, not text" in result.stderr

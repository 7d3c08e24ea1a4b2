"""Neighbour state sharing: keyrings, transport strings, the wire format, the channel over real UDP sockets
(unicast peers and loopback multicast) including hostile traffic and team members speaking as others, and the
neighbour table's extrapolation law."""

import logging
import math
import os
import random
import selectors
import socket
import time

import numpy as np
import pytest
from team_keys import CONSOLE, KEY, TEAM, ring, sealed

from flightstack import frames
from flightstack.comms.keys import Keyring, keyring_file, load_keyring, make_team, write_keyring
from flightstack.comms.mavlink import MavlinkCodec, TlogWriter, mav, read_tlog
from flightstack.comms.neighbour_table import NeighbourStatus, NeighbourTable
from flightstack.comms.neighbour_wire import (
    COMPONENT_ID,
    PAIR_TAGS_PAYLOAD_TYPE,
    NeighbourState,
    Phase,
    decode_states,
    encode_state,
    seal,
)
from flightstack.comms.neighbours import NeighbourChannel, NeighbourChannelConfig
from flightstack.comms.signing import SigningCodec, split_packets
from flightstack.config import ConfigError

OTHER_KEY = bytes(range(101, 133))
T0 = 1_800_000_000.0


def _state(vehicle_id=1, t_s=T0, pos=(1.0, 2.0, 3.0), vel=(0.5, -0.25, 0.0), radius=0.2, quality=100,
           phase="mission", **kwargs):
    return NeighbourState(vehicle_id=vehicle_id, t_s=t_s, pos_enu_m=pos, vel_enu_m_s=vel, radius_m=radius,
                          quality=quality, phase=phase, **kwargs)


def _free_port():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _receive(chan, datagrams, now_s=None, timeout_s=5.0):
    """Poll ``chan`` until ``datagrams`` more datagrams have arrived (a guard against loss, not a timing check)."""
    target = chan.counters["rx"] + datagrams
    states = []
    with selectors.DefaultSelector() as sel:
        sel.register(chan, selectors.EVENT_READ)
        deadline = time.monotonic() + timeout_s
        while chan.counters["rx"] < target:
            remaining = deadline - time.monotonic()
            assert remaining > 0, f"only {datagrams - target + chan.counters['rx']} of {datagrams} datagrams arrived"
            sel.select(remaining)
            states.extend(chan.poll(now_s=now_s))
    return states


@pytest.fixture
def receiver():
    """Vehicle 0's channel on an ephemeral port of 127.0.0.1, sending nowhere."""
    chan = NeighbourChannel(NeighbourChannelConfig.parse("peers:127.0.0.1:9,bind=127.0.0.1:0", 0), 0, ring(0))
    yield chan
    chan.close()


@pytest.fixture
def attacker():
    """A plain UDP socket to throw datagrams at a channel."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        yield sock


# --------------------------------------------------------------------------------------------------------------------
# Keyrings


def test_a_team_shares_one_link_key_and_one_pair_key_per_pair_only():
    team = make_team([0, 1, 2])
    assert sorted(team) == [1, 2, 3, CONSOLE]
    assert len({r.link_key for r in team.values()}) == 1
    assert team[1].pair_keys[2] == team[2].pair_keys[1] and team[1].pair_keys[CONSOLE] == team[CONSOLE].pair_keys[1]
    pair_keys = [key for r in team.values() for key in r.pair_keys.values()]
    assert len(set(pair_keys)) == 6 and len(pair_keys) == 12  # 4 members: 6 pairs, each key held twice
    assert team[3].peers == (1, 2, CONSOLE) and 3 not in team[3].pair_keys


def test_keyring_files_round_trip_with_mode_600_and_warn_when_readable(tmp_path, caplog):
    team = make_team([0, 1])
    path = keyring_file(tmp_path, 1)
    write_keyring(path, team[2])
    assert path.name == "v1.keys" and keyring_file(tmp_path, None).name == "console.keys"
    assert (path.stat().st_mode & 0o777) == 0o600
    assert load_keyring(path) == team[2]
    os.chmod(path, 0o644)
    with caplog.at_level(logging.WARNING):
        load_keyring(path)
    assert "read by other users" in caplog.text


@pytest.mark.parametrize(("change", "expected"), [
    (lambda d: "not json", "not a flightstack keyring"),
    (lambda d: {**d, "format": "flightstack-keyring/0"}, "not a flightstack keyring"),
    (lambda d: {**d, "extra": 1}, "extra: unknown key"),
    (lambda d: {**d, "link_key": d["link_key"][:-2]}, "link_key: not a key"),
    (lambda d: {**d, "system_id": 0}, "system_id: not a MAVLink system id"),
    (lambda d: {**d, "pair_keys": {"2": "00" * 32}}, "pair_keys.2: not a key"),
    (lambda d: {**d, "pair_keys": {"x": d["link_key"]}}, "pair_keys: not a table"),
    (lambda d: {**d, "pair_keys": {"1": d["link_key"]}}, "no pair key with itself"),
])
def test_bad_keyring_files_name_file_and_key(tmp_path, change, expected):
    import json

    path = tmp_path / "v0.keys"
    write_keyring(path, make_team([0, 1])[1])
    data = change(json.loads(path.read_text()))
    path.write_text(data if isinstance(data, str) else json.dumps(data))
    with pytest.raises(ConfigError, match=expected) as info:
        load_keyring(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)
    with pytest.raises(ConfigError, match="cannot read the keyring"):
        load_keyring(tmp_path / "missing.keys")


# --------------------------------------------------------------------------------------------------------------------
# Transport strings


def test_parse_multicast_and_peers():
    cfg = NeighbourChannelConfig.parse("mcast:239.255.145.51:14700", own_id=0)
    assert (cfg.transport, cfg.group, cfg.port, cfg.iface) == ("mcast", "239.255.145.51", 14700, "0.0.0.0")
    assert NeighbourChannelConfig.parse("mcast:239.255.145.51:14700,iface=127.0.0.1", 0).iface == "127.0.0.1"
    team = "peers:10.0.0.1:14700,10.0.0.2:14700,10.0.0.3:14701"
    cfg = NeighbourChannelConfig.parse(team, own_id=1, default_radius_m=0.3)
    assert cfg.bind == ("10.0.0.2", 14700)
    assert cfg.peers == (("10.0.0.1", 14700), ("10.0.0.3", 14701))
    assert cfg.default_radius_m == 0.3
    cfg = NeighbourChannelConfig.parse("peers:quad1.local:14700,10.0.0.2:14700,bind=10.0.0.2:14700", own_id=0)
    assert cfg.bind == ("10.0.0.2", 14700) and cfg.peers == (("quad1.local", 14700),)


@pytest.mark.parametrize(("spec", "options", "expected"), [
    ("udp:1.2.3.4:5", {}, "not a neighbour transport"),
    ("mcast:", {}, "not a neighbour transport"),
    ("mcast:10.0.0.1:14700", {}, "neighbours.group: not an IPv4 multicast group"),
    ("mcast:239.1.1.1:70000", {}, "neighbours.port: port out of range"),
    ("mcast:239.1.1.1:5,iface=nowhere", {}, "neighbours.iface: not an IPv4 address"),
    ("mcast:239.1.1.1:5,bind=1.2.3.4:5", {}, "not a multicast transport"),
    ("peers:10.0.0.1:1,10.0.0.2:x", {}, "not an address"),
    ("peers:10.0.0.1:1", {}, "no entry for vehicle 3"),
    ("peers:10.0.0.1:0,bind=0.0.0.0:0", {}, "neighbours.peers[0]: port out of range"),
    ("mcast:239.1.1.1:5", {"link_id": 256}, "neighbours.link_id: out of range"),
    ("mcast:239.1.1.1:5", {"max_datagram_bytes": 100}, "neighbours.max_datagram_bytes"),
    ("mcast:239.1.1.1:5", {"default_radius_m": math.nan}, "neighbours.default_radius_m"),
    ("mcast:239.1.1.1:5", {"bogus": 1}, "unknown option"),
])
def test_parse_errors_are_one_line_config_errors(spec, options, expected):
    with pytest.raises(ConfigError, match=expected.replace("[", r"\[").replace("]", r"\]")) as info:
        NeighbourChannelConfig.parse(spec, own_id=3, **options)
    assert "\n" not in str(info.value)


# --------------------------------------------------------------------------------------------------------------------
# Wire format


def test_phase_codes_round_trip_and_unknown_codes():
    codes = [phase.code for phase in Phase]
    assert len(set(codes)) == len(codes)
    assert all(Phase.from_code(float(phase.code)) is phase for phase in Phase)
    assert Phase.from_code(17.0) is Phase.UNKNOWN and Phase.from_code(math.nan) is Phase.UNKNOWN
    assert Phase.from_code(2.5) is Phase.UNKNOWN
    assert Phase("landing") is Phase.LANDING and Phase.MISSION == "mission"


def test_wire_format_is_signed_standard_odometry_debug_vect_and_tunnel_of_tags():
    q_enu_flu = frames.quat_from_euler(0.1, -0.2, 0.7)
    state = _state(vehicle_id=4, t_s=T0 + 0.123456, q_enu_flu_wxyz=q_enu_flu, pos_std_m=0.02, phase="hold")
    team = make_team([0, 4])  # vehicle 4 (system id 5) with vehicle 0 and the console
    codec = SigningCodec(5, COMPONENT_ID, team[5].link_key)
    datagram = seal(codec, team[5], encode_state(codec, state, now_s=T0), T0)
    odometry, companion, tunnel = MavlinkCodec(1, 1).decode(datagram).messages  # a plain tool reads it
    assert tunnel.get_type() == "TUNNEL" and tunnel.payload_type == PAIR_TAGS_PAYLOAD_TYPE
    assert tunnel.payload_length == 18 and (tunnel.payload[0], tunnel.payload[9]) == (1, CONSOLE)
    for msg in (odometry, companion, tunnel):
        assert (msg.get_srcSystem(), msg.get_srcComponent()) == (5, mav.MAV_COMP_ID_ONBOARD_COMPUTER)
    for msg in (odometry, companion):
        assert (msg.get_srcSystem(), msg.get_srcComponent()) == (5, mav.MAV_COMP_ID_ONBOARD_COMPUTER)
        assert msg.get_header().incompat_flags & mav.MAVLINK_IFLAG_SIGNED
        assert msg.time_usec == round((T0 + 0.123456) * 1e6)
    assert odometry.get_type() == "ODOMETRY" and companion.get_type() == "DEBUG_VECT"
    assert odometry.frame_id == odometry.child_frame_id == mav.MAV_FRAME_LOCAL_NED
    assert odometry.estimator_type == mav.MAV_ESTIMATOR_TYPE_VISION and odometry.quality == 100
    np.testing.assert_allclose([odometry.x, odometry.y, odometry.z], [2.0, 1.0, -3.0])  # NED
    np.testing.assert_allclose([odometry.vx, odometry.vy, odometry.vz], [-0.25, 0.5, 0.0])
    np.testing.assert_allclose(odometry.q, frames.quat_enu_flu_to_ned_frd(q_enu_flu), atol=1e-6)
    assert math.isnan(odometry.rollspeed)
    cov = np.array(odometry.pose_covariance)
    np.testing.assert_allclose(cov[[0, 6, 11]], 0.02 ** 2, rtol=1e-5)
    assert np.all(np.isnan(cov[[15, 18, 20]]))
    assert math.isnan(odometry.velocity_covariance[0])  # unknown: NaN first
    assert companion.name == "FS_NBR"
    assert (companion.x, companion.y, companion.z) == (pytest.approx(0.2), Phase.HOLD.code, 0.0)


def test_decode_round_trip_and_unknown_attitude():
    with_attitude = _state(q_enu_flu_wxyz=frames.quat_from_euler(0.0, 0.0, 1.0), vel_std_m_s=0.1, phase="takeoff")
    without = _state(t_s=T0 + 1.0)
    codec = SigningCodec(2, COMPONENT_ID, KEY)
    messages = MavlinkCodec(1, 1).decode(encode_state(codec, with_attitude) + encode_state(codec, without)).messages
    first, second = decode_states(messages, default_radius_m=0.5)
    assert first.vehicle_id == 1 and first.phase is Phase.TAKEOFF and first.t_s == pytest.approx(T0, abs=1e-6)
    np.testing.assert_allclose(first.pos_enu_m, with_attitude.pos_enu_m, atol=1e-6)
    np.testing.assert_allclose(first.vel_enu_m_s, with_attitude.vel_enu_m_s, atol=1e-6)
    np.testing.assert_allclose(first.q_enu_flu_wxyz, with_attitude.q_enu_flu_wxyz, atol=1e-6)
    assert first.pos_std_m is None and first.vel_std_m_s == pytest.approx(0.1)
    assert second.q_enu_flu_wxyz is None and second.radius_m == pytest.approx(0.2)


def test_encode_refuses_a_state_of_another_system_id():
    with pytest.raises(ValueError, match="system id"):
        encode_state(SigningCodec(9, COMPONENT_ID, KEY), _state(vehicle_id=1))


@pytest.mark.parametrize("changes", [{"vehicle_id": 255}, {"radius": -0.1}, {"quality": 101}, {"phase": "flying"},
                                     {"pos": (1.0, 2.0)}, {"t_s": math.inf}])
def test_state_rejects_impossible_values(changes):
    with pytest.raises(ValueError):
        _state(**changes)


# --------------------------------------------------------------------------------------------------------------------
# The channel over real sockets


def test_peers_channels_exchange_states_and_write_tlogs(tmp_path):
    team = f"peers:127.0.0.1:{_free_port()},127.0.0.1:{_free_port()}"
    tlog = TlogWriter(tmp_path / "v0.tlog")
    with NeighbourChannel(NeighbourChannelConfig.parse(team, 0), 0, ring(0), tlog=tlog) as v0, \
            NeighbourChannel(NeighbourChannelConfig.parse(team, 1), 1, ring(1)) as v1:
        assert v0.send(_state(vehicle_id=0, t_s=time.time(), phase="takeoff"))
        (got,) = _receive(v1, 1)
        assert got.vehicle_id == 0 and got.phase is Phase.TAKEOFF
        np.testing.assert_allclose(got.pos_enu_m, [1.0, 2.0, 3.0], atol=1e-6)
        assert v1.send(_state(vehicle_id=1, t_s=time.time()))
        (back,) = _receive(v0, 1)
        assert back.vehicle_id == 1
        with pytest.raises(ValueError):
            v0.send(_state(vehicle_id=1))
    tlog.close()
    kinds = [(msg.get_type(), msg.get_srcSystem()) for _, msg in read_tlog(tmp_path / "v0.tlog")]
    assert kinds == [(kind, sysid) for sysid in (1, 2) for kind in ("ODOMETRY", "DEBUG_VECT", "TUNNEL", "TUNNEL",
                                                                       "TUNNEL")]  # 40 others: 3 TUNNELs of tags
    assert (v0.counters["tx"], v0.counters["authenticated"], v1.counters["states"]) == (1, 1, 1)


def test_a_channel_refuses_another_members_keyring():
    with pytest.raises(ConfigError, match="the keyring is another member's"):
        NeighbourChannel(NeighbourChannelConfig.parse("peers:127.0.0.1:9,bind=127.0.0.1:0", 0), 0, ring(1))


def test_multicast_loopback_every_vehicle_hears_the_others_not_itself():
    spec = f"mcast:239.255.145.51:{_free_port()},iface=127.0.0.1"
    chans = [NeighbourChannel(NeighbourChannelConfig.parse(spec, i), i, ring(i)) for i in range(3)]
    try:
        for i, chan in enumerate(chans):
            chan.send(_state(vehicle_id=i, t_s=time.time(), pos=(float(i), 0.0, 1.0)))
        for i, chan in enumerate(chans):
            states = _receive(chan, 3)  # its own datagram comes back too (loopback)
            assert sorted(s.vehicle_id for s in states) == [j for j in range(3) if j != i]
            assert chan.counters["own"] == 5 and chan.counters["authenticated"] == 2
    finally:
        for chan in chans:
            chan.close()


def _send(sock, chan, *datagrams):
    for datagram in datagrams:
        sock.sendto(datagram, chan.address)


def test_unsigned_wrong_key_and_own_packets_are_dropped(receiver, attacker):
    now = time.time()
    unsigned = MavlinkCodec(2, COMPONENT_ID)
    plain = unsigned.encode(unsigned.mav.debug_vect_encode(b"FS_NBR", 1, 0.2, 2.0, 0.0))
    forged = encode_state(SigningCodec(2, COMPONENT_ID, OTHER_KEY), _state(t_s=now), now)
    own = sealed(SigningCodec(1, COMPONENT_ID, KEY), _state(vehicle_id=0, t_s=now), now)
    _send(attacker, receiver, plain, forged, own)
    assert _receive(receiver, 3) == []
    c = receiver.counters
    assert (c["unsigned"], c["bad_signature"], c["own"], c["accepted"]) == (1, 2, 5, 0)
    assert receiver.verifier.stream_count == 0


def test_exact_replay_and_reordered_datagrams_are_dropped(receiver, attacker):
    now = time.time()
    codec = SigningCodec(2, COMPONENT_ID, KEY)
    older = sealed(codec, _state(t_s=now), now)
    newer = sealed(codec, _state(t_s=now + 0.01), now + 0.01)
    _send(attacker, receiver, newer, newer, older)
    states = _receive(receiver, 3, now_s=now + 0.02)
    assert [s.t_s for s in states] == [pytest.approx(now + 0.01, abs=1e-6)]
    assert receiver.counters["replayed"] == 10 and receiver.counters["authenticated"] == 1


def test_forged_far_future_datagram_does_not_lock_out_the_real_sender(receiver, attacker):
    now = time.time()
    real = SigningCodec(2, COMPONENT_ID, KEY)
    forged = encode_state(SigningCodec(2, COMPONENT_ID, OTHER_KEY), _state(t_s=now), now + 86400.0)
    _send(attacker, receiver, sealed(real, _state(t_s=now), now), forged,
          sealed(real, _state(t_s=now + 0.02), now + 0.02))
    states = _receive(receiver, 3, now_s=now + 0.03)
    assert len(states) == 2 and receiver.counters["bad_signature"] == 2


def test_future_signing_timestamp_and_future_state_time_rejected(receiver, attacker):
    """Signed beyond the clock-offset bound (0.05 s), a state stamped ahead of its own packet, and a state within the
    skew of its packet but beyond the bound: all dropped, each under its own counter."""
    now = time.time()
    signed_ahead = sealed(SigningCodec(2, COMPONENT_ID, KEY), _state(t_s=now), now + 0.2)
    state_ahead = sealed(SigningCodec(3, COMPONENT_ID, KEY), _state(vehicle_id=2, t_s=now + 4.9), now)
    edge = sealed(SigningCodec(4, COMPONENT_ID, KEY), _state(vehicle_id=3, t_s=now + 0.09), now + 0.04)
    _send(attacker, receiver, signed_ahead, state_ahead, edge)
    assert _receive(receiver, 3, now_s=now) == []
    assert receiver.counters["future"] == 5 and receiver.counters["state_time_mismatch"] == 1
    assert receiver.counters["future_state"] == 1


def test_a_state_stamped_ahead_of_its_packet_cannot_shadow_the_senders_genuine_updates(receiver, attacker):
    """A key holder signs a state of vehicle 1 at the right time but stamps the state 4.9 s ahead: dropped, and the
    real sender's next updates are taken."""
    now = time.time()
    forged = sealed(SigningCodec(2, COMPONENT_ID, KEY), _state(vehicle_id=1, t_s=now + 4.9), now)
    real = SigningCodec(2, COMPONENT_ID, KEY, link_id=1)
    genuine = [sealed(real, _state(vehicle_id=1, t_s=now + 0.01 * k), now + 0.01 * k) for k in (1, 2)]
    _send(attacker, receiver, forged, *genuine)
    states = _receive(receiver, 3, now_s=now + 0.03)
    assert [s.t_s for s in states] == pytest.approx([now + 0.01, now + 0.02], abs=1e-6)
    assert receiver.counters["state_time_mismatch"] == 1


def test_odometry_without_companion_uses_the_default_radius(attacker):
    cfg = NeighbourChannelConfig.parse("peers:127.0.0.1:9,bind=127.0.0.1:0", 0, default_radius_m=0.35)
    with NeighbourChannel(cfg, 0, ring(0)) as chan:
        now = time.time()
        codec = SigningCodec(2, COMPONENT_ID, KEY)
        odometry_only = seal(codec, ring(1), split_packets(encode_state(codec, _state(t_s=now), now))[0][0], now)
        wrong_frame = seal(codec, ring(1), codec.encode(codec.mav.odometry_encode(
            round(now * 1e6), mav.MAV_FRAME_BODY_FRD, mav.MAV_FRAME_LOCAL_NED, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0,
            0, 0, 0, [math.nan] * 21, [math.nan] * 21), now), now)
        _send(attacker, chan, odometry_only, wrong_frame)
        (state,) = _receive(chan, 2)
        assert state.radius_m == pytest.approx(0.35) and state.phase is Phase.UNKNOWN
        assert chan.counters["no_companion"] == 1 and chan.counters["bad_state"] == 1


def test_garbage_truncated_oversized_and_empty_datagrams_are_counted(receiver, attacker):
    rng = random.Random(7)
    now = time.time()
    codec = SigningCodec(2, COMPONENT_ID, KEY)
    good = [sealed(codec, _state(t_s=now + 0.01 * i), now) for i in range(4)]
    plain = MavlinkCodec(2, COMPONENT_ID)
    v1 = bytes(plain.mav.heartbeat_encode(6, 8, 0, 0, 0).pack(plain.mav, force_mavlink1=True))
    junk = [bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300))) for _ in range(50)]
    junk += [bytes([rng.choice((0xFD, 0xFE))]) + bytes(rng.randrange(256) for _ in range(60)) for _ in range(50)]
    hostile = [*junk, good[0][:40], b"", b"\xfd", v1, bytes(2000), good[0] * 6]
    _send(attacker, receiver, *hostile)
    assert _receive(receiver, len(hostile), now_s=now) == []
    c = receiver.counters
    assert c["oversized"] == 2 and c["malformed"] >= 3 and c["unsigned"] >= 1 and c["accepted"] == 0
    # Bytes after the tags are not covered by them: a datagram with a few there, or cut in its last TUNNEL (our tag
    # is in the first), still counts; the damage is counted too.
    _send(attacker, receiver, good[1][:-1], good[2] + b"\x00\x01")
    short, padded = _receive(receiver, 2, now_s=now)
    assert c["malformed"] >= 5 and padded.t_s > short.t_s
    _send(attacker, receiver, good[3])
    assert len(_receive(receiver, 1, now_s=now)) == 1


def test_flood_of_signed_fake_ids_from_a_key_holder_changes_no_table(receiver, attacker):
    """5000 streams signed with the team's key, untagged or tagged with a pair key of the wrong member: nothing
    enters the stream table or the neighbour table."""
    now = time.time()
    table = NeighbourTable(own_id=0, v_max_m_s=1.5, max_neighbours=64)
    insider = Keyring(99, CONSOLE, KEY, {1: ring(2).pair_keys[1]})  # vehicle 2's pair key with us, as system 99
    for link_id in range(20):  # 20 links x 250 system ids = 5000 fake streams
        batch = []
        for sysid in range(2, 252):
            codec = SigningCodec(sysid, COMPONENT_ID, KEY, link_id=link_id)
            data = encode_state(codec, _state(vehicle_id=sysid - 1, t_s=now), now + 1e-3 * link_id)
            lying = Keyring(sysid, CONSOLE, KEY, {1: insider.pair_keys[1]}) if sysid != 3 else None
            batch.append(data if lying is None else seal(codec, lying, data, now + 1e-3 * link_id))
        for start in range(0, len(batch), 50):
            _send(attacker, receiver, *batch[start:start + 50])
            for state in _receive(receiver, len(batch[start:start + 50]), now_s=now + 0.1):
                table.update(state, now + 0.1)
    c = receiver.counters
    assert c["accepted"] == 20 * (249 * 3 + 2) and c["authenticated"] == 0
    assert c["bad_tag"] == 20 * 39 and c["unknown_sender"] == 20 * 210 and c["untagged"] == 20
    assert receiver.verifier.stream_count == 0 and len(table) == 0


def test_a_member_cannot_speak_as_another_member(receiver, attacker):
    """Vehicle 2 holds the team's signing key and its own pair keys: states it sends as vehicle 1, signed at the
    right time, fail the pair tag; vehicle 1's own states pass, and so do vehicle 2's as itself."""
    now = time.time()
    as_v1 = SigningCodec(2, COMPONENT_ID, KEY, link_id=9)
    forged = seal(as_v1, Keyring(2, CONSOLE, KEY, {1: ring(2).pair_keys[1]}),
                  encode_state(as_v1, _state(vehicle_id=1, t_s=now, pos=(9.0, 9.0, 1.0)), now), now)
    genuine = sealed(SigningCodec(2, COMPONENT_ID, KEY), _state(vehicle_id=1, t_s=now + 0.01), now + 0.01)
    itself = sealed(SigningCodec(3, COMPONENT_ID, KEY), _state(vehicle_id=2, t_s=now + 0.01), now + 0.01)
    _send(attacker, receiver, forged, genuine, itself)
    states = _receive(receiver, 3, now_s=now + 0.02)
    assert [(s.vehicle_id, s.pos_enu_m[0]) for s in states] == [(1, pytest.approx(1.0)), (2, pytest.approx(1.0))]
    assert receiver.counters["bad_tag"] == 1 and receiver.counters["authenticated"] == 2
    assert receiver.verifier.stream_timestamp(9, 2, COMPONENT_ID) is None  # the forger's stream was never stored


def test_commands_are_taken_from_the_console_only(receiver, attacker):
    now = time.time()
    packets = []
    for sysid, compid in ((CONSOLE, mav.MAV_COMP_ID_MISSIONPLANNER), (3, COMPONENT_ID)):
        codec = SigningCodec(sysid, compid, KEY)
        start = codec.mav.command_long_encode(0, 0, mav.MAV_CMD_MISSION_START, 0, 0, 0, 0, 0, 1, 2, 3)
        packets.append(seal(codec, TEAM[sysid], codec.encode(start, now), now))
    _send(attacker, receiver, *packets)
    _receive(receiver, 2, now_s=now)
    assert [msg.get_srcSystem() for msg, _ in receiver.take_commands()] == [CONSOLE]
    assert receiver.counters["command_not_from_console"] == 1


def test_packets_outside_the_tags_cover_fail_the_datagram(receiver, attacker):
    """A key holder appends a signed state of its own after another member's tags: the whole datagram is dropped."""
    now = time.time()
    codec = SigningCodec(2, COMPONENT_ID, KEY)
    genuine = sealed(codec, _state(t_s=now), now)
    extra = encode_state(codec, _state(t_s=now, pos=(5.0, 5.0, 1.0)), now + 0.001)
    _send(attacker, receiver, genuine + extra)
    assert _receive(receiver, 1, now_s=now) == []
    assert receiver.counters["untagged"] == 1 and receiver.verifier.stream_count == 0


# --------------------------------------------------------------------------------------------------------------------
# The neighbour table


def _close(actual, expected):
    # Unix times near 1.8e9 s carry ~0.24 us of rounding into every age.
    np.testing.assert_allclose(actual, expected, atol=1e-6)


def _approx(expected):
    return pytest.approx(expected, abs=1e-6)


def _one(table, t_s):
    (other,) = table.others(t_s)
    return other


def test_fresh_neighbour_is_extrapolated_at_constant_velocity():
    table = NeighbourTable(own_id=0, v_max_m_s=1.5)
    assert table.update(_state(), T0)
    other = _one(table, T0 + 0.1)
    _close(other.pos_enu_m, [1.05, 1.975, 3.0])
    _close(other.vel_enu_m_s, [0.5, -0.25, 0.0])
    assert (other.radius_m, other.is_quadrotor, other.ident) == (0.2, True, "v1")
    (row,) = table.report(T0 + 0.1)
    assert row.status is NeighbourStatus.FRESH and row.age_s == _approx(0.1)


def test_silent_neighbour_growth_law_and_hazard(caplog):
    table = NeighbourTable(own_id=0, v_max_m_s=1.5, stale_after_s=0.25, max_radius_growth_m=1.0)
    table.update(_state(), T0)
    held = [1.0 + 0.5 * 0.25, 2.0 - 0.25 * 0.25, 3.0]
    with caplog.at_level(logging.INFO, logger="flightstack.comms.neighbour_table"):
        for dt in np.arange(0.0, 0.5, 0.01):
            table.others(T0 + dt)
        silent = _one(table, T0 + 0.5)
        _close(silent.pos_enu_m, held)
        _close(silent.vel_enu_m_s, 0.0)
        assert silent.radius_m == _approx(0.2 + 1.5 * 0.25)
        assert table.report(T0 + 0.5)[0].status is NeighbourStatus.SILENT
        limit_age = 0.25 + 1.0 / 1.5
        assert _one(table, T0 + limit_age - 0.01).radius_m == _approx(0.2 + 1.5 * (limit_age - 0.26))
        for dt in (limit_age + 1e-3, 5.0, 600.0):
            hazard = _one(table, T0 + dt)
            _close(hazard.pos_enu_m, held)
            _close(hazard.vel_enu_m_s, 0.0)
            assert hazard.radius_m == _approx(1.2)
            (row,) = table.report(T0 + dt)
            assert row.status is NeighbourStatus.HAZARD and row.radius_growth_m == _approx(1.0)
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 2 and "silent" in warnings[0] and "hazard" in warnings[1]


def test_neighbour_that_talks_again_is_normal_again(caplog):
    table = NeighbourTable(own_id=0, v_max_m_s=1.5)
    table.update(_state(), T0)
    assert _one(table, T0 + 10.0).radius_m == _approx(1.2)
    assert table.update(_state(t_s=T0 + 10.0, pos=(5.0, 5.0, 1.0)), T0 + 10.0)
    with caplog.at_level(logging.INFO, logger="flightstack.comms.neighbour_table"):
        other = _one(table, T0 + 10.1)
    _close(other.pos_enu_m, [5.05, 4.975, 1.0])
    assert other.radius_m == 0.2
    assert "fresh" in caplog.text


def test_older_and_duplicate_states_are_ignored():
    table = NeighbourTable(own_id=0, v_max_m_s=1.5)
    assert table.update(_state(t_s=T0 + 0.1, pos=(0.0, 0.0, 1.0)), T0)
    assert not table.update(_state(t_s=T0, pos=(9.0, 9.0, 9.0)), T0)
    assert not table.update(_state(t_s=T0 + 0.1, pos=(9.0, 9.0, 9.0)), T0)
    _close(_one(table, T0 + 0.1).pos_enu_m, [0.0, 0.0, 1.0])
    assert table.counters["older"] == 2 and table.report(T0)[0].updates == 1


def test_failed_estimate_is_held_like_a_silent_neighbour(caplog):
    table = NeighbourTable(own_id=0, v_max_m_s=1.5)
    table.update(_state(), T0)
    with caplog.at_level(logging.WARNING, logger="flightstack.comms.neighbour_table"):
        assert table.update(_state(t_s=T0 + 0.1, pos=(math.nan,) * 3, quality=-1), T0 + 0.1)
    assert "failed estimate" in caplog.text
    _close(_one(table, T0 + 0.2).pos_enu_m, [1.1, 1.95, 3.0])  # still from the good state
    other = _one(table, T0 + 0.5)
    assert other.radius_m == _approx(0.2 + 1.5 * 0.25)
    (row,) = table.report(T0 + 0.5)
    assert row.estimator_failed and row.status is NeighbourStatus.SILENT and row.quality == -1
    assert row.heard_age_s == _approx(0.4)
    table.update(_state(t_s=T0 + 0.6), T0 + 0.6)
    assert _one(table, T0 + 0.6).radius_m == 0.2 and not table.report(T0 + 0.6)[0].estimator_failed


def test_neighbour_without_a_good_state_is_reported_not_handed_to_the_controller():
    table = NeighbourTable(own_id=0, v_max_m_s=1.5, min_quality=50)
    table.update(_state(quality=30), T0)
    assert table.others(T0) == []
    (row,) = table.report(T0)
    assert row.status is NeighbourStatus.NO_STATE and math.isnan(row.radius_m)
    assert row.as_row()["status"] == "no_state" and math.isnan(row.as_row()["x_m"])


def test_own_not_allowed_and_full_are_rejected_without_evicting_anyone():
    table = NeighbourTable(own_id=0, v_max_m_s=1.5, max_neighbours=2, allowed_ids=[0, 1, 2, 3])
    assert not table.update(_state(vehicle_id=0), T0)
    assert not table.update(_state(vehicle_id=7), T0)
    assert table.update(_state(vehicle_id=1), T0) and table.update(_state(vehicle_id=2), T0)
    assert not table.update(_state(vehicle_id=3), T0)
    assert len(table) == 2 and 1 in table and 3 not in table
    assert [o.ident for o in table.others(T0 + 100.0)] == ["v1", "v2"]
    assert (table.counters["own"], table.counters["not_allowed"], table.counters["full"]) == (1, 1, 1)


@pytest.mark.parametrize("kwargs", [{"v_max_m_s": 0.0}, {"v_max_m_s": 1.0, "stale_after_s": -1.0},
                                    {"v_max_m_s": 1.0, "max_neighbours": 0}, {"v_max_m_s": 1.0, "min_quality": 101},
                                    {"v_max_m_s": "fast"}])
def test_table_parameters_are_validated(kwargs):
    with pytest.raises(ConfigError):
        NeighbourTable(own_id=0, **kwargs)


def test_the_authentication_benchmark_checks_real_datagrams_and_reports_both_schemes():
    from flightstack.comms.auth_bench import bench_auth, format_auth_report

    report = bench_auth(neighbours=3, rate_hz=100.0, datagrams=50)
    assert report["tags_per_datagram"] == 4 and report["datagram_bytes"] > 313  # the state and one TUNNEL
    figures = report["pair_tags"]
    assert figures["send_us"] > 0 and figures["receive_us"] > 0
    assert figures["core_share"] == pytest.approx(100.0 * (figures["send_us"] + 3 * figures["receive_us"]) * 1e-6)
    assert "pair tags (flightstack)" in format_auth_report(report)

"""MAVLink 2 signing in the adapter: the signing codec, the frame splitter and the verifier's rules.

The verifier is checked against pymavlink twice: pymavlink's own check accepts what :class:`SigningCodec` signs (so
both implement the same signature), and pymavlink's check is locked out by a forged far-future packet where ours is
not (the signing-order weakness of pymavlink 2.4.50).
"""

import hashlib

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightstack.comms.mavlink import MavlinkCodec, MavlinkError, mav
from flightstack.comms.signing import (
    SIGNATURE_BLOCK_LEN,
    SIGNING_EPOCH_UNIX_S,
    SignatureVerifier,
    SigningCodec,
    Verdict,
    signing_timestamp,
    split_packets,
)

KEY = bytes(range(1, 33))
OTHER_KEY = bytes(range(101, 133))
NOW_S = 1_800_000_000.0  # a fixed wall-clock time (2027)
COMP = mav.MAV_COMP_ID_ONBOARD_COMPUTER


def _heartbeat(codec: MavlinkCodec, now_s: float = NOW_S) -> bytes:
    msg = codec.mav.heartbeat_encode(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    return codec.encode(msg, now_s) if isinstance(codec, SigningCodec) else codec.encode(msg)


def _timestamp(packet: bytes) -> int:
    block = len(packet) - SIGNATURE_BLOCK_LEN
    return int.from_bytes(packet[block + 1:block + 7], "little")


def test_signing_timestamp_counts_10_us_since_2015():
    assert signing_timestamp(SIGNING_EPOCH_UNIX_S) == 0
    assert signing_timestamp(SIGNING_EPOCH_UNIX_S + 1.5) == 150_000
    assert signing_timestamp(0.0) == 0


def test_signing_codec_timestamp_follows_the_clock_and_strictly_increases():
    codec = SigningCodec(3, COMP, KEY, link_id=7)
    first = _heartbeat(codec, NOW_S)
    same_tick = _heartbeat(codec, NOW_S)
    clock_stepped_back = _heartbeat(codec, NOW_S - 10.0)
    later = _heartbeat(codec, NOW_S + 1.0)
    assert first[2] & mav.MAVLINK_IFLAG_SIGNED
    assert first[-SIGNATURE_BLOCK_LEN] == 7  # link id
    assert _timestamp(first) == signing_timestamp(NOW_S)
    assert _timestamp(same_tick) == _timestamp(first) + 1
    assert _timestamp(clock_stepped_back) == _timestamp(first) + 2
    assert _timestamp(later) == signing_timestamp(NOW_S + 1.0)


def test_signature_is_the_specified_sha256_prefix_and_pymavlink_accepts_it():
    packet = _heartbeat(SigningCodec(3, COMP, KEY))
    assert packet[-6:] == hashlib.sha256(KEY + packet[:-6]).digest()[:6]
    receiver = mav.MAVLink(None)
    receiver.signing.secret_key = KEY
    msg = receiver.decode(bytearray(packet))
    assert msg.get_type() == "HEARTBEAT" and msg._signed


def test_one_signed_packet_is_decoded_without_the_byte_wise_parser(monkeypatch):
    """A datagram of one signed packet (every neighbour packet) takes the codec's one-packet path, as an unsigned one
    does: its length counts the 13-byte signature block."""
    codec = MavlinkCodec(1, 0)

    def byte_wise(self, data):
        raise AssertionError("framed byte by byte")

    monkeypatch.setattr(mav.MAVLink, "parse_buffer", byte_wise)
    for packet in (_heartbeat(SigningCodec(3, COMP, KEY)), _heartbeat(MavlinkCodec(3, COMP))):
        result = codec.decode(packet)
        assert [m.get_type() for m in result.messages] == ["HEARTBEAT"] and result.bad == 0


def test_codec_and_verifier_reject_unusable_keys():
    for key in (b"short", bytes(32)):
        with pytest.raises(MavlinkError):
            SigningCodec(3, COMP, key)
        with pytest.raises(MavlinkError):
            SignatureVerifier(key)


def test_good_packet_accepted_and_stream_recorded():
    verifier = SignatureVerifier(KEY)
    packet = _heartbeat(SigningCodec(3, COMP, KEY, link_id=2))
    assert verifier.verify(packet, NOW_S) is Verdict.ACCEPTED
    assert verifier.stream_timestamp(2, 3, COMP) == _timestamp(packet)
    assert verifier.stream_count == 1


def test_unsigned_packets_rejected():
    verifier = SignatureVerifier(KEY)
    plain = MavlinkCodec(3, COMP)
    v2 = _heartbeat(plain)
    v1 = bytes(plain.mav.heartbeat_encode(6, 8, 0, 0, 0).pack(plain.mav, force_mavlink1=True))
    assert v1[0] == mav.PROTOCOL_MARKER_V1
    assert verifier.verify(v2, NOW_S) is Verdict.UNSIGNED
    assert verifier.verify(v1, NOW_S) is Verdict.UNSIGNED
    assert verifier.stream_count == 0


def test_wrong_key_and_tampering_rejected_without_state_change():
    verifier = SignatureVerifier(KEY)
    good = _heartbeat(SigningCodec(3, COMP, KEY), NOW_S)
    forged = _heartbeat(SigningCodec(3, COMP, OTHER_KEY), NOW_S)
    payload_changed = bytearray(good)
    payload_changed[12] ^= 0x01
    signature_changed = bytearray(good)
    signature_changed[-1] ^= 0x80
    for packet in (forged, bytes(payload_changed), bytes(signature_changed)):
        assert verifier.verify(packet, NOW_S) is Verdict.BAD_SIGNATURE
    assert verifier.stream_count == 0
    assert verifier.verify(good, NOW_S) is Verdict.ACCEPTED


def test_exact_replay_and_reordered_older_packet_rejected():
    verifier = SignatureVerifier(KEY)
    codec = SigningCodec(3, COMP, KEY)
    older, newer = _heartbeat(codec, NOW_S), _heartbeat(codec, NOW_S + 0.01)
    assert verifier.verify(newer, NOW_S) is Verdict.ACCEPTED
    assert verifier.verify(newer, NOW_S) is Verdict.REPLAYED
    assert verifier.verify(older, NOW_S) is Verdict.REPLAYED
    assert verifier.stream_timestamp(0, 3, COMP) == _timestamp(newer)


def test_streams_are_separate_per_link_system_and_component():
    verifier = SignatureVerifier(KEY)
    packets = [_heartbeat(SigningCodec(sysid, comp, KEY, link_id=link), NOW_S)
               for sysid, comp, link in ((3, COMP, 0), (4, COMP, 0), (3, 1, 0), (3, COMP, 1))]
    assert all(_timestamp(p) == _timestamp(packets[0]) for p in packets)
    assert [verifier.verify(p, NOW_S) for p in packets] == [Verdict.ACCEPTED] * 4
    assert verifier.stream_count == 4


def test_forged_far_future_packet_does_not_lock_out_the_real_sender():
    real = SigningCodec(3, COMP, KEY)
    first = _heartbeat(real, NOW_S)
    forged = _heartbeat(SigningCodec(3, COMP, OTHER_KEY), NOW_S + 86400.0)  # same stream, a day ahead
    second = _heartbeat(real, NOW_S + 0.02)

    verifier = SignatureVerifier(KEY)
    assert verifier.verify(first, NOW_S) is Verdict.ACCEPTED
    assert verifier.verify(forged, NOW_S) is Verdict.BAD_SIGNATURE
    assert verifier.verify(second, NOW_S + 0.02) is Verdict.ACCEPTED


def test_regression_pymavlink_check_signature_is_locked_out_by_a_forged_packet():
    """Documents why the verifier exists: pymavlink 2.4.50 stores the forged timestamp before checking the
    signature. If this test fails, pymavlink has fixed the order (worth a note in the facts file)."""
    real = SigningCodec(3, COMP, KEY)
    first = _heartbeat(real, NOW_S)
    forged = _heartbeat(SigningCodec(3, COMP, OTHER_KEY), NOW_S + 86400.0)
    second = _heartbeat(real, NOW_S + 0.02)
    receiver = mav.MAVLink(None)
    receiver.signing.secret_key = KEY
    assert receiver.decode(bytearray(first)).get_type() == "HEARTBEAT"
    with pytest.raises(mav.MAVError):
        receiver.decode(bytearray(forged))
    with pytest.raises(mav.MAVError):  # the real sender's next packet: locked out
        receiver.decode(bytearray(second))


def test_future_timestamp_beyond_tolerance_rejected():
    verifier = SignatureVerifier(KEY, max_ahead_s=5.0)
    codec = SigningCodec(3, COMP, KEY)
    assert verifier.verify(_heartbeat(codec, NOW_S + 10.0), NOW_S) is Verdict.FUTURE
    assert verifier.stream_count == 0
    assert verifier.verify(_heartbeat(codec, NOW_S + 10.0), NOW_S + 5.5) is Verdict.ACCEPTED


def test_new_stream_more_than_a_minute_behind_rejected():
    verifier = SignatureVerifier(KEY)
    assert verifier.verify(_heartbeat(SigningCodec(3, COMP, KEY), NOW_S - 61.0), NOW_S) is Verdict.TOO_OLD
    assert verifier.verify(_heartbeat(SigningCodec(4, COMP, KEY), NOW_S - 59.0), NOW_S) is Verdict.ACCEPTED
    assert verifier.stream_count == 1


def test_stream_table_is_bounded_and_eviction_does_not_reopen_replays():
    verifier = SignatureVerifier(KEY, max_streams=4)
    codecs = [SigningCodec(sysid, COMP, KEY) for sysid in range(2, 12)]
    first_packets = [_heartbeat(codec, NOW_S + 0.001 * i) for i, codec in enumerate(codecs)]
    assert all(verifier.verify(p, NOW_S) is Verdict.ACCEPTED for p in first_packets)
    assert verifier.stream_count == 4
    assert verifier.evicted == 6
    assert verifier.stream_timestamp(0, 2, COMP) is None  # the least recently used went first
    assert verifier.verify(first_packets[0], NOW_S) is Verdict.REPLAYED
    assert verifier.verify(_heartbeat(codecs[0], NOW_S + 0.1), NOW_S) is Verdict.ACCEPTED


def test_flood_of_signed_streams_keeps_the_table_at_its_size():
    verifier = SignatureVerifier(KEY, max_streams=256)
    accepted = 0
    for i in range(5000):
        codec = SigningCodec(2 + i % 250, COMP, KEY, link_id=i // 250)
        accepted += verifier.verify(_heartbeat(codec, NOW_S + 1e-5 * i), NOW_S) is Verdict.ACCEPTED
    assert accepted == 5000
    assert verifier.stream_count == 256
    assert verifier.evicted == 5000 - 256


def test_split_packets_frames_datagrams():
    codec = SigningCodec(3, COMP, KEY)
    a, b = _heartbeat(codec), _heartbeat(codec)
    unsigned = _heartbeat(MavlinkCodec(3, COMP))
    assert split_packets(a + unsigned + b) == ([a, unsigned, b], False)
    assert split_packets(a + b[:-3]) == ([a], True)
    assert split_packets(a + b"\x00garbage") == ([a], True)
    assert split_packets(b"") == ([], False)
    assert split_packets(b"\xfd") == ([], True)


def test_malformed_frames_rejected():
    verifier = SignatureVerifier(KEY)
    packet = _heartbeat(SigningCodec(3, COMP, KEY))
    for bad in (b"", b"\x00" * 40, packet[:9], packet[:-1], packet + b"\x00"):
        assert verifier.verify(bad, NOW_S) is Verdict.MALFORMED


@settings(derandomize=True, max_examples=300, deadline=None)
@given(data=st.binary(max_size=400))
def test_fuzz_arbitrary_bytes_never_raise_and_are_never_accepted(data):
    verifier = SignatureVerifier(KEY)
    packets, _ = split_packets(data)
    assert b"".join(packets) == data[:len(b"".join(packets))]
    for packet in [data, *packets]:
        assert verifier.verify(packet, NOW_S) is not Verdict.ACCEPTED


@settings(derandomize=True, max_examples=300, deadline=None)
@given(position=st.integers(min_value=0, max_value=10_000), flip=st.integers(min_value=1, max_value=255))
def test_fuzz_any_single_byte_change_of_a_signed_packet_is_rejected(position, flip):
    packet = bytearray(_heartbeat(SigningCodec(3, COMP, KEY)))
    packet[position % len(packet)] ^= flip
    assert SignatureVerifier(KEY).verify(bytes(packet), NOW_S) is not Verdict.ACCEPTED

"""Fuzzing a running emulator with random and mutated MAVLink datagrams (hypothesis): afterwards it must still send
heartbeats and answer commands, with every hostile datagram counted and none raising in a handler."""

from __future__ import annotations

import json
import math
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flightstack.comms.mavlink import MavlinkCodec, mav
from flightstack.emulator.testing import free_udp_port
from flightstack.fuzz import garbage_datagrams

REPO_ROOT = Path(__file__).resolve().parents[2]
CLIENT = MavlinkCodec(245, 190)
FLOATS = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=32), st.sampled_from([0.0, 1.0, 21196.0]))


def _valid_packets() -> list[bytes]:
    m = CLIENT.mav
    nan = math.nan
    msgs = [
        m.heartbeat_encode(6, 8, 0, 0, 4, 3),
        m.command_long_encode(1, 1, 400, 0, 1, nan, nan, nan, nan, nan, nan),
        m.command_long_encode(1, 1, 176, 0, 1, 6, 0, nan, nan, nan, nan),
        m.set_attitude_target_encode(0, 1, 1, 128, [0, 0, 0, 0], 0.1, 0.2, 0.3, 0.5),
        m.set_position_target_local_ned_encode(0, 1, 1, 1, 0, 1, 2, -3, 0, 0, 0, 0, 0, 0, 0, 0),
        m.param_set_encode(1, 1, b"COM_OF_LOSS_T", 0.8, mav.MAV_PARAM_TYPE_REAL32),
        m.param_request_read_encode(1, 1, b"MAV_SYS_ID", -1),
        m.vision_position_estimate_encode(1, 0, 0, 0, 0, 0, 0),
        m.odometry_encode(1, 20, 12, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0, [nan] + [0] * 20, [nan] + [0] * 20,
                          0, 2),
        m.timesync_encode(0, 5),
    ]
    return [CLIENT.encode(msg) for msg in msgs]


VALID = _valid_packets()


@st.composite
def hostile_valid_packet(draw) -> bytes:
    """Well-formed packets (correct CRC) with hostile field values: NaN, inf, odd ids and names."""
    m = CLIENT.mav
    which = draw(st.integers(0, 4))
    f = [draw(FLOATS) for _ in range(7)]
    if which == 0:
        cmd = draw(st.sampled_from([400, 176, 22, 21, 20, 511, 512, 520, 17, 0, 65535]))
        msg = m.command_long_encode(1, draw(st.sampled_from([0, 1])), cmd, 0, *f)
    elif which == 1:
        msg = m.set_attitude_target_encode(0, 1, 1, draw(st.integers(0, 255)), f[0:4], f[4], f[5], f[6], f[0])
    elif which == 2:
        msg = m.set_position_target_local_ned_encode(0, 1, 1, draw(st.integers(0, 30)), draw(st.integers(0, 4095)),
                                                     *f, *f[0:4])
    elif which == 3:
        name = draw(st.binary(min_size=0, max_size=16))
        msg = m.param_set_encode(1, 1, name, f[0], draw(st.integers(0, 10)))
    else:
        msg = m.odometry_encode(0, draw(st.integers(0, 25)), draw(st.integers(0, 25)), *f[0:3], f[3:7], *f[0:6],
                                [f[0]] * 21, [f[1]] * 21, 0, draw(st.integers(0, 9)))
    return CLIENT.encode(msg)


DATAGRAMS = st.one_of(garbage_datagrams(VALID), hostile_valid_packet())


def _first_message(sock: socket.socket, wanted, timeout_s: float):
    """The first received MAVLink message for which ``wanted(msg)`` holds, or None after ``timeout_s``."""
    codec = MavlinkCodec(245, 190)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            data = sock.recv(65535)
        except (TimeoutError, BlockingIOError):
            continue
        for msg in codec.decode(data).messages:
            if wanted(msg):
                return msg
    return None


def _ack_for(sock: socket.socket, command: int, timeout_s: float) -> int | None:
    msg = _first_message(sock, lambda m: m.get_type() == "COMMAND_ACK" and m.command == command, timeout_s)
    return None if msg is None else int(msg.result)


def _heartbeat_within(sock: socket.socket, timeout_s: float) -> bool:
    return _first_message(sock, lambda m: m.get_type() == "HEARTBEAT", timeout_s) is not None


@pytest.mark.slow
def test_fuzzed_datagrams_do_not_stop_the_emulator(tmp_path):
    """The emulator runs in its own process, as in use (the fuzzer's CPU time must not count against its loop)."""
    api, gcs, local = free_udp_port(), free_udp_port(), free_udp_port()
    run_dir = tmp_path / "run"
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", api))
    sock.settimeout(0.05)
    process = subprocess.Popen(
        [sys.executable, "-m", "flightstack.cli", "emulate", "--count", "1", "--duration", "60", "--api-port",
         str(api), "--gcs-port", str(gcs), "--api-local-port", str(local), "--gcs-local-port", "0", "--mocap-port",
         "0", "--out", str(run_dir)], cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        target = ("127.0.0.1", local)
        assert _heartbeat_within(sock, 10.0), "the emulator did not start"
        started = time.monotonic()

        @settings(max_examples=600, deadline=None, derandomize=True, database=None,
                  suppress_health_check=list(HealthCheck))
        @given(DATAGRAMS)
        def fuzz(datagram: bytes) -> None:
            if time.monotonic() - started < 8.0:  # bounded in time as well as in count
                sock.sendto(datagram, target)

        fuzz()
        assert process.poll() is None, "the emulator process died"
        # Still alive: heartbeats keep coming and a command is answered.
        assert _heartbeat_within(sock, 2.5)
        # Sent the way real clients send commands over UDP: retransmitted (confirmation counter up) until acknowledged.
        result = None
        for confirmation in range(4):
            sock.sendto(CLIENT.encode(CLIENT.mav.command_long_encode(
                1, 1, mav.MAV_CMD_REQUEST_MESSAGE, confirmation, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                *[math.nan] * 6)), target)
            result = _ack_for(sock, mav.MAV_CMD_REQUEST_MESSAGE, 1.0)
            if result is not None:
                break
        assert result == mav.MAV_RESULT_ACCEPTED
    finally:
        sock.close()
        process.send_signal(signal.SIGINT)
        try:
            process.communicate(timeout=15)
        except subprocess.TimeoutExpired:
            process.kill()
            process.communicate()
    summary = json.loads((run_dir / "summary.json").read_text())
    counters = summary["vehicle_counters"]["v0"]
    assert counters["rx_datagrams"] >= 300
    assert counters["rx_bad"] + counters["rx_truncated"] + counters["rx_unknown"] > 50
    assert counters.get("handler_errors", 0) == 0, counters  # every hostile value handled, none raised
    # No timed assertion on the loop rate here (a loaded machine would fail it); a stalled loop shows up as the
    # missing heartbeat or acknowledgement above. The achieved rate is in summary["loop"] for the record.

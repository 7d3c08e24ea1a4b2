"""Mocap inputs: ATT_POS_MOCAP over real UDP, the motioncapture library (mock backend, errors, connect timeout),
the Y-up axis permutation, and the emulator publisher's latency jitter."""

from __future__ import annotations

import multiprocessing
import re
import select
import time

import numpy as np
import pytest

from flightstack import frames
from flightstack.comms.mavlink import MOCAP_COMPONENT_ID, MOCAP_SYSTEM_ID, MavlinkCodec, UdpEndpoint, encode_mocap_pose
from flightstack.config import ConfigError
from flightstack.emulator.mocap import MocapConfig, MocapPublisher
from flightstack.estimation.ekf import Estimator, MocapVerdict
from flightstack.estimation.mocap import (
    MocapSample,
    MocapSource,
    MocapSourceError,
    MotionCaptureSource,
    UdpMocapSource,
    open_mocap_source,
)
from flightstack.model.quadrotor import hover_state

#: Upper bound of every wait for datagrams or frames (a bound on waiting, not a timing assertion).
WAIT_S = 10.0


def poll_until(source: MocapSource, count: int) -> list[MocapSample]:
    """Poll ``source`` until ``count`` samples arrived (or WAIT_S passed)."""
    samples: list[MocapSample] = []
    deadline = time.monotonic() + WAIT_S
    while len(samples) < count and time.monotonic() < deadline:
        select.select([source.fileno()], [], [], 0.05)
        samples.extend(source.poll())
    return samples


# --------------------------------------------------------------------------------------------------------------------
# UDP / MAVLink


@pytest.mark.parametrize("scheme", ["udp", "mavlink"])
def test_udp_source_decodes_att_pos_mocap_and_counts_garbage(scheme: str) -> None:
    source = open_mocap_source(f"{scheme}:127.0.0.1:0", body="cf1", clock_offset_s=0.25)
    assert isinstance(source, UdpMocapSource)
    sender = UdpEndpoint("127.0.0.1", 0)
    codec = MavlinkCodec(MOCAP_SYSTEM_ID, MOCAP_COMPONENT_ID)
    poses = [(1_700_000_000_000_000 + 10_000 * k, np.array([1.0 + k, -2.0, 0.5 * k]),
              frames.quat_from_euler(0.1 * k, -0.2, 0.3 + k)) for k in range(3)]
    try:
        t_before = time.time()
        sender.send(b"\x00garbage\xfd\x01", source.address)
        sender.send(encode_mocap_pose(codec, *poses[0])[:-5], source.address)  # truncated
        sender.send(codec.encode(codec.mav.heartbeat_encode(6, 8, 0, 0, 0)), source.address)
        sender.send(encode_mocap_pose(codec, 5, [np.nan, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]), source.address)
        for pose in poses:
            sender.send(encode_mocap_pose(codec, *pose), source.address)
        samples = poll_until(source, 3)
    finally:
        sender.close()
        source.close()
    assert len(samples) == 3
    for sample, (time_usec, pos, q) in zip(samples, poses, strict=True):
        assert sample.body == "cf1"
        assert sample.t_capture_s == pytest.approx(time_usec * 1e-6 + 0.25, abs=1e-6)
        assert t_before <= sample.t_arrival_s <= time.time()
        np.testing.assert_allclose(sample.pos_enu_m, pos, atol=1e-6)  # float32 on the wire
        np.testing.assert_allclose(sample.q_enu_flu_wxyz, frames.quat_normalize(q), atol=1e-6)
    counters = source.counters
    assert counters["samples"] == 3 and counters["other_messages"] == 1 and counters["invalid_poses"] == 1
    assert counters["bad_packets"] >= 2


def test_udp_source_reports_a_port_in_use() -> None:
    taken = UdpEndpoint("127.0.0.1", 0)
    try:
        with pytest.raises(MocapSourceError, match="cannot bind"):
            open_mocap_source(f"udp:127.0.0.1:{taken.address[1]}", body="cf1")
    finally:
        taken.close()


def test_emulator_stream_into_the_estimator() -> None:
    """The emulator's publisher (with jitter) -> real UDP -> the source -> the estimator, every frame accepted."""
    source = open_mocap_source("udp:127.0.0.1:0", body="cf1")
    config = MocapConfig(rate_hz=100.0, latency_s=0.005, latency_jitter_s=0.005)
    epoch_us = int(time.time() * 1e6)
    publisher = MocapPublisher(config, UdpEndpoint("127.0.0.1", 0), source.address, epoch_us=epoch_us,
                               rng=np.random.default_rng(0))
    est = Estimator()
    verdicts = []
    try:
        state = hover_state([0.5, 1.0, 1.2], yaw_rad=0.7)
        for k in range(300):
            publisher.tick(k * 0.001, state)
        samples = poll_until(source, publisher.sent)
        for sample in samples:
            verdicts.append(est.on_mocap(sample.t_capture_s, sample.pos_enu_m, sample.q_enu_flu_wxyz))
    finally:
        publisher.endpoint.close()
        source.close()
    assert len(samples) == publisher.sent >= 29
    assert verdicts[0] == MocapVerdict.INITIALIZED and set(verdicts[1:]) == {MocapVerdict.ACCEPTED}
    e = est.estimate(samples[-1].t_capture_s)
    np.testing.assert_allclose(e.state[0:3], [0.5, 1.0, 1.2], atol=0.002)
    np.testing.assert_allclose(e.state[6:10], state[6:10], atol=0.003)


# --------------------------------------------------------------------------------------------------------------------
# Spec strings


@pytest.mark.parametrize("spec", ["foo:bar", "udp:127.0.0.1", "udp::14640", "udp:127.0.0.1:99999", "udp:h:port",
                                  "vicon:", "mock:", "", "optitrack"])
def test_bad_spec_is_a_config_error_naming_what_is_allowed(spec: str) -> None:
    with pytest.raises(ConfigError, match=r"mocap\.source") as info:
        open_mocap_source(spec, body="cf1")
    assert "HOST" in str(info.value)


@pytest.mark.parametrize(("kwargs", "key"), [({"body": ""}, "mocap.body"), ({"up_axis": "x"}, "mocap.up_axis"),
                                             ({"connect_timeout_s": 0.0}, "mocap.connect_timeout_s"),
                                             ({"latency_s": -0.001}, "mocap.latency_s"),
                                             ({"clock_offset_s": float("nan")}, "mocap.clock_offset_s")])
def test_bad_options_are_config_errors(kwargs: dict, key: str) -> None:
    options = {"body": "cf1", **kwargs}
    with pytest.raises(ConfigError, match=re.escape(key)):
        open_mocap_source("mock:cf1(0,0,0,1,0,0,0)", **options)


# --------------------------------------------------------------------------------------------------------------------
# The motioncapture library


def test_mock_backend_end_to_end() -> None:
    # The mock backend takes name(x,y,z,qw,qx,qy,qz); an asymmetric quaternion shows the order.
    t_open = time.time()
    with open_mocap_source("mock:cf1(1,2,3,0.8,0,0.6,0);cf2(4,5,6,1,0,0,0)", body="cf1", latency_s=0.004) as source:
        assert isinstance(source, MotionCaptureSource)
        samples = poll_until(source, 5)
        assert source.alive
    assert len(samples) >= 5
    for sample in samples:
        assert sample.body == "cf1"
        np.testing.assert_allclose(sample.pos_enu_m, [1.0, 2.0, 3.0], atol=1e-6)
        np.testing.assert_allclose(sample.q_enu_flu_wxyz, [0.8, 0.0, 0.6, 0.0], atol=1e-6)
        assert sample.t_capture_s == pytest.approx(sample.t_arrival_s - 0.004, abs=1e-9)
        assert t_open <= sample.t_arrival_s <= time.time()
    assert np.all(np.diff([s.t_arrival_s for s in samples]) > 0.0)
    assert source.counters["other_bodies"] >= len(samples)  # cf2 is ignored, and counted
    assert not multiprocessing.active_children()


def test_mock_backend_y_up_and_a_missing_body() -> None:
    with open_mocap_source("mock:cf1(1,2,3,1,0,0,0)", body="cf1", up_axis="y") as source:
        samples = poll_until(source, 2)
    np.testing.assert_allclose(samples[0].pos_enu_m, [1.0, -3.0, 2.0], atol=1e-6)
    np.testing.assert_allclose(samples[0].q_enu_flu_wxyz, [1.0, 0.0, 0.0, 0.0], atol=1e-6)
    with open_mocap_source("mock:cf2(1,2,3,1,0,0,0)", body="cf1") as source:
        deadline = time.monotonic() + WAIT_S
        while source.counters["frames_without_body"] < 3 and time.monotonic() < deadline:
            select.select([source.fileno()], [], [], 0.05)
            assert source.poll() == []
    assert source.counters["frames_without_body"] >= 3 and source.counters["samples"] == 0


def test_library_error_is_a_mocap_source_error() -> None:
    # Nothing listens on the Qualisys port of this machine: the library fails at once.
    with pytest.raises(MocapSourceError, match=r"qualisys.*cannot be opened"):
        open_mocap_source("qualisys:127.0.0.1", body="cf1", connect_timeout_s=5.0)
    assert not multiprocessing.active_children()


def test_unreachable_system_times_out_instead_of_hanging() -> None:
    # The OptiTrack backend waits forever (holding the interpreter lock) for a server that never answers; the child
    # process is ended after the connect timeout.
    with pytest.raises(MocapSourceError, match=r"did not answer within 0\.3 s"):
        open_mocap_source("optitrack:127.0.0.1", body="cf1", connect_timeout_s=0.3)
    assert not multiprocessing.active_children()


# --------------------------------------------------------------------------------------------------------------------
# Y-up axis permutation (flightstack.frames)


def test_y_up_permutation_known_poses() -> None:
    pos, q = frames.mocap_y_up_to_enu([1.0, 2.0, 3.0], [1.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(pos, [1.0, -3.0, 2.0])
    np.testing.assert_allclose(q, [1.0, 0.0, 0.0, 0.0], atol=1e-12)
    # Turning left about the mocap up axis (y) is a heading change about ENU z.
    _, q = frames.mocap_y_up_to_enu([0, 0, 0], frames.quat_from_axis_angle([0, 1, 0], 0.9))
    np.testing.assert_allclose(q, frames.quat_from_axis_angle([0, 0, 1], 0.9), atol=1e-12)
    # Mocap z points right of a vehicle facing mocap +x: a rotation about it is a pitch about -y FLU (nose up).
    _, q = frames.mocap_y_up_to_enu([0, 0, 0], frames.quat_from_axis_angle([0, 0, 1], 0.4))
    np.testing.assert_allclose(q, frames.quat_from_axis_angle([0, -1, 0], 0.4), atol=1e-12)


def test_y_up_permutation_is_a_similarity_transform() -> None:
    rng = np.random.default_rng(2)
    perm = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    assert np.linalg.det(perm) == pytest.approx(1.0)
    pos = rng.normal(size=(20, 3))
    q = frames.quat_normalize(rng.normal(size=(20, 4)))
    pos_enu, q_enu = frames.mocap_y_up_to_enu(pos, q)
    np.testing.assert_allclose(pos_enu, pos @ perm.T, atol=1e-12)
    np.testing.assert_allclose(frames.quat_to_rotmat(q_enu), perm @ frames.quat_to_rotmat(q) @ perm.T, atol=1e-12)
    # A point fixed on the body lands at the same place in both worlds.
    offset = rng.normal(size=3)
    world_mocap = pos + np.einsum("kij,j->ki", frames.quat_to_rotmat(q), offset)
    world_enu = pos_enu + np.einsum("kij,j->ki", frames.quat_to_rotmat(q_enu), perm @ offset)
    np.testing.assert_allclose(world_enu, world_mocap @ perm.T, atol=1e-12)


# --------------------------------------------------------------------------------------------------------------------
# The emulator's latency jitter


class _RecordingEndpoint:
    def __init__(self) -> None:
        self.sent: list[tuple[float, bytes]] = []
        self.now_s = 0.0

    def send(self, data: bytes, address: tuple[str, int]) -> bool:
        self.sent.append((self.now_s, data))
        return True


def _delivery_delays(config: MocapConfig, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    endpoint = _RecordingEndpoint()
    publisher = MocapPublisher(config, endpoint, ("127.0.0.1", 1), epoch_us=0,  # type: ignore[arg-type]
                               rng=np.random.default_rng(seed))
    state = hover_state([0.0, 0.0, 1.0])
    for k in range(2000):
        endpoint.now_s = k * 0.0005
        publisher.tick(endpoint.now_s, state)
    codec = MavlinkCodec(1, 1)
    captures = np.array([codec.decode(packet).messages[0].time_usec * 1e-6 for _, packet in endpoint.sent])
    sent = np.array([t for t, _ in endpoint.sent])
    return captures, sent - captures


def test_emulator_latency_jitter() -> None:
    captures, delays = _delivery_delays(MocapConfig(latency_s=0.005))
    np.testing.assert_allclose(delays, 0.005, atol=0.0005 + 1e-9)  # default: fixed latency (0.5 ms world ticks)
    captures, delays = _delivery_delays(MocapConfig(rate_hz=200.0, latency_s=0.005, latency_jitter_s=0.008))
    assert len(delays) > 150
    assert np.all(np.diff(captures) > 0.0)  # delivered in capture order
    assert np.all(delays >= 0.005 - 1e-9) and np.all(delays <= 0.005 + 0.008 + 0.0005 + 1e-9)
    assert np.std(delays) > 0.001


def test_emulator_latency_jitter_is_validated() -> None:
    with pytest.raises(ConfigError, match=r"mocap\.latency_jitter_s"):
        MocapConfig(latency_jitter_s=-0.001)

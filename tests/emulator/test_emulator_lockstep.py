"""Lockstep: the emulator's world advances one control period per answered tick request, over real UDP."""

from __future__ import annotations

import itertools
import time
from pathlib import Path

import pytest

from flightstack.comms.mavlink import MavlinkCodec, UdpEndpoint
from flightstack.config import load_mission
from flightstack.emulator.config import EmulatorConfig
from flightstack.emulator.emulator import LOCKSTEP_EPOCH_US, Emulator, EmulatorError
from flightstack.emulator.testing import free_udp_port
from flightstack.emulator.vehicle import API_LINK_RATES_HZ

HOST = "127.0.0.1"
ROOT = Path(__file__).resolve().parents[2]


def _mission(path: Path, rate_hz: float = 100.0) -> Path:
    path.write_text(f"""name: {path.stem}
duration_s: 30
vehicle_file: {ROOT / "vehicles" / "voxl2_quad.yaml"}
arena: {{min_m: [-4, -3, 0], max_m: [4, 3, 3]}}
controller: {{rate_hz: {rate_hz}}}
vehicles:
  - {{id: 0, start_m: [0.0, 0.0, 1.0], goal_m: [1.0, 0.0, 1.0]}}
""")
    return path


class Companion:
    """A stand-in for an onboard process in lockstep: reads its API link and answers tick requests on demand."""

    def __init__(self, port: int) -> None:
        self.endpoint = UdpEndpoint(HOST, port)
        self.codec = MavlinkCodec(1, 191)
        self.requests: list[int] = []
        self.imu_stamps_us: list[int] = []
        self.emulator: tuple[str, int] | None = None

    def read(self) -> None:
        for data, addr in self.endpoint.receive():
            for msg in self.codec.decode(data).messages:
                if msg.get_type() == "TIMESYNC" and msg.tc1 == 0:
                    self.emulator = addr
                    if not self.requests or msg.ts1 != self.requests[-1]:
                        self.requests.append(int(msg.ts1))
                elif msg.get_type() == "HIGHRES_IMU":
                    self.imu_stamps_us.append(int(msg.time_usec))

    def wait_request(self, count: int, timeout_s: float = 5.0) -> None:
        deadline = time.monotonic() + timeout_s
        while len(self.requests) < count:
            assert time.monotonic() < deadline, f"only {len(self.requests)} tick requests"
            self.read()
            time.sleep(0.001)

    def answer(self) -> None:
        assert self.emulator is not None
        tick = self.requests[-1]
        self.endpoint.send(self.codec.encode(self.codec.mav.timesync_encode(tick, tick)), self.emulator)

    def close(self) -> None:
        self.endpoint.close()


@pytest.fixture()
def lockstep(tmp_path):
    mission = load_mission(_mission(tmp_path / "one.yaml"))
    api = free_udp_port(HOST)
    cfg = EmulatorConfig(host=HOST, api_remote_base_port=api, gcs_remote_port=free_udp_port(HOST),
                         api_local_base_port=0, gcs_local_base_port=0, mocap_base_port=0, tlogs=False,
                         lockstep=True, lockstep_timeout_s=0.3)
    companion = Companion(api)
    emulator = Emulator(mission, cfg, run_dir=tmp_path / "emu")
    emulator.start()
    try:
        yield emulator, companion, 1.0 / mission.controller.rate_hz
    finally:
        emulator.stop()
        companion.close()


def test_the_world_steps_one_period_per_answer_and_waits_for_it(lockstep):
    emulator, companion, period_s = lockstep
    companion.wait_request(1)
    assert companion.requests[0] == LOCKSTEP_EPOCH_US * 1000  # the stamp clock starts at the fixed epoch
    for k in range(1, 21):
        time.sleep(0.02 if k % 5 == 0 else 0.0)  # a slow tick now and then: the world waits for it
        assert emulator.time_s == pytest.approx((k - 1) * period_s)
        companion.answer()
        companion.wait_request(k + 1)
        assert companion.requests[-1] - companion.requests[-2] == round(period_s * 1e9)
    time.sleep(0.1)  # no answer: no step
    assert emulator.time_s == pytest.approx(20 * period_s)
    companion.read()
    # The telemetry of a period is stamped on the same world clock: HIGHRES_IMU at its 50 Hz, 20 ms apart.
    stamps = companion.imu_stamps_us
    steps = {b - a for a, b in itertools.pairwise(stamps)}
    assert len(stamps) >= 8 and steps == {round(1e6 / API_LINK_RATES_HZ["HIGHRES_IMU"])}


def test_a_companion_that_stops_answering_is_left_behind_and_taken_back(lockstep):
    emulator, companion, period_s = lockstep
    companion.wait_request(1)
    companion.answer()
    companion.wait_request(2)
    time.sleep(0.6)  # silent for twice the timeout: the world goes on without it
    assert emulator.time_s > 10 * period_s
    assert emulator.stats["lockstep_dead"] == 1
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline:  # answering again, the latest request: waited for from then on
        companion.read()
        companion.answer()
        time.sleep(0.01)
    companion.read()
    held = emulator.time_s
    time.sleep(0.2)
    assert emulator.time_s <= held + period_s + 1e-9


def test_lockstep_needs_a_control_period_of_whole_batches(tmp_path):
    mission = load_mission(_mission(tmp_path / "odd.yaml", rate_hz=125.0))  # 8 ms: not whole 5 ms batches
    with pytest.raises(EmulatorError, match="whole"):
        Emulator(mission, EmulatorConfig(lockstep=True, mocap_base_port=0, tlogs=False, api_local_base_port=0,
                                         gcs_local_base_port=0), run_dir=tmp_path / "emu")

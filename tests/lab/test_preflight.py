"""Preflight against the bundled emulator over real UDP: a correct setup passes, and each broken setup (offboard
timeout, offboard-loss action, vision not fused, vision in the wrong frame, mocap silent, wrong signing key,
thrust-curve mismatch, clock offset) fails exactly the check that names it. The CPU check is judged with a fake
clock (no timed assertions)."""

from __future__ import annotations

import dataclasses
import json
import select
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from flightstack import frames
from flightstack.cli import main
from flightstack.comms.keys import Keyring, make_team, write_team
from flightstack.comms.mavlink import (
    MOCAP_COMPONENT_ID,
    MOCAP_SYSTEM_ID,
    MavlinkCodec,
    UdpEndpoint,
    decode_mocap_pose,
    encode_mocap_pose,
)
from flightstack.comms.neighbour_wire import NeighbourState, Phase
from flightstack.comms.neighbours import NeighbourChannel, NeighbourChannelConfig
from flightstack.config import ConfigError, MissionConfig, load_mission
from flightstack.emulator.config import EmulatorConfig
from flightstack.emulator.testing import free_udp_port, running_emulator
from flightstack.lab.preflight import CHECKS, PreflightReport, cpu_check, cpu_headroom, format_report, run_preflight
from flightstack.lab.site import SiteConfig, neighbour_spec, site_from_dict

MISSIONS = Path(__file__).resolve().parents[2] / "missions"
TEAM = make_team([0, 1])
#: Vehicle 1's keyring of another team (another signing key), and one of this team's signing key but not its pair
#: keys (a keyring made for another team by someone who had this team's signing key).
OTHER_TEAM = make_team([0, 1])[2]
FOREIGN_PAIRS = Keyring(2, TEAM[2].console_system_id, TEAM[2].link_key, make_team([0, 1])[2].pair_keys)
WINDOW_S = 1.5
MOCAP_LATENCY_S = 0.005
#: The setup a mocap lab needs and the emulator's defaults lack: land when offboard setpoints stop.
LAB_PARAMS = {"COM_OBL_RC_ACT": 4}


@pytest.fixture(scope="module")
def mission() -> MissionConfig:
    return load_mission(MISSIONS / "two_swap.yaml")


@pytest.fixture()
def key_file(tmp_path: Path) -> Path:
    """The site's key folder: both vehicles' keyrings and the console's."""
    path = tmp_path / "keys"
    path.mkdir()
    write_team(path, TEAM)
    return path


class MocapForwarder:
    """The ground relay between the emulator's mocap stream and the vehicle's mocap port; ``mode`` breaks it.

    Like ``flightstack mocap-relay`` it stamps each pose with its own clock, arrival minus the mocap latency (so the
    emulator's world clock, which slips under load, does not enter). ``pass``: as it should; ``silent``: nothing;
    ``wrong_frame``: the ENU position written into the NED fields (a relay that forgot the conversion);
    ``stale``: stamps 300 ms early (the companion's clock 300 ms ahead of the relay's).
    """

    def __init__(self, listen_port: int, mode: str) -> None:
        self.inbound = UdpEndpoint("127.0.0.1", listen_port)
        self.outbound = UdpEndpoint("127.0.0.1", 0)
        self.port = free_udp_port()
        self.mode = mode
        self.codec = MavlinkCodec(MOCAP_SYSTEM_ID, MOCAP_COMPONENT_ID)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            select.select([self.inbound.fileno()], [], [], 0.05)
            for data, _ in self.inbound.receive():
                if self.mode == "silent":
                    continue
                for msg in self.codec.decode(data).messages:
                    pose = decode_mocap_pose(msg)
                    if pose is None:
                        continue
                    stamp, pos = round((time.time() - MOCAP_LATENCY_S) * 1e6), pose.pos_enu_m
                    if self.mode == "wrong_frame":
                        pos = frames.ned_to_enu(pos)
                    elif self.mode == "stale":
                        stamp -= 300_000
                    packet = encode_mocap_pose(self.codec, stamp, pos, pose.q_enu_flu_wxyz)
                    self.outbound.send(packet, ("127.0.0.1", self.port))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.inbound.close()
        self.outbound.close()


class FakeNeighbour:
    """Vehicle 1's companion on the neighbour channel: broadcasts its signed state at 20 Hz."""

    def __init__(self, site: SiteConfig, keyring: Keyring) -> None:
        spec = neighbour_spec(site, 1, [0, 1])
        assert spec is not None
        self.channel = NeighbourChannel(NeighbourChannelConfig.parse(spec, own_id=1), own_id=1, keyring=keyring)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.channel.send(NeighbourState(1, time.time(), np.array([3.0, -0.05, 0.0]), np.zeros(3), 0.2,
                                             phase=Phase.IDLE))
            self.channel.poll()
            self._stop.wait(0.05)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.channel.close()


def lab_site(key_file: Path, api_port: int, mocap_port: int, *, transport: str = "peers") -> dict:
    """A site of two vehicles on this host, vehicle 0 being the emulated one."""
    return {
        "name": "test_lab",
        "ground": {"address": "127.0.0.1"},
        "mocap": {"kind": "relay", "latency_s": MOCAP_LATENCY_S},
        "clock": {"max_offset_s": 0.05, "expected_latency_s": MOCAP_LATENCY_S},
        "neighbours": {"transport": transport, "key_dir": str(key_file), "port": free_udp_port()},
        "vehicles": [
            {"id": 0, "body": "quad0", "companion": "127.0.0.1", "px4": f"udpin:127.0.0.1:{api_port}",
             "mocap_port": mocap_port, "neighbour_port": free_udp_port()},
            {"id": 1, "body": "quad1", "companion": "127.0.0.1", "px4": f"udpin:127.0.0.1:{free_udp_port()}",
             "mocap_port": free_udp_port(), "neighbour_port": free_udp_port()},
        ],
        # One busy test process plays the whole lab: generous rate, latency and clock limits (the faults are far
        # beyond them: no mocap at all, a 300 ms clock offset).
        "preflight": {"duration_s": WINDOW_S, "mocap_min_rate_hz": 20, "mocap_max_latency_s": 0.1},
    }


@contextmanager
def emulated_lab(tmp_path: Path, mission: MissionConfig, key_file: Path, *, params: dict | None = None,
                 mocap: str = "pass", neighbour_key: Keyring | None = TEAM[2], transport: str = "peers"
                 ) -> Iterator[tuple[SiteConfig, dict]]:
    """The emulator flying vehicle 0 of ``mission``, its mocap stream through a :class:`MocapForwarder`, and a
    fake vehicle 1 on the neighbour channel (``neighbour_key=None``: none); yields the site and its data."""
    config = EmulatorConfig(require_vision=True, param_overrides={**LAB_PARAMS, **(params or {})})
    alone = dataclasses.replace(mission, vehicles=mission.vehicles[:1])
    with running_emulator(alone, tmp_path / "emulator", config, mocap=True) as handle:
        forwarder = MocapForwarder(handle.mocap_port, mocap)
        data = lab_site(key_file, handle.api_port, forwarder.port, transport=transport)
        site = site_from_dict(data)
        neighbour = FakeNeighbour(site, neighbour_key) if neighbour_key is not None else None
        try:
            yield site, data
        finally:
            if neighbour is not None:
                neighbour.close()
            forwarder.close()


def preflight(site: SiteConfig, mission: MissionConfig) -> PreflightReport:
    report = run_preflight(site, 0, mission, skip=("cpu",))
    print(format_report(report))  # shown by pytest when an assertion fails
    return report


def test_a_correct_setup_passes(tmp_path, mission, key_file):
    with emulated_lab(tmp_path, mission, key_file) as (site, _):
        report = preflight(site, mission)
    assert report.ok, report.failed
    status = {r.name: r.status for r in report.results}
    assert [r.name for r in report.results] == list(CHECKS)
    assert status == {**{name: "pass" for name in CHECKS}, "EKF2_HGT_REF": "skip", "cpu": "skip"}
    assert report.result("version").data["version"] == [1, 15, 0]
    assert report.result("neighbours").data["heard"] == [1]
    assert report.result("vision").data["median_error_m"] < 0.05
    assert report.result("mocap").data["samples"] > 0


@pytest.mark.parametrize(("fault", "setup", "failed", "words"), [
    ("offboard timeout 5 s", {"params": {"COM_OF_LOSS_T": 5.0}}, {"COM_OF_LOSS_T"}, "offboard loss timeout 5 s"),
    ("offboard loss action: position", {"params": {"COM_OBL_RC_ACT": 0}}, {"COM_OBL_RC_ACT"}, "is position"),
    ("vision fusion off", {"params": {"EKF2_EV_CTRL": 0}}, {"EKF2_EV_CTRL", "vision"}, "fuses nothing"),
    ("vision in the wrong frame", {"mocap": "wrong_frame"}, {"vision"}, "no LOCAL_POSITION_NED"),
    ("mocap silent", {"mocap": "silent"}, {"mocap"}, "no pose of body 'quad0'"),
    ("another team's keys", {"neighbour_key": OTHER_TEAM}, {"neighbours"}, "keys of another team"),
    ("another team's pair keys", {"neighbour_key": FOREIGN_PAIRS}, {"neighbours"}, "pair-tag check"),
    ("thrust-curve mismatch", {"params": {"THR_MDL_FAC": 0.6}}, {"THR_MDL_FAC"}, "the vehicle file says 0.3"),
    ("clock offset 300 ms", {"mocap": "stale"}, {"clock"}, "clock offset to the mocap clock about +3"),
])
def test_each_broken_setup_fails_the_check_that_names_it(tmp_path, mission, key_file, fault, setup, failed, words):
    with emulated_lab(tmp_path, mission, key_file, **setup) as (site, _):
        report = preflight(site, mission)
    assert set(report.failed) == failed, fault
    details = " ".join(report.result(name).detail for name in failed)
    assert words in details
    assert all(report.result(name).fix for name in failed)


def test_checks_without_their_input_are_skipped_not_failed(tmp_path, mission, key_file):
    """No autopilot on the link: only the autopilot check fails; what needs it says so."""
    site = site_from_dict(lab_site(key_file, free_udp_port(), free_udp_port()))
    report = run_preflight(site, 0, mission, skip=("cpu", "neighbours"), duration_s=0.3)
    assert report.failed == ["autopilot", "mocap"]
    assert "no PX4 heartbeat" in report.result("autopilot").detail
    for name in ("version", "COM_OF_LOSS_T", "THR_MDL_FAC", "vision"):
        assert report.result(name).status == "skip" and "no autopilot" in report.result(name).detail
    assert report.result("clock").status == "skip" and "no mocap poses" in report.result("clock").detail


def test_cli_multicast_probe_comes_back_and_json_report(tmp_path, mission, key_file, capsys):
    """Through the CLI with a site file: multicast neighbour channel with nobody else on it (the own signed probe
    must come back through the group), JSON output, exit status 0."""
    import yaml

    with emulated_lab(tmp_path, mission, key_file, neighbour_key=None, transport="mcast") as (_, data):
        site_file = tmp_path / "site.yaml"
        site_file.write_text(yaml.safe_dump(data))
        code = main(["preflight", "--site", str(site_file), "--vehicle", "0", "--mission",
                     str(MISSIONS / "two_swap.yaml"), "--skip", "cpu", "--json"])
    report = json.loads(capsys.readouterr().out)
    assert code == 0 and report["ok"] and report["failed"] == []
    neighbours = next(c for c in report["checks"] if c["name"] == "neighbours")
    assert neighbours["status"] == "pass" and neighbours["data"]["probes_back"] > 0
    assert "probe came back" in neighbours["detail"]


class FakeClock:
    """Every read advances by ``step_s``: each timed NMPC step takes exactly ``step_s``."""

    def __init__(self, step_s: float) -> None:
        self.step_s = step_s
        self.now = 0.0

    def __call__(self) -> float:
        self.now += self.step_s
        return self.now


def test_cpu_headroom_times_the_missions_controller_with_neighbours(mission):
    result = cpu_headroom(mission, 0, steps=20, neighbours=3, timer=FakeClock(0.002))
    assert result["steps"] == 20 and result["neighbours"] == 3
    assert result["period_ms"] == pytest.approx(10.0)
    assert result["p99_ms"] == pytest.approx(2.0) and result["max_ms"] == pytest.approx(2.0)
    assert sum(result["statuses"].values()) == 20


@pytest.mark.parametrize(("step_s", "status"), [(0.004, "pass"), (0.006, "fail")])
def test_cpu_check_compares_p99_with_the_budget(key_file, mission, step_s, status):
    data = lab_site(key_file, 1, 1)
    data["preflight"].update(cpu_steps=10, cpu_neighbours=2, cpu_max_fraction=0.5)
    result = cpu_check(site_from_dict(data), 0, mission, timer=FakeClock(step_s))
    assert result.status == status
    assert result.data["budget_ms"] == pytest.approx(5.0)
    assert ("above the 5.0 ms budget" in result.detail) == (status == "fail")


def test_unknown_checks_and_vehicles_are_config_errors(key_file, mission):
    site = site_from_dict(lab_site(key_file, 1, 1))
    with pytest.raises(ConfigError, match="unknown check"):
        run_preflight(site, 0, mission, skip=("gps",))
    with pytest.raises(ConfigError, match="has no vehicle 7"):
        run_preflight(site, 7, mission)

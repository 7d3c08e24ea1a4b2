"""Fault injection: specifications, the emulator's, the onboard process's and the orchestrator's hooks, the judging of
run folders (on synthetic folders), and a few fault scenarios end to end over real processes."""

from __future__ import annotations

import csv
import json
import math
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from team_keys import TEAM, ring

from flightstack.comms.mavlink import MavlinkCodec, TlogWriter, UdpEndpoint, decode_mocap_pose
from flightstack.comms.neighbours import COUNTER_NAMES, NeighbourChannel, NeighbourChannelConfig
from flightstack.config import ConfigError, load_mission
from flightstack.emulator.autopilot import MODE_LAND
from flightstack.emulator.config import EmulatorConfig
from flightstack.emulator.emulator import Emulator
from flightstack.emulator.mocap import MocapConfig
from flightstack.emulator.testing import free_udp_port
from flightstack.estimation.ekf import Estimate
from flightstack.faults import judge as j
from flightstack.faults.network import FlyFaults, PortPlan
from flightstack.faults.onboard import OnboardFaults
from flightstack.faults.scenarios import SCENARIOS, run_scenario, select, write_report
from flightstack.faults.spec import KINDS, FaultSpec, check_faults, parse_faults
from flightstack.fly import FlyConfig, fly

ROOT = Path(__file__).resolve().parents[2]
PASS_MISSION = ROOT / "missions" / "faults_pass.yaml"
HOST = "127.0.0.1"


@pytest.fixture(scope="module")
def mission():
    return load_mission(PASS_MISSION)


# ------------------------------------------------------------------------------------------------------------ specs


def test_specs_parse_validate_and_round_trip():
    spec = FaultSpec.parse(" mocap-dropout : vehicle=0, at_s=9, for_s=1 ")
    assert (spec.kind, spec.layer, spec.vehicle, spec.at_s, spec.for_s) == ("mocap-dropout", "emulator", 0, 9.0, 1.0)
    assert spec.get("clock") == "takeoff"
    assert str(spec) == "mocap-dropout:at_s=9,for_s=1,vehicle=0"
    for text in ("neighbours:loss=0.3,delay_s=0.1", "px4-link:vehicle=0,direction=up,loss=1,at_s=5",
                 "kill-emulator:at_s=6", "hostile:attack=junk", "reboot:vehicle=1,at_s=0.5,clock=world"):
        parsed = FaultSpec.parse(text)
        assert FaultSpec.parse(str(parsed)) == parsed
    net = FaultSpec.parse("neighbours:loss=0.3,delay_s=0.1")
    assert net.impairment() == {"loss": 0.3, "delay_s": 0.1, "jitter_s": 0.0, "duplicate": 0.0, "reorder": 0.0,
                                "corrupt": 0.0, "seed": 0}
    assert net.active(None) and net.at_s is None and net.for_s is None  # the whole run
    window = FaultSpec.parse("px4-link:vehicle=0,loss=1,at_s=5,for_s=2")
    assert not window.active(None) and not window.active(4.9) and window.active(5.0) and not window.active(7.0)
    assert FaultSpec.parse("qp-fail:vehicle=0,at_s=1").for_s == 0.0  # one control step
    assert set(KINDS) >= {"mocap-dropout", "mocap-outlier", "mocap-frozen", "mocap-wrong-body", "pilot-mode", "reboot",
                          "qp-fail", "nan-estimate", "kill", "kill-emulator", "neighbours", "px4-link", "mocap-link",
                          "hostile"}


@pytest.mark.parametrize("text, words", [
    ("bogus", "unknown fault kind"),
    ("mocap-dropout:vehicle=0,for_s=1", "mocap-dropout.at_s: missing option"),
    ("mocap-dropout:vehicle=0,at_s=1,for_s=1,speed=3", "unknown option"),
    ("neighbours:loss=1.5", "neighbours.loss: out of range"),
    ("neighbours:loss=lots", "neighbours.loss: not a number"),
    ("neighbours:loss", "not KEY=VALUE"),
    ("neighbours:loss=0.1,loss=0.2", "option given twice"),
    ("kill:vehicle=1.5,at_s=2", "kill.vehicle: not an integer"),
    ("kill:vehicle=0,at_s=nan", "kill.at_s: out of range"),
    ("pilot-mode:vehicle=0,at_s=1,mode=manual", "unknown value"),
    ("mocap-wrong-body:vehicle=0,body=0,at_s=1,for_s=1", "another vehicle's"),
    ("hostile:to=0", "hostile.attack: missing option"),
])
def test_bad_specs_are_one_line_config_errors(text, words):
    with pytest.raises(ConfigError) as info:
        FaultSpec.parse(text)
    assert words in str(info.value) and "\n" not in str(info.value)


def test_faults_are_checked_against_the_mission_and_the_layer():
    faults = parse_faults(["kill:vehicle=3,at_s=1"])
    with pytest.raises(ConfigError, match="no such vehicle"):
        check_faults(faults, vehicle_ids=[0, 1])
    with pytest.raises(ConfigError, match="qp-fail is injected by the onboard process, not by the emulator"):
        check_faults(parse_faults(["qp-fail:vehicle=0,at_s=1"]), layer="emulator")
    with pytest.raises(ConfigError, match="kill is injected by flightstack fly, not by the onboard process"):
        OnboardFaults(parse_faults(["kill:vehicle=0,at_s=1"]), 0)
    with pytest.raises(ConfigError, match="no such vehicle"):
        OnboardFaults(parse_faults(["qp-fail:vehicle=1,at_s=1"]), 0)
    with pytest.raises(ConfigError, match="not by the emulator"):
        EmulatorConfig(faults=parse_faults(["kill-emulator:at_s=1"]))


def test_fly_rejects_a_fault_for_a_vehicle_the_mission_lacks_before_starting_anything(tmp_path):
    with pytest.raises(ConfigError, match="no such vehicle"):
        fly(FlyConfig(mission_path=PASS_MISSION, out_dir=tmp_path / "run",
                      faults=parse_faults(["mocap-dropout:vehicle=7,at_s=1,for_s=1"])))
    assert not (tmp_path / "run" / "emulator").exists()


def test_fly_command_line_reports_a_bad_fault_in_one_line():
    out = subprocess.run([sys.executable, "-m", "flightstack", "fly", str(PASS_MISSION), "--fault", "mocap-dropout"],
                         capture_output=True, text=True)
    assert out.returncode == 2
    assert "mocap-dropout.vehicle: missing option" in out.stderr and "Traceback" not in out.stderr


# ------------------------------------------------------------------------------------------------------ emulator


def _consecutive_free_ports(n: int) -> int:
    for _ in range(50):
        base = free_udp_port(HOST)
        sockets = []
        try:
            for k in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                sockets.append(s)
                s.bind((HOST, base + k))
            return base
        except OSError:
            continue
        finally:
            for s in sockets:
                s.close()
    raise RuntimeError("no consecutive free ports")


def _emulate(mission, tmp_path, faults, seconds, *, listen_api=False):
    """Run the emulator in a thread for ``seconds`` of world time; returns (emulator, frames per vehicle,
    API-link messages of vehicle 0 with their world receive times)."""
    mocap_base = _consecutive_free_ports(2)
    api_base = _consecutive_free_ports(2)
    cfg = EmulatorConfig(host=HOST, api_remote_base_port=api_base, gcs_remote_port=free_udp_port(HOST),
                         api_local_base_port=0, gcs_local_base_port=0, mocap_base_port=mocap_base,
                         mocap=MocapConfig(rate_hz=100.0, pos_noise_m=0.0, rot_noise_rad=0.0),
                         faults=parse_faults(faults), tlogs=False)
    receivers = [UdpEndpoint(HOST, mocap_base + k) for k in range(2)]
    api = UdpEndpoint(HOST, api_base) if listen_api else None
    codec = MavlinkCodec(255, 190)
    frames: list[list] = [[], []]
    api_messages: list = []
    emulator = Emulator(mission, cfg, run_dir=tmp_path / "emu")
    emulator.start()
    try:
        while emulator.time_s < seconds:
            for k, receiver in enumerate(receivers):
                for data, _ in receiver.receive():
                    for msg in codec.decode(data).messages:
                        frames[k].append(decode_mocap_pose(msg))
            if api is not None:
                for data, _ in api.receive():
                    api_messages += [(emulator.time_s, m) for m in codec.decode(data).messages]
            time.sleep(0.002)
    finally:
        summary = emulator.stop()
        for endpoint in receivers + ([api] if api is not None else []):
            endpoint.close()
    return emulator, summary, frames, api_messages


def test_emulator_mocap_faults_change_exactly_the_frames_they_name(mission, tmp_path):
    faults = ["mocap-dropout:vehicle=0,at_s=0.2,for_s=0.2,clock=world",
              "mocap-outlier:vehicle=0,at_s=0.6,for_s=0.05,offset_m=2,clock=world",
              "mocap-frozen:vehicle=1,at_s=0.2,for_s=0.2,clock=world",
              "mocap-wrong-body:vehicle=1,body=0,at_s=0.6,for_s=0.1,clock=world"]
    _, summary, frames, _ = _emulate(mission, tmp_path, faults, 1.0)
    epoch = summary["mocap_epoch_us"]
    start0, start1 = (np.asarray(e.start_m[:2]) for e in mission.vehicles)
    # v0: no frame captured in [0.2, 0.4), five 2 m outliers from 0.6 s, the rest where it stands
    t0 = np.array([(f.time_usec - epoch) * 1e-6 for f in frames[0]])
    x0 = np.array([f.pos_enu_m[0] for f in frames[0]])
    assert not np.any((t0 > 0.205) & (t0 < 0.395)) and np.any(t0 > 0.45)
    outliers = np.flatnonzero(np.abs(x0 - start0[0] - 2.0) < 1e-3)
    assert 4 <= len(outliers) <= 6 and np.all(np.abs(t0[outliers] - 0.625) < 0.03)
    assert np.sum(np.abs(x0 - start0[0]) < 1e-3) == len(frames[0]) - len(outliers)
    # v1: frames keep coming for 0.2 s from 0.2 s, all with one time stamp; from 0.6 s for 0.1 s they carry v0's pose
    t1 = np.array([(f.time_usec - epoch) * 1e-6 for f in frames[1]])
    stamps, counts = np.unique(t1, return_counts=True)
    assert 19 <= counts.max() <= 21 and abs(stamps[np.argmax(counts)] - 0.2) < 0.015
    assert not np.any((t1 > 0.215) & (t1 < 0.395)) and len(t1) >= 95
    xy1 = np.array([f.pos_enu_m[:2] for f in frames[1]])
    at_v0 = np.linalg.norm(xy1 - start0, axis=1) < 1e-3
    assert 9 <= np.sum(at_v0) <= 11 and np.sum(np.linalg.norm(xy1 - start1, axis=1) < 1e-3) == len(xy1) - np.sum(at_v0)
    kinds = [(e["vehicle"], e["fault"].split(":")[0], e["event"]) for e in summary["faults"]]
    assert ("v0", "mocap-dropout", "start") in kinds and ("v0", "mocap-dropout", "end") in kinds
    assert ("v0", "mocap-outlier", "start") in kinds and ("v1", "mocap-wrong-body", "end") in kinds
    assert 19 <= summary["vehicle_counters"]["v0"]["fault_mocap-dropout_frames"] <= 21


def test_emulator_reboot_silences_the_autopilot_and_restarts_its_clock(mission, tmp_path):
    faults = ["reboot:vehicle=0,at_s=0.5,for_s=0.6,clock=world", "pilot-mode:vehicle=1,at_s=0.2,mode=land,clock=world"]
    emulator, summary, _, api = _emulate(mission, tmp_path, faults, 1.6, listen_api=True)
    kinds = [m.get_type() for _, m in api]
    boot_ms = np.array([m.time_boot_ms for _, m in api if m.get_type() == "ATTITUDE"], dtype=float)
    # ATTITUDE at 100 Hz for 0.5 s, nothing for 0.6 s, then again with the clock restarted (one step back)
    drops = np.flatnonzero(np.diff(boot_ms) < 0)
    assert len(drops) == 1 and boot_ms[drops[0]] >= 480 and boot_ms[drops[0] + 1] < boot_ms[drops[0]] - 400
    assert 85 <= len(boot_ms) <= 110
    first_after = kinds.index("ATTITUDE") + int(drops[0]) + 1
    assert "HEARTBEAT" in kinds[first_after - 3:]  # it announces itself when it is back
    assert summary["vehicle_counters"]["v0"]["reboots"] == 1
    assert emulator.vehicles[1].autopilot.mode == MODE_LAND and not emulator.vehicles[0].autopilot.armed


def test_emulator_ground_truth_is_on_disk_while_it_runs(mission, tmp_path):
    cfg = EmulatorConfig(host=HOST, api_remote_base_port=_consecutive_free_ports(2),
                         gcs_remote_port=free_udp_port(HOST), api_local_base_port=0, gcs_local_base_port=0,
                         mocap_base_port=0, tlogs=False)
    emulator = Emulator(mission, cfg, run_dir=tmp_path)
    emulator.start()
    try:
        while emulator.time_s < 1.3:
            time.sleep(0.01)
        with (tmp_path / "ground_truth.csv").open() as stream:
            rows = list(csv.reader(stream))
    finally:
        emulator.stop()
    assert rows[0][0] == "t_s" and len(rows) >= 100 and all(len(r) == len(rows[0]) for r in rows)


# --------------------------------------------------------------------------------------------------------- onboard


def _own_qp_solver(*args):
    """The controller's own QP solver (DAQP behind a function of its own, so that it is told apart from DAQP's)."""
    import daqp

    return daqp.solve(*args)


class _Sqp:
    def __init__(self):
        self.qp_solver = _own_qp_solver


class _Solver:
    """A controller whose step reports whether its SQP's QP solver solves a small QP."""

    def __init__(self):
        self.sqp = _Sqp()

    def step(self):
        H, f = np.eye(2), np.array([1.0, -1.0])
        z, _, exitflag, _ = self.sqp.qp_solver(H, f, np.zeros((0, 2)), np.full(2, 10.0), np.full(2, -10.0),
                                               np.zeros(2, dtype=np.int32))
        return "solved" if exitflag >= 1 and np.all(np.isfinite(z)) else None


def _estimate():
    state = np.zeros(13)
    state[6] = 1.0
    return Estimate(t_s=0.0, state=state, pos_std_m=np.zeros(3), vel_std_m_s=np.zeros(3), att_std_rad=np.zeros(3),
                    health="ok", mocap_age_s=0.01, mode="imu")


def test_onboard_faults_act_in_their_window_on_the_mission_clock():
    faults = OnboardFaults(parse_faults(["nan-estimate:vehicle=0,at_s=2,for_s=0.5", "qp-fail:vehicle=0,at_s=3"]), 0)
    est = _estimate()
    assert faults.estimate(None, est) is est and faults.estimate(1.99, est) is est
    assert np.all(np.isnan(faults.estimate(2.0, est).state)) and np.all(np.isnan(faults.estimate(2.49, est).state))
    assert faults.estimate(2.5, est) is est
    solver = _Solver()
    results = []
    for t in (2.9, 3.0, 3.01, 3.02):  # for_s = 0: exactly one control step fails
        faults.arm_controller(solver, t)
        results.append(solver.step())
    assert results == ["solved", None, "solved", "solved"]
    assert solver.sqp.qp_solver is _own_qp_solver  # what the fault replaced, put back
    assert faults.counters == {"fault_nan-estimate_steps": 2, "fault_qp-fail_steps": 1}


def test_clock_skew_moves_the_team_clock_only_and_counts_its_steps():
    faults = OnboardFaults(parse_faults(["clock-skew:vehicle=1,offset_s=0.03"]), 1)
    assert faults.team_clock(1000.0) == pytest.approx(1000.03) and faults.team_clock(1000.01) == pytest.approx(1000.04)
    assert faults.counters == {"fault_clock-skew_steps": 2}
    assert OnboardFaults((), 1).team_clock(1000.0) == 1000.0
    assert FaultSpec.parse("clock-skew:vehicle=1,offset_s=0.03").at_s is None
    with pytest.raises(ConfigError, match="offset_s"):
        FaultSpec.parse("clock-skew:vehicle=1")


def test_a_failed_qp_is_handled_by_the_nmpc_and_never_raises(mission):
    from flightstack.control.reference import MinimumJerkReference
    from flightstack.mission import make_controller

    entry = mission.vehicles[0]
    nmpc = make_controller(entry, mission)
    faults = OnboardFaults(parse_faults(["qp-fail:vehicle=0,at_s=0.0,for_s=1"]), 0)
    state = np.zeros(13)
    state[0:3], state[6] = entry.start_m, 1.0
    ref = MinimumJerkReference(np.asarray(entry.start_m), np.asarray(entry.goal_m), peak_speed_m_s=0.6,
                               a_max_m_s2=2.0)
    statuses = []
    for k in range(30):
        faults.arm_controller(nmpc, 0.5 if k >= 10 else None)
        out = nmpc.step(0.01 * k, state, ref)
        statuses.append(out.status)
        assert np.all(np.isfinite(out.thrusts_n))
    assert set(statuses[:10]) <= {"ok", "relaxed"}
    assert "reused" in statuses[10:] and statuses[-1] == "braking"


# ------------------------------------------------------------------------------------------------------ fly layer


def _ports():
    return PortPlan(HOST, 24540, 24640, 24700)


def test_without_faults_the_wiring_is_the_plain_one(mission):
    plan = FlyFaults((), mission, _ports())
    assert plan.px4_connection(1) == "udpin:127.0.0.1:24541" and plan.mocap_source(0) == "udp:127.0.0.1:24640"
    assert plan.neighbour_channel(0) == "peers:bind=127.0.0.1:24700,127.0.0.1:24701"
    assert not plan.timed and plan.poll(time.time(), {0: None, 1: None}) == []
    assert plan.close() == {"events": [], "proxies": {}, "attackers": {}}


def test_impaired_links_are_rewired_through_proxies(mission):
    faults = parse_faults(["px4-link:vehicle=0,direction=up,loss=1,at_s=4", "neighbours:from=1,to=0,loss=1",
                           "hostile:attack=replay"])
    plan = FlyFaults(faults, mission, _ports())
    try:
        px4 = plan.px4_connection(0)
        assert px4 != "udpin:127.0.0.1:24540" and plan.px4_connection(1) == "udpin:127.0.0.1:24541"
        assert plan.mocap_source(0) == "udp:127.0.0.1:24640"
        peers0 = plan.neighbour_channel(0).split(",")
        peers1 = plan.neighbour_channel(1).split(",")
        assert peers0[1] == "127.0.0.1:24701"  # v0 -> v1 is not impaired
        assert peers1[1] != "127.0.0.1:24700"  # v1 -> v0 goes through a proxy
        assert peers0[2] == peers1[2]  # both also send to the replay attacker
        assert plan.timed
    finally:
        plan.close()


def test_a_timed_impairment_switches_a_live_proxy_on_and_off(mission):
    target = UdpEndpoint(HOST, 0)
    ports = PortPlan(HOST, 24540, 24640, target.address[1])  # v0's neighbour port is the target
    plan = FlyFaults(parse_faults(["neighbours:to=0,loss=1,at_s=1,for_s=1"]), mission, ports)
    sender = UdpEndpoint(HOST, 0)
    host, port = plan.neighbour_channel(1).split(",")[1].split(":")
    received = []
    try:
        plan.start()
        t0 = time.time() - 0.5
        for t_mission in (0.5, 1.5, 2.5):  # before, during, after the window
            plan.poll(t0 + t_mission, {0: t0, 1: t0})
            for n in range(20):
                sender.send(f"{t_mission} {n}".encode(), (host, int(port)))
            deadline = time.time() + 0.3
            while time.time() < deadline:
                received += [d.decode() for d, _ in target.receive()]
                time.sleep(0.01)
    finally:
        report = plan.close()
        sender.close()
        target.close()
    assert sum(r.startswith("0.5 ") for r in received) == 20 and sum(r.startswith("2.5 ") for r in received) == 20
    assert not any(r.startswith("1.5 ") for r in received)
    assert [e["event"].split()[1] for e in report["events"]] == ["neighbours:at_s=1,for_s=1,loss=1,to=0", "off"]
    assert report["proxies"]["neighbours v1->v0"]["forward_dropped"] == 20


@pytest.mark.parametrize("attack, rejected", [("wrong-key", ("bad_signature",)),
                                              ("junk", ("unsigned", "oversized", "malformed")),
                                              ("insider", ("bad_tag",)),
                                              ("time-forgery", ("future", "state_time_mismatch", "too_old"))])
def test_attackers_reach_the_channel_and_are_rejected(mission, tmp_path, attack, rejected):
    channel = NeighbourChannel(NeighbourChannelConfig("peers", bind=(HOST, 0), peers=((HOST, 9),)), own_id=0,
                               keyring=ring(0))
    ports = PortPlan(HOST, 24540, 24640, channel.address[1])
    plan = FlyFaults(parse_faults([f"hostile:attack={attack},to=0,rate_hz=100"]), mission, ports, TEAM)
    states = []
    try:
        plan.start()
        deadline = time.time() + 0.5
        while time.time() < deadline:
            states += channel.poll()
            time.sleep(0.01)
    finally:
        report = plan.close()
        channel.close()
    assert not states
    assert all(channel.counters[r] > 0 for r in rejected), channel.counters
    assert sum(next(iter(report["attackers"].values())).values()) > 0


# ---------------------------------------------------------------------------------------------------------- judge


_TABLE_COLUMNS = ["t_s", "unix_s", "phase", "offboard", "status", "silent", "hazards"]


def _write_tlog(path: Path, messages: list, system_id: int = 1) -> None:
    codec = MavlinkCodec(system_id, 1)
    writer = TlogWriter(path)
    for t_s, msg in messages:
        writer.write(codec.encode(msg), round(t_s * 1e6))
    writer.close()


def _heartbeat():
    return MavlinkCodec(1, 1).mav.heartbeat_encode(2, 12, 0, 0, 3, 3)


def _setpoint(thrust: float = 0.5):
    return MavlinkCodec(1, 1).mav.set_attitude_target_encode(0, 1, 1, 0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, thrust)


def _synthetic_run(root: Path, mission, *, t0: float = 1000.0) -> Path:
    """A complete, uneventful run folder of the two-vehicle mission."""
    emu = root / "emulator"
    emu.mkdir(parents=True)
    names = [f"v{e.id}" for e in mission.vehicles]
    (root / "summary.json").write_text(json.dumps({
        "legs_total": 2, "legs_completed": dict.fromkeys(names, 2),
        "processes": {**dict.fromkeys(names, 0), "emulator": 0}, "faults": {"events": [], "proxies": {},
                                                                              "attackers": {}, "emulator": []}}))
    (emu / "summary.json").write_text(json.dumps({
        "violations": 0, "collisions": 0, "min_margin_m": 0.6, "mocap_epoch_us": int((t0 - 10.0) * 1e6),
        "loop": {"real_time_factor": 1.0, "slips": 0}, "hard_landings": [],
        "vehicle_counters": {n: {} for n in names}}))
    with (emu / "ground_truth.csv").open("w") as stream:
        stream.write("t_s,v0_main_mode,v0_sub_mode\n0.0,4,3\n0.01,6,0\n")
    with (emu / "distances.csv").open("w") as stream:
        stream.write("t_s,v0-v1_m\n0.0,2.0\n0.01,1.5\n")
    for k in range(2):
        for kind in ("api", "gcs", "mocap"):
            _write_tlog(emu / f"vehicle{k}_{kind}.tlog", [(t0, _heartbeat())])
    for entry in mission.vehicles:
        folder = root / f"vehicle{entry.id}"
        folder.mkdir()
        (folder / "onboard.json").write_text(json.dumps({
            "exit_reason": "landed", "mission_t0_unix_s": t0, "phases": [{"t_s": 1.0, "phase": "mission"}],
            "counters": {"status_ok": 10}, "neighbour_counters": {"accepted": 50}, "neighbours": [
                {"vehicle_id": 1 - entry.id}]}))
        (folder / "onboard.log").write_text("... started\n... onboard process stopped: landed\n")
        with (folder / f"vehicle_{entry.id}.csv").open("w", newline="") as stream:
            writer = csv.writer(stream)
            writer.writerow(_TABLE_COLUMNS)
            writer.writerow(["", f"{t0 - 1:.6f}", "ready", "flying", "ok", 0, 0])
            writer.writerow(["0", f"{t0:.6f}", "mission", "flying", "ok", 0, 0])
            writer.writerow(["1", f"{t0 + 1:.6f}", "released", "released", "", 0, 0])
        _write_tlog(folder / "px4.tlog", [(t0 - 1, _heartbeat()), (t0 + 0.5, _setpoint())], system_id=entry.id + 1)
        _write_tlog(folder / "neighbours.tlog", [(t0, _heartbeat())], system_id=entry.id + 1)
    return root


def _update_json(path: Path, **changes) -> None:
    data = json.loads(path.read_text())
    data.update(changes)
    path.write_text(json.dumps(data))


def test_an_uneventful_run_passes_and_says_what_happened(mission, tmp_path):
    run = j.Run(_synthetic_run(tmp_path, mission), mission)
    verdict = j.judge(run, j.Expectation(), ())
    assert verdict.passed, verdict.failures
    assert verdict.happened.startswith("violations 0, collisions 0, min margin 0.60 m; legs v0 2/2, v1 2/2; ")
    assert "v0 exit 0 (landed), v1 exit 0 (landed), emulator exit 0; logs complete" in verdict.happened
    assert run.mission_t0(0) == 1000.0


def test_incomplete_logs_are_found(mission, tmp_path):
    root = _synthetic_run(tmp_path, mission)
    with (root / "vehicle0" / "px4.tlog").open("ab") as stream:
        stream.write(b"\x00\x00\x01")  # a record cut short
    with (root / "vehicle1" / "vehicle_1.csv").open("a") as stream:
        stream.write("2,1002.0,mis")  # a row cut short
    (root / "vehicle1" / "onboard.log").write_text("... started\n")
    (root / "emulator" / "vehicle0_mocap.tlog").unlink()
    problems = j.log_problems(j.Run(root, mission))
    assert len(problems) == 4 and problems[0].startswith("vehicle0/px4.tlog: 3 of "), problems
    assert problems[1:] == ["emulator/vehicle0_mocap.tlog missing", "vehicle1/vehicle_1.csv: 1 incomplete rows",
                            "vehicle1/onboard.log does not end with the process's last line"]
    verdict = j.judge(j.Run(root, mission), j.Expectation(), ())
    assert not verdict.passed and "logs: " in verdict.happened


def test_a_killed_process_may_lose_its_last_record_but_nothing_more(mission, tmp_path):
    root = _synthetic_run(tmp_path, mission)
    (root / "vehicle1" / "onboard.json").unlink()
    (root / "vehicle1" / "onboard.log").write_text("... started\n")
    with (root / "vehicle1" / "vehicle_1.csv").open("a") as stream:
        stream.write("2,1002.0,mis")
    with (root / "vehicle1" / "px4.tlog").open("ab") as stream:
        stream.write(b"\x00" * 20)
    _update_json(root / "summary.json", processes={"v0": 0, "v1": -9, "emulator": 0})
    run = j.Run(root, mission)
    assert j.log_problems(run, killed=("v1",)) == []
    assert j.judge(run, j.Expectation(exits={"v1": -9}, killed=("v1",)), ()).passed
    assert not j.judge(run, j.Expectation(), ()).passed  # not expected to be killed: v1's logs are incomplete
    with (root / "vehicle1" / "px4.tlog").open("ab") as stream:
        stream.write(b"\x00" * 400)  # more than one record is gone
    problems = j.log_problems(j.Run(root, mission), killed=("v1",))
    assert len(problems) == 1 and problems[0].startswith("vehicle1/px4.tlog: 420 of "), problems


def test_exits_reasons_legs_and_collisions_are_judged(mission, tmp_path):
    root = _synthetic_run(tmp_path, mission)
    _update_json(root / "summary.json", processes={"v0": 1, "v1": 0, "emulator": 0}, legs_completed={"v0": 1, "v1": 2})
    _update_json(root / "vehicle0" / "onboard.json", exit_reason="landed after failsafe")
    _update_json(root / "emulator" / "summary.json", collisions=1, violations=2)
    failures = j.judge(j.Run(root, mission), j.Expectation(), ()).failures
    assert failures == ["collisions 1 (allowed 0)", "violations 2 (allowed 0)",
                        "v0 flew 1 legs (expected at least 2)", "v0 exited 1 (expected 0)",
                        "v0 ended 'landed after failsafe' (expected landed)"]
    relaxed = j.Expectation(exits={"v0": 1}, reasons={"v0": ("landed after failsafe",)}, legs={"v0": 0},
                            max_violations=None, max_collisions=1)
    assert j.judge(j.Run(root, mission), relaxed, ()).passed


def test_without_the_emulator_summary_safety_comes_from_the_distances(mission, tmp_path):
    root = _synthetic_run(tmp_path, mission)
    (root / "emulator" / "summary.json").unlink()
    with (root / "emulator" / "distances.csv").open("a") as stream:
        stream.write("0.02,0.7\n0.03,0.3\n0.04,1.0\n0.05")  # below the barrier distance, then touching; cut short
    run = j.Run(root, mission)
    violations, collisions, margin, source = run.safety()
    assert (violations, collisions) == (1, 1) and margin == pytest.approx(0.3 - 0.8) and "distances.csv" in source
    expect = j.Expectation(exits={"emulator": 0}, killed=("emulator",), max_collisions=1, max_violations=1)
    assert j.judge(run, expect, ()).passed
    assert "emulator/summary.json missing or unreadable" in j.log_problems(run)


def test_fault_evidence_per_layer(mission, tmp_path):
    root = _synthetic_run(tmp_path, mission)
    dropout, qp, silent, attack, kill = parse_faults([
        "mocap-dropout:vehicle=0,at_s=8,for_s=1", "qp-fail:vehicle=1,at_s=4", "neighbours:from=1,loss=1",
        "hostile:attack=junk", "kill:vehicle=1,at_s=4"])
    run = j.Run(root, mission)
    assert all(j.fault_evidence(run, f) is None for f in (dropout, qp, silent, attack, kill))
    _update_json(root / "summary.json", faults={
        "events": [{"fault": str(kill), "event": "fired", "t_unix_s": 1004.0, "t_mission_s": 4.0}],
        "proxies": {"neighbours v1->v0": {"forward_in": 10, "forward_dropped": 10, "reverse_in": 0}},
        "attackers": {str(attack): {"ticks": 5, "random": 5, "unsigned": 5}},
        "emulator": [{"vehicle": "v0", "fault": str(dropout), "event": "start", "t_world_s": 15.5,
                      "t_unix_s": 1005.5}]})
    _update_json(root / "vehicle1" / "onboard.json", counters={"fault_qp-fail_steps": 1})
    run = j.Run(root, mission)
    assert j.fault_evidence(run, dropout) == "mocap-dropout at mission time 5.5 s"
    assert j.fault_evidence(run, qp) == "qp-fail for 1 control steps"
    assert j.fault_evidence(run, silent) == "proxies carried 10 datagrams: 10 dropped"
    assert j.fault_evidence(run, attack) == "5 random, 5 unsigned datagrams sent"
    assert j.fault_evidence(run, kill) == "kill at mission time 4.0 s"
    assert j.judge(run, j.Expectation(), (dropout, qp, silent, attack, kill)).passed


def test_each_network_fault_is_evidenced_by_the_proxies_of_its_own_links(mission, tmp_path):
    root = _synthetic_run(tmp_path, mission)
    _update_json(root / "summary.json", faults={"proxies": {
        "neighbours v0->v1": {"forward_in": 10, "forward_dropped": 4, "reverse_in": 0},
        "neighbours v1->v0": {"forward_in": 20, "forward_dropped": 0, "reverse_in": 0},
        "px4-link v1": {"forward_in": 7, "reverse_in": 1}}})
    run = j.Run(root, mission)
    evidence = [j.fault_evidence(run, FaultSpec.parse(text)) for text in (
        "neighbours:from=0,loss=1", "neighbours:to=0,loss=1", "neighbours:loss=0.1", "px4-link:vehicle=1,loss=1",
        "px4-link:vehicle=0,loss=1")]
    assert evidence == ["proxies carried 10 datagrams: 4 dropped", "proxies carried 20 datagrams",
                        "proxies carried 30 datagrams: 4 dropped", "proxies carried 8 datagrams", None]


def test_scenario_checks_on_synthetic_logs(mission, tmp_path):
    root = _synthetic_run(tmp_path, mission)
    run = j.Run(root, mission)
    # v0's table reaches 'released' at t0 + 1; its only setpoint was sent at t0 + 0.5
    assert j.check_stopped_commanding(0, ("released",))(run).ok
    assert not j.check_stopped_commanding(0, ("landing",))(run).ok
    _write_tlog(root / "vehicle0" / "px4.tlog", [(1001.5, _setpoint()), (1002.0, _setpoint(math.nan))])
    assert j.check_stopped_commanding(0, ("released",))(j.Run(root, mission)).text == "v0 2 setpoints after released"
    assert j.check_setpoints_finite(0)(j.Run(root, mission)).text == "v0 1 non-finite setpoints"
    assert j.check_setpoints_finite(1)(run).ok
    assert j.check_mode(0, 4, 3, "AUTO.LOITER")(run).ok and not j.check_mode(0, 4, 6, "AUTO.LAND")(run).ok
    assert j.check_phase(0, "mission")(run).ok and j.check_phase(0, "failsafe", present=False)(run).ok
    assert j.check_counter(0, ("neighbour_counters", "accepted"), ">", 10, "accepted")(run).text == "v0 accepted 50"
    assert not j.check_counter(0, ("neighbour_counters", "replayed"), ">", 0, "replayed")(run).ok
    # "== 0" on a count nobody reported cannot pass, whether its table or only the counter is missing: it is "not
    # reported", not zero. The neighbour channel reports every counter it has, zeros included.
    missing = j.check_counter(0, ("no_such_table", "replayed"), "==", 0, "replayed")(run)
    assert not missing.ok and missing.text == "v0 replayed: not reported"
    assert not j.check_counter(0, ("neighbour_counters", "replayed"), "==", 0, "replayed")(run).ok
    _update_json(root / "vehicle0" / "onboard.json", neighbour_counters=dict.fromkeys(COUNTER_NAMES, 0))
    assert j.check_counter(0, ("neighbour_counters", "replayed"), "==", 0, "replayed")(j.Run(root, mission)).ok
    assert not j.check_counter(7, ("neighbour_counters", "replayed"), "==", 0, "replayed")(run).ok
    assert not j.check_saw_silent(0, 1)(run).ok and j.check_no_foreign_neighbours(0)(run).ok
    assert not j.check_hard_landing(0, True)(run).ok and j.check_hard_landing(0, False)(run).ok
    _update_json(root / "vehicle0" / "onboard.json", neighbours=[{"vehicle_id": 1}, {"vehicle_id": 77}])
    assert j.check_no_foreign_neighbours(0)(j.Run(root, mission)).text == "v0 neighbour table holds [77]"


def test_the_report_is_generated_from_the_verdicts(tmp_path):
    out = tmp_path / "runs"
    (out / "baseline").mkdir(parents=True)
    (out / "baseline" / "verdict.json").write_text(json.dumps({
        "name": "baseline", "passed": True, "happened": "violations 0 | all fine", "failures": [], "details": {},
        "load_avg": [0.5, 0.7], "wall_s": 33.0}))
    (out / "kill-emulator").mkdir()
    (out / "kill-emulator" / "verdict.json").write_text(json.dumps({
        "name": "kill-emulator", "passed": False, "happened": "x", "failures": ["v0 exited 0 (expected 1)"],
        "details": {}, "load_avg": [1.0, 1.0], "wall_s": 40.0}))
    (out / "mocap-wrong-body").mkdir()
    runs = [{"seed": k, "passed": k != 3, "failures": ["v0 exited 0 (expected 1)"] if k == 3 else []} for k in range(5)]
    (out / "mocap-wrong-body" / "verdict.json").write_text(json.dumps({
        "name": "mocap-wrong-body", "passed": False, "happened": "y", "failures": ["v0 exited 0 (expected 1)"],
        "details": {}, "runs": runs, "passed_runs": 4, "lockstep": True, "commit": "abc1234",
        "load_avg": [1.0, 1.0], "wall_s": 140.0}))
    text = write_report(tmp_path / "reliability.md", out)
    rows = [line for line in text.splitlines() if line.startswith("| ") and line[2].isdigit()]
    assert len(rows) == len(SCENARIOS) >= 20
    wrong_body = next(r for r in rows if "`mocap-wrong-body`" in r)
    assert wrong_body.endswith("| 4 of 5 pass (lockstep); first failure: v0 exited 0 (expected 1) |")
    assert "Code: commit abc1234." in text and "5 runs each with seeds 0 to 4" in text
    assert "| 1 | `baseline` |" in rows[0] and "violations 0 \\| all fine" in rows[0] and rows[0].endswith("| pass |")
    kill = next(r for r in rows if "`kill-emulator`" in r)
    assert "**FAIL**: v0 exited 0 (expected 1)" in kill
    assert f"**1 of {len(SCENARIOS)} scenarios pass**; {len(SCENARIOS) - 3} not run" in text
    assert (tmp_path / "reliability.md").read_text() == text
    with pytest.raises(ConfigError, match="unknown scenario"):
        select(["no-such-scenario"])


# ------------------------------------------------------------------------------------- end to end (real processes)


def _scenario(name):
    return select([name])[0]


@pytest.mark.slow
def test_setpoint_stream_loss_end_to_end(tmp_path):
    """PX4's offboard-loss failsafe lands v0; v0's onboard process notices, stops commanding, exits by itself."""
    result = run_scenario(_scenario("setpoint-stream-loss"), tmp_path)
    details = result["details"]
    assert details["collisions"] == 0 and details["log_problems"] == [], result["happened"]
    assert details["processes"] == {"v0": 1, "v1": 0, "emulator": 0}, result["happened"]
    assert "v0 exit 1 (landed after released)" in result["happened"]
    assert "AUTO.LAND" in result["happened"] and "v0 0 setpoints after released" in result["happened"]


@pytest.mark.slow
def test_killed_emulator_end_to_end(tmp_path):
    """The onboard processes notice the lost autopilot link and stop by themselves with complete logs."""
    result = run_scenario(_scenario("kill-emulator"), tmp_path)
    details = result["details"]
    assert details["processes"] == {"v0": 1, "v1": 1, "emulator": -9}, result["happened"]
    assert "v0 exit 1 (link_lost_final), v1 exit 1 (link_lost_final)" in result["happened"]
    assert details["log_problems"] == [] and details["collisions"] == 0, result["happened"]
    with (tmp_path / "kill-emulator" / "emulator" / "ground_truth.csv").open() as stream:
        assert sum(1 for _ in stream) > 500  # the ground truth up to the kill was on disk



def test_lockstep_takes_the_faults_on_simulated_time_and_refuses_the_wall_clock_ones(tmp_path):
    from flightstack.faults.spec import LOCKSTEP_KINDS
    from flightstack.fly import FlyConfig, fly

    assert {"mocap-dropout", "mocap-wrong-body", "qp-fail", "pilot-mode"} <= LOCKSTEP_KINDS
    assert not {"stall", "reboot", "kill", "neighbours", "px4-link", "hostile", "clock-skew"} & LOCKSTEP_KINDS
    by_name = {s.name: s for s in SCENARIOS}
    assert by_name["mocap-wrong-body"].lockstep_capable and by_name["baseline"].lockstep_capable
    assert not by_name["lab-demo-loss-delay"].lockstep_capable
    with pytest.raises(ConfigError, match="wall clock"):
        fly(FlyConfig(mission_path=PASS_MISSION, out_dir=tmp_path / "run", lockstep=True,
                      faults=(FaultSpec.parse("neighbours:loss=0.3"),)))


def test_the_trust_rows_inject_what_their_names_say():
    faults = {s.name: [FaultSpec.parse(f) for f in s.faults] for s in select(
        ["insider-impersonation", "future-timestamp", "clock-skew", "mocap-wrong-body"])}
    assert [(f.kind, f.get("attack")) for f in faults["insider-impersonation"]] == [("hostile", "insider")]
    assert [(f.kind, f.get("attack")) for f in faults["future-timestamp"]] == [("hostile", "time-forgery")]
    assert [(f.kind, f.vehicle) for f in faults["clock-skew"]] == [("clock-skew", 1)]
    assert [(f.kind, f.get("body")) for f in faults["mocap-wrong-body"]] == [("mocap-wrong-body", 1)]


def test_rejudging_reads_the_run_folders_again_and_keeps_the_runs_commit(mission, tmp_path):
    from flightstack.faults.scenarios import rejudge_scenario

    baseline = _scenario("baseline")
    row = tmp_path / "baseline"
    for seed in (0, 1):
        _synthetic_run(row / f"seed{seed}", mission)
    _update_json(row / "seed1" / "summary.json", processes={"v0": 1, "v1": 0, "emulator": 0})
    (row / "verdict.json").write_text(json.dumps({
        "name": "baseline", "passed": True, "happened": "old", "failures": [], "details": {}, "lockstep": True,
        "runs": [{"seed": 0, "passed": True, "failures": []}, {"seed": 1, "passed": True, "failures": []}],
        "passed_runs": 2, "commit": "abc1234", "load_avg": [0.1, 0.1], "wall_s": 10.0}))
    result = rejudge_scenario(baseline, tmp_path)
    assert result is not None and not result["passed"] and result["passed_runs"] == 1
    assert result["runs"][1]["failures"] == ["v0 exited 1 (expected 0)"] and result["commit"] == "abc1234"
    assert json.loads((row / "verdict.json").read_text())["judged_by"] == result["judged_by"]
    assert rejudge_scenario(_scenario("qp-failure"), tmp_path) is None  # never flown


def test_attacker_and_clock_checks_compare_the_receivers_counts_and_fail_on_missing_ones(mission, tmp_path):
    root = _synthetic_run(tmp_path, mission)
    attack = "hostile:attack=insider,to=0"
    covers = j.check_counter_covers_attacker(0, ("neighbour_counters", "bad_tag"), attack, ("impersonated",), 0.8,
                                             "forged")
    lead = j.check_clock_lead(0, 1, 0.03, 0.01)
    assert not covers(j.Run(root, mission)).ok  # no attacker report: fails
    assert not lead(j.Run(root, mission)).ok  # no clock lead reported: fails
    _update_json(root / "summary.json", faults={"attackers": {attack: {"impersonated": 100}}})
    _update_json(root / "vehicle0" / "onboard.json", neighbour_counters={"bad_tag": 79},
                 neighbour_clock_lead_ms={"1": 25.5})
    result = covers(j.Run(root, mission))
    assert not result.ok and result.text == "v0 forged: 79 datagrams of 100 datagrams sent"
    _update_json(root / "vehicle0" / "onboard.json", neighbour_counters={"bad_tag": 80},
                 neighbour_clock_lead_ms={"1": 25.5})
    assert covers(j.Run(root, mission)).ok and lead(j.Run(root, mission)).ok
    for lead_ms in (19.9, 35.1):
        _update_json(root / "vehicle0" / "onboard.json", neighbour_clock_lead_ms={"1": lead_ms})
        assert not lead(j.Run(root, mission)).ok
    _update_json(root / "summary.json", faults={"attackers": {attack: {"impersonated": 0}}})
    assert not covers(j.Run(root, mission)).ok  # nothing sent: the fault did not act


def test_a_hard_landing_or_a_slow_real_time_loop_fails_a_run_unless_the_row_expects_it(mission, tmp_path):
    root = _synthetic_run(tmp_path, mission)
    _update_json(root / "emulator" / "summary.json",
                 hard_landings=[{"t_s": 9.0, "vehicle": "v0", "speed_m_s": 5.0, "tilt_rad": 0.1}])
    _update_json(root / "vehicle1" / "onboard.json", achieved_rate_hz=61.0)
    failures = j.judge(j.Run(root, mission), j.Expectation(), ()).failures
    assert failures == ["v0 hit the floor at 5.0 m/s (no hard landing expected)",
                        "v1 loop 61 Hz (expected at least 80)"]
    assert j.judge(j.Run(root, mission), j.Expectation(hard_landings=("v0",), min_loop_hz=None), ()).passed
    _update_json(root / "vehicle1" / "onboard.json", lockstep=True)  # ticks on the world's clock: not judged
    assert j.judge(j.Run(root, mission), j.Expectation(hard_landings=("v0",)), ()).passed

"""End to end: ``flightstack fly`` runs the emulator and one onboard process per vehicle as separate OS processes
over real UDP; judged on the emulator's ground truth."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from flightstack.comms.mavlink import read_tlog
from flightstack.fly import FlyConfig, fly
from flightstack.records import VEHICLE_COLUMNS

ROOT = Path(__file__).resolve().parents[1]
VEHICLE_FILE = ROOT / "vehicles" / "voxl2_quad.yaml"

pytestmark = pytest.mark.slow


def _mission(path: Path, *, vehicles: list[tuple[list[float], list[float]]], legs: int, obstacles: str = "",
             duration_s: float = 40.0, speed_m_s: float = 0.6) -> Path:
    lines = [
        f"name: {path.stem}",
        f"duration_s: {duration_s}",
        f"vehicle_file: {VEHICLE_FILE}",
        "arena: {min_m: [-4, -3, 0], max_m: [4, 3, 3]}",
        "controller: {detection_range_quad_m: auto, detection_range_obstacle_m: auto}",
        f"reference: {{legs: {legs}, hover_s: 1.0, peak_speed_m_s: {speed_m_s}}}",
        "vehicles:",
    ]
    for k, (start, goal) in enumerate(vehicles):
        lines.append(f"  - {{id: {k}, start_m: {start}, goal_m: {goal}}}")
    if obstacles:
        lines += ["obstacles:", obstacles]
    path.write_text("\n".join(lines) + "\n")
    return path


#: Lanes 1.8 m apart, neighbours flying against each other (as in missions/lab_demo.yaml), 2.5 m long.
LANES = [([-1.25, -1.8, 1.2], [1.25, -1.8, 1.2]), ([1.25, 0.0, 1.4], [-1.25, 0.0, 1.4]),
         ([-1.25, 1.8, 1.6], [1.25, 1.8, 1.6])]


def _truth(run_dir: Path) -> tuple[list[str], np.ndarray]:
    with (run_dir / "emulator" / "ground_truth.csv").open() as stream:
        reader = csv.reader(stream)
        header = next(reader)
        rows = np.array([[float(v) for v in row] for row in reader])
    return header, rows


def test_two_vehicles_pass_each_other_in_rate_mode(tmp_path):
    """In lockstep (the logic, whatever the machine's load); the real-time path is the other tests'."""
    mission = _mission(tmp_path / "pass.yaml", vehicles=LANES[:2], legs=2,
                       obstacles="  - {name: o1, position_m: [0.0, -0.9, 1.3], radius_m: 0.15, motion: {kind: static}}")
    summary = fly(FlyConfig(mission_path=mission, out_dir=tmp_path / "run", lockstep=True))
    run = tmp_path / "run"
    assert summary["collisions"] == 0 and summary["violations"] == 0, summary["events"]
    assert summary["all_legs_completed"], summary["legs_completed"]
    assert summary["processes"] == {"emulator": 0, "v0": 0, "v1": 0}
    for k in (0, 1):
        folder = run / f"vehicle{k}"
        onboard = json.loads((folder / "onboard.json").read_text())
        assert onboard["exit_reason"] == "landed"
        phases = [p["phase"] for p in onboard["phases"]]
        assert phases == ["takeoff", "ready", "mission", "descend", "landing", "landed"]
        assert onboard["latency_ms"]["p99"] is not None and onboard["lockstep"]
        # The loop rate is on the process's clock, world time here: 100 Hz whatever the wall clock did.
        assert onboard["achieved_rate_hz"] == pytest.approx(100.0, rel=1e-3)
        assert onboard["loop_dt_ms"]["max"] == pytest.approx(10.0, abs=1e-3)  # each tick one period of world time
        assert onboard["neighbour_counters"]["accepted"] > 0
        with (folder / f"vehicle_{k}.csv").open() as stream:
            reader = csv.DictReader(stream)
            rows = list(reader)
        assert tuple(reader.fieldnames or ()) == VEHICLE_COLUMNS  # the table a simulation writes too
        flying = [r for r in rows if r["phase"] == "mission"]
        assert flying and all(r["status"] for r in flying)
        assert any(f"v{1 - k}" in r["neighbours"] for r in flying)  # the other vehicle was in its constraints
        sent = read_tlog(folder / "px4.tlog")
        kinds = {m.get_type() for _, m in sent}
        assert {"SET_ATTITUDE_TARGET", "ODOMETRY", "HEARTBEAT", "COMMAND_LONG", "COMMAND_ACK"} <= kinds
        # Neighbour traffic never goes to the autopilot: every ODOMETRY on the PX4 link is this vehicle's own.
        assert all(m.get_srcSystem() == k + 1 for _, m in sent if m.get_type() == "ODOMETRY")
    header, truth = _truth(run)
    for k in (0, 1):
        assert truth[-1, header.index(f"v{k}_armed")] == 0.0
        assert truth[-1, header.index(f"v{k}_pos_z_m")] < 0.1
    for name in ("summary.json", "distances.png", "paths.png", "emulator/summary.json", "emulator/vehicle0_api.tlog"):
        assert (run / name).exists(), name


def test_lockstep_runs_of_one_seed_are_identical_and_another_seed_differs(tmp_path):
    """Two lockstep runs of the same mission and seed write byte-identical ground truth (the emulator owns time:
    neither the machine's load nor the processes' speed enters the world); another seed changes the noise."""
    mission = _mission(tmp_path / "hop.yaml", vehicles=[([0.0, 0.0, 1.0], [1.5, 0.5, 1.3])], legs=1)
    truths = []
    for name, seed in (("a", 3), ("b", 3), ("c", 4)):
        summary = fly(FlyConfig(mission_path=mission, out_dir=tmp_path / name, seed=seed, lockstep=True))
        assert summary["all_legs_completed"] and summary["processes"] == {"emulator": 0, "v0": 0}, summary
        truths.append((tmp_path / name / "emulator" / "ground_truth.csv").read_bytes())
    assert truths[0] == truths[1]
    assert truths[0] != truths[2]


def test_actuator_mode_through_the_legacy_autopilot(tmp_path):
    mission = _mission(tmp_path / "hop.yaml", vehicles=[([0.0, 0.0, 1.0], [1.5, 0.5, 1.3])], legs=1)
    summary = fly(FlyConfig(mission_path=mission, out_dir=tmp_path / "run", setpoint_mode="actuator"))
    assert summary["collisions"] == 0 and summary["all_legs_completed"], summary
    assert summary["processes"] == {"emulator": 0, "v0": 0}
    sent = {m.get_type() for _, m in read_tlog(tmp_path / "run" / "vehicle0" / "px4.tlog")}
    assert "SET_ACTUATOR_CONTROL_TARGET" in sent and "SET_ATTITUDE_TARGET" not in sent
    emu = json.loads((tmp_path / "run" / "emulator" / "summary.json").read_text())
    assert emu["vehicle_counters"]["v0"].get("actuator_targets_ignored", 0) == 0


def test_killed_onboard_process_fails_safe_and_the_others_fly_on(tmp_path):
    mission = _mission(tmp_path / "three.yaml", vehicles=LANES, legs=2)
    summary = fly(FlyConfig(mission_path=mission, out_dir=tmp_path / "run", kill=((1, 2.0),)))
    run = tmp_path / "run"
    assert summary["collisions"] == 0, summary["events"]
    assert summary["processes"]["v1"] == -9 and summary["processes"]["emulator"] == 0
    assert summary["processes"]["v0"] == 0 and summary["processes"]["v2"] == 0
    # v1 goes down in the middle lane, within a silent neighbour's grown reach (up to 1 m more) of the outer lanes:
    # the others give way around it rather than pass blindly, so whether they reach every goal within tolerance
    # depends on where it landed. What must hold: they keep their distance and end their missions normally.
    assert summary["violations"] == 0, summary["events"]
    for k in (0, 2):
        onboard = json.loads((run / f"vehicle{k}" / "onboard.json").read_text())
        assert onboard["exit_reason"] == "landed", onboard["exit_reason"]
        assert [p["phase"] for p in onboard["phases"]][-4:] == ["mission", "descend", "landing", "landed"]
    header, truth = _truth(run)
    # v1's autopilot lost its setpoint stream and its vision input: PX4's failsafe landed and disarmed it.
    assert truth[-1, header.index("v1_armed")] == 0.0
    assert truth[-1, header.index("v1_pos_z_m")] < 0.1
    modes = set(truth[:, header.index("v1_main_mode")].astype(int).tolist())
    assert 4 in modes  # AUTO (land / hold)
    # The others saw v1 go silent and kept it in their constraints as a growing, then persistent, hazard.
    for k in (0, 2):
        with (run / f"vehicle{k}" / f"vehicle_{k}.csv").open() as stream:
            rows = list(csv.DictReader(stream))
        assert any(int(r["silent"] or 0) + int(r["hazards"] or 0) > 0 for r in rows)


def test_fly_command_line_help():
    out = subprocess.run([sys.executable, "-m", "flightstack", "fly", "--help"], capture_output=True, text=True,
                         check=True)
    assert "--setpoints" in out.stdout and "--kill" in out.stdout


def test_a_stalled_emulator_keeps_honest_stamps_and_the_vehicle_flies_on(tmp_path):
    """The emulator's loop stops for 0.3 s of wall time in flight (``stall`` fault). It catches up what it can
    (``max_catch_up_s``) and gives up the rest, and every mocap frame it sends still carries the world's pose at
    the frame's stamp (within 1 mm, the position noise off); the onboard process flies its mission on."""
    from flightstack.faults.spec import FaultSpec

    mission = _mission(tmp_path / "hop.yaml", vehicles=[([0.0, 0.0, 1.0], [1.5, 0.5, 1.3])], legs=2)
    summary = fly(FlyConfig(mission_path=mission, out_dir=tmp_path / "run", emulator_args=("--mocap-noise", "0"),
                            faults=(FaultSpec.parse("stall:at_s=14,for_s=0.3"),)))
    assert summary["all_legs_completed"] and summary["collisions"] == 0, summary
    assert summary["processes"] == {"emulator": 0, "v0": 0}
    emu = json.loads((tmp_path / "run" / "emulator" / "summary.json").read_text())
    assert [f["fault"] for f in emu["faults"]] == ["stall:at_s=14,for_s=0.3"]
    assert emu["loop"]["slips"] >= 1 and 0.1 < emu["loop"]["slipped_s"] < 0.3, emu["loop"]  # 0.1 s caught up
    assert emu["loop"]["catch_up_batches"] >= 1, emu["loop"]  # in longer batches
    onboard = json.loads((tmp_path / "run" / "vehicle0" / "onboard.json").read_text())
    assert "failsafe" not in [p["phase"] for p in onboard["phases"]]
    header, truth = _truth(tmp_path / "run")
    clock = truth[:, header.index("clock_unix_us")].astype(np.int64)
    pos = truth[:, [header.index(f"v0_pos_{a}_m") for a in "xyz"]]
    stall_unix_us = clock[np.searchsorted(truth[:, 0], 14.0)]
    checked = 0
    lateness_s, after_stall = [], []
    for sent_us, msg in read_tlog(tmp_path / "run" / "emulator" / "vehicle0_mocap.tlog"):
        lateness_s.append((sent_us - int(msg.time_usec)) * 1e-6)  # sent (wall clock) minus stamp
        after_stall.append(int(msg.time_usec) > stall_unix_us)
        row = np.searchsorted(clock, int(msg.time_usec))
        assert row < len(clock) and clock[row] == msg.time_usec, "a mocap stamp that no world state has"
        pos_enu = np.array([msg.y, msg.x, -msg.z])  # NED -> ENU
        assert np.all(np.abs(pos_enu - pos[row]) < 1e-3), (msg.time_usec, pos_enu, pos[row])
        checked += abs(int(msg.time_usec) - int(stall_unix_us)) < 1_000_000
    assert checked > 150  # the frames of the second before and after the stall, at 100 Hz
    # Never sent before its stamp. Frames captured before the stall and queued for their latency leave after it,
    # 0.3 s late; frames captured after it are late by at most the catch-up bound (0.1 s) and the latency, and on
    # time again once the world has caught up: the stamps moved on by the time given up.
    lateness_s, after_stall = np.array(lateness_s), np.array(after_stall)
    assert lateness_s.min() >= 0.0 and lateness_s[~after_stall].max() < 0.36, lateness_s.max()
    assert lateness_s[after_stall].max() < 0.13, lateness_s[after_stall].max()
    assert np.median(lateness_s) < 0.02 and np.median(lateness_s[-100:]) < 0.02

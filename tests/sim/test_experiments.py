"""Tests of flightstack.sim.experiments: the head-on swap set-up and the detection-range bisection."""

from __future__ import annotations

import csv
import dataclasses
import json
import math

import numpy as np
import pytest

from flightstack.config import load_vehicle
from flightstack.control.reference import MinimumJerkReference
from flightstack.sim import experiments as ex
from flightstack.sim.campaign_runs import DEFAULT_VEHICLE_FILE

VEHICLE = load_vehicle(DEFAULT_VEHICLE_FILE)


def test_swap_bounds_are_the_papers_at_1_5_m_s():
    b = ex.swap_bounds(1.5)
    assert b["non_conservative_discrete_m"] == pytest.approx(3.8945, abs=1e-4)
    assert b["conservative_discrete_m"] == pytest.approx(4.1145, abs=1e-4)
    assert b["required_distance_m"] == pytest.approx(0.8)


@pytest.mark.parametrize("v_max", [0.5, 1.25, 2.0])
def test_the_leg_puts_both_vehicles_near_v_max_at_the_conservative_bound(v_max):
    separation = ex.swap_bounds(v_max)["conservative_discrete_m"]
    leg = ex.swap_leg_length_m(v_max, separation)
    assert leg >= ex.MIN_LEG_M
    mission = ex.swap_mission(v_max, 2.0, leg_m=leg, vehicle=VEHICLE)
    refs = [MinimumJerkReference(e.start_m, e.goal_m, peak_speed_m_s=v_max, a_max_m_s2=ex.A_MAX_M_S2)
            for e in mission.vehicles]
    t = np.linspace(0.0, refs[0].end_time_s, 20001)
    (p0, v0, _), (p1, _, _) = refs[0].sample(t), refs[1].sample(t)
    gap = np.linalg.norm(p0 - p1, axis=1)
    k = int(np.argmax(gap <= separation))  # first time the pair is the bound apart
    speed = float(np.linalg.norm(v0[k]))
    if leg > ex.MIN_LEG_M:
        assert speed == pytest.approx(ex.SPEED_FRACTION_AT_DETECTION * v_max, rel=2e-3)
    else:
        assert speed >= ex.SPEED_FRACTION_AT_DETECTION * v_max
    assert np.max(np.linalg.norm(v0, axis=1)) == pytest.approx(v_max, rel=1e-3)


def test_swap_mission_geometry_and_settings():
    mission = ex.swap_mission(1.0, 2.5, leg_m=8.0, vehicle=VEHICLE)
    a, b = mission.vehicles
    assert a.start_m == (-4.0, 0.05, 1.5)
    assert b.start_m == (4.0, -0.05, 1.5) and a.goal_m == (4.0, 0.05, 1.5) and b.goal_m == (-4.0, -0.05, 1.5)
    ctrl = mission.controller
    assert (ctrl.v_max_m_s, ctrl.a_max_m_s2, ctrl.detection_range_quad_m, ctrl.alpha1, ctrl.alpha2) == \
        (1.0, 2.0, 2.5, 36.0, 22.0)
    assert mission.peak_speed_m_s == 1.0 and mission.obstacles == ()
    leg = MinimumJerkReference(a.start_m, a.goal_m, peak_speed_m_s=1.0, a_max_m_s2=2.0)
    assert mission.duration_s == pytest.approx(leg.end_time_s + ex.EXTRA_TIME_S)
    assert math.isinf(ex.swap_mission(1.0, math.inf, leg_m=8.0, vehicle=VEHICLE).controller.detection_range_quad_m)


def _fake(monkeypatch, violates):
    """Replace the simulation by ``violates(range_m) -> bool``; returns the list of simulated ranges."""
    calls = []

    def simulate(mission):
        range_m = mission.controller.detection_range_quad_m
        calls.append(range_m)
        bad = violates(range_m)
        return {"violations": int(bad), "collisions": 0, "min_margin_m": -0.1 if bad else 0.1,
                "infeasible_steps": 0, "sim_s": 1.0, "wall_s": 0.01}

    monkeypatch.setattr(ex, "_simulate", simulate)
    return calls


def test_bisection_finds_the_smallest_safe_grid_point_and_checks_above(monkeypatch):
    calls = _fake(monkeypatch, lambda r: r < 1.93)
    row = ex.find_min_detection_range(1.5, resolution_m=0.05, vehicle=VEHICLE)
    assert row["simulated_min_range_m"] == pytest.approx(1.95)
    assert not row["non_monotonic"] and row["violating_above_m"] == []
    assert calls[0] == pytest.approx(4.15)  # the conservative discrete bound, rounded up to the grid
    assert {round(c, 9) for c in calls} >= {2.0, 2.05}  # the monotonicity checks
    assert len(set(calls)) == len(calls) == row["runs"]
    assert 0.8 not in calls  # the required distance is assumed unsafe
    assert row["unlimited_safe"] is None
    ranges = [e["range_m"] for e in row["evaluations"]]
    assert ranges == sorted(ranges)


def test_bisection_reports_non_monotonic_and_unlimited_only_cases(monkeypatch):
    _fake(monkeypatch, lambda r: r < 1.5 or abs(r - 1.6) < 1e-9)
    row = ex.find_min_detection_range(1.0, resolution_m=0.05, vehicle=VEHICLE)
    assert row["simulated_min_range_m"] == pytest.approx(1.5)
    assert row["non_monotonic"] and row["violating_above_m"] == pytest.approx([1.6])

    calls = _fake(monkeypatch, lambda r: math.isfinite(r) and r < 5.0)  # even the conservative bound violates
    row = ex.find_min_detection_range(1.0, resolution_m=0.1, vehicle=VEHICLE)
    assert row["unlimited_safe"] is True and math.inf in calls
    assert row["simulated_min_range_m"] == pytest.approx(5.0)

    _fake(monkeypatch, lambda r: True)
    row = ex.find_min_detection_range(1.0, resolution_m=0.1, vehicle=VEHICLE)
    assert row["simulated_min_range_m"] is None and row["unlimited_safe"] is False and row["runs"] == 2
    with pytest.raises(ValueError):
        ex.find_min_detection_range(1.0, resolution_m=0.0, vehicle=VEHICLE)


def test_outputs_table_and_figure(monkeypatch, tmp_path):
    _fake(monkeypatch, lambda r: r < 1.2)
    rows = [ex.find_min_detection_range(v, resolution_m=0.1, vehicle=VEHICLE) for v in (2.0, 0.5)]
    files = ex.write_detection_range_outputs(tmp_path / "out", rows, resolution_m=0.1, workers=1, wall_s=3.0)
    with files[0].open() as stream:
        table = list(csv.DictReader(stream))
    assert [float(r["v_max_m_s"]) for r in table] == [0.5, 2.0]
    assert [float(r["simulated_min_range_m"]) for r in table] == pytest.approx([1.2, 1.2])
    assert float(table[1]["non_conservative_discrete_m"]) == pytest.approx(ex.swap_bounds(2.0)[
        "non_conservative_discrete_m"], rel=1e-5)
    data = json.loads(files[1].read_text())
    assert data["resolution_m"] == 0.1 and len(data["rows"]) == 2 and data["rows"][0]["evaluations"]
    assert files[2].read_bytes()[:4] == b"\x89PNG"
    text = ex.format_detection_table(data["rows"])
    assert "monotonic" in text and "1.20" in text


def test_a_failing_speed_is_reported_and_does_not_end_the_experiment(tmp_path, capsys):
    from flightstack.cli import main

    # v_max <= 0 fails inside the worker process, like a worker that dies: reported per speed, no traceback.
    result = ex.run_detection_range_experiment(tmp_path / "bad", speeds_m_s=(-1.0, 0.0), progress=False)
    assert result["rows"] == [] and result["files"] == []
    assert [f["v_max_m_s"] for f in result["failed"]] == [-1.0, 0.0]
    assert all(f["error"].startswith("ConfigError") for f in result["failed"])
    assert main(["experiment", "detection-range", "--out", str(tmp_path / "cli"), "--no-progress",
                 "--resolution", "-1"]) == 1
    assert "FAILED: ValueError" in capsys.readouterr().out


def test_a_range_just_above_the_safety_distance_violates_in_the_real_simulation():
    v_max = 2.0
    leg = ex.swap_leg_length_m(v_max, ex.swap_bounds(v_max)["conservative_discrete_m"])
    mission = ex.swap_mission(v_max, 0.85, leg_m=leg, vehicle=VEHICLE)
    ref = MinimumJerkReference(mission.vehicles[0].start_m, mission.vehicles[0].goal_m, peak_speed_m_s=v_max,
                               a_max_m_s2=ex.A_MAX_M_S2)
    mission = dataclasses.replace(mission, duration_s=0.5 * ref.leg_duration_s + 1.0)  # just past the crossing
    result = ex._simulate(mission)
    assert result["violations"] >= 1
    assert result["min_margin_m"] < 0.0


def test_lab_experiment_flies_each_setpoint_mode_and_tabulates_the_pairs(monkeypatch, tmp_path):
    """The wiring of ``flightstack experiment lab``: one ``fly`` per mode, judged from its summary (the flights
    themselves are covered by tests/test_fly.py)."""
    import flightstack.fly

    flown = []

    def fake_fly(config):
        assert config.lockstep and config.seed == 2
        flown.append((config.setpoint_mode, config.out_dir, config.mission_path))
        bad = config.setpoint_mode == "actuator"
        return {"violations": 1 if bad else 0, "collisions": 0, "all_legs_completed": True,
                "legs_completed": {"v0": 10, "v1": 10}, "legs_total": 10,
                "pairs": {"v0-v1": {"kind": "quadrotor", "required_m": 0.8, "min_distance_m": 0.9123,
                                    "min_margin_m": 0.1123, "violations": 0},
                          "v0-o1": {"kind": "obstacle", "required_m": 0.55, "min_distance_m": 0.5412,
                                    "min_margin_m": -0.0088, "violations": 1 if bad else 0}},
                "onboard": {"v0": {"achieved_rate_hz": 99.9, "loop_dt_ms": {"p99": 14.2},
                                   "latency_ms": {"median": 12.0, "p99": 30.5}, "exit_reason": "landed"}}}

    monkeypatch.setattr(flightstack.fly, "fly", fake_fly)
    result = ex.run_lab_experiment(tmp_path, setpoint_modes=("rate", "actuator"), lockstep=True, seed=2)
    assert [m for m, _, _ in flown] == ["rate", "actuator"]
    assert [d.name for _, d, _ in flown] == ["fly-rate", "fly-actuator"]
    assert all(p == ex.LAB_MISSION for _, _, p in flown)
    assert [f["ok"] for f in result["flights"]] == [True, False]
    text = (tmp_path / "lab_experiment.md").read_text()
    assert "## Setpoints: rate (ok)" in text and "## Setpoints: actuator (FAILED)" in text
    assert "| v0-o1 | obstacle | 0.55 | 0.541 | -0.009 | 1 |" in text
    assert "| v0 | 99.9 | 14.2 | 12.0 / 30.5 | landed |" in text
    saved = json.loads((tmp_path / "lab_experiment.json").read_text())
    assert saved["flights"][1]["violations"] == 1

    # Ctrl-C during a flight (fly lands everything and returns) ends the experiment: no further flight.
    flown.clear()
    monkeypatch.setattr(flightstack.fly, "fly", lambda config: {**fake_fly(config), "stop_reason": "interrupted"})
    result = ex.run_lab_experiment(tmp_path / "stopped", setpoint_modes=("rate", "actuator"), lockstep=True, seed=2)
    assert [m for m, _, _ in flown] == ["rate"] and len(result["flights"]) == 1
    assert (tmp_path / "stopped" / "lab_experiment.md").exists()

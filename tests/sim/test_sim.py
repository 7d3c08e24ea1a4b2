"""Tests of the batch simulation: safety and goal metrics, the physics world, plots and end-to-end runs."""

from __future__ import annotations

import csv
import dataclasses
import datetime
import json
import math
from pathlib import Path

import numpy as np
import pytest

from flightstack.config import ConfigError, MissionConfig, load_mission, mission_from_dict
from flightstack.model.quadrotor import hover_thrust_n
from flightstack.records import VEHICLE_COLUMNS
from flightstack.sim.metrics import EVENT_COLLISION, EVENT_VIOLATION, GoalMonitor, SafetyMonitor
from flightstack.sim.world import PAIR_KIND_OBSTACLE, PAIR_KIND_QUAD, World

REPO = Path(__file__).resolve().parents[2]
TWO_SWAP = REPO / "missions" / "two_swap.yaml"
RUN_FILES = ("summary.json", "vehicle_0.csv", "vehicle_1.csv", "ground_truth.csv", "distances.csv",
             "distances.png", "paths.png")


# --------------------------------------------------------------------------------------------------------------------
# SafetyMonitor


def _monitor(required=(0.8,), contact=(0.4,)) -> SafetyMonitor:
    names = [f"p{k}" for k in range(len(required))]
    return SafetyMonitor(names, required, contact, kinds=["quad"] * len(required))


def _feed(monitor: SafetyMonitor, series) -> None:
    series = np.asarray(series, dtype=float)
    monitor.update_series(0.1 * np.arange(len(series)), series.reshape(len(series), -1))


def test_a_crossing_counts_once_while_it_stays_below():
    monitor = _monitor()
    _feed(monitor, [1.5, 1.0, 0.79, 0.6, 0.6, 0.7, 0.75])
    assert monitor.violations == 1
    assert monitor.collisions == 0
    [event] = monitor.events
    assert event.kind == EVENT_VIOLATION
    assert event.pair == "p0"
    assert event.t_s == pytest.approx(0.2)
    assert event.distance_m == pytest.approx(0.79)
    assert event.threshold_m == pytest.approx(0.8)
    assert monitor.min_margin_m == pytest.approx(0.6 - 0.8)
    assert monitor.unsafe_now.tolist() == [True]


def test_a_reentry_counts_twice():
    monitor = _monitor()
    _feed(monitor, [1.0, 0.7, 0.85, 0.9, 0.7, 1.0])
    assert monitor.violations == 2
    assert [e.t_s for e in monitor.events] == pytest.approx([0.1, 0.4])
    assert monitor.pair_summary()["p0"]["violations"] == 2


def test_exactly_at_the_required_distance_is_safe():
    monitor = _monitor()
    _feed(monitor, [1.0, 0.8, 0.8, 1.0])
    assert monitor.violations == 0
    assert monitor.min_margin_m == pytest.approx(0.0)
    assert monitor.events == []


def test_touching_counts_a_collision_and_a_violation():
    monitor = _monitor()
    _feed(monitor, [1.0, 0.5, 0.39, 0.45, 0.3, 0.9])
    assert monitor.violations == 1
    assert monitor.collisions == 2
    kinds = [(e.kind, round(e.t_s, 6)) for e in monitor.events]
    assert kinds == [(EVENT_VIOLATION, 0.1), (EVENT_COLLISION, 0.2), (EVENT_COLLISION, 0.4)]
    assert monitor.min_distance_m[0] == pytest.approx(0.3)


def test_pairs_are_counted_separately_and_starting_unsafe_counts():
    monitor = _monitor(required=(0.8, 0.55), contact=(0.4, 0.35))
    _feed(monitor, [[0.7, 2.0], [0.7, 0.5], [0.9, 0.5], [0.9, 0.6]])
    assert monitor.violations == 2
    summary = monitor.pair_summary()
    assert summary["p0"]["violations"] == 1 and summary["p1"]["violations"] == 1
    assert summary["p0"]["min_margin_m"] == pytest.approx(-0.1)
    assert summary["p1"]["min_margin_m"] == pytest.approx(-0.05)
    assert summary["p0"]["t_min_s"] == pytest.approx(0.0)
    assert summary["p1"]["unsafe_s"] == pytest.approx(0.2)
    assert monitor.min_margin_m == pytest.approx(-0.1)
    np.testing.assert_allclose(monitor.margin_per_pair_m, [-0.1, -0.05])


def test_non_finite_distances_are_ignored_and_shapes_checked():
    monitor = _monitor()
    _feed(monitor, [1.0, math.nan, 0.7, math.nan, 0.7])
    assert monitor.violations == 1
    assert monitor.min_distance_m[0] == pytest.approx(0.7)
    with pytest.raises(ValueError, match="shape"):
        monitor.update(1.0, [1.0, 2.0])
    with pytest.raises(ValueError):
        SafetyMonitor(["a"], [0.8, 0.8], [0.4])


def test_no_pairs_gives_infinite_margin():
    monitor = SafetyMonitor([], [], [])
    monitor.update(0.0, [])
    assert monitor.violations == 0
    assert monitor.min_margin_m == math.inf


# --------------------------------------------------------------------------------------------------------------------
# GoalMonitor


def test_goal_counts_only_after_the_reference_ends():
    goals = GoalMonitor([[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]], [2.0, 0.0], 0.3, names=["a", "b"])
    goals.update(1.0, [[1.0, 0.0, 0.0], [5.0, 0.0, 0.0]])  # a is there, but its reference has not ended
    assert goals.goals_reached == 0
    goals.update(2.0, [[1.1, 0.0, 0.0], [5.0, 0.0, 0.0]])
    goals.update(3.0, [[1.0, 0.2, 0.0], [0.2, 0.0, 0.0]])
    assert goals.goals_reached == 2
    assert goals.all_at_goal
    assert goals.time_to_goal_s == pytest.approx([2.0, 3.0])


def test_goal_left_before_the_end_is_not_reached():
    goals = GoalMonitor([[0.0, 0.0, 0.0]], [0.0], 0.3)
    goals.update(1.0, [[0.1, 0.0, 0.0]])
    goals.update(2.0, [[0.5, 0.0, 0.0]])
    assert goals.goals_reached == 0
    assert goals.time_to_goal_s == [None]
    goals.update(3.0, [[0.0, 0.0, 0.0]])
    assert goals.time_to_goal_s == pytest.approx([1.0])  # the first time it got there
    with pytest.raises(ValueError):
        GoalMonitor([[0.0, 0.0, 0.0]], [0.0, 1.0], 0.3)


# --------------------------------------------------------------------------------------------------------------------
# World


def _mission(**changes) -> MissionConfig:
    data = {
        "name": "world_test",
        "duration_s": 5,
        "vehicle_file": "vehicles/voxl2_quad.yaml",
        "arena": {"min_m": [-5, -5, 0], "max_m": [5, 5, 4]},
        "plant_dt_s": 0.001,
        "vehicles": [
            {"id": 0, "start_m": [-2.0, 0.0, 1.5], "goal_m": [2.0, 0.0, 1.5]},
            {"id": 3, "start_m": [2.0, 1.0, 1.0], "goal_m": [-2.0, 1.0, 1.0], "yaw_rad": 0.5},
        ],
        "obstacles": [
            {"name": "still", "position_m": [0.0, -2.0, 1.5], "radius_m": 0.3},
            {"name": "mover", "position_m": [0.0, 3.0, 1.5], "radius_m": 0.2,
             "motion": {"kind": "constant_velocity", "velocity_m_s": [0.5, 0.0, 0.0]}},
            {"name": "waypointer", "radius_m": 0.15,
             "motion": {"kind": "waypoints", "waypoints": [[0.0, [-3.0, -3.0, 1.0]], [1.0, [-3.0, -2.0, 1.0]]]}},
        ],
    }
    data.update(changes)
    return mission_from_dict(data, base_dir=REPO)


def test_obstacles_follow_their_scripted_motion():
    mission = _mission()
    world = World(mission)
    pos, vel, radii = world.obstacle_states()
    np.testing.assert_allclose(pos, [[0.0, -2.0, 1.5], [0.0, 3.0, 1.5], [-3.0, -3.0, 1.0]])
    np.testing.assert_allclose(vel, [[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [0.0, 1.0, 0.0]])
    np.testing.assert_allclose(radii, [0.3, 0.2, 0.15])
    world.advance(0.5)
    assert world.time_s == pytest.approx(0.5)
    assert world.step_count == 500
    pos, vel, _ = world.obstacle_states()
    np.testing.assert_allclose(pos, [[0.0, -2.0, 1.5], [0.25, 3.0, 1.5], [-3.0, -2.5, 1.0]], atol=1e-12)
    for k, obstacle in enumerate(mission.obstacles):
        np.testing.assert_allclose(pos[k], obstacle.position_at(0.5))
        np.testing.assert_allclose(world.obstacle_positions(2.0)[k], obstacle.position_at(2.0))
    np.testing.assert_allclose(world.obstacle_states(1.5)[1][2], [0.0, 0.0, 0.0])  # after the last waypoint


def test_pairs_and_distances():
    mission = _mission()
    world = World(mission)
    pairs = world.pairs
    assert pairs.names == ("v0-v3", "v0-still", "v0-mover", "v0-waypointer", "v3-still", "v3-mover",
                           "v3-waypointer")
    assert pairs.kinds == (PAIR_KIND_QUAD,) + (PAIR_KIND_OBSTACLE,) * 6
    d_s, d_so = mission.controller.safety_distance_quad_m, mission.controller.safety_distance_obstacle_m
    np.testing.assert_allclose(pairs.required_m, [d_s + 0.4, d_so + 0.5, d_so + 0.4, d_so + 0.35, d_so + 0.5,
                                                  d_so + 0.4, d_so + 0.35])
    np.testing.assert_allclose(pairs.contact_m, [0.4, 0.5, 0.4, 0.35, 0.5, 0.4, 0.35])
    p = world.vehicle_states()[:, 0:3]
    o = world.obstacle_positions()
    expected = [np.linalg.norm(p[0] - p[1])] + [np.linalg.norm(p[i] - o[k]) for i in range(2) for k in range(3)]
    np.testing.assert_allclose(world.pair_distances(), expected)
    seen: list[tuple[float, np.ndarray]] = []
    world.add_step_listener(lambda t, d: seen.append((t, d.copy())))
    world.advance(0.01)
    assert len(seen) == 10
    assert seen[-1][0] == pytest.approx(0.01)
    np.testing.assert_allclose(seen[-1][1], world.pair_distances())
    assert seen[-1][1][2] > expected[2]  # the mover flies +x, away from v0 at x = -2
    monitor = SafetyMonitor.from_pairs(pairs)
    monitor.update(world.time_s, world.pair_distances())
    assert monitor.violations == 0


def test_hover_thrust_holds_altitude_for_one_second():
    mission = _mission()
    # A second, heavier airframe: the world integrates it in its own plant.
    heavy = dataclasses.replace(mission.vehicles[1].vehicle, mass_kg=1.3)
    mission = dataclasses.replace(mission, vehicles=(mission.vehicles[0],
                                                     dataclasses.replace(mission.vehicles[1], vehicle=heavy)))
    world = World(mission)
    start = world.vehicle_states()
    world.set_commands([[hover_thrust_n(e.vehicle)] * 4 for e in mission.vehicles])
    world.advance(1.0)
    end = world.vehicle_states()
    np.testing.assert_allclose(end[:, 0:3], start[:, 0:3], atol=1e-9)
    np.testing.assert_allclose(end[:, 3:6], 0.0, atol=1e-9)
    np.testing.assert_allclose(end[:, 6:10], start[:, 6:10], atol=1e-9)
    np.testing.assert_allclose(world.motor_thrusts(), [[2.4525] * 4, [1.3 * 9.81 / 4] * 4])
    np.testing.assert_allclose(world.vehicle_accelerations(), 0.0, atol=1e-9)
    # Without thrust it falls freely: z drops g t^2 / 2 (the motors spin down with their 30 ms lag).
    world.set_commands(np.zeros((2, 4)))
    world.advance(0.5)
    drop = end[:, 2] - world.vehicle_states()[:, 2]
    assert np.all(drop > 0.8) and np.all(drop < 0.5 * 9.81 * 0.25)


def test_world_interface_checks_and_others():
    mission = _mission()
    world = World(mission)
    with pytest.raises(ValueError, match="shape"):
        world.set_commands(np.zeros((3, 4)))
    with pytest.raises(ValueError, match="whole number"):
        world.advance(0.0005)
    with pytest.raises(ValueError, match="initial_states"):
        World(mission, initial_states=np.zeros((1, 13)))
    world.set_vehicle_command(1, [1.0, 2.0, 3.0, 4.0])
    np.testing.assert_allclose(world.commands()[1], [1.0, 2.0, 3.0, 4.0])
    others = world.others_for(1)
    assert [o.ident for o in others] == ["v0", "still", "mover", "waypointer"]
    assert [o.is_quadrotor for o in others] == [True, False, False, False]
    np.testing.assert_allclose(others[0].pos_enu_m, [-2.0, 0.0, 1.5])
    np.testing.assert_allclose(others[2].vel_enu_m_s, [0.5, 0.0, 0.0])
    assert others[1].radius_m == pytest.approx(0.3)
    assert world.advance_to(0.0105) == 10
    assert world.time_s == pytest.approx(0.01)
    assert world.advance_to(0.005) == 0


# --------------------------------------------------------------------------------------------------------------------
# Plots and helpers


def test_plots_from_arrays(tmp_path):
    from flightstack.sim.plots import plot_distances, plot_paths

    t = np.linspace(0.0, 4.0, 41)
    dist = np.stack([2.0 - np.sin(t), 1.0 + t, np.full_like(t, 0.9)], axis=1)
    out = plot_distances(tmp_path / "d" / "distances.png", t, dist, ["v0-v1", "v0-o", "v1-o"],
                         ["quad", "obstacle", "obstacle"], [0.8, 0.55, 0.55], leg_windows_s=[(0.0, 2.0), (3.0, 4.0)])
    assert out.is_file() and out.stat().st_size > 1000
    pos = np.stack([np.stack([t - 2, 0 * t, 1 + 0 * t], axis=1), np.stack([2 - t, 0.1 + 0 * t, 1 + 0 * t], axis=1)],
                   axis=1)
    out = plot_paths(tmp_path / "paths.png", pos, ["v0", "v1"], pos[0], pos[-1], np.tile([0.0, 1.0, 1.0], (41, 1, 1)),
                     [0.3], obstacle_names=["o"], arena_min_m=[-3, -3, 0], arena_max_m=[3, 3, 3])
    assert out.is_file()
    out = plot_paths(tmp_path / "paths_empty.png", pos, ["v0", "v1"], pos[0], pos[-1], np.zeros((41, 0, 3)), [])
    assert out.is_file()


def test_controller_overrides_and_run_dir(tmp_path):
    from flightstack.sim.run import apply_controller_overrides, default_run_dir

    mission = load_mission(TWO_SWAP)
    changed = apply_controller_overrides(mission, {"ecbf": False, "detection_range_quad_m": 2.5,
                                                   "weights": {"thrust": 1.0}})
    assert changed.controller.ecbf is False
    assert changed.controller.detection_range_quad_m == 2.5
    assert changed.controller.detection_range_quad_spec == "2.5"
    assert changed.controller.weights.thrust == 1.0
    assert apply_controller_overrides(mission, None) is mission
    # An auto range follows the settings it depends on.
    faster = apply_controller_overrides(mission, {"v_max_m_s": 2.0})
    assert faster.controller.detection_range_quad_m > mission.controller.detection_range_quad_m
    with pytest.raises(ConfigError, match="unknown controller override"):
        apply_controller_overrides(mission, {"ecbff": False})
    with pytest.raises(ConfigError, match=r"controller\.alpha1"):
        apply_controller_overrides(mission, {"alpha1": -1.0})
    now = datetime.datetime(2026, 1, 2, 3, 4, 5)
    first = default_run_dir(mission, root=tmp_path, now=now)
    assert first == tmp_path / "sim-two_swap-20260102-030405"
    first.mkdir()
    assert default_run_dir(mission, root=tmp_path, now=now) == tmp_path / "sim-two_swap-20260102-030405-2"


def test_seeds_perturb_the_starts_by_a_millimetre():
    from flightstack.sim.run import _initial_states

    mission = load_mission(TWO_SWAP)
    a = _initial_states(mission, np.random.default_rng(0), 1e-3)
    b = _initial_states(mission, np.random.default_rng(1), 1e-3)
    nominal = np.array([e.start_m for e in mission.vehicles])
    np.testing.assert_allclose(np.linalg.norm(a[:, 0:3] - nominal, axis=1), 1e-3)
    assert not np.allclose(a, b)
    np.testing.assert_allclose(_initial_states(mission, np.random.default_rng(0), 0.0)[:, 0:3], nominal)


# --------------------------------------------------------------------------------------------------------------------
# End to end


@pytest.fixture(scope="module")
def swap_run(tmp_path_factory):
    from flightstack.sim.run import run_simulation

    out = tmp_path_factory.mktemp("sim") / "two_swap"
    summary = run_simulation(load_mission(TWO_SWAP), out_dir=out, seed=0, progress=False)
    return summary, out


@pytest.mark.slow
def test_two_swap_is_safe_and_reaches_both_goals(swap_run):
    summary, _ = swap_run
    numbers = {key: summary[key] for key in ("violations", "collisions", "min_margin_m", "goals_reached",
                                             "infeasible_steps", "status_counts", "solve_ms", "left_arena")}
    assert summary["violations"] == 0, numbers
    assert summary["collisions"] == 0, numbers
    assert summary["goals_reached"] == 2, numbers
    assert summary["min_margin_m"] >= 0.0, numbers
    assert all(t is not None for t in summary["time_to_goal_s"]), numbers


@pytest.mark.slow
def test_run_folder_has_every_file(swap_run):
    summary, out = swap_run
    for name in RUN_FILES:
        assert (out / name).is_file(), name
    on_disk = json.loads((out / "summary.json").read_text())
    for key in ("mission", "seed", "duration_s", "violations", "collisions", "min_margin_m", "goals_reached",
                "vehicles", "time_to_goal_s", "solve_ms", "infeasible_steps", "status_counts", "events", "wall_s",
                "realtime_factor"):
        assert key in on_disk, key
    assert on_disk["mission"] == "two_swap"
    assert on_disk["vehicles"] == 2
    assert len(on_disk["time_to_goal_s"]) == 2
    assert set(on_disk["solve_ms"]) == {"median", "p95", "max"}
    assert sum(on_disk["status_counts"].values()) == on_disk["control_steps"]
    assert summary["run_dir"] == str(out)
    with (out / "vehicle_0.csv").open() as stream:
        reader = csv.DictReader(stream)
        rows = list(reader)
    assert tuple(reader.fieldnames or ()) == VEHICLE_COLUMNS  # the onboard process's table
    assert all(r["health"] == "" and r["latency_ms"] == "" for r in rows)  # what a simulation does not measure
    assert len(rows) == on_disk["control_steps"] // 2
    assert {"t_s", "pos_x_m", "q_w", "ref_pos_x_m", "ref_vel_x_m_s", "thrust_3_n", "solve_ms", "status",
            "sqp_iterations", "n_constraints", "min_h_m2", "min_g", "neighbours"} <= set(rows[0])
    assert float(rows[1]["t_s"]) == pytest.approx(0.01)
    assert any(row["neighbours"] == "v1" for row in rows)  # the other vehicle comes into detection range
    with (out / "ground_truth.csv").open() as stream:
        truth = list(csv.reader(stream))
    assert truth[0][:7] == ["t_s", "v0_pos_x_m", "v0_pos_y_m", "v0_pos_z_m", "v0_vel_x_m_s", "v0_vel_y_m_s",
                            "v0_vel_z_m_s"]
    assert len(truth) - 1 == len(rows) + 1  # every control tick and the final state
    assert float(truth[-1][0]) == pytest.approx(on_disk["duration_s"])


@pytest.mark.slow
def test_without_the_barrier_the_swap_violates_the_safety_distance(tmp_path):
    """The safety of the swap comes from the ECBF: the same mission with ``controller.ecbf = False`` is unsafe."""
    from flightstack.sim.run import run_simulation

    mission = load_mission(TWO_SWAP)
    unsafe = dataclasses.replace(mission, controller=dataclasses.replace(mission.controller, ecbf=False))
    # The references cross at mid-leg, 3.75 s.
    summary = run_simulation(unsafe, out_dir=tmp_path / "no_ecbf", duration_s=5.0, progress=False, plots=False)
    assert summary["controller"]["ecbf"] is False
    assert summary["violations"] >= 1, {key: summary[key] for key in ("violations", "collisions", "min_margin_m")}
    assert summary["events"][0]["pair"] == "v0-v1"
    assert summary["min_margin_m"] < 0.0


def test_cli_sim_writes_a_run_folder(tmp_path, capsys):
    from flightstack.cli import main

    out = tmp_path / "cli_run"
    status = main(["sim", str(TWO_SWAP), "--out", str(out), "--duration", "0.5", "--no-progress", "--seed", "3"])
    assert status == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["seed"] == 3
    assert printed["duration_s"] == pytest.approx(0.5)
    for name in RUN_FILES:
        assert (out / name).is_file(), name


@pytest.mark.parametrize("deadlock", ["detect", "off"])
def test_the_wall_deadlocks_without_detection_and_is_passed_with_it(tmp_path, deadlock):
    """``missions/wall.yaml``: a wall across the whole arena height. Only ``deadlock: detect`` gets round it."""
    from flightstack.sim.run import run_simulation

    mission = load_mission(REPO / "missions" / "wall.yaml")
    assert mission.controller.deadlock == "detect"
    mission = dataclasses.replace(mission, controller=dataclasses.replace(mission.controller, deadlock=deadlock))
    summary = run_simulation(mission, out_dir=tmp_path / deadlock, progress=False, plots=False)
    facts = {key: summary[key] for key in ("violations", "goals_reached", "detour_steps", "time_to_goal_s")}
    assert summary["violations"] == 0 and summary["collisions"] == 0, facts
    if deadlock == "detect":
        assert summary["goals_reached"] == 1 and summary["detour_steps"] > 0, facts
    else:
        assert summary["goals_reached"] == 0 and summary["detour_steps"] == 0, facts


def test_a_series_of_distance_samples_counts_like_the_samples_one_by_one():
    """SafetyMonitor.update_series (the emulator feeds a batch of plant steps at once) against update per sample:
    the same violations, collisions, events in the same order, unsafe times and minima."""
    from flightstack.sim.metrics import SafetyMonitor

    rng = np.random.default_rng(7)
    names = [f"p{k}" for k in range(4)]
    one, series = SafetyMonitor(names, [1.0] * 4, [0.4] * 4), SafetyMonitor(names, [1.0] * 4, [0.4] * 4)
    t = 0.0
    for batch in range(40):
        times = t + 0.001 * np.arange(1, 6)
        t = float(times[-1])
        dist = rng.uniform(0.3, 1.6, (5, 4)) if batch % 3 else rng.uniform(1.1, 2.0, (5, 4))
        if batch == 7:
            dist[2, 1] = np.nan  # a non-finite sample keeps the pair's state
        for time_s, row in zip(times, dist, strict=True):
            one.update(time_s, row)
        series.update_series(times, dist)
    assert one.violations > 10 and one.collisions > 3
    assert (series.violations, series.collisions, series.samples) == (one.violations, one.collisions, one.samples)
    assert [e.as_dict() for e in series.events] == [e.as_dict() for e in one.events]
    for name in names:
        assert series.pair_summary()[name]["unsafe_s"] == pytest.approx(one.pair_summary()[name]["unsafe_s"])
    np.testing.assert_array_equal(series.min_distance_m, one.min_distance_m)
    np.testing.assert_array_equal(series.min_distance_t_s, one.min_distance_t_s)

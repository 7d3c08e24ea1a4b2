"""Tests of flightstack.config: shipped files load, values are validated, errors name file, key path and value."""

from __future__ import annotations

import copy
import dataclasses
import math
import pickle
import shutil
import types
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

import flightstack.bounds
from flightstack.config import (
    MAX_FILE_BYTES,
    ConfigError,
    ControllerConfig,
    MissionConfig,
    ObstacleConfig,
    ObstacleMotion,
    VehicleConfig,
    load_mission,
    load_vehicle,
    mission_from_dict,
    vehicle_from_dict,
    write_mission,
)

REPO = Path(__file__).resolve().parents[2]
MISSIONS = REPO / "missions"
DEFAULT_VEHICLE = REPO / "vehicles" / "voxl2_quad.yaml"
#: name -> number of vehicles
SHIPPED_MISSIONS = {"two_swap": 2, "paper_real_world": 3, "crowded": 10, "intruder": 1, "lab_demo": 3, "faults_pass": 2,
                    "faults_close": 2, "wall": 1}


def _leg_duration_s(length_m: float, v_m_s: float, a_m_s2: float) -> float:
    """Minimum-jerk leg duration that respects both the peak speed and the peak acceleration."""
    return max(1.875 * length_m / v_m_s, math.sqrt(5.7735 * length_m / a_m_s2))


def _mission_dict() -> dict[str, Any]:
    """A valid two-vehicle mission with one obstacle; detection ranges numeric so no bounds module is needed."""
    return {
        "name": "test",
        "duration_s": 10,
        "vehicle_file": "quad.yaml",
        "arena": {"min_m": [-5, -5, 0], "max_m": [5, 5, 4]},
        "controller": {"detection_range_quad_m": 4.0, "detection_range_obstacle_m": "inf"},
        "vehicles": [
            {"id": 0, "start_m": [-3, 0, 1.5], "goal_m": [3, 0, 1.5]},
            {"id": 1, "start_m": [3, 1, 1.5], "goal_m": [-3, 1, 1.5]},
        ],
        "obstacles": [{"name": "o1", "position_m": [0, -2, 1.5], "radius_m": 0.3}],
    }


@pytest.fixture()
def folder(tmp_path: Path) -> Path:
    """A temporary folder holding a copy of the default vehicle as ``quad.yaml``."""
    shutil.copy(DEFAULT_VEHICLE, tmp_path / "quad.yaml")
    return tmp_path


def _write(folder: Path, data: Any, name: str = "mission.yaml") -> Path:
    path = folder / name
    path.write_text(data if isinstance(data, str) else yaml.safe_dump(data, sort_keys=False))
    return path


def _mission_error(folder: Path, data: Any) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        load_mission(_write(folder, data))
    return info.value


def _vehicle_error(folder: Path, changes: dict[str, Any]) -> ConfigError:
    data = {**yaml.safe_load(DEFAULT_VEHICLE.read_text()), **changes}
    with pytest.raises(ConfigError) as info:
        load_vehicle(_write(folder, data, "vehicle.yaml"))
    return info.value


# --------------------------------------------------------------------------------------------------------------------
# Shipped files


def test_default_vehicle_values() -> None:
    vehicle = load_vehicle(DEFAULT_VEHICLE)
    assert vehicle.name == "voxl2_quad"
    assert vehicle.mass_kg == 1.0
    assert vehicle.inertia_kg_m2 == (0.005, 0.005, 0.009)
    assert isinstance(vehicle.inertia_kg_m2, tuple)
    assert vehicle.arm_length_m == 0.15
    assert (vehicle.motor_thrust_min_n, vehicle.motor_thrust_max_n) == (0.0, 6.13)
    assert 4 * vehicle.motor_thrust_max_n / (vehicle.mass_kg * 9.81) == pytest.approx(2.5, abs=0.01)
    assert vehicle.yaw_torque_coefficient_m == 0.013
    assert vehicle.motor_time_constant_s == 0.03
    assert vehicle.radius_m == 0.2
    assert vehicle.max_body_rate_rad_s == 6.0
    assert vehicle.thrust_model_factor == 0.3
    assert vehicle.max_tilt_rad == 0.7
    assert vehicle.source == DEFAULT_VEHICLE
    assert isinstance(vehicle.mass_kg, float)


def test_every_shipped_mission_is_tested() -> None:
    assert {p.stem for p in MISSIONS.glob("*.yaml")} == set(SHIPPED_MISSIONS)


@pytest.mark.parametrize("name", sorted(SHIPPED_MISSIONS))
def test_shipped_mission_loads(name: str) -> None:
    path = MISSIONS / f"{name}.yaml"
    mission = load_mission(path)
    assert mission.name == name
    assert mission.source == path
    assert mission.n_vehicles == SHIPPED_MISSIONS[name]
    for entry in mission.vehicles:
        assert entry.vehicle.source.resolve() == DEFAULT_VEHICLE.resolve()
        assert mission.vehicle_by_id(entry.id) is entry
    controller = mission.controller
    assert math.isfinite(controller.detection_range_quad_m)
    assert math.isfinite(controller.detection_range_obstacle_m)
    # Long enough for every leg of the reference, with its hovers.
    legs = mission.reference.legs
    for entry in mission.vehicles:
        leg_s = _leg_duration_s(math.dist(entry.start_m, entry.goal_m), mission.peak_speed_m_s, controller.a_max_m_s2)
        assert mission.duration_s >= legs * leg_s + (legs - 1) * mission.reference.hover_s


def test_two_swap_layout() -> None:
    mission = load_mission(MISSIONS / "two_swap.yaml")
    a, b = mission.vehicles
    # Head-on along x over 6 m; each keeps its side of the 0.1 m lateral offset (swapping the goals exactly would
    # put both on the same line and make the offset meaningless).
    assert (a.start_m, a.goal_m) == ((-3.0, 0.05, 1.5), (3.0, 0.05, 1.5))
    assert (b.start_m, b.goal_m) == ((3.0, -0.05, 1.5), (-3.0, -0.05, 1.5))
    assert mission.controller.v_max_m_s == 1.5 and mission.peak_speed_m_s == 1.5
    assert mission.reference.legs == 1 and mission.duration_s == 30
    assert mission.obstacles == ()
    assert mission.arena.min_m == (-5.0, -5.0, 0.0) and mission.arena.max_m == (5.0, 5.0, 4.0)
    assert mission.controller.detection_range_quad_spec == "auto"


def test_paper_real_world_layout() -> None:
    mission = load_mission(MISSIONS / "paper_real_world.yaml")
    controller = mission.controller
    assert controller.detection_range_quad_m == 3.9 and controller.detection_range_quad_spec == "3.9"
    assert controller.detection_range_obstacle_m == 1.85 and controller.detection_range_obstacle_spec == "1.85"
    assert mission.reference.legs == 10 and mission.reference.hover_s == 2.0
    assert mission.arena.min_m == (-5.0, -3.0, 0.0) and mission.arena.max_m == (5.0, 3.0, 4.0)
    assert len(mission.obstacles) == 3
    assert all(o.radius_m == 0.15 and o.motion.kind == "static" for o in mission.obstacles)
    centre = np.array([0.0, 0.0, 1.5])
    for obstacle in mission.obstacles:
        assert np.linalg.norm(obstacle.position_at(0.0) - centre) < 1.0
    # Each straight path passes close to the obstacles (within 1 m) without running through any of them.
    for entry in mission.vehicles:
        start, goal = np.array(entry.start_m), np.array(entry.goal_m)
        s = np.linspace(0.0, 1.0, 2001)[:, None]
        line = start + s * (goal - start)
        gaps = [np.min(np.linalg.norm(line - o.position_at(0.0), axis=1)) for o in mission.obstacles]
        assert min(gaps) < 1.0
        assert min(gaps) > 0.15 + entry.vehicle.radius_m
    # The three paths cross near the centre: pairwise closest approaches (in the plane) within 1 m of it.
    lines = [(np.array(e.start_m[:2]), np.array(e.goal_m[:2])) for e in mission.vehicles]
    for i in range(3):
        for j in range(i + 1, 3):
            (p, q), (r, t) = lines[i], lines[j]
            u, w = np.linalg.solve(np.column_stack([q - p, r - t]), r - p)
            assert 0.0 < u < 1.0 and 0.0 < w < 1.0
            assert np.linalg.norm(p + u * (q - p)) < 1.0


def test_intruder_meets_the_reference_at_mid_leg() -> None:
    mission = load_mission(MISSIONS / "intruder.yaml")
    (entry,) = mission.vehicles
    (intruder,) = mission.obstacles
    assert entry.start_m == (-4.0, 0.0, 1.5) and entry.goal_m == (4.0, 0.0, 1.5)
    assert intruder.radius_m == 0.2 and intruder.motion.kind == "constant_velocity"
    np.testing.assert_allclose(intruder.velocity_at(0.0), [0.0, 1.0, 0.0])
    t_mid = mission.reference.start_delay_s + _leg_duration_s(8.0, mission.peak_speed_m_s,
                                                              mission.controller.a_max_m_s2) / 2.0
    assert t_mid == pytest.approx(5.0)
    np.testing.assert_allclose(intruder.position_at(t_mid), [0.0, 0.0, 1.5], atol=1e-12)
    assert mission.duration_s == 20


def test_crowded_layout() -> None:
    mission = load_mission(MISSIONS / "crowded.yaml")
    assert mission.n_vehicles == 10 and len(mission.obstacles) == 10
    assert mission.duration_s == 60
    assert mission.arena.min_m == (-10.0, -10.0, 0.0) and mission.arena.max_m == (10.0, 10.0, 3.0)
    low, high = np.array([-8, -8, 0.5]), np.array([8, 8, 2])
    points = [p for e in mission.vehicles for p in (e.start_m, e.goal_m)] + [o.position_m for o in mission.obstacles]
    assert all(np.all(low <= p) and np.all(p <= high) for p in map(np.array, points))
    assert all(0.1 <= o.radius_m <= 1.0 and o.motion.kind == "static" for o in mission.obstacles)
    assert mission.controller.detection_range_quad_spec == "auto"
    assert mission.controller.detection_range_obstacle_spec == "auto"


# --------------------------------------------------------------------------------------------------------------------
# Detection ranges


def test_auto_resolves_to_more_than_the_required_distance(folder: Path) -> None:
    data = _mission_dict()
    data["controller"] = {"detection_range_quad_m": "auto"}  # obstacle range left out: auto too
    mission = load_mission(_write(folder, data))
    controller = mission.controller
    assert controller.detection_range_quad_spec == "auto" and controller.detection_range_obstacle_spec == "auto"
    assert controller.detection_range_quad_m > 0.4 + 2 * 0.2
    assert controller.detection_range_obstacle_m > 0.2 + 0.2 + 0.3
    # The paper's discrete non-conservative quadrotor bound, 3.60 + 2 dt v_max = 3.9 m (printed rounded).
    assert controller.detection_range_quad_m == pytest.approx(3.9, abs=0.01)


def test_auto_passes_the_papers_worst_case(folder: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[dict[str, float]] = []

    def fake_bounds(**kwargs: float) -> types.SimpleNamespace:
        calls.append(kwargs)
        return types.SimpleNamespace(non_conservative_discrete_m=10 * kwargs["required_distance_m"])

    monkeypatch.setattr(flightstack.bounds, "detection_range_bounds", fake_bounds)
    data = _mission_dict()
    data["controller"] = {"v_max_m_s": 1.2, "a_max_m_s2": 2.5, "dt_s": 0.05, "detection_range_quad_m": "auto",
                          "detection_range_obstacle_m": "auto"}
    data["obstacles"].append({"name": "o2", "position_m": [0, 3, 1.5], "radius_m": 0.5})
    mission = load_mission(_write(folder, data))
    quad, obstacle = calls
    common = {"alpha1": 36.0, "alpha2": 22.0, "a_max_m_s2": 2.5, "dt_s": 0.05}
    assert quad == {**common, "v_rel_max_m_s": 2.4, "required_distance_m": pytest.approx(0.4 + 2 * 0.2)}
    assert obstacle == {**common, "v_rel_max_m_s": 1.2, "required_distance_m": pytest.approx(0.2 + 0.2 + 0.5)}
    assert mission.controller.detection_range_quad_m == pytest.approx(8.0)
    assert mission.controller.detection_range_obstacle_m == pytest.approx(9.0)


@pytest.mark.parametrize(("written", "spec"), [("inf", "inf"), (".inf", "inf"), ("INF", "inf")])
def test_inf_detection_range(folder: Path, written: str, spec: str) -> None:
    text = _write(folder, _mission_dict()).read_text().replace("detection_range_quad_m: 4.0",
                                                               f"detection_range_quad_m: {written}")
    mission = load_mission(_write(folder, text))
    assert mission.controller.detection_range_quad_m == math.inf
    assert mission.controller.detection_range_quad_spec == spec
    assert mission.controller.detection_range_obstacle_m == math.inf  # written as the string 'inf'
    assert mission.controller.detection_range_obstacle_spec == "inf"


def test_numeric_detection_range_keeps_its_text(folder: Path) -> None:
    mission = load_mission(_write(folder, _mission_dict()))
    assert mission.controller.detection_range_quad_m == 4.0
    assert mission.controller.detection_range_quad_spec == "4"


def test_bad_detection_range(folder: Path) -> None:
    data = _mission_dict()
    data["controller"]["detection_range_obstacle_m"] = "far"
    err = _mission_error(folder, data)
    assert err.key_path == "controller.detection_range_obstacle_m"
    assert "'far'" in str(err) and "auto" in str(err) and "inf" in str(err)
    data["controller"]["detection_range_obstacle_m"] = 0
    assert "out of range" in str(_mission_error(folder, data))


# --------------------------------------------------------------------------------------------------------------------
# Errors: each names the file, the key path, the value and what is allowed


def test_valid_base_mission_loads(folder: Path) -> None:
    mission = load_mission(_write(folder, _mission_dict()))
    assert mission.n_vehicles == 2
    assert mission.vehicles[0].vehicle is mission.vehicles[1].vehicle  # one vehicle file, loaded once


def test_unknown_key_suggests_the_right_one(folder: Path) -> None:
    data = _mission_dict()
    data["controller"]["horizn_s"] = 1.0
    err = _mission_error(folder, data)
    assert err.file is not None and err.file.name == "mission.yaml"
    assert err.key_path == "controller.horizn_s"
    text = str(err)
    assert text.startswith(f"{folder / 'mission.yaml'}: controller.horizn_s: unknown key")
    assert "did you mean 'horizon_s'?" in text
    assert "dt_s" in text  # the allowed keys are listed


def test_unknown_key_in_a_list_entry(folder: Path) -> None:
    data = _mission_dict()
    data["vehicles"][1]["goal"] = [0, 0, 1]
    err = _mission_error(folder, data)
    assert err.key_path == "vehicles[1].goal"
    assert "did you mean 'goal_m'?" in str(err) and "vehicle_file" in str(err)


def test_unknown_key_in_a_vehicle_file(folder: Path) -> None:
    err = _vehicle_error(folder, {"mas_kg": 1.0})
    assert "vehicle.yaml: mas_kg: unknown key" in str(err)
    assert "did you mean 'mass_kg'?" in str(err)


def test_missing_required_key(folder: Path) -> None:
    data = _mission_dict()
    del data["duration_s"]
    err = _mission_error(folder, data)
    assert err.key_path == "duration_s" and "missing required key" in str(err) and "mission.yaml" in str(err)


def test_wrong_type(folder: Path) -> None:
    data = _mission_dict()
    data["controller"]["dt_s"] = "fast"
    err = _mission_error(folder, data)
    assert err.key_path == "controller.dt_s"
    assert "wrong type" in str(err) and "got 'fast'" in str(err) and "a finite number > 0" in str(err)


def test_number_written_as_text_gets_a_hint(folder: Path) -> None:
    text = _write(folder, _mission_dict()).read_text().replace("duration_s: 10", "duration_s: 1e1")
    err = _mission_error(folder, text)
    assert err.key_path == "duration_s" and "1.0e1" in str(err)


def test_bare_off_is_the_word_not_a_boolean(folder: Path) -> None:
    text = _write(folder, _mission_dict()).read_text().replace("controller:\n", "controller:\n  deadlock: off\n")
    assert load_mission(_write(folder, text)).controller.deadlock == "off"
    text = text.replace("deadlock: off", "relative_velocity: yes")
    err = _mission_error(folder, text)
    assert err.key_path == "controller.relative_velocity" and "quote it" in str(err)


def test_a_mission_without_switches_flies_the_default_profile_and_one_key_gives_the_papers(folder: Path) -> None:
    from flightstack.config import CONTROLLER_PROFILES
    from flightstack.sim.run import apply_controller_overrides

    default = load_mission(_write(folder, _mission_dict()))
    governed = {key: getattr(default.controller, key) for key in CONTROLLER_PROFILES["paper"]}
    assert default.controller.profile == "default"
    assert governed == {"relative_velocity": "exact", "deadlock": "detect", "barrier_margin_m": 0.05,
                        "ecbf_first_node": False, "acceleration_limit": False}
    text = _write(folder, _mission_dict()).read_text().replace("controller:\n", "controller:\n  profile: paper\n")
    paper = load_mission(_write(folder, text)).controller
    assert {key: getattr(paper, key) for key in governed} == dict(CONTROLLER_PROFILES["paper"])
    assert paper.relative_velocity == "conservative" and paper.deadlock == "off" and paper.barrier_margin_m == 0.0
    assert paper.acceleration_limit
    # A key the mission sets itself wins over its profile.
    mixed = load_mission(_write(folder, text.replace("profile: paper\n", "profile: paper\n  deadlock: detect\n")))
    assert mixed.controller.deadlock == "detect" and mixed.controller.relative_velocity == "conservative"
    # An override of the profile resets what the profile governs (campaign --set profile=paper).
    over = apply_controller_overrides(default, {"profile": "paper"}).controller
    assert {key: getattr(over, key) for key in governed} == dict(CONTROLLER_PROFILES["paper"])
    back = apply_controller_overrides(dataclasses.replace(default, controller=paper), {"profile": "default"})
    assert back.controller.barrier_margin_m == 0.05 and back.controller.relative_velocity == "exact"
    err = _mission_error(folder, text.replace("profile: paper", "profile: papr"))
    assert err.key_path == "controller.profile" and "did you mean 'paper'" in str(err)


def test_bool_is_not_a_number(folder: Path) -> None:
    err = _vehicle_error(folder, {"mass_kg": True})
    assert "vehicle.yaml: mass_kg:" in str(err) and "true/false is not a number" in str(err)
    data = _mission_dict()
    data["vehicles"][0]["id"] = False
    assert _mission_error(folder, data).key_path == "vehicles[0].id"


def test_list_of_the_wrong_length(folder: Path) -> None:
    data = _mission_dict()
    data["vehicles"][1]["start_m"] = [3, 1]
    err = _mission_error(folder, data)
    assert err.key_path == "vehicles[1].start_m" and "wrong length" in str(err) and "[3, 1]" in str(err)


def test_non_finite_number(folder: Path) -> None:
    text = _write(folder, _mission_dict()).read_text().replace("duration_s: 10", "duration_s: .nan")
    err = _mission_error(folder, text)
    assert err.key_path == "duration_s" and "not a finite number" in str(err)


def test_negative_obstacle_radius(folder: Path) -> None:
    data = _mission_dict()
    data["obstacles"][0]["radius_m"] = -0.3
    err = _mission_error(folder, data)
    assert err.key_path == "obstacles[0].radius_m"
    assert "out of range, got -0.3" in str(err) and "> 0" in str(err)


def test_negative_vehicle_radius_and_mass(folder: Path) -> None:
    err = _vehicle_error(folder, {"radius_m": -0.2})
    assert "vehicle.yaml: radius_m: out of range, got -0.2" in str(err)
    assert _vehicle_error(folder, {"mass_kg": 0}).key_path == "mass_kg"


def test_vehicle_that_cannot_hover(folder: Path) -> None:
    err = _vehicle_error(folder, {"mass_kg": 3.0})
    assert err.key_path == "motor_thrust_max_n" and "cannot hover" in str(err)


def test_error_in_a_vehicle_file_names_it_and_the_mission_key(folder: Path) -> None:
    _vehicle_error(folder, {"radius_m": -0.2})  # writes the bad vehicle.yaml
    data = _mission_dict()
    data["vehicles"][1]["vehicle_file"] = "vehicle.yaml"
    err = _mission_error(folder, data)
    assert err.file == folder / "vehicle.yaml" and err.key_path == "radius_m"
    assert "mission.yaml: vehicles[1].vehicle_file" in str(err)


def test_start_inside_an_obstacle(folder: Path) -> None:
    data = _mission_dict()
    data["vehicles"][1]["start_m"] = [0.3, -2, 1.5]  # 0.3 m from the centre of o1 (needs 0.3 + 0.2 + 0.2)
    err = _mission_error(folder, data)
    assert err.key_path == "vehicles[1].start_m"
    text = str(err)
    assert "mission.yaml" in text and "inside obstacle 'o1'" in text
    assert "0.3 m from its centre" in text and "at least 0.7 m" in text


def test_goal_inside_an_obstacle(folder: Path) -> None:
    data = _mission_dict()
    data["vehicles"][0]["goal_m"] = [0, -1.4, 1.5]
    err = _mission_error(folder, data)
    assert err.key_path == "vehicles[0].goal_m" and "0.6 m from its centre" in str(err)


@pytest.mark.parametrize("key", ["start_m", "goal_m"])
def test_vehicles_too_close(folder: Path, key: str) -> None:
    data = _mission_dict()
    data["vehicles"][1][key] = [data["vehicles"][0][key][0], 0.5, 1.5]
    err = _mission_error(folder, data)
    assert err.key_path == f"vehicles[1].{key}"
    assert f"0.5 m from vehicles[0].{key}" in str(err) and "at least 0.8 m" in str(err)


def test_start_outside_the_arena(folder: Path) -> None:
    data = _mission_dict()
    data["vehicles"][0]["start_m"] = [-6, 0, 1.5]
    err = _mission_error(folder, data)
    assert err.key_path == "vehicles[0].start_m" and "outside the arena" in str(err)


def test_missing_vehicle_file(folder: Path) -> None:
    data = _mission_dict()
    data["vehicles"][1]["vehicle_file"] = "vehicles/nope.yaml"
    err = _mission_error(folder, data)
    assert err.key_path == "vehicles[1].vehicle_file"
    assert err.file == folder / "mission.yaml"
    assert str((folder / "vehicles" / "nope.yaml").resolve()) in str(err)


def test_missing_default_vehicle_file(folder: Path) -> None:
    data = _mission_dict()
    data["vehicle_file"] = "other.yaml"
    err = _mission_error(folder, data)
    assert err.key_path == "vehicle_file" and "not found" in str(err)


def test_duplicate_ids(folder: Path) -> None:
    data = _mission_dict()
    data["vehicles"][1]["id"] = 0
    err = _mission_error(folder, data)
    assert err.key_path == "vehicles[1].id"
    assert "duplicate id (also vehicles[0]), got 0" in str(err) and "mission.yaml" in str(err)


def test_yaml_syntax_error(folder: Path) -> None:
    err = _mission_error(folder, "name: test\nduration_s: 10\n  arena: [1, 2\n")
    assert str(err).startswith(f"{folder / 'mission.yaml'}: YAML syntax error at line 3, column ")


def test_python_object_tag_is_refused(folder: Path) -> None:
    err = _mission_error(folder, "name: !!python/object:collections.OrderedDict {}\nduration_s: 10\n")
    assert "mission.yaml" in str(err)
    assert "YAML tag not allowed at line 1" in str(err) and "python/object" in str(err)


def test_duplicate_yaml_key(folder: Path) -> None:
    text = _write(folder, _mission_dict()).read_text() + "duration_s: 12\n"
    err = _mission_error(folder, text)
    assert err.key_path == "duration_s" and "duplicate key" in str(err)


def test_file_too_large(folder: Path) -> None:
    text = _write(folder, _mission_dict()).read_text() + "#" * MAX_FILE_BYTES + "\n"
    err = _mission_error(folder, text)
    assert "mission.yaml: file too large" in str(err) and "1 MiB" in str(err)


@pytest.mark.parametrize(("text", "problem"), [("", "empty"), ("- 1\n- 2\n", "not a mapping")])
def test_file_that_is_not_a_mapping(folder: Path, text: str, problem: str) -> None:
    assert problem in str(_mission_error(folder, text))


def test_missing_mission_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"nothing\.yaml: file not found"):
        load_mission(tmp_path / "nothing.yaml")


def test_horizon_not_a_multiple_of_dt(folder: Path) -> None:
    data = _mission_dict()
    data["controller"]["dt_s"] = 0.3
    err = _mission_error(folder, data)
    assert err.key_path == "controller.dt_s" and "not a whole number of dt_s steps, got 0.3" in str(err)


def test_alpha_pair_with_complex_roots(folder: Path) -> None:
    data = _mission_dict()
    data["controller"].update(alpha1=36, alpha2=10)
    err = _mission_error(folder, data)
    assert err.key_path == "controller.alpha2"
    assert "complex roots" in str(err) and "alpha2 >= 2 sqrt(alpha1) = 12" in str(err)


def test_plant_step_must_divide_the_control_period(folder: Path) -> None:
    data = _mission_dict()
    data["plant_dt_s"] = 0.003
    assert _mission_error(folder, data).key_path == "plant_dt_s"


def test_reference_faster_than_v_max(folder: Path) -> None:
    data = _mission_dict()
    data["reference"] = {"peak_speed_m_s": 2.0}
    err = _mission_error(folder, data)
    assert err.key_path == "reference.peak_speed_m_s" and "v_max_m_s = 1.5" in str(err)


def test_unknown_motion_kind(folder: Path) -> None:
    data = _mission_dict()
    data["obstacles"][0]["motion"] = {"kind": "constant_speed"}
    err = _mission_error(folder, data)
    assert err.key_path == "obstacles[0].motion.kind" and "'constant_velocity'" in str(err)


def test_error_pickles_with_its_fields() -> None:
    err = ConfigError("out of range", key_path="a.b", value=-1, allowed="> 0", file="x.yaml")
    copy_ = pickle.loads(pickle.dumps(err))
    assert (copy_.key_path, copy_.file, copy_.value, str(copy_)) == ("a.b", Path("x.yaml"), -1, str(err))
    assert str(err) == "x.yaml: a.b: out of range, got -1; > 0"


# --------------------------------------------------------------------------------------------------------------------
# Dataclasses: frozen, typed, validated when built in code


def test_configs_are_frozen(folder: Path) -> None:
    mission = load_mission(_write(folder, _mission_dict()))
    with pytest.raises(dataclasses.FrozenInstanceError):
        mission.duration_s = 5.0  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        mission.controller.dt_s = 0.05  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        mission.vehicles[0].vehicle.mass_kg = 2.0  # type: ignore[misc]
    assert isinstance(mission.vehicles, tuple) and isinstance(mission.vehicles[0].start_m, tuple)
    assert isinstance(mission.controller.weights.position, tuple)
    assert all(isinstance(x, float) for x in mission.vehicles[0].start_m)  # YAML ints become floats
    assert isinstance(mission.controller.max_constraints, int)


def test_defaults() -> None:
    controller = ControllerConfig()
    assert controller.n_intervals == 10
    assert (controller.alpha1, controller.alpha2, controller.v_max_m_s, controller.a_max_m_s2) == (36, 22, 1.5, 2)
    assert controller.weights.position == (10.0, 10.0, 40.0) and controller.weights.attitude == (5.0,) * 4
    assert controller.max_constraints == 30 and controller.max_sqp_iterations == 2 and controller.ecbf is True


def test_code_construction_is_validated() -> None:
    with pytest.raises(ConfigError) as info:
        ControllerConfig(horizon_s=1.0, dt_s=0.15)
    assert info.value.key_path == "dt_s" and info.value.file is None
    with pytest.raises(ConfigError, match="max_constraints: out of range"):
        ControllerConfig(max_constraints=65)
    no_barrier = dataclasses.replace(ControllerConfig(), ecbf=False, detection_range_quad_m=2)
    assert no_barrier.ecbf is False
    assert no_barrier.detection_range_quad_m == 2.0 and no_barrier.detection_range_quad_spec == "2"


def test_mission_from_dict_without_a_file(folder: Path) -> None:
    data = _mission_dict()
    mission = mission_from_dict(data, base_dir=folder)
    assert mission.source is None and mission.n_vehicles == 2
    assert mission.vehicles[0].vehicle.source == folder / "quad.yaml"
    bad = copy.deepcopy(data)
    bad["vehicles"][0]["start_m"] = [9, 0, 1]
    with pytest.raises(ConfigError) as info:
        mission_from_dict(bad, base_dir=folder)
    assert str(info.value).startswith("vehicles[0].start_m: outside the arena")


def test_vehicle_from_dict() -> None:
    data = yaml.safe_load(DEFAULT_VEHICLE.read_text())
    assert vehicle_from_dict(data) == dataclasses.replace(load_vehicle(DEFAULT_VEHICLE), source=None)
    with pytest.raises(ConfigError, match=r"^arm_length_m: missing required key"):
        vehicle_from_dict({k: v for k, v in data.items() if k != "arm_length_m"})
    assert isinstance(vehicle_from_dict(data), VehicleConfig)


def test_vehicle_by_id(folder: Path) -> None:
    data = _mission_dict()
    data["vehicles"][0]["id"] = 7
    mission = load_mission(_write(folder, data))
    assert isinstance(mission, MissionConfig)
    assert mission.vehicle_by_id(7).start_m == (-3.0, 0.0, 1.5)
    with pytest.raises(KeyError):
        mission.vehicle_by_id(0)


# --------------------------------------------------------------------------------------------------------------------
# Obstacle motion


def test_static_obstacle() -> None:
    obstacle = ObstacleConfig("o", (1.0, 2.0, 3.0), 0.5)
    assert obstacle.motion.kind == "static"
    np.testing.assert_array_equal(obstacle.position_at(10.0), [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(obstacle.velocity_at(10.0), [0.0, 0.0, 0.0])
    with pytest.raises(ConfigError, match="velocity_m_s is not used by motion kind 'static'"):
        ObstacleMotion("static", velocity_m_s=(1.0, 0.0, 0.0))


def test_constant_velocity_obstacle() -> None:
    obstacle = ObstacleConfig("o", (1.0, -5.0, 1.5), 0.2, ObstacleMotion("constant_velocity", (0.0, 1.0, 0.5)))
    np.testing.assert_allclose(obstacle.position_at(0.0), [1.0, -5.0, 1.5])
    np.testing.assert_allclose(obstacle.position_at(4.0), [1.0, -1.0, 3.5])
    np.testing.assert_allclose(obstacle.velocity_at(4.0), [0.0, 1.0, 0.5])


def test_waypoint_obstacle(folder: Path) -> None:
    data = _mission_dict()
    data["obstacles"][0] = {"name": "w", "radius_m": 0.2, "motion": {
        "kind": "waypoints", "waypoints": [[1.0, [0, -2, 1]], [3.0, [2, -2, 1]], [4.0, [2, -3, 1]]]}}
    (obstacle,) = load_mission(_write(folder, data)).obstacles
    assert obstacle.position_m == (0.0, -2.0, 1.0)  # left out: the first waypoint's
    assert obstacle.motion.waypoints[1] == (3.0, (2.0, -2.0, 1.0))
    np.testing.assert_allclose(obstacle.position_at(0.0), [0, -2, 1])  # holds the first waypoint before its time
    np.testing.assert_allclose(obstacle.position_at(2.0), [1, -2, 1])
    np.testing.assert_allclose(obstacle.position_at(3.5), [2, -2.5, 1])
    np.testing.assert_allclose(obstacle.position_at(9.0), [2, -3, 1])  # and the last one after
    np.testing.assert_allclose(obstacle.velocity_at(0.5), [0, 0, 0])
    np.testing.assert_allclose(obstacle.velocity_at(2.0), [1, 0, 0])
    np.testing.assert_allclose(obstacle.velocity_at(3.0), [0, -1, 0])  # a waypoint time starts the next segment
    np.testing.assert_allclose(obstacle.velocity_at(4.0), [0, 0, 0])


def test_waypoint_errors() -> None:
    with pytest.raises(ConfigError, match=r"waypoints\[1\]\[0\]: waypoint times must increase strictly"):
        ObstacleMotion("waypoints", waypoints=((1.0, (0, 0, 0)), (1.0, (1, 0, 0))))
    with pytest.raises(ConfigError, match="needs at least one waypoint"):
        ObstacleMotion("waypoints")
    with pytest.raises(ConfigError, match="position_m: position_m differs from the first waypoint"):
        ObstacleConfig("o", (1.0, 0.0, 0.0), 0.2, ObstacleMotion("waypoints", waypoints=((0.0, (0, 0, 0)),)))
    with pytest.raises(ConfigError, match="position_m: missing required key"):
        ObstacleConfig("o", None, 0.2)  # type: ignore[arg-type]


# --------------------------------------------------------------------------------------------------------------------
# Writing mission files


def _without_sources(mission: MissionConfig) -> MissionConfig:
    """The mission minus what records where it was read from (file paths and how each range was written)."""
    vehicles = tuple(dataclasses.replace(e, vehicle=dataclasses.replace(e.vehicle, source=None))
                     for e in mission.vehicles)
    controller = dataclasses.replace(mission.controller, detection_range_quad_spec="",
                                     detection_range_obstacle_spec="")
    return dataclasses.replace(mission, source=None, vehicles=vehicles, controller=controller)


@pytest.mark.parametrize("name", sorted(SHIPPED_MISSIONS))
def test_a_written_mission_file_reads_back_as_the_same_mission(name, tmp_path):
    mission = load_mission(MISSIONS / f"{name}.yaml")
    path = write_mission(mission, tmp_path / "written.yaml")
    again = load_mission(path)
    assert _without_sources(again) == _without_sources(mission)
    assert again.source == path and again.vehicles[0].vehicle.source == tmp_path / "written.vehicle0.yaml"


def test_a_written_mission_keeps_moving_obstacles_unlimited_ranges_and_two_airframes(tmp_path):
    light = dataclasses.replace(load_vehicle(DEFAULT_VEHICLE), name="light", mass_kg=0.5, source=None)
    mission = load_mission(MISSIONS / "two_swap.yaml")
    mission = dataclasses.replace(
        mission, vehicles=(mission.vehicles[0], dataclasses.replace(mission.vehicles[1], vehicle=light)),
        controller=dataclasses.replace(mission.controller, detection_range_quad_m=math.inf, profile="paper"),
        obstacles=(ObstacleConfig("w", None, 0.2, ObstacleMotion("waypoints", waypoints=(
            (1.0, (0.0, -2.0, 1.0)), (3.0, (2.0, -2.0, 1.0))))),))
    text = write_mission(mission, tmp_path / "m.yaml").read_text()
    assert "detection_range_quad_m: inf" in text and "profile: paper" in text
    again = load_mission(tmp_path / "m.yaml")
    assert _without_sources(again) == _without_sources(mission)
    assert [e.vehicle.name for e in again.vehicles] == [mission.vehicles[0].vehicle.name, "light"]
    assert again.obstacles[0].position_at(2.0) == pytest.approx([1.0, -2.0, 1.0])

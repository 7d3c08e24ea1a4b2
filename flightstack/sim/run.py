"""Batch team simulation of a mission on simulated time: one ECBF-NMPC per vehicle, one physics world.

Loop (``flightstack sim MISSION``): at every control tick (``1 / controller.rate_hz``) each vehicle's controller
computes its motor thrusts from the true states of itself and of every other vehicle and obstacle (the paper's
relative information through communication; the controller applies its detection ranges). All controllers see the
same snapshot. Then the world advances one control period with the new commands held; a
:class:`~flightstack.sim.metrics.SafetyMonitor` sees the pair distances after every physics step.

The run stops at the duration limit, or one second after every vehicle's reference has ended with every vehicle at
its goal. The run folder gets ``summary.json``, ``vehicle_<id>.csv`` (controller internals at the control rate),
``ground_truth.csv`` and ``distances.csv`` (world truth at the control rate), ``distances.png`` and ``paths.png``.
"""

from __future__ import annotations

import csv
import dataclasses
import datetime as _dt
import logging
import math
import os
import time
from collections import Counter
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from flightstack.config import (
    CONTROLLER_PROFILES,
    DETECTION_RANGE_KEYS,
    ConfigError,
    ControllerConfig,
    MissionConfig,
    auto_detection_ranges,
)
from flightstack.control.nmpc import ControlOutput
from flightstack.control.reference import MinimumJerkReference
from flightstack.mission import GOAL_HOLD_S, make_controller, mission_reference
from flightstack.model.quadrotor import hover_state
from flightstack.records import STATE_COLUMNS, VEHICLE_COLUMNS, format_cell, vehicle_row
from flightstack.sim.metrics import GoalMonitor, SafetyMonitor
from flightstack.sim.world import World
from flightstack.summary import RunSummary, write_summary

__all__ = [
    "MAX_SUMMARY_EVENTS",
    "apply_controller_overrides",
    "build_references",
    "controller_summary",
    "default_run_dir",
    "run_simulation",
]

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

#: At most this many safety events are written into ``summary.json`` (``events_total`` counts them all).
MAX_SUMMARY_EVENTS = 100

_AXES = ("x", "y", "z")
#: The numeric columns of the per-vehicle table a simulation fills (see :mod:`flightstack.records`), in the order
#: of :meth:`_Recorder.control`.
_VEHICLE_NUMERIC = (
    "t_s", *STATE_COLUMNS, *[f"ref_pos_{a}_m" for a in _AXES], *[f"ref_vel_{a}_m_s" for a in _AXES],
    *[f"thrust_{k}_n" for k in range(4)], "solve_ms", "sqp_iterations", "n_constraints", "min_h_m2", "min_g",
    "max_violation",
)


# --------------------------------------------------------------------------------------------------------------------
# Set-up helpers


def apply_controller_overrides(mission: MissionConfig, overrides: Mapping[str, Any] | None) -> MissionConfig:
    """The mission with some controller settings replaced (campaign sweeps, tests).

    Parameters
    ----------
    mission : MissionConfig
    overrides : mapping, optional
        ``ControllerConfig`` field names to new values, e.g. ``{"ecbf": False, "detection_range_quad_m": 2.0}``;
        ``"weights"`` may be a mapping of ``WeightsConfig`` fields. Detection ranges whose spec is ``auto`` are
        recomputed for the new settings. ``"profile"`` also resets the keys that profile governs
        (:data:`flightstack.config.CONTROLLER_PROFILES`) to its values, unless the overrides name them too.

    Returns
    -------
    MissionConfig

    Raises
    ------
    ConfigError
        On an unknown field or an invalid value.
    """
    if not overrides:
        return mission
    ctrl = mission.controller
    allowed = [f.name for f in dataclasses.fields(ControllerConfig) if f.metadata.get("yaml", True)]
    changes = dict(overrides)
    for key in changes:
        if key not in allowed:
            raise ConfigError("unknown controller override", key_path=f"controller.{key}",
                              allowed=f"one of {', '.join(allowed)}")
    if "profile" in changes:
        # A new profile gives its own values to the keys it governs, unless the overrides set them too.
        profile_keys = CONTROLLER_PROFILES.get(changes["profile"], {})
        changes = {**{key: None for key in profile_keys}, **changes}
    if isinstance(changes.get("weights"), Mapping):
        changes["weights"] = dataclasses.replace(ctrl.weights, **changes["weights"])
    for key in DETECTION_RANGE_KEYS:
        if key in changes:
            changes[key.removesuffix("_m") + "_spec"] = ""  # the number's text, set by the config's own check
    try:
        new = dataclasses.replace(ctrl, **changes)
    except ConfigError as exc:
        fields = {"value": exc.value} if exc.has_value else {}
        raise ConfigError(exc.problem, key_path=f"controller.{exc.key_path}", allowed=exc.allowed,
                          note="controller_overrides", **fields) from None
    auto = [key for key in DETECTION_RANGE_KEYS if getattr(new, key.removesuffix("_m") + "_spec") == "auto"]
    if auto:
        ranges = dict(zip(DETECTION_RANGE_KEYS, auto_detection_ranges(
            new, max_vehicle_radius_m=mission.max_vehicle_radius_m,
            max_obstacle_radius_m=mission.max_obstacle_radius_m,
            max_obstacle_speed_m_s=mission.max_obstacle_speed_m_s), strict=True))
        new = dataclasses.replace(new, **{key: ranges[key] for key in auto})
    return dataclasses.replace(mission, controller=new)


def build_references(mission: MissionConfig) -> list[MinimumJerkReference]:
    """The minimum-jerk reference of every vehicle (mission order), from its start to its goal.

    Parameters
    ----------
    mission : MissionConfig

    Returns
    -------
    list of MinimumJerkReference
    """
    return [mission_reference(entry, mission) for entry in mission.vehicles]


def default_run_dir(mission: MissionConfig, *, root: str | os.PathLike[str] = "runs",
                    now: _dt.datetime | None = None, kind: str = "sim") -> Path:
    """``runs/<kind>-<mission name>-<YYYYmmdd-HHMMSS>`` (relative to the working directory), not yet existing.

    Parameters
    ----------
    mission : MissionConfig
    root : str or Path
        Parent folder.
    kind : str
        What made the run (``sim``, ``emulate``, ...).
    now : datetime, optional
        Time stamp; default the local time now.

    Returns
    -------
    Path
        A folder name that does not exist yet (``-2``, ``-3``, ... appended if needed).
    """
    stamp = (now or _dt.datetime.now()).strftime("%Y%m%d-%H%M%S")
    safe_name = "".join(c if c.isalnum() or c in "-_." else "_" for c in mission.name)
    base = Path(root) / f"{kind}-{safe_name}-{stamp}"
    candidate, k = base, 1
    while candidate.exists():
        k += 1
        candidate = base.with_name(f"{base.name}-{k}")
    return candidate


def _initial_states(mission: MissionConfig, rng: np.random.Generator, perturbation_m: float) -> Array:
    """Hover states at each start, each moved by ``perturbation_m`` in a random direction."""
    states = np.array([hover_state(e.start_m, e.yaw_rad) for e in mission.vehicles], dtype=float)
    if perturbation_m > 0.0:
        direction = rng.normal(size=(mission.n_vehicles, 3))
        direction /= np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-12)
        states[:, 0:3] += perturbation_m * direction
    return states


# --------------------------------------------------------------------------------------------------------------------
# Recording


class _Recorder:
    """Preallocated per-tick records of the controllers and the world's truth."""

    def __init__(self, n_ticks: int, n_vehicles: int, n_obstacles: int, n_pairs: int) -> None:
        rows = n_ticks + 1  # one more ground-truth row for the final state
        self.k_ctrl = 0
        self.k_truth = 0
        self.vehicle = np.full((n_ticks, n_vehicles, len(_VEHICLE_NUMERIC)), np.nan)
        self.status: list[list[str]] = [[] for _ in range(n_vehicles)]
        self.neighbours: list[list[str]] = [[] for _ in range(n_vehicles)]
        self.truth_t = np.full(rows, np.nan)
        self.truth_vehicles = np.full((rows, n_vehicles, 6), np.nan)
        self.truth_obstacles = np.full((rows, n_obstacles, 3), np.nan)
        self.truth_distances = np.full((rows, n_pairs), np.nan)

    def truth(self, t_s: float, states: Array, obstacle_pos_m: Array, distances_m: Array) -> None:
        k = self.k_truth
        self.truth_t[k] = t_s
        self.truth_vehicles[k] = states[:, 0:6]
        self.truth_obstacles[k] = obstacle_pos_m
        self.truth_distances[k] = distances_m
        self.k_truth += 1

    def control(self, i: int, t_s: float, state: Array, ref_pos: Array, ref_vel: Array, out: ControlOutput) -> None:
        self.vehicle[self.k_ctrl, i] = np.concatenate([
            [t_s], state, ref_pos, ref_vel, out.thrusts_n,
            [out.solve_ms, out.sqp_iterations, out.n_constraints, out.min_h_m2, out.min_g, out.max_violation],
        ])
        self.status[i].append(out.status)
        self.neighbours[i].append(";".join(out.neighbours))

    def next_tick(self) -> None:
        self.k_ctrl += 1


def _write_vehicle_csv(path: Path, rec: _Recorder, i: int) -> None:
    with path.open("w", newline="") as stream:
        writer = csv.writer(stream)
        writer.writerow(VEHICLE_COLUMNS)
        for k in range(rec.k_ctrl):
            values = dict(zip(_VEHICLE_NUMERIC, rec.vehicle[k, i].tolist(), strict=True))
            writer.writerow(vehicle_row({**values, "status": rec.status[i][k], "neighbours": rec.neighbours[i][k]}))


def _write_ground_truth_csv(path: Path, rec: _Recorder, vehicle_names: Sequence[str],
                            obstacle_names: Sequence[str]) -> None:
    header = ["t_s"]
    for name in vehicle_names:
        header += [f"{name}_pos_{a}_m" for a in _AXES] + [f"{name}_vel_{a}_m_s" for a in _AXES]
    for name in obstacle_names:
        header += [f"{name}_pos_{a}_m" for a in _AXES]
    with path.open("w", newline="") as stream:
        writer = csv.writer(stream)
        writer.writerow(header)
        for k in range(rec.k_truth):
            values = np.concatenate([[rec.truth_t[k]], rec.truth_vehicles[k].reshape(-1),
                                     rec.truth_obstacles[k].reshape(-1)])
            writer.writerow([format_cell(v) for v in values])


def _write_distances_csv(path: Path, rec: _Recorder, pair_names: Sequence[str]) -> None:
    with path.open("w", newline="") as stream:
        writer = csv.writer(stream)
        writer.writerow(["t_s", *[f"{name}_m" for name in pair_names]])
        for k in range(rec.k_truth):
            writer.writerow([format_cell(rec.truth_t[k]), *[format_cell(v) for v in rec.truth_distances[k]]])


def _json_number(value: float) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None


def _leg_windows(references: Sequence[MinimumJerkReference]) -> list[tuple[float, float]]:
    """Per leg index, the earliest start and latest end over the vehicles."""
    windows = [ref.leg_windows_s() for ref in references]
    legs = max((len(w) for w in windows), default=0)
    merged = []
    for k in range(legs):
        spans = [w[k] for w in windows if len(w) > k and w[k][1] > w[k][0]]
        if spans:
            merged.append((min(s[0] for s in spans), max(s[1] for s in spans)))
    return merged


# --------------------------------------------------------------------------------------------------------------------
# The run


@dataclasses.dataclass
class _StepTally:
    """What the controllers' steps add up to over a run: statuses, solve times, infeasible and detour steps."""

    statuses: Counter[str] = dataclasses.field(default_factory=Counter)
    solve_ms: list[float] = dataclasses.field(default_factory=list)
    infeasible: int = 0
    detour_steps: int = 0

    def add(self, out: ControlOutput) -> None:
        self.statuses[out.status] += 1
        self.solve_ms.append(out.solve_ms)
        self.infeasible += int(out.infeasible)
        self.detour_steps += int(out.detour)


@dataclasses.dataclass
class _GoalHold:
    """Whether the whole team has stood at its goals for :data:`GOAL_HOLD_S` without a break."""

    since_s: float | None = None

    def held(self, t_s: float, all_at_goal: bool) -> bool:
        """Note the team at ``t_s`` (s); true once it has been at its goals since ``GOAL_HOLD_S`` before."""
        if not all_at_goal:
            self.since_s = None
            return False
        self.since_s = t_s if self.since_s is None else self.since_s
        return t_s - self.since_s >= GOAL_HOLD_S - 1e-9


def _control_team(t_s: float, states: Array, world: World, controllers: Sequence[Any],
                  references: Sequence[MinimumJerkReference], rec: _Recorder, tally: _StepTally) -> Array:
    """Every vehicle's controller step at ``t_s`` on the same snapshot; its record and tally.

    Returns
    -------
    ndarray, shape (N, 4)
        The motor thrusts of every vehicle, N.
    """
    thrusts_n = np.empty((world.n_vehicles, 4))
    for i, (controller, reference) in enumerate(zip(controllers, references, strict=True)):
        out = controller.step(t_s, states[i], reference, world.others_for(i))
        thrusts_n[i] = out.thrusts_n
        ref_pos, ref_vel, _ = reference.sample(t_s)
        rec.control(i, t_s, states[i], ref_pos[0], ref_vel[0], out)
        tally.add(out)
    rec.next_tick()
    return thrusts_n


def run_simulation(
    mission: MissionConfig,
    *,
    out_dir: str | os.PathLike[str] | None = None,
    seed: int = 0,
    duration_s: float | None = None,
    progress: bool = True,
    controller_overrides: Mapping[str, Any] | None = None,
    initial_perturbation_m: float = 1e-3,
    stop_at_goal: bool = True,
    plots: bool = True,
) -> dict[str, Any]:
    """Simulate a mission with one ECBF-NMPC per vehicle and write the run folder.

    Parameters
    ----------
    mission : MissionConfig
        The mission (vehicles, obstacles, controller, reference, ``plant_dt_s``, ``duration_s``).
    out_dir : str or Path, optional
        Run folder, created if needed; default :func:`default_run_dir` (``runs/sim-<name>-<time>``).
    seed : int
        Seed of the initial perturbations.
    duration_s : float, optional
        Simulated time limit, s; default ``mission.duration_s``.
    progress : bool
        Show a tqdm progress bar of simulated time.
    controller_overrides : mapping, optional
        Controller settings to replace, see :func:`apply_controller_overrides`.
    initial_perturbation_m : float
        Each start is moved by this distance (m) in a seeded random direction, so that seeds differ.
    stop_at_goal : bool
        Stop :data:`GOAL_HOLD_S` after all vehicles are at their goals with their references ended.
    plots : bool
        Write ``distances.png`` and ``paths.png``.

    Returns
    -------
    dict
        The contents of ``summary.json`` plus ``run_dir`` (the folder, as a string): the keys of
        :class:`~flightstack.summary.RunSummary`, then the simulation's own: ``seed``, ``duration_limit_s``,
        ``min_distance_m``, ``left_arena`` (ids of the vehicles outside the arena box at some control tick),
        ``detour_steps`` (the deadlock rule shifted the reference), ``events_total``, ``controller``, ``build_s``,
        ``wall_s`` (simulation loop), ``realtime_factor`` (simulated / wall).

    Raises
    ------
    ConfigError
        On invalid controller overrides.
    ValueError
        On a non-positive duration or a negative perturbation.
    """
    wall_start = time.perf_counter()
    mission = apply_controller_overrides(mission, controller_overrides)
    limit_s = float(mission.duration_s if duration_s is None else duration_s)
    if not (math.isfinite(limit_s) and limit_s > 0.0):
        raise ValueError(f"duration_s must be finite and > 0, got {duration_s!r}")
    if initial_perturbation_m < 0.0:
        raise ValueError(f"initial_perturbation_m must be >= 0, got {initial_perturbation_m!r}")
    run_dir = Path(out_dir) if out_dir is not None else default_run_dir(mission)
    run_dir.mkdir(parents=True, exist_ok=True)
    world = World(mission, initial_states=_initial_states(mission, np.random.default_rng(seed), initial_perturbation_m))
    references = build_references(mission)
    build_start = time.perf_counter()
    controllers = [make_controller(entry, mission) for entry in mission.vehicles]
    build_s = time.perf_counter() - build_start

    period_s = 1.0 / mission.controller.rate_hz
    steps_per_tick = mission.plant_steps_per_control
    n_ticks = max(1, math.ceil(limit_s / period_s - 1e-9))
    pairs = world.pairs
    monitor = SafetyMonitor.from_pairs(pairs)
    goals = GoalMonitor([ref.final_goal_m for ref in references], [ref.end_time_s for ref in references],
                        mission.goal_tolerance_m, world.vehicle_names)
    rec = _Recorder(n_ticks, world.n_vehicles, world.n_obstacles, len(pairs))
    monitor.update(world.time_s, world.pair_distances())
    world.add_step_listener(monitor.update)
    tally = _StepTally()
    stop_reason = "duration"
    hold = _GoalHold()
    arena_min, arena_max = np.asarray(mission.arena.min_m), np.asarray(mission.arena.max_m)
    left_arena = np.zeros(world.n_vehicles, dtype=bool)

    bar = _progress_bar(mission.name, n_ticks, period_s, enabled=progress)
    loop_start = time.perf_counter()
    try:
        for _tick in range(n_ticks):
            t = world.time_s
            states = world.vehicle_states()
            rec.truth(t, states, world.obstacle_positions(), world.pair_distances())
            goals.update(t, states[:, 0:3])
            left_arena |= ~np.all((states[:, 0:3] >= arena_min) & (states[:, 0:3] <= arena_max), axis=1)
            if stop_at_goal and hold.held(t, goals.all_at_goal):
                stop_reason = "goals reached"
                rec.k_truth -= 1  # this row is recorded again as the final state below
                break
            world.set_commands(_control_team(t, states, world, controllers, references, rec, tally))
            for _ in range(steps_per_tick):
                world.step()
            bar.update(1)
    except BaseException:
        stop_reason = "error"
        raise
    finally:
        bar.close()
        wall_s = time.perf_counter() - loop_start
        world.remove_step_listener(monitor.update)
        t_end = world.time_s
        final_states = world.vehicle_states()
        rec.truth(t_end, final_states, world.obstacle_positions(), world.pair_distances())
        goals.update(t_end, final_states[:, 0:3])
        run_summary = _summary(mission, seed=seed, limit_s=limit_s, t_end=t_end, stop_reason=stop_reason,
                               monitor=monitor, goals=goals, tally=tally, build_s=build_s, wall_s=wall_s,
                               left_arena=left_arena)
        summary = _write_outputs(run_dir, run_summary, rec, world, pairs)
    if plots:
        _write_plots(run_dir, mission, rec, world, references)
    summary["run_dir"] = str(run_dir)
    _log_result(summary, wall_s)
    log.debug("whole run_simulation call %.2f s", time.perf_counter() - wall_start)
    return summary


def _progress_bar(name: str, n_ticks: int, period_s: float, *, enabled: bool) -> Any:
    """A tqdm bar of simulated time over ``n_ticks`` control ticks of ``period_s`` (hidden unless ``enabled``)."""
    from tqdm.auto import tqdm

    return tqdm(total=n_ticks, unit_scale=period_s, unit="s", desc=f"sim {name}", disable=not enabled,
                bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.2f}/{total:.2f} s sim [{elapsed}<{remaining}]")


def _log_result(summary: Mapping[str, Any], wall_s: float) -> None:
    """One log line of a finished simulation (its summary with ``run_dir``; ``wall_s``: the loop's wall time)."""
    log.info(
        "sim %s seed %d: %.2f s simulated in %.1f s (x%.1f), %s; violations %d, collisions %d, min margin %s m, "
        "goals %d/%d, solve ms median %s p95 %s, infeasible steps %d -> %s",
        summary["mission"], summary["seed"], summary["duration_s"], wall_s, summary["realtime_factor"] or 0.0,
        summary["stop_reason"], summary["violations"], summary["collisions"], _short(summary["min_margin_m"]),
        summary["goals_reached"], summary["vehicles"], _short(summary["solve_ms"]["median"]),
        _short(summary["solve_ms"]["p95"]), summary["infeasible_steps"], summary["run_dir"])


def _short(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.3g}"


def _summary(mission: MissionConfig, *, seed: int, limit_s: float, t_end: float, stop_reason: str,
             monitor: SafetyMonitor, goals: GoalMonitor, tally: _StepTally, build_s: float, wall_s: float,
             left_arena: NDArray[np.bool_]) -> RunSummary:
    min_distance = float(np.min(monitor.min_distance_m, initial=math.inf))
    return RunSummary.of_mission(
        "sim", mission, solve_ms=tally.solve_ms, statuses=tally.statuses, infeasible_steps=tally.infeasible,
        controller=controller_summary(mission.controller),
        duration_s=round(float(t_end), 9), stop_reason=stop_reason,
        violations=monitor.violations, collisions=monitor.collisions, min_margin_m=_json_number(monitor.min_margin_m),
        goals_reached=goals.goals_reached,
        time_to_goal_s=[None if t is None else round(t, 9) for t in goals.time_to_goal_s],
        goal_distance_m=[float(d) for d in goals.distance_m],
        events=[{**event.as_dict(), "t_s": round(event.t_s, 9)} for event in monitor.events[:MAX_SUMMARY_EVENTS]],
        pairs=monitor.pair_summary(), wall_s=float(wall_s),
        # a simulation's own keys
        seed=int(seed), duration_limit_s=float(limit_s), min_distance_m=_json_number(min_distance),
        left_arena=[entry.id for entry, left in zip(mission.vehicles, left_arena, strict=True) if left],
        detour_steps=int(tally.detour_steps), events_total=len(monitor.events), build_s=float(build_s),
        realtime_factor=_json_number(t_end / wall_s) if wall_s > 0 else None,
    )


def controller_summary(ctrl: ControllerConfig) -> dict[str, Any]:
    """The controller settings a run's ``summary.json`` records (infinite ranges as ``None``)."""
    return {
        "profile": ctrl.profile,
        "relative_velocity": ctrl.relative_velocity,
        "deadlock": ctrl.deadlock,
        "barrier_margin_m": ctrl.barrier_margin_m,
        "ecbf": ctrl.ecbf,
        "rate_hz": ctrl.rate_hz,
        "detection_range_quad_m": _json_number(ctrl.detection_range_quad_m),
        "detection_range_obstacle_m": _json_number(ctrl.detection_range_obstacle_m),
        "safety_distance_quad_m": ctrl.safety_distance_quad_m,
        "safety_distance_obstacle_m": ctrl.safety_distance_obstacle_m,
        "max_sqp_iterations": ctrl.max_sqp_iterations,
        "trust_region_min_n": ctrl.trust_region_min_n,
    }


def _write_outputs(run_dir: Path, summary: RunSummary, rec: _Recorder, world: World, pairs: Any) -> dict[str, Any]:
    """Write the run folder's files; returns the summary as written."""
    data = write_summary(run_dir / "summary.json", summary)
    for i, entry in enumerate(world.mission.vehicles):
        _write_vehicle_csv(run_dir / f"vehicle_{entry.id}.csv", rec, i)
    _write_ground_truth_csv(run_dir / "ground_truth.csv", rec, world.vehicle_names, world.obstacle_names)
    _write_distances_csv(run_dir / "distances.csv", rec, pairs.names)
    return data


def _write_plots(run_dir: Path, mission: MissionConfig, rec: _Recorder, world: World,
                 references: Sequence[MinimumJerkReference]) -> None:
    from flightstack.sim.plots import plot_distances, plot_paths

    k = rec.k_truth
    pairs = world.pairs
    plot_distances(run_dir / "distances.png", rec.truth_t[:k], rec.truth_distances[:k], pairs.names, pairs.kinds,
                   pairs.required_m, leg_windows_s=_leg_windows(references),
                   title=f"{mission.name}: pairwise distances")
    plot_paths(run_dir / "paths.png", rec.truth_vehicles[:k, :, 0:3], world.vehicle_names,
               [e.start_m for e in mission.vehicles], [ref.final_goal_m for ref in references],
               rec.truth_obstacles[:k], world.obstacle_radii_m, obstacle_names=world.obstacle_names,
               arena_min_m=mission.arena.min_m, arena_max_m=mission.arena.max_m, title=f"{mission.name}: paths")


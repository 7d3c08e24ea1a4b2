"""Simulation campaigns: the paper's grid of random scenes (section V, Fig. 3), run in parallel, resumable, reported.

A campaign is a grid of runs: for every setup (``N`` quadrotors, ``N_o`` static obstacles), every detection setting
and every seed one random scene, simulated by :func:`flightstack.sim.run.run_simulation`. Each finished run is
appended as one JSON object per line to ``runs.jsonl`` (flushed line by line), so an interrupted campaign resumes
where it stopped (:func:`run_campaign` with ``resume=True``); :func:`write_report` turns ``runs.jsonl`` into
``summary.csv``, ``summary.md``, ``violations.png`` and ``report.md`` and can be rerun on its own.

Scenes (:func:`generate_scene`)
-------------------------------
Obstacle centres, starts and goals are uniform in the scene box (the paper's ``[-8, 8] x [-8, 8] x [0.5, 2]`` m),
obstacle radii uniform in ``[0.1, 1]`` m. Obstacles are drawn first and may overlap each other. Each start, then
each goal, is redrawn until it is clear of

* every obstacle: centre distance at least ``r_o + r_q + d_so + margin`` (0.9 m + ``r_o`` with the paper's values
  and the default margin of 0.5 m),
* every start drawn before it (starts) or every goal drawn before it (goals): at least ``d_s + 2 r_q + margin``
  (1.3 m).

A start and a goal (of the same or of another vehicle) are not checked against each other. The scene depends only
on ``(seed, N, N_o)`` and the scene settings, so every detection setting of a seed flies the same scene, and so
does every controller override (the rules use the paper's ``d_s`` and ``d_so`` whatever the overrides say).

Runs
----
The controller has the paper's values (:data:`PAPER_CONTROLLER`: alpha1 = 36, alpha2 = 22, d_s = 0.4 m,
d_so = 0.2 m, v_max = 1.5 m/s, a_max = 2 m/s^2, T = 1 s, dt = 0.1 s), plus any controller overrides of the campaign
(recorded in every row). The references are minimum-jerk lines at peak speed ``v_max``; each run's simulated time
limit is the end of the slowest reference plus :attr:`CampaignGrid.extra_time_s` (5 s for the paper grid: in
measured runs 54 of 56 goal arrivals came before that, and the rest of a run that goes on is spent mostly on stuck
vehicles, at the highest cost per simulated second), optionally capped, and a run stops early one second after every
vehicle is at its goal. Detection settings:

* ``unlimited``: no range limit;
* ``bounds``: the non-conservative discrete bounds of Proposition 2 for the campaign's controller, computed for the
  largest obstacle radius the scenes can draw (1 m), as in the paper (3.89 m between quadrotors, 2.63 m to
  obstacles), the same for every scene;
* ``Q/O``: ``Q`` m between quadrotors, ``O`` m to obstacles (the paper's ``2.0/2.0`` and ``1.0/1.5``).

Executors: ``local`` runs worker processes (spawned, each with one BLAS/OpenMP thread); ``dask`` submits the runs to
a Dask distributed cluster (a scheduler address, or a ``LocalCluster`` started for the campaign). A run that raises
is recorded as an error row (and retried by a resumed campaign); it does not stop the campaign.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import datetime as _dt
import json
import logging
import math
import os
import platform
import re
import socket
import statistics
import tempfile
import time
import traceback
import uuid
from collections import Counter, defaultdict
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import yaml
from numpy.typing import NDArray

from flightstack.config import (
    DETECTION_RANGE_KEYS,
    ArenaConfig,
    ConfigError,
    ControllerConfig,
    MissionConfig,
    ObstacleConfig,
    VehicleConfig,
    VehicleEntry,
    auto_detection_ranges,
    load_vehicle,
)
from flightstack.errors import FlightstackError
from flightstack.sim.metrics import EVENT_VIOLATION

if TYPE_CHECKING:
    from matplotlib.axes import Axes

__all__ = [
    "DEFAULT_VEHICLE_FILE",
    "DETECTION_SETTINGS",
    "EXECUTORS",
    "GRIDS",
    "MANIFEST_FILE",
    "PAPER_CONTROLLER",
    "RUNS_FILE",
    "STATUS_OK",
    "THREAD_ENV_VARS",
    "CampaignError",
    "CampaignGrid",
    "RunSpec",
    "Scene",
    "SceneError",
    "SceneSpec",
    "benchmark_campaign",
    "build_run_mission",
    "check_claims",
    "default_campaign_dir",
    "detection_order",
    "detection_ranges",
    "execute_run",
    "execute_runs",
    "format_benchmark",
    "generate_scene",
    "local_pool",
    "override_tag",
    "parse_overrides",
    "read_rows",
    "run_campaign",
    "run_key",
    "single_thread_env",
    "summarise",
    "write_report",
]

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

#: The vehicle file of the campaigns (relative to the repository root: ``vehicles/voxl2_quad.yaml``).
DEFAULT_VEHICLE_FILE = Path(__file__).resolve().parents[2] / "vehicles" / "voxl2_quad.yaml"
#: The paper's controller values (section V); every other controller setting keeps its default.
PAPER_CONTROLLER: Mapping[str, float] = {
    "horizon_s": 1.0, "dt_s": 0.1, "alpha1": 36.0, "alpha2": 22.0, "safety_distance_quad_m": 0.4,
    "safety_distance_obstacle_m": 0.2, "v_max_m_s": 1.5, "a_max_m_s2": 2.0,
}
#: The paper's detection settings (Fig. 3), in its order.
DETECTION_SETTINGS = ("unlimited", "bounds", "2.0/2.0", "1.0/1.5")
#: Allowed executors of :func:`run_campaign`.
EXECUTORS = ("local", "dask")
#: Environment variables set to ``1`` for the worker processes (one BLAS/OpenMP thread each).
THREAD_ENV_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS",
                   "VECLIB_MAXIMUM_THREADS")

#: Files of a campaign folder: one JSON row per finished run, and the grid with the controller.
RUNS_FILE = "runs.jsonl"
MANIFEST_FILE = "campaign.json"
#: ``status`` of a row whose run finished.
STATUS_OK = "ok"
_STATUS_ERROR = "error"
_TRACEBACK_LINES = 12


class CampaignError(FlightstackError):
    """A campaign cannot start or be reported as asked (existing output without resume, mismatching grid, ...)."""


class SceneError(FlightstackError, RuntimeError):
    """No scene satisfying the clearance rules was found in the allowed number of draws."""


# --------------------------------------------------------------------------------------------------------------------
# Scenes


def _config_error(problem: str, key: str, value: Any, allowed: str) -> ConfigError:
    return ConfigError(problem, key_path=key, value=value, allowed=allowed)


@dataclass(frozen=True)
class SceneSpec:
    """How random scenes are drawn (see the module docstring for the rules).

    Attributes
    ----------
    box_min_m, box_max_m : tuple of 3 float
        Corners of the box that obstacle centres, starts and goals are drawn in, ENU, m.
    obstacle_radius_range_m : tuple of 2 float
        Obstacle radii are uniform in ``[low, high]``, m, ``0 < low <= high``.
    clearance_margin_m : float
        Extra clearance added to the safety distances in the rejection rules, m, >= 0.
    arena_margin_m : float
        The arena (hard walls of the controller) is the box grown by this much horizontally, m, >= 0.
    arena_z_m : tuple of 2 float
        Floor and ceiling of the arena, m; must contain the box's z range.
    max_draws : int
        Draws allowed per start or goal before :class:`SceneError`.
    """

    box_min_m: tuple[float, float, float] = (-8.0, -8.0, 0.5)
    box_max_m: tuple[float, float, float] = (8.0, 8.0, 2.0)
    obstacle_radius_range_m: tuple[float, float] = (0.1, 1.0)
    clearance_margin_m: float = 0.5
    arena_margin_m: float = 2.0
    arena_z_m: tuple[float, float] = (0.0, 4.0)
    max_draws: int = 10_000

    def __post_init__(self) -> None:
        for name in ("box_min_m", "box_max_m", "obstacle_radius_range_m", "arena_z_m"):
            object.__setattr__(self, name, tuple(float(v) for v in getattr(self, name)))
        lo, hi = np.asarray(self.box_min_m), np.asarray(self.box_max_m)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(np.isfinite(lo) & np.isfinite(hi) & (lo <= hi)):
            raise _config_error("not a box", "scene.box_min_m", (self.box_min_m, self.box_max_m),
                                "two finite 3-vectors with box_min_m <= box_max_m")
        r_lo, r_hi = self.obstacle_radius_range_m
        if not (0.0 < r_lo <= r_hi < math.inf):
            raise _config_error("not a radius range", "scene.obstacle_radius_range_m", self.obstacle_radius_range_m,
                                "0 < low <= high, finite (m)")
        for name in ("clearance_margin_m", "arena_margin_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise _config_error("out of range", f"scene.{name}", value, "a finite number >= 0 (m)")
        z0, z1 = self.arena_z_m
        if not (z0 <= self.box_min_m[2] and self.box_max_m[2] <= z1):
            raise _config_error("arena does not contain the box", "scene.arena_z_m", self.arena_z_m,
                                f"floor <= {self.box_min_m[2]:g} m and ceiling >= {self.box_max_m[2]:g} m")
        if not (isinstance(self.max_draws, int) and self.max_draws >= 1):
            raise _config_error("out of range", "scene.max_draws", self.max_draws, "an integer >= 1")

    @property
    def arena(self) -> ArenaConfig:
        """The arena of the scenes' missions: the box grown by ``arena_margin_m`` in x and y, floor to ceiling."""
        grow = np.array([self.arena_margin_m, self.arena_margin_m, 0.0])
        lo = np.asarray(self.box_min_m) - grow
        hi = np.asarray(self.box_max_m) + grow
        return ArenaConfig(min_m=(lo[0], lo[1], self.arena_z_m[0]), max_m=(hi[0], hi[1], self.arena_z_m[1]))

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready fields."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}


@dataclass(frozen=True)
class Scene:
    """One random scene.

    Attributes
    ----------
    starts_m, goals_m : ndarray, shape (N, 3)
        Start and goal of each vehicle, ENU, m.
    obstacle_pos_m : ndarray, shape (N_o, 3)
        Obstacle centres, ENU, m.
    obstacle_radius_m : ndarray, shape (N_o,)
        Obstacle radii, m.
    """

    starts_m: Array
    goals_m: Array
    obstacle_pos_m: Array
    obstacle_radius_m: Array


def _draw_clear_points(rng: np.random.Generator, count: int, lo: Array, hi: Array, *, obstacle_pos_m: Array,
                       obstacle_need_m: Array, spacing_m: float, max_draws: int, what: str) -> Array:
    """``count`` points uniform in ``[lo, hi]``, each redrawn until clear of the obstacles and the earlier points."""
    points = np.empty((count, 3))
    for i in range(count):
        for _ in range(max_draws):
            p = rng.uniform(lo, hi)
            if np.all(np.linalg.norm(obstacle_pos_m - p, axis=1) >= obstacle_need_m) and \
                    np.all(np.linalg.norm(points[:i] - p, axis=1) >= spacing_m):
                points[i] = p
                break
        else:
            raise SceneError(f"could not place {what} {i} clear of the obstacles and the other {what}s in "
                             f"{max_draws} draws")
    return points


def generate_scene(n_vehicles: int, n_obstacles: int, seed: int, spec: SceneSpec | None = None, *,
                   vehicle_radius_m: float = 0.2, safety_distance_quad_m: float = 0.4,
                   safety_distance_obstacle_m: float = 0.2) -> Scene:
    """Draw a random scene of the campaign grid.

    Parameters
    ----------
    n_vehicles : int
        Number of quadrotors N, >= 1.
    n_obstacles : int
        Number of static obstacles N_o, >= 0.
    seed : int
        Scene seed, >= 0; the scene depends only on ``(seed, n_vehicles, n_obstacles)`` and the settings.
    spec : SceneSpec, optional
        Box, radii and margins; default the paper's.
    vehicle_radius_m : float
        r_q, m.
    safety_distance_quad_m, safety_distance_obstacle_m : float
        d_s and d_so of the rejection rules, m.

    Returns
    -------
    Scene

    Raises
    ------
    SceneError
        If a start or goal cannot be placed (too many vehicles or obstacles for the box).
    ValueError
        On negative counts or seed.
    """
    spec = spec or SceneSpec()
    if n_vehicles < 1 or n_obstacles < 0 or seed < 0:
        raise ValueError(f"need n_vehicles >= 1, n_obstacles >= 0, seed >= 0; got {n_vehicles}, {n_obstacles}, "
                         f"{seed}")
    rng = np.random.default_rng([int(seed), int(n_vehicles), int(n_obstacles)])
    lo, hi = np.asarray(spec.box_min_m), np.asarray(spec.box_max_m)
    obstacle_pos = rng.uniform(lo, hi, size=(n_obstacles, 3))
    radii = rng.uniform(*spec.obstacle_radius_range_m, size=n_obstacles)
    need = radii + vehicle_radius_m + safety_distance_obstacle_m + spec.clearance_margin_m
    spacing = safety_distance_quad_m + 2.0 * vehicle_radius_m + spec.clearance_margin_m
    common = {"obstacle_pos_m": obstacle_pos, "obstacle_need_m": need, "spacing_m": spacing,
              "max_draws": spec.max_draws}
    starts = _draw_clear_points(rng, n_vehicles, lo, hi, what="start", **common)
    goals = _draw_clear_points(rng, n_vehicles, lo, hi, what="goal", **common)
    return Scene(starts_m=starts, goals_m=goals, obstacle_pos_m=obstacle_pos, obstacle_radius_m=radii)


# --------------------------------------------------------------------------------------------------------------------
# Grid and runs


def detection_ranges(setting: str, controller: ControllerConfig, *, max_vehicle_radius_m: float,
                     max_obstacle_radius_m: float) -> tuple[float, float]:
    """The detection ranges (quadrotors, obstacles) of a detection setting, m.

    Parameters
    ----------
    setting : str
        ``unlimited``, ``bounds`` or ``Q/O`` (two numbers of metres, e.g. ``2.0/2.0``).
    controller : ControllerConfig
        The settings the ``bounds`` are computed for.
    max_vehicle_radius_m, max_obstacle_radius_m : float
        Largest radii the ``bounds`` are computed for, m.

    Returns
    -------
    quad_m, obstacle_m : float
        ``inf`` for no limit.

    Raises
    ------
    ConfigError
        On an unknown setting.
    """
    if setting == "unlimited":
        return math.inf, math.inf
    if setting == "bounds":
        return auto_detection_ranges(controller, max_vehicle_radius_m=max_vehicle_radius_m,
                                     max_obstacle_radius_m=max_obstacle_radius_m)
    match = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*/\s*([0-9]*\.?[0-9]+)\s*", setting)
    if match and float(match[1]) > 0.0 and float(match[2]) > 0.0:
        return float(match[1]), float(match[2])
    raise ConfigError("unknown detection setting", key_path="detection", value=setting,
                      allowed="unlimited, bounds, or QUAD/OBSTACLE ranges in metres (e.g. 2.0/2.0)")


@dataclass(frozen=True)
class CampaignGrid:
    """A campaign's grid of setups, detection settings and seeds, and how each run is set up.

    Attributes
    ----------
    name : str
        Grid name (``paper``, ``smoke``, ...), recorded in every row.
    vehicle_counts, obstacle_counts : tuple of int
        The setups are all pairs (N, N_o).
    detections : tuple of str
        Detection settings, see :func:`detection_ranges`.
    seeds : tuple of int
        Scene seeds.
    scene : SceneSpec
        How scenes are drawn.
    extra_time_s : float
        Simulated time allowed after the slowest reference ends, s.
    max_time_s : float or None
        Cap of every run's simulated time limit, s.
    stop_at_goal : bool
        Stop a run one second after every vehicle is at its goal.
    """

    name: str
    vehicle_counts: tuple[int, ...]
    obstacle_counts: tuple[int, ...]
    detections: tuple[str, ...]
    seeds: tuple[int, ...]
    scene: SceneSpec = field(default_factory=SceneSpec)
    extra_time_s: float = 10.0
    max_time_s: float | None = None
    stop_at_goal: bool = True

    def __post_init__(self) -> None:
        for name in ("vehicle_counts", "obstacle_counts", "detections", "seeds"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        if not (self.vehicle_counts and self.obstacle_counts and self.detections and self.seeds):
            raise _config_error("empty grid", "grid", self.name, "at least one N, N_o, detection setting and seed")
        if min(self.vehicle_counts) < 1 or min(self.obstacle_counts) < 0 or min(self.seeds) < 0:
            raise _config_error("out of range", "grid", (self.vehicle_counts, self.obstacle_counts, self.seeds),
                                "N >= 1, N_o >= 0, seeds >= 0")
        for setting in self.detections:
            if setting not in ("unlimited", "bounds"):
                detection_ranges(setting, ControllerConfig(), max_vehicle_radius_m=0.0, max_obstacle_radius_m=0.0)
        if not (math.isfinite(self.extra_time_s) and self.extra_time_s >= 0.0):
            raise _config_error("out of range", "grid.extra_time_s", self.extra_time_s, "a finite number >= 0 (s)")
        if self.max_time_s is not None and not (math.isfinite(self.max_time_s) and self.max_time_s > 0.0):
            raise _config_error("out of range", "grid.max_time_s", self.max_time_s, "a finite number > 0 (s) or None")

    @property
    def setups(self) -> list[tuple[int, int]]:
        """All (N, N_o) pairs, N outer."""
        return [(n, n_o) for n in self.vehicle_counts for n_o in self.obstacle_counts]

    def runs(self, overrides: Mapping[str, Any] | None = None, vehicle: VehicleConfig | None = None) -> list[RunSpec]:
        """Every run of the grid: setups (N outer, N_o inner), then seeds, then detection settings.

        Parameters
        ----------
        overrides : mapping, optional
            Controller overrides of every run (see :func:`flightstack.sim.run.apply_controller_overrides`).
        vehicle : VehicleConfig, optional
            Airframe of every vehicle; default :data:`DEFAULT_VEHICLE_FILE`.

        Returns
        -------
        list of RunSpec
        """
        vehicle = vehicle or load_vehicle(DEFAULT_VEHICLE_FILE)
        overrides = dict(overrides or {})
        return [RunSpec(grid=self, n_vehicles=n, n_obstacles=n_o, detection=d, seed=s, overrides=overrides,
                        vehicle=vehicle)
                for n, n_o in self.setups for s in self.seeds for d in self.detections]

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready fields."""
        return {"name": self.name, "vehicle_counts": list(self.vehicle_counts),
                "obstacle_counts": list(self.obstacle_counts), "detections": list(self.detections),
                "seeds": list(self.seeds), "scene": self.scene.as_dict(), "extra_time_s": self.extra_time_s,
                "max_time_s": self.max_time_s, "stop_at_goal": self.stop_at_goal}


#: The named grids of ``flightstack campaign --grid``: the paper's 480 runs and a small smoke test.
GRIDS: Mapping[str, CampaignGrid] = {
    "paper": CampaignGrid(name="paper", vehicle_counts=(3, 5, 10), obstacle_counts=(0, 5, 10, 20),
                          detections=DETECTION_SETTINGS, seeds=tuple(range(10)), extra_time_s=5.0),
    "smoke": CampaignGrid(name="smoke", vehicle_counts=(3,), obstacle_counts=(0, 5), detections=("unlimited", "bounds"),
                          seeds=(0,), scene=SceneSpec(box_min_m=(-3.0, -3.0, 0.5), box_max_m=(3.0, 3.0, 2.0),
                                                      obstacle_radius_range_m=(0.1, 0.4)),
                          extra_time_s=3.0),
}


@dataclass(frozen=True)
class RunSpec:
    """One run of a campaign: everything a worker needs (picklable).

    Attributes
    ----------
    grid : CampaignGrid
    n_vehicles, n_obstacles : int
    detection : str
    seed : int
    overrides : mapping
        Controller overrides.
    vehicle : VehicleConfig
        Airframe of every vehicle.
    run_dir : str or None
        Folder to keep the run's files in (``None``: a temporary folder, deleted).
    """

    grid: CampaignGrid
    n_vehicles: int
    n_obstacles: int
    detection: str
    seed: int
    overrides: Mapping[str, Any]
    vehicle: VehicleConfig
    run_dir: str | None = None

    @property
    def key(self) -> str:
        """Identity of the run within its campaign, e.g. ``N10-No20-bounds-s3``."""
        return run_key(self.n_vehicles, self.n_obstacles, self.detection, self.seed)

    def identity(self) -> dict[str, Any]:
        """The fields that identify the run in its row."""
        return {"key": self.key, "grid": self.grid.name, "n_vehicles": self.n_vehicles,
                "n_obstacles": self.n_obstacles, "detection": self.detection, "seed": self.seed,
                "overrides": dict(self.overrides)}


def run_key(n_vehicles: int, n_obstacles: int, detection: str, seed: int) -> str:
    """``N<N>-No<N_o>-<detection>-s<seed>``."""
    return f"N{n_vehicles}-No{n_obstacles}-{detection}-s{seed}"


def build_run_mission(spec: RunSpec) -> MissionConfig:
    """The mission of one campaign run: its scene, the paper's controller with the overrides, its time limit.

    Parameters
    ----------
    spec : RunSpec

    Returns
    -------
    MissionConfig
        With numeric detection ranges and ``duration_s`` = the run's time limit.

    Raises
    ------
    SceneError
        If the scene cannot be drawn.
    ConfigError
        On invalid overrides (or overrides of the detection ranges, which the detection setting owns).
    """
    from flightstack.sim.run import apply_controller_overrides, build_references

    overrides = dict(spec.overrides)
    for key in DETECTION_RANGE_KEYS:
        if key in overrides:
            raise ConfigError("the detection setting owns this field", key_path=f"controller.{key}",
                              value=overrides[key], allowed="choose the ranges with the grid's detection settings")
    grid = spec.grid
    scene = generate_scene(spec.n_vehicles, spec.n_obstacles, spec.seed, grid.scene,
                           vehicle_radius_m=spec.vehicle.radius_m,
                           safety_distance_quad_m=PAPER_CONTROLLER["safety_distance_quad_m"],
                           safety_distance_obstacle_m=PAPER_CONTROLLER["safety_distance_obstacle_m"])
    vehicles = tuple(VehicleEntry(id=i, start_m=tuple(scene.starts_m[i]), goal_m=tuple(scene.goals_m[i]),
                                  vehicle=spec.vehicle) for i in range(spec.n_vehicles))
    obstacles = tuple(ObstacleConfig(name=f"o{k}", position_m=tuple(scene.obstacle_pos_m[k]),
                                     radius_m=float(scene.obstacle_radius_m[k])) for k in range(spec.n_obstacles))
    mission = MissionConfig(name=f"{grid.name}-{spec.key}".replace("/", "_"), duration_s=1.0, arena=grid.scene.arena,
                            controller=ControllerConfig(**PAPER_CONTROLLER), vehicles=vehicles, obstacles=obstacles)
    mission = apply_controller_overrides(mission, overrides)
    quad_m, obstacle_m = detection_ranges(spec.detection, mission.controller,
                                          max_vehicle_radius_m=spec.vehicle.radius_m,
                                          max_obstacle_radius_m=grid.scene.obstacle_radius_range_m[1])
    mission = apply_controller_overrides(mission, dict(zip(DETECTION_RANGE_KEYS, (quad_m, obstacle_m), strict=True)))
    limit_s = max(ref.end_time_s for ref in build_references(mission)) + grid.extra_time_s
    if grid.max_time_s is not None:
        limit_s = min(limit_s, grid.max_time_s)
    return dataclasses.replace(mission, duration_s=limit_s)


def _json_float(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


def _metrics(summary: Mapping[str, Any]) -> dict[str, Any]:
    """The row fields taken from a run summary of :func:`~flightstack.sim.run.run_simulation`."""
    by_kind: dict[str, Counter[str]] = defaultdict(Counter)
    for pair in summary["pairs"].values():
        by_kind[pair["kind"]]["violations"] += pair["violations"]
        by_kind[pair["kind"]]["collisions"] += pair["collisions"]
    return {
        "violations": summary["violations"],
        "violations_quad": by_kind["quad"]["violations"],
        "violations_obstacle": by_kind["obstacle"]["violations"],
        "collisions": summary["collisions"],
        "collisions_quad": by_kind["quad"]["collisions"],
        "collisions_obstacle": by_kind["obstacle"]["collisions"],
        "min_margin_m": summary["min_margin_m"],
        "violation_t_s": [event["t_s"] for event in summary["events"] if event["kind"] == EVENT_VIOLATION],
        "goals_reached": summary["goals_reached"],
        "time_to_goal_s": summary["time_to_goal_s"],
        "left_arena": len(summary["left_arena"]),
        "infeasible_steps": summary["infeasible_steps"],
        "detour_steps": summary["detour_steps"],
        "control_steps": summary["control_steps"],
        "status_counts": summary["status_counts"],
        "solve_ms": summary["solve_ms"],
        "sim_s": summary["duration_s"],
        "time_limit_s": summary["duration_limit_s"],
        "stop_reason": summary["stop_reason"],
        "sim_wall_s": summary["wall_s"],
    }


def execute_run(spec: RunSpec, log_level: int = logging.ERROR) -> dict[str, Any]:
    """Simulate one campaign run and return its row; never raises for a failing run (an error row instead).

    Parameters
    ----------
    spec : RunSpec
    log_level : int
        Level of the ``flightstack`` loggers in this process during the run (the controllers warn a lot in
        crowded scenes; campaigns count the events instead).

    Returns
    -------
    dict
        ``spec.identity()`` plus ``status`` (``ok`` or ``error``), the detection ranges (``None`` = unlimited), the
        metrics (``violations``, ``violation_t_s`` (times of the first 100 safety events that were violations),
        ``collisions``, ``goals_reached``, ``time_to_goal_s``, ``infeasible_steps``, ``solve_ms``, ``sim_s``,
        ``time_limit_s``, ``stop_reason``, ...), ``wall_s`` (whole run), ``finished_at``
        and ``worker`` (host, pid, OpenMP threads); an error row has ``error`` and ``traceback`` instead of the
        metrics.
    """
    from flightstack.sim.run import run_simulation

    start = time.perf_counter()
    logger = logging.getLogger("flightstack")
    saved_level = logger.level
    logger.setLevel(log_level)
    row: dict[str, Any] = spec.identity()
    try:
        mission = build_run_mission(spec)
        row["detection_range_quad_m"] = _json_float(mission.controller.detection_range_quad_m)
        row["detection_range_obstacle_m"] = _json_float(mission.controller.detection_range_obstacle_m)
        with contextlib.ExitStack() as stack:
            run_dir = spec.run_dir or stack.enter_context(tempfile.TemporaryDirectory(prefix="flightstack-run-"))
            summary = run_simulation(mission, out_dir=run_dir, seed=spec.seed, progress=False, plots=False,
                                     stop_at_goal=spec.grid.stop_at_goal)
        row["status"] = STATUS_OK
        row.update(_metrics(summary))
    except Exception as exc:  # a failing run becomes an error row; the campaign goes on
        row["status"] = _STATUS_ERROR
        row["error"] = f"{type(exc).__name__}: {exc}"
        row["traceback"] = "".join(traceback.format_exc().splitlines(keepends=True)[-_TRACEBACK_LINES:])
        log.debug("run %s failed", spec.key, exc_info=True)
    finally:
        logger.setLevel(saved_level)
    row["wall_s"] = time.perf_counter() - start
    row["finished_at"] = _dt.datetime.now().astimezone().isoformat(timespec="seconds")
    row["worker"] = {"host": socket.gethostname(), "pid": os.getpid(),
                     "omp_num_threads": os.environ.get("OMP_NUM_THREADS")}
    return row


def _error_row(spec: RunSpec, exc: BaseException) -> dict[str, Any]:
    """The row of a run whose worker failed outside :func:`execute_run` (process died, cluster error)."""
    return {**spec.identity(), "status": _STATUS_ERROR, "error": f"{type(exc).__name__}: {exc}",
            "traceback": "", "wall_s": None,
            "finished_at": _dt.datetime.now().astimezone().isoformat(timespec="seconds"), "worker": None}


# --------------------------------------------------------------------------------------------------------------------
# Executors


@contextlib.contextmanager
def single_thread_env() -> Iterator[None]:
    """Set :data:`THREAD_ENV_VARS` to ``1`` while the block runs (for the worker processes started in it).

    Spawned worker processes inherit the environment when they start, before they import NumPy, so their BLAS and
    OpenMP libraries start with one thread. The previous values are restored on exit.
    """
    saved = {name: os.environ.get(name) for name in THREAD_ENV_VARS}
    os.environ.update({name: "1" for name in THREAD_ENV_VARS})
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


@contextlib.contextmanager
def local_pool(workers: int) -> Iterator[Any]:
    """A ``ProcessPoolExecutor`` of ``workers`` spawned single-threaded processes (see :func:`single_thread_env`).

    Parameters
    ----------
    workers : int
        Number of processes, >= 1.

    Yields
    ------
    concurrent.futures.ProcessPoolExecutor
    """
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    with single_thread_env():
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"))
        try:
            yield pool
        except BaseException:
            pool.shutdown(wait=True, cancel_futures=True)
            raise
        else:
            pool.shutdown(wait=True)


def _run_local(specs: Sequence[RunSpec], workers: int, log_level: int) -> Iterator[dict[str, Any]]:
    from concurrent.futures import as_completed

    with local_pool(workers) as pool:
        futures = {pool.submit(execute_run, spec, log_level): spec for spec in specs}
        for future in as_completed(futures):
            try:
                yield future.result()
            except Exception as exc:  # the worker process died
                yield _error_row(futures[future], exc)


def _run_dask(specs: Sequence[RunSpec], workers: int, log_level: int,
              scheduler: str | None) -> Iterator[dict[str, Any]]:
    from distributed import Client, LocalCluster, as_completed

    with contextlib.ExitStack() as stack:
        if scheduler:
            client = stack.enter_context(Client(scheduler))
        else:
            cluster = stack.enter_context(LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                                       dashboard_address=None))
            client = stack.enter_context(Client(cluster))
        log.info("dask client %s", client)
        token = uuid.uuid4().hex[:12]
        futures = {client.submit(execute_run, spec, log_level, pure=False, key=f"flightstack-{token}-{k}"): spec
                   for k, spec in enumerate(specs)}
        try:
            for future in as_completed(futures):
                try:
                    yield future.result()
                except Exception as exc:  # the worker died or the cluster failed the task
                    yield _error_row(futures[future], exc)
        finally:
            client.cancel(list(futures))


def _check_executor(executor: str, workers: int, scheduler: str | None) -> None:
    if executor not in EXECUTORS:
        raise CampaignError(f"unknown executor {executor!r}; use one of {', '.join(EXECUTORS)}")
    if workers < 1:
        raise CampaignError(f"--workers must be >= 1, got {workers}")
    if scheduler and executor != "dask":
        raise CampaignError("--scheduler needs --executor dask")


def execute_runs(specs: Sequence[RunSpec], *, workers: int = 1, executor: str = "local",
                 scheduler: str | None = None, log_level: int = logging.ERROR) -> Iterator[dict[str, Any]]:
    """Run campaign runs in parallel and yield their rows as they finish (in completion order).

    Parameters
    ----------
    specs : sequence of RunSpec
    workers : int
        Worker processes (``local``) or ``LocalCluster`` workers (``dask`` without a scheduler), >= 1.
    executor : str
        ``local`` or ``dask``.
    scheduler : str, optional
        Address of a running Dask scheduler (``dask`` only), e.g. ``tcp://10.0.0.5:8786``; the cluster's workers
        must have flightstack installed.
    log_level : int
        Log level of the ``flightstack`` loggers in the workers.

    Yields
    ------
    dict
        One row per run (see :func:`execute_run`).

    Raises
    ------
    CampaignError
        On an unknown executor, fewer than one worker, or a scheduler without the ``dask`` executor.
    """
    _check_executor(executor, workers, scheduler)
    if not specs:
        return
    if executor == "local":
        yield from _run_local(specs, workers, log_level)
    else:
        yield from _run_dask(specs, workers, log_level, scheduler)


# --------------------------------------------------------------------------------------------------------------------
# Campaign


def parse_overrides(items: Iterable[str]) -> dict[str, Any]:
    """Controller overrides from ``KEY=VALUE`` texts (values read as YAML: numbers, true/false, words, lists).

    ``weights.position=[10, 10, 40]`` sets one field of the weights section.

    Parameters
    ----------
    items : iterable of str

    Returns
    -------
    dict

    Raises
    ------
    ConfigError
        On an item without ``=`` or with an unreadable value.
    """
    overrides: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError("not KEY=VALUE", key_path="--set", value=item, allowed="e.g. deadlock=right_hand")
        try:
            value = yaml.safe_load(text)
        except yaml.YAMLError:
            raise ConfigError("unreadable value", key_path=f"--set {key}", value=text,
                              allowed="a YAML scalar or list") from None
        section, dot, sub = key.partition(".")
        if dot:
            overrides.setdefault(section, {})[sub] = value
        else:
            overrides[key] = value
    return overrides


def override_tag(overrides: Mapping[str, Any]) -> str:
    """Short text of the overrides for names, e.g. ``deadlock=right_hand``; ``""`` without overrides."""
    parts = []
    for key in sorted(overrides):
        value = overrides[key]
        if isinstance(value, Mapping):
            parts += [f"{key}.{sub}={json.dumps(value[sub])}" for sub in sorted(value)]
        else:
            parts.append(f"{key}={value if isinstance(value, str) else json.dumps(value)}")
    return ",".join(parts)


def default_campaign_dir(grid: str, overrides: Mapping[str, Any] | None = None, *,
                         root: str | os.PathLike[str] = "runs") -> Path:
    """``runs/campaign-<grid>[-<overrides>]`` (relative to the working directory; the same folder for a resume).

    Parameters
    ----------
    grid : str
        Grid name.
    overrides : mapping, optional
        Controller overrides, put into the name (see :func:`override_tag`).
    root : str or Path
        Parent folder.

    Returns
    -------
    Path
    """
    tag = override_tag(overrides or {})
    name = f"campaign-{grid}" + (f"-{tag}" if tag else "")
    return Path(root) / re.sub(r"[^A-Za-z0-9._=,+-]", "_", name)


def read_rows(path: str | os.PathLike[str], *, repair: bool = False) -> list[dict[str, Any]]:
    """The rows of a ``runs.jsonl`` file, skipping lines that are not complete JSON objects.

    Parameters
    ----------
    path : str or Path
        The file; a missing file has no rows.
    repair : bool
        Rewrite the file without the unreadable lines (e.g. the truncated last line of an interrupted campaign),
        so that appended rows start on a line of their own.

    Returns
    -------
    list of dict
        In file order; a key that appears more than once is kept once, its last ``ok`` row winning (else its
        last row).
    """
    path = Path(path)
    if not path.exists():
        return []
    text = path.read_text(encoding="utf-8", errors="replace")
    rows: list[dict[str, Any]] = []
    bad = 0
    for line in text.splitlines():
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            bad += 1
            continue
        if isinstance(row, dict) and "key" in row:
            rows.append(row)
        else:
            bad += 1
    by_key: dict[str, dict[str, Any]] = {}
    for row in rows:
        old = by_key.get(row["key"])
        if old is None or row.get("status") == STATUS_OK or old.get("status") != STATUS_OK:
            by_key[row["key"]] = row
    unique = list(by_key.values())
    if bad:
        log.warning("%s: skipped %d unreadable line(s)", path, bad)
    if repair and (bad or len(unique) != len(rows) or (text and not text.endswith("\n"))):
        _write_rows(path, unique)
    return unique


def _write_rows(path: Path, rows: Sequence[Mapping[str, Any]]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", encoding="utf-8") as stream:
        for row in rows:
            stream.write(json.dumps(row, allow_nan=False) + "\n")
    os.replace(tmp, path)


def _manifest(grid: CampaignGrid, overrides: Mapping[str, Any]) -> dict[str, Any]:
    from flightstack import __version__

    return {"grid": grid.as_dict(), "overrides": dict(overrides), "controller": dict(PAPER_CONTROLLER),
            "flightstack_version": __version__, "python": platform.python_version()}


def run_campaign(grid: CampaignGrid, out_dir: str | os.PathLike[str], *, workers: int = 1, executor: str = "local",
                 scheduler: str | None = None, resume: bool = False, overrides: Mapping[str, Any] | None = None,
                 keep_runs: bool = False, progress: bool = True, log_level: int = logging.ERROR) -> dict[str, Any]:
    """Run (or resume) a campaign and write its report.

    Parameters
    ----------
    grid : CampaignGrid
    out_dir : str or Path
        Output folder (created): ``campaign.json`` (the grid and overrides), ``runs.jsonl``, then the report files
        of :func:`write_report`.
    workers : int
        Parallel workers, >= 1.
    executor : str
        ``local`` (worker processes) or ``dask``.
    scheduler : str, optional
        Dask scheduler address (``dask`` only); default a ``LocalCluster`` of ``workers`` processes.
    resume : bool
        Continue the campaign in ``out_dir``: runs with an ``ok`` row are skipped, error rows are retried, a
        truncated last line is dropped. Without it an ``out_dir`` that already has rows is refused.
    overrides : mapping, optional
        Controller overrides of every run, recorded in every row.
    keep_runs : bool
        Keep each run's folder (``summary.json`` and CSV files, no plots) under ``out_dir/runs/<key>``.
    progress : bool
        Show a progress bar with an ETA.
    log_level : int
        Level of the ``flightstack`` loggers in the workers.

    Returns
    -------
    dict
        What :func:`write_report` returns, plus ``ran`` (runs executed now) and ``skipped`` (already done).

    Raises
    ------
    CampaignError
        If ``out_dir`` has rows and ``resume`` is false, or its ``campaign.json`` is for another grid or other
        overrides, or on an unknown executor.
    ConfigError
        On invalid overrides.
    """
    _check_executor(executor, workers, scheduler)
    overrides = dict(overrides or {})
    out = Path(out_dir)
    runs_path = out / RUNS_FILE
    manifest = _manifest(grid, overrides)
    manifest_path = out / MANIFEST_FILE
    if runs_path.exists() and runs_path.stat().st_size > 0 and not resume:
        raise CampaignError(f"{runs_path} already has runs: pass --resume to continue that campaign, or choose "
                            "another --out")
    if resume and manifest_path.exists():
        old = json.loads(manifest_path.read_text(encoding="utf-8"))
        for key in ("grid", "overrides"):
            if old.get(key) != json.loads(json.dumps(manifest[key])):
                raise CampaignError(f"{manifest_path}: the campaign there has another {key} ({old.get(key)!r}); "
                                    "resume it with the same settings, or choose another --out")
    specs = grid.runs(overrides)
    build_run_mission(specs[0])  # invalid overrides fail here, not in every worker
    out.mkdir(parents=True, exist_ok=True)
    manifest_path.write_text(json.dumps(manifest, indent=2) + "\n", encoding="utf-8")
    previous = read_rows(runs_path, repair=True)
    kept = [row for row in previous if row.get("status") == STATUS_OK]
    if len(kept) < len(previous):  # error rows are retried: drop them so that no key appears twice
        log.info("%s: retrying %d failed run(s)", runs_path, len(previous) - len(kept))
        _write_rows(runs_path, kept)
    done = {row["key"] for row in kept}
    valid = {spec.key for spec in specs}
    extra = done - valid
    if extra:
        log.warning("%s has %d row(s) outside the grid (kept, not reported): %s", runs_path, len(extra),
                    ", ".join(sorted(extra)[:5]))
    # Largest scenes first: the progress bar's ETA does not start optimistic, and no long run is left for the end.
    pending = sorted((spec for spec in specs if spec.key not in done),
                     key=lambda spec: (-spec.n_vehicles, -spec.n_obstacles))
    if keep_runs:
        pending = [dataclasses.replace(spec, run_dir=str(out / "runs" / spec.key.replace("/", "_")))
                   for spec in pending]
    log.info("campaign %s: %d runs, %d done, %d to run with %d %s worker(s)", grid.name, len(specs),
             len(specs) - len(pending), len(pending), workers, executor)
    from tqdm.auto import tqdm

    ran = 0
    totals: Counter[str] = Counter()
    with runs_path.open("a", encoding="utf-8") as stream, \
            tqdm(total=len(pending), desc=f"campaign {grid.name}", unit="run", disable=not progress) as bar:
        for row in execute_runs(pending, workers=workers, executor=executor, scheduler=scheduler,
                                log_level=log_level):
            stream.write(json.dumps(row, allow_nan=False) + "\n")
            stream.flush()
            ran += 1
            totals["violations"] += row.get("violations") or 0
            totals["errors"] += row["status"] == _STATUS_ERROR
            bar.set_postfix(violations=totals["violations"], errors=totals["errors"], refresh=False)
            bar.update(1)
            if row["status"] == _STATUS_ERROR:
                log.warning("run %s failed: %s", row["key"], row["error"])
    report = write_report(out)
    report.update(ran=ran, skipped=len(specs) - len(pending))
    return report


# --------------------------------------------------------------------------------------------------------------------
# Summary and report


def _median(values: Sequence[float]) -> float | None:
    return float(statistics.median(values)) if values else None


def detection_order(detections: Iterable[str]) -> list[str]:
    """The distinct detection settings, the paper's first in its order, then any others sorted."""
    seen = list(dict.fromkeys(detections))
    known = [d for d in DETECTION_SETTINGS if d in seen]
    return known + sorted(d for d in seen if d not in known)


def summarise(rows: Iterable[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Per (N, N_o, detection setting) totals of a campaign's rows.

    Parameters
    ----------
    rows : iterable of dict
        Rows of ``runs.jsonl`` (see :func:`execute_run`).

    Returns
    -------
    list of dict
        Sorted by N, N_o and detection setting (paper order). Keys: ``n_vehicles``, ``n_obstacles``,
        ``detection``, ``detection_range_quad_m``, ``detection_range_obstacle_m`` (``None``: unlimited), ``runs``
        (ok rows), ``errors``, ``violations``, ``violations_quad``, ``violations_obstacle``, ``collisions``,
        ``runs_with_violations``, ``goal_reach_pct`` (vehicles at their goal, % of all vehicles of the ok runs),
        ``median_time_to_goal_s`` (over the vehicles that reached their goal), ``infeasible_steps``,
        ``infeasible_pct`` (of all control steps), ``solve_ms_median`` and ``solve_ms_p95`` (medians over the runs
        of each run's median and 95th percentile), ``solve_ms_max``, ``sim_s`` and ``wall_s`` (sums).
    """
    groups: dict[tuple[int, int, str], list[Mapping[str, Any]]] = defaultdict(list)
    for row in rows:
        groups[(row["n_vehicles"], row["n_obstacles"], row["detection"])].append(row)
    order = {d: k for k, d in enumerate(detection_order(d for _, _, d in groups))}
    out = []
    for (n, n_o, detection) in sorted(groups, key=lambda g: (g[0], g[1], order[g[2]])):
        members = groups[(n, n_o, detection)]
        ok = [r for r in members if r.get("status") == STATUS_OK]
        times = [t for r in ok for t in r["time_to_goal_s"] if t is not None]
        steps = sum(r["control_steps"] for r in ok)
        infeasible = sum(r["infeasible_steps"] for r in ok)
        solve = [r["solve_ms"] for r in ok if r["solve_ms"]["median"] is not None]
        ranges = ok[0] if ok else members[0]
        out.append({
            "n_vehicles": n, "n_obstacles": n_o, "detection": detection,
            "detection_range_quad_m": ranges.get("detection_range_quad_m"),
            "detection_range_obstacle_m": ranges.get("detection_range_obstacle_m"),
            "runs": len(ok), "errors": len(members) - len(ok),
            "violations": sum(r["violations"] for r in ok),
            "violations_quad": sum(r["violations_quad"] for r in ok),
            "violations_obstacle": sum(r["violations_obstacle"] for r in ok),
            "collisions": sum(r["collisions"] for r in ok),
            "runs_with_violations": sum(r["violations"] > 0 for r in ok),
            "goal_reach_pct": (100.0 * sum(r["goals_reached"] for r in ok) / (n * len(ok))) if ok else None,
            "median_time_to_goal_s": _median(times),
            "infeasible_steps": infeasible,
            "infeasible_pct": 100.0 * infeasible / steps if steps else None,
            "solve_ms_median": _median([s["median"] for s in solve]),
            "solve_ms_p95": _median([s["p95"] for s in solve]),
            "solve_ms_max": max((s["max"] for s in solve), default=None),
            "sim_s": sum(r["sim_s"] for r in ok),
            "wall_s": sum(r["wall_s"] or 0.0 for r in members),
        })
    return out


_SUMMARY_COLUMNS = ("n_vehicles", "n_obstacles", "detection", "detection_range_quad_m", "detection_range_obstacle_m",
                    "runs", "errors", "violations", "violations_quad", "violations_obstacle", "collisions",
                    "runs_with_violations", "goal_reach_pct", "median_time_to_goal_s", "infeasible_steps",
                    "infeasible_pct", "solve_ms_median", "solve_ms_p95", "solve_ms_max", "sim_s", "wall_s")


def _cell(value: Any, digits: int = 3) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.{digits}g}" if abs(value) < 1e4 else f"{value:.0f}"
    return str(value)


def _range_cell(value: float | None) -> str:
    return "inf" if value is None else f"{value:.2f}"


def _write_summary_csv(path: Path, groups: Sequence[Mapping[str, Any]]) -> None:
    with path.open("w", newline="", encoding="utf-8") as stream:
        writer = csv.writer(stream)
        writer.writerow(_SUMMARY_COLUMNS)
        for g in groups:
            writer.writerow(["" if g[c] is None else (f"{g[c]:.6g}" if isinstance(g[c], float) else g[c])
                             for c in _SUMMARY_COLUMNS])


def _setup_tables(groups: Sequence[Mapping[str, Any]]) -> list[str]:
    """Markdown: one table per setup (N, N_o), one row per detection setting."""
    lines: list[str] = []
    by_setup: dict[tuple[int, int], list[Mapping[str, Any]]] = defaultdict(list)
    for g in groups:
        by_setup[(g["n_vehicles"], g["n_obstacles"])].append(g)
    header = ("| detection | R_dd / R_ddo (m) | runs | violations (quad/obst) | collisions | goal reach | "
              "median time to goal (s) | infeasible steps | solve ms median / p95 |")
    for (n, n_o), members in by_setup.items():
        lines += [f"### N = {n}, N_o = {n_o}", "", header, "|" + "---|" * 9]
        for g in members:
            errors = f" (+{g['errors']} errors)" if g["errors"] else ""
            reach = "" if g["goal_reach_pct"] is None else f"{g['goal_reach_pct']:.0f} %"
            lines.append(
                f"| {g['detection']} | {_range_cell(g['detection_range_quad_m'])} / "
                f"{_range_cell(g['detection_range_obstacle_m'])} | {g['runs']}{errors} | {g['violations']} "
                f"({g['violations_quad']}/{g['violations_obstacle']}) | {g['collisions']} | {reach} | "
                f"{_cell(g['median_time_to_goal_s'])} | {g['infeasible_steps']} ({_cell(g['infeasible_pct'], 2)} %) | "
                f"{_cell(g['solve_ms_median'])} / {_cell(g['solve_ms_p95'])} |")
        lines.append("")
    return lines


def _total(groups: Sequence[Mapping[str, Any]], detection: str,
           where: Callable[[Mapping[str, Any]], bool] = lambda g: True) -> tuple[int, int]:
    """(violations, setups) of the groups of a detection setting that pass ``where``."""
    chosen = [g for g in groups if g["detection"] == detection and where(g) and g["runs"]]
    return sum(g["violations"] for g in chosen), len(chosen)


def check_claims(groups: Sequence[Mapping[str, Any]]) -> list[dict[str, str]]:
    """Compare a campaign's summary with the paper's claims about Fig. 3.

    Parameters
    ----------
    groups : sequence of dict
        Output of :func:`summarise`.

    Returns
    -------
    list of dict
        ``claim``, ``rule`` (how it is checked), ``verdict`` (``holds``, ``does not hold`` or ``not covered`` when
        the campaign has no run for it) and ``detail`` (the numbers).
    """
    claims = []

    def add(claim: str, rule: str, covered: bool, ok: bool, detail: str) -> None:
        claims.append({"claim": claim, "rule": rule, "verdict": ("holds" if ok else "does not hold") if covered
                       else "not covered", "detail": detail})

    small, n_small = _total(groups, "bounds", lambda g: g["n_vehicles"] <= 5 and g["n_obstacles"] <= 5)
    add("With the bounds, all robots stay safe for N <= 5 and N_o <= 5.",
        "total violations at `bounds` over the setups with N <= 5, N_o <= 5 is 0", n_small > 0, small == 0,
        f"{small} violation(s) over {n_small} setup(s)")
    dense = [g for g in groups if g["detection"] == "bounds" and g["n_vehicles"] == 10 and g["n_obstacles"] >= 10
             and g["runs"]]
    add("With the bounds, N = 10 and N_o >= 10 give at most 4 violations.",
        "total violations at `bounds` is <= 4 in each setup with N = 10, N_o >= 10", bool(dense),
        all(g["violations"] <= 4 for g in dense),
        ", ".join(f"N_o = {g['n_obstacles']}: {g['violations']}" for g in dense) or "no such setup")
    b_total, b_setups = _total(groups, "bounds")
    u_total, u_setups = _total(groups, "unlimited")
    add("The bounds do not affect overall safety compared with an unlimited range.",
        "total violations at `bounds` <= total at `unlimited` + 2 (over all setups)", b_setups > 0 and u_setups > 0,
        b_total <= u_total + 2, f"bounds {b_total}, unlimited {u_total}")
    r_total, r_setups = _total(groups, "1.0/1.5")
    per_setup = {(g["n_vehicles"], g["n_obstacles"]): g["violations"] for g in groups
                 if g["detection"] == "bounds" and g["runs"]}
    restrictive = [g for g in groups if g["detection"] == "1.0/1.5" and g["runs"]
                   and (g["n_vehicles"], g["n_obstacles"]) in per_setup]
    add("At 1.0/1.5 m the number of violations increases dramatically.",
        "total at `1.0/1.5` >= 2 x max(total at `bounds`, 1), and `1.0/1.5` >= `bounds` in every setup",
        r_setups > 0 and b_setups > 0,
        r_total >= 2 * max(b_total, 1) and all(g["violations"] >= per_setup[(g["n_vehicles"], g["n_obstacles"])]
                                               for g in restrictive),
        f"1.0/1.5 {r_total}, bounds {b_total}")
    return claims


def _plot_violations(path: Path, groups: Sequence[Mapping[str, Any]], title: str) -> None:
    """Fig. 3 layout: one panel per N, total violations per N_o as bars grouped by detection setting."""
    from flightstack.sim.plots import _new_figure, _save

    counts = sorted({g["n_vehicles"] for g in groups})
    obstacles = sorted({g["n_obstacles"] for g in groups})
    detections = detection_order(g["detection"] for g in groups)
    fig = _new_figure(3.6 * max(len(counts), 1), 3.4)
    axes: list[Axes] = list(np.atleast_1d(fig.subplots(1, max(len(counts), 1), sharey=True)))
    width = 0.8 / max(len(detections), 1)
    value = {(g["n_vehicles"], g["n_obstacles"], g["detection"]): g["violations"] for g in groups if g["runs"]}
    labels = {d: d for d in detections}
    for g in groups:  # the bounds with their numbers
        if g["detection"] == "bounds" and g["detection_range_quad_m"] is not None:
            labels["bounds"] = f"bounds {g['detection_range_quad_m']:.2f}/{g['detection_range_obstacle_m']:.2f}"
    for ax, n in zip(axes, counts, strict=False):
        x = np.arange(len(obstacles), dtype=float)
        for k, detection in enumerate(detections):
            heights = [value.get((n, n_o, detection), np.nan) for n_o in obstacles]
            bars = ax.bar(x + (k - (len(detections) - 1) / 2) * width, heights, width, label=labels[detection])
            ax.bar_label(bars, labels=["" if math.isnan(h) else f"{h:.0f}" for h in heights], fontsize=7)
        ax.set_xticks(x, [str(n_o) for n_o in obstacles])
        ax.set_xlabel("number of obstacles $N_o$")
        ax.set_title(f"N = {n}")
        ax.grid(axis="y", alpha=0.3)
    from matplotlib.ticker import MaxNLocator

    top = max((v for v in value.values()), default=0)
    for ax in axes:
        ax.set_ylim(0.0, 1.15 * max(top, 1))
        ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    axes[0].set_ylabel("total barrier violations")
    axes[0].legend(title="$R_{dd}$ / $R_{ddo}$ (m)", fontsize=7, title_fontsize=7)
    fig.suptitle(title)
    _save(fig, path, dpi=150)


def write_report(out_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """Summarise a campaign folder's ``runs.jsonl``: ``summary.csv``, ``summary.md``, ``violations.png``, ``report.md``.

    Parameters
    ----------
    out_dir : str or Path
        Campaign folder with ``runs.jsonl`` (and ``campaign.json``, if written by :func:`run_campaign`).

    Returns
    -------
    dict
        ``out_dir``, ``rows``, ``ok``, ``errors``, ``violations``, ``collisions``, ``sim_s``, ``wall_s``,
        ``groups`` (:func:`summarise`), ``claims`` (:func:`check_claims`), ``files``.

    Raises
    ------
    CampaignError
        If the folder has no readable rows.
    """
    out = Path(out_dir)
    rows = read_rows(out / RUNS_FILE)
    if not rows:
        raise CampaignError(f"{out / RUNS_FILE}: no runs to report")
    manifest_path = out / MANIFEST_FILE
    manifest = json.loads(manifest_path.read_text(encoding="utf-8")) if manifest_path.exists() else {}
    grid = manifest.get("grid", {})
    if grid:
        valid = {run_key(n, n_o, d, s) for n in grid["vehicle_counts"] for n_o in grid["obstacle_counts"]
                 for d in grid["detections"] for s in grid["seeds"]}
        rows = [row for row in rows if row["key"] in valid]
    groups = summarise(rows)
    claims = check_claims(groups)
    ok = [r for r in rows if r.get("status") == STATUS_OK]
    errors = [r for r in rows if r.get("status") != STATUS_OK]
    overrides = manifest.get("overrides") or (rows[0].get("overrides") or {})
    tag = override_tag(overrides)
    name = grid.get("name") or rows[0].get("grid", "campaign")
    title = f"Campaign {name}" + (f" ({tag})" if tag else "")
    totals = {"rows": len(rows), "ok": len(ok), "errors": len(errors),
              "violations": sum(r["violations"] for r in ok), "collisions": sum(r["collisions"] for r in ok),
              "sim_s": sum(r["sim_s"] for r in ok), "wall_s": sum(r["wall_s"] or 0.0 for r in rows)}
    expected = None
    if grid:
        expected = (len(grid["vehicle_counts"]) * len(grid["obstacle_counts"]) * len(grid["detections"])
                    * len(grid["seeds"]))

    _write_summary_csv(out / "summary.csv", groups)
    (out / "summary.md").write_text("\n".join([f"# {title}: summary", "", *_setup_tables(groups)]),
                                    encoding="utf-8")
    _plot_violations(out / "violations.png", groups, f"{title}: total barrier violations")

    reached = sum(r["goals_reached"] for r in ok)
    vehicles = sum(r["n_vehicles"] for r in ok)
    stops = Counter(r["stop_reason"] for r in ok)
    lines = [f"# {title}", ""]
    if grid:
        scene = grid["scene"]
        cap = f", capped at {grid['max_time_s']:g} s" if grid.get("max_time_s") else ""
        lines += [
            "## Grid", "",
            f"- Setups: N in {grid['vehicle_counts']}, N_o in {grid['obstacle_counts']}; detection settings "
            f"{', '.join(grid['detections'])}; seeds {grid['seeds'][0]}..{grid['seeds'][-1]} "
            f"({len(grid['seeds'])} per setting): {expected} runs.",
            f"- Scenes: starts, goals and obstacle centres uniform in {scene['box_min_m']} .. {scene['box_max_m']} m, "
            f"obstacle radii uniform in {scene['obstacle_radius_range_m']} m; starts (goals) at least "
            f"d_s + 2 r_q + {scene['clearance_margin_m']:g} m apart and r_o + r_q + d_so + "
            f"{scene['clearance_margin_m']:g} m from every obstacle; arena walls {scene['arena_margin_m']:g} m "
            f"outside the box, z in {scene['arena_z_m']} m.",
            f"- Controller: profile {overrides.get('profile', 'default')}, "
            f"{', '.join(f'{k} {v:g}' for k, v in manifest['controller'].items())}"
            + (f"; overrides: {tag}" if tag else "") + ".",
            f"- Time limit per run: the end of the slowest minimum-jerk reference + {grid['extra_time_s']:g} s{cap}; "
            + ("a run stops 1 s after every vehicle is at its goal." if grid["stop_at_goal"] else
               "runs do not stop at the goal."),
            "",
        ]
    lines += [
        "## Totals", "",
        f"- Runs: {len(ok)} ok, {len(errors)} errors" + (f", {expected - len(rows)} missing" if expected and
                                                         expected > len(rows) else "") + ".",
        f"- Barrier violations {totals['violations']}, collisions {totals['collisions']}; goals reached "
        f"{reached}/{vehicles}.",
        f"- Stop reasons: {', '.join(f'{k} {v}' for k, v in stops.most_common())}.",
        f"- Simulated {totals['sim_s']:.0f} s in {totals['wall_s']:.0f} s of worker wall time.",
        "",
        "## The paper's claims", "",
        "| claim | check | verdict | numbers |", "|---|---|---|---|",
        *[f"| {c['claim']} | {c['rule']} | **{c['verdict']}** | {c['detail']} |" for c in claims],
        "",
        "## Per setup", "", "![total barrier violations](violations.png)", "",
        *_setup_tables(groups),
    ]
    if errors:
        lines += ["## Errors", "", *[f"- `{r['key']}`: {r['error']}" for r in errors], ""]
    (out / "report.md").write_text("\n".join(lines), encoding="utf-8")
    files = [str(out / name) for name in ("summary.csv", "summary.md", "violations.png", "report.md")]
    return {"out_dir": str(out), **totals, "groups": groups, "claims": claims, "files": files}


# --------------------------------------------------------------------------------------------------------------------
# Throughput benchmark


def benchmark_campaign(*, workers: int = 2, seconds: float = 10.0, n_vehicles: int = 10, n_obstacles: int = 10,
                       scenes: int | None = None, progress: bool = False) -> dict[str, Any]:
    """Campaign throughput in simulated vehicle-seconds per wall-second, with 1 worker and with ``workers``.

    The same ``scenes`` random scenes (seeds 0, 1, ...; detection setting ``bounds``; no stop at the goal) are run
    for ``seconds`` simulated seconds each, first by one worker process, then by ``workers`` processes.

    Parameters
    ----------
    workers : int
        Workers of the parallel pass, >= 1 (1: only the serial pass).
    seconds : float
        Simulated seconds per run, > 0.
    n_vehicles, n_obstacles : int
        Scene size.
    scenes : int, optional
        Runs per pass; default ``max(2, workers)``.
    progress : bool
        Log each finished run.

    Returns
    -------
    dict
        ``n_vehicles``, ``n_obstacles``, ``seconds``, ``scenes``, ``passes`` (list of ``{workers, wall_s,
        vehicle_s, vehicle_s_per_wall_s, vehicle_s_per_wall_s_per_core, sim_s_per_wall_s_per_run, errors}``) and
        ``parallel_efficiency`` (per-core throughput of the last pass / the first).
    """
    if not (math.isfinite(seconds) and seconds > 0.0):
        raise ValueError(f"seconds must be > 0, got {seconds!r}")
    scenes = max(2, workers) if scenes is None else scenes
    grid = CampaignGrid(name="bench", vehicle_counts=(n_vehicles,), obstacle_counts=(n_obstacles,),
                        detections=("bounds",), seeds=tuple(range(scenes)), max_time_s=float(seconds),
                        stop_at_goal=False)
    specs = grid.runs()
    passes = []
    for count in dict.fromkeys((1, workers)):
        start = time.perf_counter()
        rows = []
        for row in execute_runs(specs, workers=count):
            rows.append(row)
            if progress:
                log.warning("bench: %d worker(s): %s done in %.1f s", count, row["key"], row["wall_s"] or 0.0)
        wall = time.perf_counter() - start
        ok = [r for r in rows if r["status"] == STATUS_OK]
        vehicle_s = sum(r["n_vehicles"] * r["sim_s"] for r in ok)
        passes.append({"workers": count, "wall_s": wall, "vehicle_s": vehicle_s,
                       "vehicle_s_per_wall_s": vehicle_s / wall,
                       "vehicle_s_per_wall_s_per_core": vehicle_s / wall / count,
                       "sim_s_per_wall_s_per_run": (sum(r["sim_s"] for r in ok) / sum(r["wall_s"] for r in ok)
                                                    if ok else None),
                       "errors": len(rows) - len(ok)})
    return {"n_vehicles": n_vehicles, "n_obstacles": n_obstacles, "seconds": float(seconds), "scenes": scenes,
            "cpu_count": os.cpu_count(), "passes": passes,
            "parallel_efficiency": passes[-1]["vehicle_s_per_wall_s_per_core"]
            / passes[0]["vehicle_s_per_wall_s_per_core"]}


def format_benchmark(report: Mapping[str, Any]) -> str:
    """The benchmark of :func:`benchmark_campaign` as a small table (no trailing newline)."""
    lines = [f"Campaign throughput: N = {report['n_vehicles']}, N_o = {report['n_obstacles']}, "
             f"{report['scenes']} scenes x {report['seconds']:g} s simulated (cpu count {report['cpu_count']})", "",
             f"  {'workers':>7}{'wall s':>9}{'vehicle-s':>11}{'veh-s/wall-s':>14}{'per core':>10}{'errors':>8}"]
    for p in report["passes"]:
        lines.append(f"  {p['workers']:>7}{p['wall_s']:>9.1f}{p['vehicle_s']:>11.0f}{p['vehicle_s_per_wall_s']:>14.2f}"
                     f"{p['vehicle_s_per_wall_s_per_core']:>10.2f}{p['errors']:>8}")
    lines += ["", f"  parallel efficiency (per-core throughput, last pass / 1 worker): "
                  f"{report['parallel_efficiency']:.2f}"]
    return "\n".join(lines)

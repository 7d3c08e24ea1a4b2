"""The runs of a simulation campaign: the grid, one run's mission and result row, and the rows on disk.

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

A run goes through one of two paths (:data:`THROUGH`): ``sim``, the in-process simulator
(:func:`flightstack.sim.run.run_simulation`), or ``fly``, the full MAVLink path in lockstep
(:func:`flightstack.fly.fly` with ``lockstep=True``: the emulator and one onboard process per vehicle, which take
off from the ground below their starts, fly start -> goal and land; the mission is written to the run folder as
``mission.yaml``). A ``fly`` row is judged on the emulator's ground truth and has the same metrics except the
simulator's own (``left_arena``, ``detour_steps``), plus the legs flown and the process exit codes, so the two
paths' numbers compare on the same scenes (``flightstack campaign-compare``).

A run that raises is recorded as an error row (and retried by a resumed campaign); it does not stop the campaign.
Each finished run is one JSON object per line of ``runs.jsonl`` (:func:`read_rows`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as _dt
import json
import logging
import math
import os
import re
import socket
import tempfile
import time
import traceback
from collections import Counter, defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import yaml
from numpy.typing import NDArray

from flightstack.config import (
    DETECTION_RANGE_KEYS,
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
from flightstack.sim.scenes import SceneSpec, generate_scene

if TYPE_CHECKING:
    pass

__all__ = [
    "DEFAULT_VEHICLE_FILE",
    "DETECTION_SETTINGS",
    "GRIDS",
    "MANIFEST_FILE",
    "PAPER_CONTROLLER",
    "RUNS_FILE",
    "STATUS_ERROR",
    "STATUS_OK",
    "THROUGH",
    "CampaignError",
    "CampaignGrid",
    "RunSpec",
    "build_run_mission",
    "detection_ranges",
    "error_row",
    "execute_run",
    "override_tag",
    "parse_overrides",
    "read_rows",
    "run_key",
    "write_rows",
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

#: Files of a campaign folder: one JSON row per finished run, and the grid with the controller.
RUNS_FILE = "runs.jsonl"
MANIFEST_FILE = "campaign.json"
#: ``status`` of a row whose run finished.
STATUS_OK = "ok"
STATUS_ERROR = "error"
#: The paths a campaign run can take: the in-process simulator, or ``flightstack fly --lockstep``.
THROUGH = ("sim", "fly")
_TRACEBACK_LINES = 12


class CampaignError(FlightstackError):
    """A campaign cannot start or be reported as asked (existing output without resume, mismatching grid, ...)."""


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
            raise ConfigError("empty grid", key_path="grid", value=self.name,
                              allowed="at least one N, N_o, detection setting and seed")
        if min(self.vehicle_counts) < 1 or min(self.obstacle_counts) < 0 or min(self.seeds) < 0:
            raise ConfigError("out of range", key_path="grid",
                              value=(self.vehicle_counts, self.obstacle_counts, self.seeds),
                              allowed="N >= 1, N_o >= 0, seeds >= 0")
        for setting in self.detections:
            if setting not in ("unlimited", "bounds"):
                detection_ranges(setting, ControllerConfig(), max_vehicle_radius_m=0.0, max_obstacle_radius_m=0.0)
        if not (math.isfinite(self.extra_time_s) and self.extra_time_s >= 0.0):
            raise ConfigError("out of range", key_path="grid.extra_time_s", value=self.extra_time_s,
                              allowed="a finite number >= 0 (s)")
        if self.max_time_s is not None and not (math.isfinite(self.max_time_s) and self.max_time_s > 0.0):
            raise ConfigError("out of range", key_path="grid.max_time_s", value=self.max_time_s,
                              allowed="a finite number > 0 (s) or None")

    @property
    def setups(self) -> list[tuple[int, int]]:
        """All (N, N_o) pairs, N outer."""
        return [(n, n_o) for n in self.vehicle_counts for n_o in self.obstacle_counts]

    def runs(self, overrides: Mapping[str, Any] | None = None, vehicle: VehicleConfig | None = None,
             through: str = "sim") -> list[RunSpec]:
        """Every run of the grid: setups (N outer, N_o inner), then seeds, then detection settings.

        Parameters
        ----------
        overrides : mapping, optional
            Controller overrides of every run (see :func:`flightstack.sim.run.apply_controller_overrides`).
        vehicle : VehicleConfig, optional
            Airframe of every vehicle; default :data:`DEFAULT_VEHICLE_FILE`.
        through : str
            The path of every run (:data:`THROUGH`).

        Returns
        -------
        list of RunSpec
        """
        vehicle = vehicle or load_vehicle(DEFAULT_VEHICLE_FILE)
        overrides = dict(overrides or {})
        return [RunSpec(grid=self, n_vehicles=n, n_obstacles=n_o, detection=d, seed=s, overrides=overrides,
                        vehicle=vehicle, through=through)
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
    through : str
        ``sim`` or ``fly`` (:data:`THROUGH`).
    """

    grid: CampaignGrid
    n_vehicles: int
    n_obstacles: int
    detection: str
    seed: int
    overrides: Mapping[str, Any]
    vehicle: VehicleConfig
    run_dir: str | None = None
    through: str = "sim"

    def __post_init__(self) -> None:
        if self.through not in THROUGH:
            raise CampaignError(f"unknown path {self.through!r} of a campaign run; use one of {', '.join(THROUGH)}")

    @property
    def key(self) -> str:
        """Identity of the run within its campaign, e.g. ``N10-No20-bounds-s3``."""
        return run_key(self.n_vehicles, self.n_obstacles, self.detection, self.seed)

    def identity(self) -> dict[str, Any]:
        """The fields that identify the run in its row."""
        return {"key": self.key, "grid": self.grid.name, "n_vehicles": self.n_vehicles,
                "n_obstacles": self.n_obstacles, "detection": self.detection, "seed": self.seed,
                "overrides": dict(self.overrides), "through": self.through}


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
    """The row fields taken from a run summary (:class:`flightstack.summary.RunSummary`) of either path."""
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
        "infeasible_steps": summary["infeasible_steps"],
        "control_steps": summary["control_steps"],
        "status_counts": summary["status_counts"],
        "solve_ms": summary["solve_ms"],
        "sim_s": summary["duration_s"],
        "stop_reason": summary["stop_reason"],
        "sim_wall_s": summary["wall_s"],
    }


def _simulated_row(summary: Mapping[str, Any]) -> dict[str, Any]:
    """The row fields of a ``sim`` run: the common metrics and the simulator's own."""
    return {**_metrics(summary), "left_arena": len(summary["left_arena"]), "detour_steps": summary["detour_steps"],
            "time_limit_s": summary["duration_limit_s"]}


def _flown_row(summary: Mapping[str, Any], mission: MissionConfig) -> dict[str, Any]:
    """The row fields of a ``fly`` run: the common metrics, the legs flown and how every process ended."""
    return {**_metrics(summary), "time_limit_s": mission.duration_s, "legs_completed": summary["legs_completed"],
            "all_legs_completed": summary["all_legs_completed"], "processes": summary["processes"],
            "exit_reasons": {name: o.get("exit_reason") for name, o in summary["onboard"].items()},
            "hard_landings": len(summary["hard_landings"])}


def _fly_run(spec: RunSpec, mission: MissionConfig, run_dir: Path) -> dict[str, Any]:
    """Fly one campaign run through ``flightstack fly --lockstep`` in ``run_dir`` and return its row fields."""
    from flightstack.config import write_mission
    from flightstack.fly import FlyConfig, fly

    path = write_mission(mission, run_dir / "mission.yaml")
    summary = fly(FlyConfig(mission_path=path, out_dir=run_dir / "fly", seed=spec.seed, lockstep=True))
    return _flown_row(summary, mission)


def execute_run(spec: RunSpec, log_level: int = logging.ERROR) -> dict[str, Any]:
    """Simulate or fly one campaign run (``spec.through``) and return its row; never raises for a failing run (an
    error row instead).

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
        ``time_limit_s``, ``stop_reason``, ...; a ``fly`` row also ``legs_completed``, ``processes`` (exit codes)
        and ``exit_reasons``), ``wall_s`` (whole run), ``finished_at``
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
            run_dir = Path(spec.run_dir or stack.enter_context(tempfile.TemporaryDirectory(prefix="flightstack-run-")))
            run_dir.mkdir(parents=True, exist_ok=True)
            if spec.through == "fly":
                metrics = _fly_run(spec, mission, run_dir)
            else:
                metrics = _simulated_row(run_simulation(mission, out_dir=run_dir, seed=spec.seed, progress=False,
                                                        plots=False, stop_at_goal=spec.grid.stop_at_goal))
        row["status"] = STATUS_OK
        row.update(metrics)
    except Exception as exc:  # a failing run becomes an error row; the campaign goes on
        row["status"] = STATUS_ERROR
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


def error_row(spec: RunSpec, exc: BaseException) -> dict[str, Any]:
    """The row of a run whose worker failed outside :func:`execute_run` (process died, cluster error)."""
    return {**spec.identity(), "status": STATUS_ERROR, "error": f"{type(exc).__name__}: {exc}",
            "traceback": "", "wall_s": None,
            "finished_at": _dt.datetime.now().astimezone().isoformat(timespec="seconds"), "worker": None}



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


# --------------------------------------------------------------------------------------------------------------------
# Rows on disk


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
        write_rows(path, unique)
    return unique


def write_rows(path: Path, rows: Sequence[Mapping[str, Any]]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", encoding="utf-8") as stream:
        for row in rows:
            stream.write(json.dumps(row, allow_nan=False) + "\n")
    os.replace(tmp, path)

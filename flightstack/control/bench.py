"""``flightstack bench nmpc``: closed-loop control-step timing in a scene where the barriers are active.

The scene is the squeeze of ``shared/notes/nmpc_solver_notes.md``: the ego flies 6 m along +x at 1.5 m while a
static obstacle stands 0.8 m beside its path and two non-reacting quadrotors (one nearly head-on at 0.6 m/s, one
crossing at 0.7 m/s) squeeze it at about t = 5 s. With more constraints, further obstacles and quadrotors are
placed at random (fixed seed) in the arena, mostly inactive but inside the detection range, so that every slot
is occupied. Each control step is timed in full: parameter update, solve, safety check, reading the command.

The scene is pure NumPy so that ``tools/bench_acados.py`` (which runs in its own virtual environment) builds the
same one.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from flightstack.control.reference import MinimumJerkReference

if TYPE_CHECKING:
    from flightstack.config import ControllerConfig, MissionConfig, VehicleConfig

Array = NDArray[np.float64]

CONTROL_RATE_HZ = 100.0
PLANT_DT_S = 0.001
SCENE_DURATION_S = 8.0
ARENA_MIN_M = np.array([-4.0, -6.0, 0.0])
ARENA_MAX_M = np.array([10.0, 6.0, 4.0])
START_M = np.array([0.0, 0.0, 1.5])
GOAL_M = np.array([6.0, 0.0, 1.5])
#: Vehicle and controller settings of the benchmark unless told otherwise.
DEFAULT_MISSION = Path(__file__).resolve().parents[2] / "missions" / "two_swap.yaml"


@dataclass(frozen=True)
class ScriptedEntity:
    """A non-reacting entity moving at constant velocity."""

    name: str
    pos0_enu_m: Array
    vel_enu_m_s: Array
    radius_m: float
    is_quadrotor: bool

    def position_at(self, t_s: float) -> Array:
        """Position at ``t_s`` (ENU, m), shape (3,)."""
        return self.pos0_enu_m + self.vel_enu_m_s * t_s


def squeeze_scene(n_constraints: int, seed: int = 0) -> list[ScriptedEntity]:
    """The entities of the benchmark scene with ``n_constraints`` barrier constraints.

    Parameters
    ----------
    n_constraints : int
        0, or at least 3 (the static obstacle and the two squeezing quadrotors come first).
    seed : int
        Seed of the extra, randomly placed entities.

    Returns
    -------
    list of ScriptedEntity
    """
    if n_constraints == 0:
        return []
    base = [
        ScriptedEntity("obstacle", np.array([3.0, 0.8, 1.5]), np.zeros(3), 0.2, False),
        ScriptedEntity("head-on", np.array([6.5, 0.05, 1.5]), np.array([-0.6, 0.0, 0.0]), 0.2, True),
        ScriptedEntity("crossing", np.array([3.6, -3.5, 1.5]), np.array([0.0, 0.7, 0.0]), 0.2, True),
    ]
    rng = np.random.default_rng(seed)
    extra = []
    while len(base) + len(extra) < n_constraints:
        # Within 3.5 m of the ego's path (inside the detection ranges) but at least 1.4 m away from it.
        pos = np.array([rng.uniform(-1.0, 7.0), rng.uniform(-3.0, 3.0), rng.uniform(0.6, 3.4)])
        if abs(pos[1]) < 1.4 and abs(pos[2] - 1.5) < 1.4:
            continue
        is_quad = bool(rng.random() < 0.5)
        vel = rng.uniform(-0.2, 0.2, 3) if is_quad else np.zeros(3)
        extra.append(ScriptedEntity(f"extra{len(extra)}", pos, vel, 0.2 if is_quad else 0.3, is_quad))
    return (base + extra)[:n_constraints]


def _percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q))


def run_nmpc_benchmark(steps: int = 400, constraint_counts: tuple[int, ...] = (0, 3, 10, 30),
                       mission_path: Path | None = None,
                       variants: Mapping[str, MissionConfig] | None = None) -> dict:
    """Build each controller once, then time closed-loop control steps for each constraint count.

    Parameters
    ----------
    steps : int
        Timed control steps per constraint count, taken from the part of the scene where the squeeze happens
        (the run starts ``steps`` control periods before t = 6 s, at least at t = 0).
    constraint_counts : tuple of int
        Barrier constraints of each run (0, or 3 and more).
    mission_path : Path, optional
        Take vehicle and controller settings from this mission (default ``missions/two_swap.yaml`` settings with
        ``max_constraints`` raised to the largest count). Ignored with ``variants``.
    variants : mapping of str to MissionConfig, optional
        Several controllers to time side by side in the same run, by name (for example the mission as it is and
        with a feature switched on); for each constraint count they run one after the other, in this order.

    Returns
    -------
    dict
        ``{"build_s", "backend", "cached", "variants", "results": [{"variant", "constraints", "median_ms",
        "p95_ms", "max_ms", "steps", "min_margin_m", "relaxed_steps", "mean_sqp_iterations"}, ...]}``
        (``build_s`` summed over the variants).
    """
    from flightstack.config import load_mission
    from flightstack.control.nmpc import EcbfNmpc

    if variants is None:
        variants = {"mission": load_mission(mission_path or DEFAULT_MISSION)}
    build_s, controllers, backend, cached = 0.0, {}, "", True
    for name, mission in variants.items():
        controller = replace(mission.controller, detection_range_quad_m=math.inf,
                             detection_range_obstacle_m=math.inf,
                             max_constraints=max(max(constraint_counts), mission.controller.max_constraints))
        vehicle = mission.vehicles[0].vehicle
        start = time.perf_counter()
        nmpc = EcbfNmpc(vehicle, controller, arena_min_m=ARENA_MIN_M, arena_max_m=ARENA_MAX_M)
        build_s += time.perf_counter() - start
        backend, cached = nmpc.build_info["backend"], cached and nmpc.build_info["cached"]
        controllers[name] = (vehicle, controller)
    results = [{"variant": name, **_time_scene(vehicle, controller, count, steps)}
               for count in constraint_counts for name, (vehicle, controller) in controllers.items()]
    return {"build_s": build_s, "backend": backend, "cached": cached, "variants": list(controllers),
            "results": results}


def _time_scene(vehicle: VehicleConfig, controller: ControllerConfig, count: int, steps: int) -> dict:
    """One closed-loop run of the squeeze scene with ``count`` constraints; the timed steps' statistics."""
    from flightstack.control.nmpc import EcbfNmpc, Other
    from flightstack.model.quadrotor import QuadrotorPlant, hover_state

    reference = MinimumJerkReference(START_M, GOAL_M, peak_speed_m_s=controller.v_max_m_s,
                                     a_max_m_s2=controller.a_max_m_s2)
    period = 1.0 / CONTROL_RATE_HZ
    n_total = round(SCENE_DURATION_S * CONTROL_RATE_HZ)
    first_timed = max(0, round(6.0 * CONTROL_RATE_HZ) - steps)
    entities = squeeze_scene(count)
    nmpc_run = EcbfNmpc(vehicle, controller, arena_min_m=ARENA_MIN_M, arena_max_m=ARENA_MAX_M)
    plant = QuadrotorPlant(vehicle, hover_state(START_M)[None, :])
    times_ms, iterations = [], []
    relaxed = 0
    min_margin = math.inf
    for k in range(min(n_total, first_timed + steps)):
        t = k * period
        others = [Other(e.position_at(t), e.vel_enu_m_s, e.radius_m, e.is_quadrotor, e.name) for e in entities]
        tic = time.perf_counter()
        out = nmpc_run.step(t, plant.state[0], reference, others)
        command = out.thrusts_n.copy()
        elapsed_ms = (time.perf_counter() - tic) * 1e3
        if k >= first_timed:
            times_ms.append(elapsed_ms)
            iterations.append(out.sqp_iterations)
            relaxed += int(out.infeasible)
        for e in entities:
            d_s = controller.safety_distance_quad_m if e.is_quadrotor else controller.safety_distance_obstacle_m
            gap = float(np.linalg.norm(e.position_at(t) - plant.state[0, :3])) - d_s - vehicle.radius_m - e.radius_m
            min_margin = min(min_margin, gap)
        for _ in range(round(period / PLANT_DT_S)):
            plant.step(command[None, :], PLANT_DT_S)
    return {
        "constraints": count,
        "steps": len(times_ms),
        "median_ms": statistics.median(times_ms),
        "p95_ms": _percentile(times_ms, 95),
        "max_ms": max(times_ms),
        "min_margin_m": min_margin if entities else None,
        "relaxed_steps": relaxed,
        "mean_sqp_iterations": float(np.mean(iterations)),
    }


def format_report(report: dict) -> str:
    """Readable table of :func:`run_nmpc_benchmark`'s result (a variant column when there are several)."""
    several = len(report.get("variants", ())) > 1
    width = max([len(v) for v in report.get("variants", ())] + [7])
    head = f"{'variant':<{width}} " if several else ""
    lines = [f"NMPC build {report['build_s']:.2f} s (backend {report['backend']}, cached {report['cached']})",
             f"{head}{'constraints':>11} {'median ms':>10} {'p95 ms':>8} {'max ms':>8} {'SQP it':>7} {'relaxed':>8}"
             f" {'min margin m':>13}"]
    for r in report["results"]:
        margin = "-" if r["min_margin_m"] is None else f"{r['min_margin_m']:.3f}"
        name = f"{r['variant']:<{width}} " if several else ""
        lines.append(f"{name}{r['constraints']:>11} {r['median_ms']:>10.3f} {r['p95_ms']:>8.3f} {r['max_ms']:>8.3f}"
                     f" {r['mean_sqp_iterations']:>7.2f} {r['relaxed_steps']:>8d} {margin:>13}")
    return "\n".join(lines)

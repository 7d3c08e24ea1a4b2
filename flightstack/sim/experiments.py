"""The paper's experiments: the detection-range validation (Fig. 2) and the lab experiment (Fig. 4).

Lab experiment (:func:`run_lab_experiment`, ``flightstack experiment lab``): ``missions/paper_real_world.yaml``
flown end to end through ``flightstack fly`` (emulator and onboard processes over real sockets), once per setpoint
mode; each flight's run folder holds the Fig. 4 plot (``distances.png``: every inter-robot and robot-obstacle
distance over time against ``d_s + 2 r_q = 0.8 m`` and ``d_so + r_q + r_o = 0.55 m``, each leg shaded), and
``lab_experiment.{md,json}`` tabulate the closest approach of every pair, the legs flown and the loop figures.

Detection-range validation: the smallest range at which a head-on swap stays safe.

Two quadrotors swap positions head-on along x at z = 1.5 m, on lines :data:`LATERAL_OFFSET_M` apart in y (so that
they do not meet exactly on one line; each start is also moved 1 mm in a seeded random direction by the
simulation), each tracking a minimum-jerk reference whose peak speed is the controller's ``v_max``
(a_max = 2 m/s^2, the paper's other controller values). The leg is long enough that each vehicle's reference is at
:data:`SPEED_FRACTION_AT_DETECTION` of ``v_max`` or faster when the two are the conservative bound apart, so the
pair meets at nearly ``v_rel,max = 2 v_max``: the worst case of the bounds (at least :data:`MIN_LEG_M`).

For each ``v_max`` the quadrotor detection range is bisected on the grid ``k * resolution`` down to the smallest
value at which the run has no barrier violation. Bisection assumes that a larger range is never less safe: the
bracket's lower end is the required distance ``d_s + 2 r_q`` (assumed unsafe, not simulated: the barrier would
start at its boundary), its upper end the conservative discrete bound (simulated; if it violates, the initial
separation, i.e. an unlimited range, is tried instead). The found range and the next :data:`CHECKS_ABOVE` grid points
above it are simulated as a monotonicity check; a violation there is reported as non-monotonic.

A run lasts until the references end plus :data:`EXTRA_TIME_S` (the barriers make the pair negotiate the encounter
for several seconds after the references cross), or stops one second after both vehicles are at their goals.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from flightstack.bounds import detection_range_bounds
from flightstack.config import ArenaConfig, ControllerConfig, MissionConfig, VehicleConfig, VehicleEntry, load_vehicle
from flightstack.control.reference import MinimumJerkReference

__all__ = [
    "A_MAX_M_S2",
    "CHECKS_ABOVE",
    "EXTRA_TIME_S",
    "LAB_MISSION",
    "LATERAL_OFFSET_M",
    "MIN_LEG_M",
    "SPEED_FRACTION_AT_DETECTION",
    "SWAP_SPEEDS_M_S",
    "find_min_detection_range",
    "format_detection_table",
    "plot_detection_range",
    "run_detection_range_experiment",
    "run_lab_experiment",
    "swap_bounds",
    "swap_leg_length_m",
    "swap_mission",
    "write_detection_range_outputs",
]

log = logging.getLogger(__name__)

#: The speeds of Fig. 2, m/s.
SWAP_SPEEDS_M_S = (0.5, 0.75, 1.0, 1.25, 1.5, 1.75, 2.0)
#: Acceleration limit of the experiment, m/s^2.
A_MAX_M_S2 = 2.0
#: Distance between the two vehicles' lines, m (each is this / 2 off the x axis).
LATERAL_OFFSET_M = 0.1
#: Flight altitude, m.
ALTITUDE_M = 1.5
#: The reference speed of each vehicle when the pair is the conservative bound apart, as a fraction of v_max.
SPEED_FRACTION_AT_DETECTION = 0.95
#: Shortest leg, m.
MIN_LEG_M = 6.0
#: Simulated time after the references end, s.
EXTRA_TIME_S = 10.0
#: Grid points above the found range that are simulated as a monotonicity check.
CHECKS_ABOVE = 2
#: Seed of the runs (the 1 mm initial perturbation).
SEED = 0

#: The paper's lab experiment (relative to the repository root).
LAB_MISSION = Path(__file__).resolve().parents[2] / "missions" / "paper_real_world.yaml"

_CSV_COLUMNS = ("v_max_m_s", "simulated_min_range_m", "conservative_discrete_m", "non_conservative_discrete_m",
                "conservative_m", "non_conservative_m", "required_distance_m", "resolution_m", "leg_length_m",
                "duration_s", "runs", "non_monotonic", "violating_above_m", "unlimited_safe", "wall_s")


def _controller(v_max_m_s: float, detection_range_quad_m: float) -> ControllerConfig:
    from flightstack.sim.campaign_runs import PAPER_CONTROLLER

    return ControllerConfig(**{**PAPER_CONTROLLER, "profile": "paper", "v_max_m_s": v_max_m_s,
                               "a_max_m_s2": A_MAX_M_S2, "detection_range_quad_m": detection_range_quad_m})


def swap_bounds(v_max_m_s: float, vehicle_radius_m: float = 0.2) -> dict[str, float]:
    """The four detection-range bounds of the swap at ``v_max`` (quadrotor pair, ``v_rel,max = 2 v_max``).

    Parameters
    ----------
    v_max_m_s : float
        Speed limit of each vehicle, m/s.
    vehicle_radius_m : float
        r_q, m.

    Returns
    -------
    dict
        ``conservative_m``, ``non_conservative_m``, ``conservative_discrete_m``, ``non_conservative_discrete_m``
        and ``required_distance_m`` (``d_s + 2 r_q``), m.
    """
    ctrl = _controller(v_max_m_s, math.inf)
    required = ctrl.safety_distance_quad_m + 2.0 * vehicle_radius_m
    result = detection_range_bounds(alpha1=ctrl.alpha1, alpha2=ctrl.alpha2, a_max_m_s2=ctrl.a_max_m_s2,
                                    v_rel_max_m_s=2.0 * v_max_m_s, required_distance_m=required, dt_s=ctrl.dt_s)
    return {**result.as_dict(), "required_distance_m": required}


def swap_leg_length_m(v_max_m_s: float, separation_m: float) -> float:
    """Leg length at which each reference is at :data:`SPEED_FRACTION_AT_DETECTION` of ``v_max`` or faster when the
    two vehicles are ``separation_m`` apart (at least :data:`MIN_LEG_M`).

    With ``s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5`` the speed is ``f v_max`` at ``tau(1 - tau) = sqrt(f) / 4``; the
    pair is then ``L (1 - 2 s(tau))`` apart, so ``L = separation / (1 - 2 s(tau))``.

    Parameters
    ----------
    v_max_m_s : float
        Peak speed, m/s (the minimum-jerk shape does not depend on it while speed, not acceleration, limits).
    separation_m : float
        Distance between the vehicles, m.

    Returns
    -------
    float
        Leg length, m.
    """
    tau = 0.5 * (1.0 - math.sqrt(1.0 - math.sqrt(SPEED_FRACTION_AT_DETECTION)))
    s = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau * tau)
    return max(MIN_LEG_M, separation_m / (1.0 - 2.0 * s))


def swap_mission(v_max_m_s: float, detection_range_quad_m: float, *, leg_m: float,
                 vehicle: VehicleConfig) -> MissionConfig:
    """The head-on swap at ``v_max`` with a quadrotor detection range.

    Parameters
    ----------
    v_max_m_s : float
        Controller speed limit and reference peak speed, m/s.
    detection_range_quad_m : float
        Quadrotor detection range, m (``inf``: unlimited).
    leg_m : float
        Distance from start to goal, m.
    vehicle : VehicleConfig

    Returns
    -------
    MissionConfig
        Time limit: the references' end plus :data:`EXTRA_TIME_S`.
    """
    half, dy = 0.5 * leg_m, 0.5 * LATERAL_OFFSET_M
    controller = _controller(v_max_m_s, detection_range_quad_m)
    vehicles = (VehicleEntry(id=0, start_m=(-half, dy, ALTITUDE_M), goal_m=(half, dy, ALTITUDE_M), vehicle=vehicle),
                VehicleEntry(id=1, start_m=(half, -dy, ALTITUDE_M), goal_m=(-half, -dy, ALTITUDE_M), vehicle=vehicle))
    leg = MinimumJerkReference(vehicles[0].start_m, vehicles[0].goal_m, peak_speed_m_s=v_max_m_s,
                               a_max_m_s2=A_MAX_M_S2)
    arena = ArenaConfig(min_m=(-half - 3.0, -5.0, 0.0), max_m=(half + 3.0, 5.0, 4.0))
    return MissionConfig(name=f"swap-v{v_max_m_s:g}-R{detection_range_quad_m:g}",
                         duration_s=leg.end_time_s + EXTRA_TIME_S, arena=arena, controller=controller,
                         vehicles=vehicles)


def _simulate(mission: MissionConfig) -> dict[str, Any]:
    from flightstack.sim.run import run_simulation

    with tempfile.TemporaryDirectory(prefix="flightstack-swap-") as tmp:
        summary = run_simulation(mission, out_dir=tmp, seed=SEED, progress=False, plots=False)
    return {"violations": summary["violations"], "collisions": summary["collisions"],
            "min_margin_m": summary["min_margin_m"], "infeasible_steps": summary["infeasible_steps"],
            "sim_s": summary["duration_s"], "wall_s": summary["wall_s"]}


def find_min_detection_range(v_max_m_s: float, *, resolution_m: float = 0.05, vehicle: VehicleConfig | None = None,
                             log_level: int = logging.ERROR) -> dict[str, Any]:
    """Bisect the smallest violation-free quadrotor detection range of the swap at ``v_max`` (module docstring).

    Parameters
    ----------
    v_max_m_s : float
        Speed limit, m/s.
    resolution_m : float
        Grid step of the bisected ranges, m, > 0.
    vehicle : VehicleConfig, optional
        Default ``vehicles/voxl2_quad.yaml``.
    log_level : int
        Level of the ``flightstack`` loggers during the runs.

    Returns
    -------
    dict
        ``v_max_m_s``, ``simulated_min_range_m`` (``None`` if even an unlimited range violates), the bounds of
        :func:`swap_bounds`, ``resolution_m``, ``leg_length_m``, ``duration_s`` (simulated time limit of a run),
        ``runs``, ``non_monotonic``, ``violating_above_m`` (check points above the result that violated),
        ``unlimited_safe`` (``None`` when not simulated), ``evaluations`` (every run: ``range_m`` (``None`` =
        unlimited), ``violations``, ``collisions``, ``min_margin_m``, ``infeasible_steps``, ``wall_s``) and ``wall_s``.
    """
    from flightstack.sim.campaign_runs import DEFAULT_VEHICLE_FILE

    if not (math.isfinite(resolution_m) and resolution_m > 0.0):
        raise ValueError(f"resolution_m must be > 0, got {resolution_m!r}")
    start = time.perf_counter()
    logger = logging.getLogger("flightstack")
    saved_level = logger.level
    logger.setLevel(log_level)
    vehicle = vehicle or load_vehicle(DEFAULT_VEHICLE_FILE)
    bounds = swap_bounds(v_max_m_s, vehicle.radius_m)
    leg_m = swap_leg_length_m(v_max_m_s, bounds["conservative_discrete_m"])
    evaluations: dict[float, dict[str, Any]] = {}

    def safe(range_m: float) -> bool:
        if range_m not in evaluations:
            mission = swap_mission(v_max_m_s, range_m, leg_m=leg_m, vehicle=vehicle)
            evaluations[range_m] = {"range_m": range_m if math.isfinite(range_m) else None, **_simulate(mission)}
            log.info("swap v_max %.2f m/s, range %s m: %d violation(s), min margin %s m", v_max_m_s, range_m,
                     evaluations[range_m]["violations"], evaluations[range_m]["min_margin_m"])
        return evaluations[range_m]["violations"] == 0

    try:
        k_lo = math.floor(bounds["required_distance_m"] / resolution_m + 1e-9)
        k_hi = math.ceil(bounds["conservative_discrete_m"] / resolution_m - 1e-9)
        unlimited_safe = None
        found = safe(k_hi * resolution_m)
        if not found:
            unlimited_safe = safe(math.inf)
            found = unlimited_safe
            k_hi = math.ceil(leg_m / resolution_m)  # detected from the start on: taken as safe like unlimited
        result = None
        violating_above: list[float] = []
        if found:
            while k_hi - k_lo > 1:
                k_mid = (k_lo + k_hi) // 2
                if safe(k_mid * resolution_m):
                    k_hi = k_mid
                else:
                    k_lo = k_mid
            result = k_hi * resolution_m
            violating_above = [(k_hi + j) * resolution_m for j in range(1, CHECKS_ABOVE + 1)
                               if not safe((k_hi + j) * resolution_m)]
    finally:
        logger.setLevel(saved_level)
    duration = swap_mission(v_max_m_s, math.inf, leg_m=leg_m, vehicle=vehicle).duration_s
    return {"v_max_m_s": v_max_m_s, "simulated_min_range_m": result, **bounds, "resolution_m": resolution_m,
            "leg_length_m": leg_m, "duration_s": duration, "runs": len(evaluations),
            "non_monotonic": bool(violating_above), "violating_above_m": violating_above,
            "unlimited_safe": unlimited_safe,
            "evaluations": sorted(evaluations.values(), key=lambda e: math.inf if e["range_m"] is None
                                  else e["range_m"]),
            "wall_s": time.perf_counter() - start}


def plot_detection_range(path: str | os.PathLike[str], rows: Sequence[dict[str, Any]]) -> Path:
    """Fig. 2 layout: simulated minimum ranges against the conservative and non-conservative discrete bounds.

    Parameters
    ----------
    path : str or Path
        PNG file to write.
    rows : sequence of dict
        Rows of :func:`find_min_detection_range`.

    Returns
    -------
    Path
    """
    from flightstack.sim.plots import _new_figure, _save

    rows = sorted(rows, key=lambda r: r["v_max_m_s"])
    v = np.array([r["v_max_m_s"] for r in rows])
    fig = _new_figure(5.0, 3.6)
    ax = fig.subplots()
    v_fine = np.linspace(v.min(), v.max(), 200) if len(v) > 1 else v
    fine = [swap_bounds(float(x)) for x in v_fine]
    ax.plot(v_fine, [b["conservative_discrete_m"] for b in fine], "--", color="tab:red",
            label="conservative bound (Prop. 1, discrete)")
    ax.plot(v_fine, [b["non_conservative_discrete_m"] for b in fine], "-", color="tab:blue",
            label="non-conservative bound (Prop. 2, discrete)")
    ax.axhline(rows[0]["required_distance_m"], ls=":", color="grey", label=r"required distance $d_s + 2 r_q$")
    sim = [(r["v_max_m_s"], r["simulated_min_range_m"], r["resolution_m"]) for r in rows
           if r["simulated_min_range_m"] is not None]
    if sim:
        xs, ys, res = (np.array(c) for c in zip(*sim, strict=True))
        ax.errorbar(xs, ys - res / 2, yerr=res / 2, fmt="o", color="black", ms=5, capsize=3,
                    label="simulated minimum (bisection interval)")
    flagged = [r["v_max_m_s"] for r in rows if r["non_monotonic"]]
    if flagged:
        ax.plot(flagged, [r["simulated_min_range_m"] for r in rows if r["non_monotonic"]], "x", color="tab:orange",
                ms=10, label="non-monotonic")
    ax.set_xlabel(r"$v_{max}$ (m/s)")
    ax.set_ylabel("minimum detection range (m)")
    ax.set_title(rf"Two quadrotors swapping, $a_{{max}}$ = {A_MAX_M_S2:g} m/s$^2$, discrete time", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path, dpi=150)


def run_detection_range_experiment(out_dir: str | os.PathLike[str], *, speeds_m_s: Sequence[float] = SWAP_SPEEDS_M_S,
                                   resolution_m: float = 0.05, workers: int = 1, progress: bool = True,
                                   log_level: int = logging.ERROR) -> dict[str, Any]:
    """Run :func:`find_min_detection_range` for every speed and write ``detection_range.{csv,json,png}``.

    Parameters
    ----------
    out_dir : str or Path
        Output folder (created).
    speeds_m_s : sequence of float
        The ``v_max`` values, m/s.
    resolution_m : float
        Bisection grid step, m.
    workers : int
        Worker processes (one speed each at a time), >= 1.
    progress : bool
        Progress bar over the speeds.
    log_level : int
        Level of the ``flightstack`` loggers in the workers.

    Returns
    -------
    dict
        ``rows`` (sorted by speed), ``failed`` (``v_max_m_s`` and ``error`` of each speed whose run failed or whose
        worker died; logged), ``files`` (none when every speed failed) and ``wall_s``.
    """
    from concurrent.futures import as_completed

    from tqdm.auto import tqdm

    from flightstack.sim.executors import local_pool

    start = time.perf_counter()
    rows = []
    failed = []
    with local_pool(workers) as pool, tqdm(total=len(speeds_m_s), desc="detection range", unit="speed",
                                           disable=not progress) as bar:
        futures = {pool.submit(find_min_detection_range, float(v), resolution_m=resolution_m, log_level=log_level):
                   float(v) for v in speeds_m_s}
        for future in as_completed(futures):
            bar.update(1)
            try:
                row = future.result()
            except Exception as exc:  # a failing speed or a dead worker: the other speeds are still written
                log.error("detection range at v_max %.2f m/s failed: %s: %s", futures[future], type(exc).__name__, exc)
                failed.append({"v_max_m_s": futures[future], "error": f"{type(exc).__name__}: {exc}"})
                continue
            rows.append(row)
            bar.set_postfix(v_max=row["v_max_m_s"], range_m=row["simulated_min_range_m"], refresh=False)
    wall = time.perf_counter() - start
    files = write_detection_range_outputs(out_dir, rows, resolution_m=resolution_m, workers=workers,
                                          wall_s=wall) if rows else []
    return {"rows": sorted(rows, key=lambda r: r["v_max_m_s"]), "failed": sorted(failed, key=lambda f: f["v_max_m_s"]),
            "files": [str(f) for f in files], "wall_s": wall}


def write_detection_range_outputs(out_dir: str | os.PathLike[str], rows: Sequence[dict[str, Any]], *,
                                  resolution_m: float, workers: int, wall_s: float) -> list[Path]:
    """Write ``detection_range.csv``, ``detection_range.json`` and ``detection_range.png``.

    Parameters
    ----------
    out_dir : str or Path
        Output folder (created).
    rows : sequence of dict
        Rows of :func:`find_min_detection_range`.
    resolution_m : float
        Bisection grid step, m (recorded).
    workers : int
        Worker processes used (recorded).
    wall_s : float
        Wall time of the experiment, s (recorded).

    Returns
    -------
    list of Path
        The three files.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = sorted(rows, key=lambda r: r["v_max_m_s"])
    files = [out / "detection_range.csv", out / "detection_range.json", out / "detection_range.png"]
    with files[0].open("w", newline="", encoding="utf-8") as stream:
        writer = csv.writer(stream)
        writer.writerow(_CSV_COLUMNS)
        for row in rows:
            writer.writerow([";".join(f"{x:.4g}" for x in row[c]) if isinstance(row[c], list) else
                             ("" if row[c] is None else (f"{row[c]:.6g}" if isinstance(row[c], float) else row[c]))
                             for c in _CSV_COLUMNS])
    meta = {"controller_profile": "paper", "a_max_m_s2": A_MAX_M_S2, "lateral_offset_m": LATERAL_OFFSET_M,
            "altitude_m": ALTITUDE_M,
            "speed_fraction_at_detection": SPEED_FRACTION_AT_DETECTION, "extra_time_s": EXTRA_TIME_S,
            "checks_above": CHECKS_ABOVE, "seed": SEED, "resolution_m": resolution_m, "workers": workers,
            "wall_s": wall_s}
    files[1].write_text(json.dumps({"experiment": "detection_range", **meta, "rows": rows}, indent=2,
                                   allow_nan=False) + "\n", encoding="utf-8")
    plot_detection_range(files[2], rows)
    return files


def format_detection_table(rows: Sequence[dict[str, Any]]) -> str:
    """The experiment's rows as a text table (no trailing newline).

    Parameters
    ----------
    rows : sequence of dict
        Rows of :func:`find_min_detection_range`.

    Returns
    -------
    str
    """
    lines = [f"  {'v_max':>6}{'simulated':>11}{'non-cons.':>11}{'conserv.':>10}{'runs':>6}  check",
             f"  {'m/s':>6}{'min m':>11}{'discr. m':>11}{'discr. m':>10}"]
    for r in rows:
        found = "none" if r["simulated_min_range_m"] is None else f"{r['simulated_min_range_m']:.2f}"
        check = ("non-monotonic: violations at " + ", ".join(f"{x:.2f}" for x in r["violating_above_m"])
                 if r["non_monotonic"] else "monotonic" if r["simulated_min_range_m"] is not None
                 else "violates with unlimited range")
        lines.append(f"  {r['v_max_m_s']:>6.2f}{found:>11}{r['non_conservative_discrete_m']:>11.2f}"
                     f"{r['conservative_discrete_m']:>10.2f}{r['runs']:>6}  {check}")
    return "\n".join(lines)


def run_lab_experiment(out_dir: str | os.PathLike[str], *, mission_path: str | os.PathLike[str] = LAB_MISSION,
                       setpoint_modes: Sequence[str] = ("rate", "actuator"), lockstep: bool = False,
                       seed: int = 0) -> dict[str, Any]:
    """Fly the lab mission through ``flightstack fly`` once per setpoint mode and tabulate the closest approaches.

    Parameters
    ----------
    out_dir : str or Path
        Output folder (created): one ``fly-<mode>`` run folder per flight, ``lab_experiment.md`` and
        ``lab_experiment.json``.
    mission_path : str or Path
        The mission (default the paper's lab experiment).
    setpoint_modes : sequence of str
        ``rate`` (attitude-rate setpoints) and/or ``actuator`` (motor setpoints).
    lockstep : bool
        Fly in lockstep (``fly --lockstep``: the same figures for the same ``seed`` on any machine).
    seed : int
        The emulator's noise seed.

    Returns
    -------
    dict
        ``mission``, ``flights`` (per flight: ``setpoint_mode``, ``run_dir``, ``ok``, ``violations``,
        ``collisions``, ``legs_completed``, ``legs_total``, ``pairs``, ``controller`` (the settings the run's summary
        records, its profile among them) and ``onboard`` loop figures) and ``files``.
        A flight stopped by Ctrl-C ends the experiment: the flights so far are written.
    """
    from flightstack.fly import FlyConfig, fly

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    flights = []
    for mode in setpoint_modes:
        run_dir = out / f"fly-{mode}"
        summary = fly(FlyConfig(mission_path=Path(mission_path), out_dir=run_dir, setpoint_mode=mode,
                                lockstep=lockstep, seed=seed))
        flights.append({
            "setpoint_mode": mode, "run_dir": str(run_dir),
            "ok": bool(summary["violations"] == 0 and summary["collisions"] == 0 and summary["all_legs_completed"]),
            "violations": summary["violations"], "collisions": summary["collisions"],
            "legs_completed": summary["legs_completed"], "legs_total": summary["legs_total"],
            "pairs": summary.get("pairs") or {}, "controller": summary.get("controller") or {},
            "onboard": {name: {"achieved_rate_hz": o.get("achieved_rate_hz"),
                               "loop_dt_p99_ms": (o.get("loop_dt_ms") or {}).get("p99"),
                               "latency_p50_ms": (o.get("latency_ms") or {}).get("median"),
                               "latency_p99_ms": (o.get("latency_ms") or {}).get("p99"),
                               "exit_reason": o.get("exit_reason")}
                        for name, o in (summary.get("onboard") or {}).items()},
        })
        if summary.get("stop_reason") == "interrupted":
            log.warning("lab experiment: the %s flight was interrupted (Ctrl-C); not flying the others", mode)
            break
    result = {"mission": str(mission_path), "flights": flights}
    files = [out / "lab_experiment.json", out / "lab_experiment.md"]
    files[0].write_text(json.dumps(result, indent=2, default=str) + "\n", encoding="utf-8")
    files[1].write_text(_lab_markdown(result), encoding="utf-8")
    result["files"] = [str(f) for f in files]
    return result


def _number(value: Any, digits: int = 2) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _lab_markdown(result: dict[str, Any]) -> str:
    """``lab_experiment.md``: one section per flight, its pairs' closest approaches and the loop figures."""
    lines = [f"# Lab experiment (paper Fig. 4): `{Path(result['mission']).name}` through `flightstack fly`", ""]
    for f in result["flights"]:
        legs = ", ".join(f"{name} {count}/{f['legs_total']}" for name, count in f["legs_completed"].items())
        ctrl = f["controller"]
        lines += [f"## Setpoints: {f['setpoint_mode']} ({'ok' if f['ok'] else 'FAILED'})", "",
                  f"- Controller: profile {ctrl.get('profile')} (relative velocity {ctrl.get('relative_velocity')}, "
                  f"deadlock {ctrl.get('deadlock')}, barrier margin {_number(ctrl.get('barrier_margin_m'))} m).",
                  f"- Violations {f['violations']}, collisions {f['collisions']}; legs {legs}.",
                  f"- Distances over time: `{Path(f['run_dir']).name}/distances.png`.", "",
                  "| pair | kind | required (m) | closest (m) | margin (m) | violations |", "|---|---|---|---|---|---|"]
        for name, p in sorted(f["pairs"].items()):
            lines.append(f"| {name} | {p.get('kind')} | {_number(p.get('required_m'))} | "
                         f"{_number(p.get('min_distance_m'), 3)} | {_number(p.get('min_margin_m'), 3)} | "
                         f"{p.get('violations')} |")
        lines += ["", "| vehicle | loop (Hz) | loop interval p99 (ms) | latency p50 / p99 (ms) | ended |",
                  "|---|---|---|---|---|"]
        for name, o in sorted(f["onboard"].items()):
            lines.append(f"| {name} | {_number(o['achieved_rate_hz'], 1)} | {_number(o['loop_dt_p99_ms'], 1)} | "
                         f"{_number(o['latency_p50_ms'], 1)} / {_number(o['latency_p99_ms'], 1)} | "
                         f"{o['exit_reason']} |")
        lines.append("")
    return "\n".join(lines)

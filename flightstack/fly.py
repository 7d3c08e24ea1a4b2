"""``flightstack fly MISSION``: the emulator and one onboard process per vehicle, as separate OS processes.

The emulator runs in its mocap-lab setup (``--require-vision``: a vehicle has a position estimate, can arm and can
hold position only while its onboard process forwards the mocap pose as vision input). Each onboard process talks
to its emulated autopilot over real UDP exactly as it would to PX4, reads its mocap stream, and shares its state
with the others over the signed neighbour channel (fresh keyrings per run, in ``keys/``, mode 0600).

The orchestrator

1. builds the NMPC and the estimator's steps once (so the processes load the compiled code from the cache instead
   of compiling it three times at once), writes the keyrings, picks free UDP ports;
2. starts the emulator, then the onboard processes, each in its own session (a Ctrl-C in the terminal reaches only
   the orchestrator, which stops the children in order) and with a parent-death signal (Linux), so nothing is
   orphaned even if the orchestrator is killed;
3. listens to the vehicles' ground-station links (as a ground station does) to know when every vehicle is
   disarmed;
4. waits until every onboard process has ended and every vehicle is disarmed, or the time limit; on Ctrl-C or at
   the limit it sends SIGINT to the onboard processes (they land), then stops the emulator (which writes the
   ground truth), escalating to SIGKILL after a grace period;
5. writes ``summary.json`` (the form of ``flightstack sim``'s, judged on the emulator's ground truth, plus the
   legs completed, the onboard loop figures and the process exit codes) and the plots.

Fault injection (``--fault SPEC``, :mod:`flightstack.faults`): each fault goes to the layer that injects it, the
emulator (mocap, pilot, autopilot faults), one onboard process (controller faults), or the orchestrator itself
(impairment proxies on the neighbour channel, a mocap stream or a PX4 link, hostile senders, ``kill -9``); after a
killed emulator the orchestrator waits for the onboard processes to notice and stop by themselves. Without faults
the wiring is the plain one.

Run folder: ``emulator/`` (its log, ``.tlog`` of every link, ``ground_truth.csv``, ``distances.csv``, its
``summary.json``), ``vehicle<id>/`` (``onboard.log``, ``console.log``, ``px4.tlog``, ``neighbours.tlog``,
``vehicle_<id>.csv``, ``onboard.json``), ``summary.json``, ``distances.png``, ``paths.png``.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from flightstack.comms.keys import keyring_file, make_team, write_team
from flightstack.comms.mavlink import (
    PORT_API_LOCAL,
    PORT_API_REMOTE,
    PORT_GCS,
    PORT_GCS_LOCAL,
    PORT_MOCAP,
    PORT_NEIGHBOURS,
    MavlinkCodec,
    UdpEndpoint,
    mav,
)
from flightstack.config import ConfigError, MissionConfig, load_mission, vehicle_name
from flightstack.control.reference import MinimumJerkReference
from flightstack.estimation import ekf_steps
from flightstack.faults.network import FlyFaults, PortPlan, emulator_faults_args, onboard_faults_args
from flightstack.faults.spec import LOCKSTEP_KINDS, FaultSpec, check_faults
from flightstack.mission import make_controller, mission_reference
from flightstack.sim.run import controller_summary, default_run_dir
from flightstack.sim.world import PairSet
from flightstack.summary import RunSummary, write_summary

__all__ = ["FlyConfig", "fly", "mission_t0_from_table", "summarize_run"]

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

_API_BASE, _GCS_REMOTE, _API_LOCAL_BASE, _GCS_LOCAL_BASE, _MOCAP_BASE, _NEIGHBOUR_BASE = (
    PORT_API_REMOTE, PORT_GCS, PORT_API_LOCAL, PORT_GCS_LOCAL, PORT_MOCAP, PORT_NEIGHBOURS)
_PORT_OFFSETS = (0, 1000, 2000, 3000, 4000, 5000, 6000, 7000)
_GRACE_S = 30.0
_LOAD_TIMEOUT_S = 60.0
_STOP_EMULATOR_S = 20.0
_POLL_S = 0.2
_LOCKSTEP_LIMIT_FACTOR = 4.0  # lockstep may run slower than real time on a loaded machine
_PR_SET_PDEATHSIG = 1


@dataclass(frozen=True)
class FlyConfig:
    """One ``flightstack fly`` run.

    Attributes
    ----------
    mission_path : Path
        Mission file (the children load it themselves).
    out_dir : Path or None
        Run folder; default ``runs/fly-<mission>-<time>``.
    setpoint_mode : str
        ``"rate"`` or ``"actuator"`` (the emulator then honours actuator setpoints, like PX4 <= v1.13).
    time_limit_s : float or None
        Wall-clock limit from launch, s; default the mission's duration + 90 s (start-up, takeoff, landing).
    seed : int
        Seed of the emulator's sensor noise.
    kill : tuple of (int, float)
        Fault injection: ``(vehicle id, t)`` sends SIGKILL to that vehicle's onboard process ``t`` seconds after
        its mission started (read from its table); the same as a ``kill`` fault.
    faults : tuple of FaultSpec
        Fault injection (``--fault``, :mod:`flightstack.faults.spec`): each goes to the layer that injects it
        (the emulator, a vehicle's onboard process, or this orchestrator: :mod:`flightstack.faults.network`).
    emulator_args, onboard_args : tuple of str
        Extra command-line arguments for the children.
    host : str
        Loopback address everything binds to.
    lockstep : bool
        The emulator owns time (``emulate --lockstep``, ``onboard --lockstep``); the wall-clock limit is then
        ``_LOCKSTEP_LIMIT_FACTOR`` times the default one. Only faults on simulated time
        (:data:`~flightstack.faults.spec.LOCKSTEP_KINDS`) can be injected in lockstep.
    """

    mission_path: Path
    out_dir: Path | None = None
    setpoint_mode: str = "rate"
    time_limit_s: float | None = None
    seed: int = 0
    kill: tuple[tuple[int, float], ...] = ()
    faults: tuple[FaultSpec, ...] = ()
    emulator_args: tuple[str, ...] = ()
    onboard_args: tuple[str, ...] = ()
    host: str = "127.0.0.1"
    extra_env: dict[str, str] = field(default_factory=dict)
    lockstep: bool = False


@dataclass
class _Child:
    name: str
    process: subprocess.Popen[bytes]
    console: Any
    vehicle_id: int | None = None
    exit_code: int | None = None
    killed: bool = False
    killed_s: float = math.inf


def _ports_free(host: str, ports: Sequence[int]) -> bool:
    sockets = []
    try:
        for port in ports:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sockets.append(s)
            s.bind((host, port))
        return True
    except OSError:
        return False
    finally:
        for s in sockets:
            s.close()


def _port_offset(host: str, n: int) -> int:
    for offset in _PORT_OFFSETS:
        ports = [base + offset + k for base in (_API_BASE, _API_LOCAL_BASE, _GCS_LOCAL_BASE, _MOCAP_BASE,
                                                _NEIGHBOUR_BASE) for k in range(n)] + [_GCS_REMOTE + offset]
        if _ports_free(host, ports):
            return offset
    raise ConfigError("no free block of UDP ports for the emulator and the onboard processes",
                      allowed=f"free ports {_API_BASE}.. {_NEIGHBOUR_BASE + n} (or one of the offsets "
                              f"{list(_PORT_OFFSETS)})")


def _die_with_parent() -> None:  # pragma: no cover - runs in the child between fork and exec
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):
        pass


class _GroundStation:
    """Listens to the emulated vehicles' ground-station links: armed flags from their heartbeats."""

    def __init__(self, host: str, port: int, n: int) -> None:
        self.endpoint = UdpEndpoint(host, port)
        self.codec = MavlinkCodec(250, mav.MAV_COMP_ID_MISSIONPLANNER)
        self.armed: dict[int, bool] = {}
        self.seen: set[int] = set()
        self.n = n

    def poll(self) -> None:
        for data, _ in self.endpoint.receive():
            for msg in self.codec.decode(data).messages:
                if msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == mav.MAV_COMP_ID_AUTOPILOT1:
                    sysid = msg.get_srcSystem()
                    self.seen.add(sysid)
                    self.armed[sysid] = bool(int(msg.base_mode) & mav.MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def any_armed(self) -> bool:
        return any(self.armed.values())

    def close(self) -> None:
        self.endpoint.close()


def fly(config: FlyConfig) -> dict[str, Any]:
    """Run the emulated mission end to end and write the run folder.

    Parameters
    ----------
    config : FlyConfig

    Returns
    -------
    dict
        The contents of ``summary.json`` plus ``run_dir``.

    Raises
    ------
    ConfigError
        If the mission is invalid or no ports are free.
    """
    mission = load_mission(config.mission_path)
    if config.setpoint_mode not in ("rate", "actuator"):
        raise ConfigError("unknown setpoint mode", key_path="setpoints", value=config.setpoint_mode,
                          allowed="rate or actuator")
    run_dir = Path(config.out_dir) if config.out_dir is not None else default_run_dir(mission, kind="fly")
    run_dir.mkdir(parents=True, exist_ok=True)
    n = mission.n_vehicles
    offset = _port_offset(config.host, n)
    faults = tuple(config.faults) + tuple(FaultSpec("kill", (("vehicle", vid), ("at_s", t))) for vid, t in config.kill)
    check_faults(faults, vehicle_ids=[e.id for e in mission.vehicles])
    wall_clock = [str(f) for f in faults if f.kind not in LOCKSTEP_KINDS]
    if config.lockstep and wall_clock:
        raise ConfigError("these faults act on the wall clock: not with --lockstep", key_path="fault",
                          value=", ".join(wall_clock), allowed=", ".join(sorted(LOCKSTEP_KINDS)))
    key_dir = run_dir / "keys"
    key_dir.mkdir(exist_ok=True)
    keyrings = make_team([e.id for e in mission.vehicles])
    write_team(key_dir, keyrings)
    injector = FlyFaults([f for f in faults if f.layer == "fly"], mission,
                         PortPlan(config.host, _API_BASE + offset, _MOCAP_BASE + offset, _NEIGHBOUR_BASE + offset),
                         keyrings)
    build_start = time.perf_counter()
    for entry in {e.vehicle.name: e for e in mission.vehicles}.values():
        make_controller(entry, mission)  # warms the compiled-code cache for the children
    ekf_steps.load()  # and the estimator's: each child would otherwise compile it too, side by side
    log.info("controller and estimator built/loaded in %.1f s", time.perf_counter() - build_start)

    limit_s = config.time_limit_s if config.time_limit_s is not None else mission.duration_s + 90.0
    wall_limit_s = limit_s * _LOCKSTEP_LIMIT_FACTOR if config.lockstep and config.time_limit_s is None else limit_s
    lockstep = ["--lockstep"] if config.lockstep else []
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", **config.extra_env}
    python = [sys.executable, "-m", "flightstack"]
    children: list[_Child] = []
    ground = _GroundStation(config.host, _GCS_REMOTE + offset, n)
    interrupted = False
    launch = time.time()

    def start(name: str, argv: list[str], folder: Path, vehicle_id: int | None = None) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        console = (folder / "console.log").open("wb")
        proc = subprocess.Popen(argv, stdout=console, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env,
                                start_new_session=True, preexec_fn=_die_with_parent if sys.platform == "linux"
                                else None)
        children.append(_Child(name, proc, console, vehicle_id))
        log.info("started %s (pid %d)", name, proc.pid)

    emulator_dir = run_dir / "emulator"
    try:
        emulator_argv = [*python, "emulate", str(config.mission_path), "--require-vision", "--out", str(emulator_dir),
                         "--host", config.host, "--api-port", str(_API_BASE + offset),
                         "--gcs-port", str(_GCS_REMOTE + offset), "--api-local-port", str(_API_LOCAL_BASE + offset),
                         "--gcs-local-port", str(_GCS_LOCAL_BASE + offset),
                         "--mocap-port", str(_MOCAP_BASE + offset), "--seed", str(config.seed),
                         *emulator_faults_args(faults), *lockstep, *config.emulator_args]
        if config.setpoint_mode == "actuator":
            emulator_argv.append("--legacy-actuator")
        injector.start()
        for k, entry in enumerate(mission.vehicles):
            folder = run_dir / f"vehicle{entry.id}"
            argv = [*python, "onboard", "--mission", str(config.mission_path), "--vehicle", str(entry.id),
                    "--px4", injector.px4_connection(k), "--mocap", injector.mocap_source(k),
                    "--out", str(folder), "--setpoints", config.setpoint_mode,
                    "--time-limit", f"{limit_s:.1f}", *onboard_faults_args(faults, entry.id), *lockstep,
                    *config.onboard_args]
            if n > 1:
                argv += ["--neighbours", injector.neighbour_channel(k),
                         "--key-file", str(keyring_file(key_dir, entry.id))]
            start(vehicle_name(entry.id), argv, folder, entry.id)
        # The onboard processes start first: importing and loading the controller takes each a few seconds of
        # CPU, which would otherwise starve the real-time emulator while the vehicles take off.
        _wait_until_loaded(children, run_dir, _LOAD_TIMEOUT_S)
        start("emulator", emulator_argv, emulator_dir)
        interrupted = _supervise(children, ground, injector, launch, wall_limit_s, run_dir)
    finally:
        _stop_all(children, ground)
        fault_report = injector.close()
    summary = summarize_run(run_dir, mission, children=children, setpoint_mode=config.setpoint_mode,
                            wall_s=time.time() - launch, interrupted=interrupted,
                            faults=fault_report if faults else None)
    summary["run_dir"] = str(run_dir)
    return summary


def _supervise(children: list[_Child], ground: _GroundStation, injector: FlyFaults, launch: float, limit_s: float,
               run_dir: Path) -> bool:
    """Wait for the mission to end; returns whether it was interrupted (Ctrl-C)."""
    onboard = [c for c in children if c.vehicle_id is not None]
    emulator = next(c for c in children if c.vehicle_id is None)
    t0: dict[int, float | None] = {c.vehicle_id: None for c in onboard if c.vehicle_id is not None}
    interrupted = False
    stop_sent_s: float | None = None
    previous = signal.getsignal(signal.SIGINT)
    flags = {"sigint": 0}

    def on_sigint(signum: int, frame: Any) -> None:
        flags["sigint"] += 1
        log.warning("Ctrl-C: %s", "landing every vehicle, then stopping" if flags["sigint"] == 1
                    else "stopping now")

    try:
        signal.signal(signal.SIGINT, on_sigint)
    except ValueError:  # not in the main thread
        previous = None
    try:
        while True:
            time.sleep(_POLL_S)
            ground.poll()
            now = time.time()
            for child in children:
                if child.exit_code is None and child.process.poll() is not None:
                    child.exit_code = child.process.returncode
                    log.log(logging.INFO if child.exit_code == 0 else logging.WARNING, "%s exited with %d",
                            child.name, child.exit_code)
            if emulator.exit_code is not None and not emulator.killed:
                log.error("the emulator ended (exit %s): stopping", emulator.exit_code)
                return interrupted
            if injector.timed:
                for vid, known in t0.items():
                    if known is None:
                        t0[vid] = mission_t0_from_table(run_dir / f"vehicle{vid}" / f"vehicle_{vid}.csv")
            for target in injector.poll(now, t0):
                child = next(c for c in children if c.vehicle_id == target)
                if child.exit_code is None and not child.killed:
                    log.warning("fault injection: SIGKILL to %s", child.name)
                    child.process.kill()
                    child.killed = True
                    child.killed_s = now
            if flags["sigint"] and stop_sent_s is None:
                interrupted = True
                stop_sent_s = now
                for child in onboard:
                    if child.exit_code is None:
                        child.process.send_signal(signal.SIGINT)
            if flags["sigint"] > 1:
                return interrupted
            if now - launch >= limit_s and stop_sent_s is None:
                log.error("time limit %.0f s reached: asking every onboard process to land and stop", limit_s)
                stop_sent_s = now
                for child in onboard:
                    if child.exit_code is None:
                        child.process.send_signal(signal.SIGINT)
            all_ended = all(c.exit_code is not None for c in onboard)
            if emulator.killed:  # no autopilot is left to report: the onboard processes must stop by themselves
                if all_ended:
                    return interrupted
                if now - emulator.killed_s > _GRACE_S:
                    log.error("onboard processes still running %.0f s after the emulator was killed", _GRACE_S)
                    return interrupted
                continue
            if all_ended and (not ground.any_armed or (stop_sent_s is not None and now - stop_sent_s > _GRACE_S)):
                return interrupted
            if all_ended and ground.any_armed and now - launch >= limit_s + _GRACE_S:
                log.error("vehicles still armed after their onboard processes ended: stopping anyway")
                return interrupted
            if stop_sent_s is not None and now - stop_sent_s > _GRACE_S:
                return interrupted
    finally:
        if previous is not None:
            signal.signal(signal.SIGINT, previous)


def _wait_until_loaded(children: list[_Child], run_dir: Path, timeout_s: float) -> None:
    """Wait until every onboard process has opened its vehicle table (imports done, controller loaded)."""
    deadline = time.time() + timeout_s
    pending = {c.vehicle_id: c for c in children if c.vehicle_id is not None}
    while pending and time.time() < deadline:
        for vid, child in list(pending.items()):
            if (run_dir / f"vehicle{vid}" / f"vehicle_{vid}.csv").exists() or child.process.poll() is not None:
                del pending[vid]
        time.sleep(0.1)
    if pending:
        log.warning("onboard processes %s not ready after %.0f s; starting the emulator anyway", sorted(pending),
                    timeout_s)


def mission_t0_from_table(path: Path) -> float | None:
    """Unix time a vehicle's mission started, from the first ``mission`` row of its table.

    Parameters
    ----------
    path : Path
        The onboard process's ``vehicle_<id>.csv`` (it may still be written).

    Returns
    -------
    float or None
        Unix s; ``None`` if the mission has not started (or the table cannot be read).
    """
    try:
        with path.open(newline="") as stream:
            reader = csv.reader(stream)
            header = next(reader)
            i_phase, i_unix, i_t = header.index("phase"), header.index("unix_s"), header.index("t_s")
            for row in reader:
                if len(row) > i_phase and row[i_phase] == "mission" and row[i_t]:
                    return float(row[i_unix]) - float(row[i_t])
    except (OSError, StopIteration, ValueError):
        return None
    return None


def _stop_all(children: list[_Child], ground: _GroundStation) -> None:
    """Stop what still runs: onboard processes first (SIGINT, then SIGKILL), then the emulator (SIGINT)."""
    onboard = [c for c in children if c.vehicle_id is not None]
    for child in onboard:
        if child.process.poll() is None:
            child.process.send_signal(signal.SIGINT)
    deadline = time.time() + 10.0
    for child in onboard:
        _wait(child, deadline)
    for child in children:
        if child.vehicle_id is None and child.process.poll() is None:
            child.process.send_signal(signal.SIGINT)
            _wait(child, time.time() + _STOP_EMULATOR_S)
    for child in children:
        child.exit_code = child.process.returncode if child.exit_code is None else child.exit_code
        child.console.close()
    ground.close()


def _wait(child: _Child, deadline: float) -> None:
    try:
        child.process.wait(timeout=max(0.1, deadline - time.time()))
    except subprocess.TimeoutExpired:
        log.error("%s did not stop: SIGKILL", child.name)
        child.process.kill()
        child.process.wait(timeout=5.0)


# --------------------------------------------------------------------------------------------------------------------
# The summary


def _legs_flown(t_s: Array, pos_m: Array, ref: MinimumJerkReference, t0_s: float,
                tolerance_m: float) -> tuple[int, float | None]:
    """How many legs a vehicle flew, in order, from its ground-truth track, and when it finished the last one.

    Leg ``k`` counts when the vehicle comes within ``tolerance_m`` of the leg's end point after it finished leg
    ``k - 1`` (after the mission started for leg 0), whatever the time: a vehicle that gave way arrives late but
    must not skip a turn.

    Parameters
    ----------
    t_s : ndarray, shape (T,)
        Sample times (world clock), s.
    pos_m : ndarray, shape (T, 3)
        Positions, ENU, m.
    ref : MinimumJerkReference
        The vehicle's reference (start, goal and number of legs).
    t0_s : float
        Mission start on the same clock, s.
    tolerance_m : float

    Returns
    -------
    int, float or None
        Legs flown, and the mission time at which the last of them ended (``None`` if none).
    """
    done, t_last = 0, None
    since = t0_s
    for k in range(ref.legs):
        end_point = ref.goal_m if k % 2 == 0 else ref.start_m
        hits = np.flatnonzero((t_s >= since) & (np.linalg.norm(pos_m - end_point, axis=1) <= tolerance_m))
        if not hits.size:
            break
        since = float(t_s[hits[0]])
        done, t_last = k + 1, since - t0_s
    return done, t_last


def _read_csv(path: Path) -> tuple[list[str], Array]:
    with path.open(newline="") as stream:
        reader = csv.reader(stream)
        header = next(reader)
        rows = [[float(v) if v not in ("", "nan") else math.nan for v in row] for row in reader if row]
    return header, np.array(rows, dtype=float).reshape(len(rows), len(header))


def _json_load(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def summarize_run(run_dir: str | os.PathLike[str], mission: MissionConfig, *, children: Sequence[_Child] = (),
                  setpoint_mode: str = "rate", wall_s: float | None = None,
                  interrupted: bool = False, faults: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Judge a ``fly`` run folder on the emulator's ground truth and write ``summary.json`` and the plots.

    Parameters
    ----------
    run_dir : str or Path
        The run folder (``emulator/`` and ``vehicle<id>/`` inside).
    mission : MissionConfig
    children : sequence
        The processes (for their exit codes), if known.
    setpoint_mode : str
    wall_s : float, optional
        Wall time of the whole run.
    interrupted : bool
        Whether the run was stopped by Ctrl-C.
    faults : mapping, optional
        What the orchestrator's fault injection did (:meth:`flightstack.faults.network.FlyFaults.close`); with
        the emulator's fault events it becomes the summary's ``faults`` (absent in runs without faults).

    Returns
    -------
    dict
        ``summary.json``: the keys of ``flightstack sim``'s summary (violations, collisions, goals, solve times,
        ...) plus ``legs_completed`` / ``legs_total`` per vehicle, ``onboard`` (per vehicle exit reason, loop rate,
        p99 loop interval and latency) and ``processes`` (exit codes).
    """
    run_dir = Path(run_dir)
    emu = _json_load(run_dir / "emulator" / "summary.json")
    names = [vehicle_name(e.id) for e in mission.vehicles]
    truth_path = run_dir / "emulator" / "ground_truth.csv"
    header, truth = _read_csv(truth_path) if truth_path.exists() else ([], np.zeros((0, 1)))
    epoch_s = float(emu.get("mocap_epoch_us", 0)) * 1e-6
    onboard = {e.id: _json_load(run_dir / f"vehicle{e.id}" / "onboard.json") for e in mission.vehicles}
    ref_cfg = mission.reference
    legs_completed: dict[str, int] = {}
    time_to_goal: list[float | None] = []
    goal_distance: list[float | None] = []
    goals_reached = 0
    leg_windows: list[tuple[float, float]] = []
    t_truth = truth[:, 0] if truth.size else np.zeros(0)
    for entry, name in zip(mission.vehicles, names, strict=True):
        t0_unix = onboard[entry.id].get("mission_t0_unix_s")
        cols = [header.index(f"{name}_pos_{a}_m") for a in "xyz"] if header else []
        if t0_unix is None or not cols:
            legs_completed[name] = 0
            time_to_goal.append(None)
            goal_distance.append(None)
            continue
        t0_world = float(t0_unix) - epoch_s
        ref = mission_reference(entry, mission, t0_world)
        if not leg_windows:
            leg_windows = ref.leg_windows_s()
        done, t_done = _legs_flown(t_truth, truth[:, cols], ref, t0_world, mission.goal_tolerance_m)
        legs_completed[name] = done
        goals_reached += int(done == ref_cfg.legs)
        time_to_goal.append(t_done if done == ref_cfg.legs else None)
        goal_distance.append(float(np.linalg.norm(truth[-1, cols] - ref.final_goal_m)) if len(truth) else None)

    solve: list[float] = []
    statuses: dict[str, int] = {}
    infeasible = 0
    for entry in mission.vehicles:
        table = run_dir / f"vehicle{entry.id}" / f"vehicle_{entry.id}.csv"
        if not table.exists():
            continue
        with table.open(newline="") as stream:
            for row in csv.DictReader(stream):
                status = row.get("status") or ""
                if not status:
                    continue
                statuses[status] = statuses.get(status, 0) + 1
                infeasible += int(status != "ok")
                if row.get("solve_ms"):
                    solve.append(float(row["solve_ms"]))

    exits = {c.name: c.exit_code for c in children}
    extra: dict[str, Any] = {}
    if faults is not None or "faults" in emu:
        extra["faults"] = {**(faults or {}), "emulator": emu.get("faults", [])}
    run_summary = RunSummary.of_mission(
        "fly", mission, solve_ms=solve, statuses=statuses, infeasible_steps=infeasible,
        controller=controller_summary(mission.controller),
        duration_s=emu.get("world_time_s"), stop_reason="interrupted" if interrupted else "mission ended",
        violations=emu.get("violations"), collisions=emu.get("collisions"), min_margin_m=emu.get("min_margin_m"),
        goals_reached=goals_reached, time_to_goal_s=time_to_goal, goal_distance_m=goal_distance,
        events=emu.get("events", []), pairs=emu.get("pairs", {}), wall_s=wall_s,
        # a flight's own keys
        setpoint_mode=setpoint_mode, legs_total=ref_cfg.legs, legs_completed=legs_completed,
        all_legs_completed=all(v == ref_cfg.legs for v in legs_completed.values()),
        hard_landings=emu.get("hard_landings", []),
        onboard={vehicle_name(i): {
            "exit_reason": o.get("exit_reason"),
            "achieved_rate_hz": o.get("achieved_rate_hz"),
            "cpu_share": o.get("cpu_share"),
            "cpu_share_by_part": o.get("cpu_share_by_part"),
            "loop_dt_ms": o.get("loop_dt_ms"),
            "latency_ms": o.get("latency_ms"),
            "solve_ms": o.get("solve_ms"),
            "late_ticks": (o.get("counters") or {}).get("late_ticks", 0),
        } for i, o in onboard.items()},
        emulator_loop=emu.get("loop"), processes=exits, **extra,
    )
    summary = write_summary(run_dir / "summary.json", run_summary, lenient=True)
    if truth.size:
        _plots(run_dir, mission, header, truth, leg_windows)
    return summary


def _plots(run_dir: Path, mission: MissionConfig, header: list[str], truth: Array,
           leg_windows: list[tuple[float, float]]) -> None:
    from flightstack.sim.plots import plot_distances, plot_paths

    dist_path = run_dir / "emulator" / "distances.csv"
    pairs = PairSet.for_mission(mission)
    if dist_path.exists():
        _, dist = _read_csv(dist_path)
        plot_distances(run_dir / "distances.png", dist[:, 0], dist[:, 1:], pairs.names, pairs.kinds,
                       pairs.required_m, leg_windows_s=leg_windows, title=f"{mission.name} (fly): pairwise distances")
    names = [vehicle_name(e.id) for e in mission.vehicles]
    pos = np.stack([truth[:, [header.index(f"{n}_pos_{a}_m") for a in "xyz"]] for n in names], axis=1)
    obstacles = np.stack([truth[:, [header.index(f"{o.name}_pos_{a}_m") for a in "xyz"]]
                          for o in mission.obstacles], axis=1) if mission.obstacles else np.zeros((len(truth), 0, 3))
    plot_paths(run_dir / "paths.png", pos, names, [e.start_m for e in mission.vehicles],
               [e.goal_m for e in mission.vehicles], obstacles, [o.radius_m for o in mission.obstacles],
               obstacle_names=[o.name for o in mission.obstacles], arena_min_m=mission.arena.min_m,
               arena_max_m=mission.arena.max_m, title=f"{mission.name} (fly): paths")

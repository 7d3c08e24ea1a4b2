"""The emulator process: every vehicle of a mission in one physics world, each a PX4-like MAVLink system.

One thread runs one selector-based loop. The world advances against the wall clock times ``speedup`` in batches
of :data:`~flightstack.emulator.physics.BATCH_STEPS` plant steps (``plant_dt_s``, 1 kHz; one call of generated C
per vehicle and batch, :mod:`flightstack.emulator.physics`). Sockets are drained before each batch (the loop
sleeps in between, one wake-up per batch). A world behind the wall clock catches up: at once, and in batches of
:data:`~flightstack.emulator.physics.CATCH_UP_STEPS` steps while it is several batches behind (the same plant
steps, fewer outer-loop updates and frames, so less work per simulated second; counted in ``loop.catch_up_batches``
and logged). It gives up time rather than spiralling when it falls more than ``max_catch_up_s`` behind.
Before each batch every autopilot runs its flight logic and outer loops; after it, each vehicle sends the telemetry
and mocap frames that are due.

Clocks: every stamp sent (mocap ``time_usec``, the autopilot's ``time_boot_ms`` / ``time_usec``) is the world time
of the state it describes on the stamp clock ``unix0 + given_up + (t - t0)``, which is the wall clock while the
world keeps up and moves on by every slip (``given_up``, the wall time given up so far). A frame is therefore sent
at or after its stamp (late by the lag, at most ``max_catch_up_s`` plus one batch), never before, and the world
never falls further behind the stamps' clock than that: what a stalled world gives up is said in the log, counted
in the summary (``loop.slips``, ``loop.slipped_s``) and in the ground truth's ``clock_unix_us`` column.

Lockstep (``lockstep=True``, ``flightstack emulate --lockstep``): the world owns time. It advances one control
period at a time (``1 / controller.rate_hz``), and only once every live companion has answered the period's tick
request (:meth:`~flightstack.emulator.vehicle.EmulatedVehicle.request_tick`, sent on each API link after the
telemetry and mocap frames of that instant), so it runs as fast as the processes allow and slows down rather than
breaks on a loaded machine. Until every vehicle's companion has answered once (or ``lockstep_start_timeout_s`` of
wall time) the world waits; a companion silent for ``lockstep_timeout_s`` of wall time is taken for dead (logged)
and not waited for. The stamp clock starts at :data:`LOCKSTEP_EPOCH_US` whatever the wall clock says, so that two
runs of the same mission and seed are identical.

The run folder gets ``vehicle<k>_api.tlog``, ``vehicle<k>_gcs.tlog`` and ``vehicle<k>_mocap.tlog`` (both
directions of the MAVLink links, the mocap frames sent), ``ground_truth.csv`` (true states, motor thrusts, armed
flag, mode and landed state at ``truth_rate_hz``), ``distances.csv`` (every pair's distance at the same rate) and
``summary.json`` (barrier violations, collisions, margins, hard landings, loop rate and real-time factor, packet
counters, ports).
"""

from __future__ import annotations

import json
import logging
import math
import os
import selectors
import threading
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from flightstack.comms.mavlink import (
    MavlinkError,
    TlogWriter,
    UdpEndpoint,
    unix_time_us,
)
from flightstack.config import (
    MissionConfig,
    VehicleEntry,
    vehicle_name,
)
from flightstack.emulator.autopilot import Autopilot
from flightstack.emulator.config import EmulatorConfig
from flightstack.emulator.faults import VehicleFaults, faults_by_vehicle
from flightstack.emulator.mocap import MocapPublisher
from flightstack.emulator.params import ParameterError, ParameterStore, default_param_specs, hover_collective
from flightstack.emulator.physics import BATCH_STEPS, CATCH_UP_STEPS, VehiclePhysics, ground_states
from flightstack.emulator.truth import GroundTruthLog
from flightstack.emulator.vehicle import API_LINK_RATES_HZ, GCS_LINK_RATES_HZ, EmulatedVehicle, Link
from flightstack.errors import FlightstackError
from flightstack.faults.spec import check_faults
from flightstack.sim import run as sim_run
from flightstack.sim.metrics import SafetyMonitor
from flightstack.sim.world import PairSet
from flightstack.stats import CpuByPart

__all__ = ["LOCKSTEP_EPOCH_US", "Emulator", "EmulatorError", "default_run_dir"]

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

#: Lockstep: the stamp clock at world time 0 (2026-01-01 00:00 UTC), Unix us.
LOCKSTEP_EPOCH_US = 1_767_225_600_000_000
_REPORT_EVERY_S = 10.0
#: The parts of the loop whose CPU time the summary reports (``loop.cpu_share_by_part``): the datagrams received
#: (decoded and handled), the autopilots' flight logic and outer loops, the physics, the safety monitor and the ground
#: truth, the telemetry and mocap frames sent.
LOOP_PARTS = ("receive", "autopilots", "physics", "safety", "telemetry")
#: Batches due at once from which the world catches up in one longer batch (CATCH_UP_STEPS plant steps).
_CATCH_UP_BATCHES = CATCH_UP_STEPS // BATCH_STEPS
_TICK_RESEND_S = 0.2  # lockstep: a tick request not answered yet is sent again after this much wall time
_TRUTH_FLUSH_S = 1.0


class EmulatorError(FlightstackError):
    """The emulator cannot start (a port is taken, the run folder cannot be written)."""


def default_run_dir(mission: MissionConfig, root: str | os.PathLike[str] = "runs") -> Path:
    """``runs/emulate-<mission>-<YYYYmmdd-HHMMSS>`` (``-2``, ``-3``, ... if it exists)."""
    return sim_run.default_run_dir(mission, root=root, kind="emulate")


class Emulator:
    """Every vehicle of a mission as a PX4-like MAVLink system in one real-time physics world.

    Parameters
    ----------
    mission : MissionConfig
        Vehicles (placed on the floor below their start positions, with their yaw), obstacles, ``plant_dt_s``.
    config : EmulatorConfig
        Ports, clock, sensors.
    run_dir : str or Path
        Run folder (created).

    Raises
    ------
    EmulatorError
        If a socket cannot be bound or the run folder cannot be written.

    Notes
    -----
    Use :meth:`run` in the foreground (the CLI), or :meth:`start` / :meth:`stop` to run it in a background thread
    (tests). The ground truth is written as it is recorded (flushed every second of world time, so a killed
    emulator loses at most that); :meth:`close` (called by :meth:`run` and :meth:`stop`) writes the rest and the
    summary.
    """

    def __init__(self, mission: MissionConfig, config: EmulatorConfig | None = None, *,
                 run_dir: str | os.PathLike[str]) -> None:
        self.mission = mission
        self.config = config or EmulatorConfig()
        self.run_dir = Path(run_dir)
        try:
            self.run_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise EmulatorError(f"cannot create the run folder {self.run_dir}: {exc.strerror or exc}") from None
        cfg = self.config
        starts = np.array([e.start_m for e in mission.vehicles], dtype=float)
        yaws = np.array([e.yaw_rad for e in mission.vehicles], dtype=float)
        self.plant_dt_s = float(mission.plant_dt_s)
        #: Lockstep: batches per control period.
        self._period_batches = max(1, round(1.0 / (mission.controller.rate_hz * self.plant_dt_s * BATCH_STEPS)))
        if cfg.lockstep and abs(self._period_batches * BATCH_STEPS * self.plant_dt_s * mission.controller.rate_hz
                                - 1.0) > 1e-9:
            raise EmulatorError(f"lockstep needs a control period ({1.0 / mission.controller.rate_hz:g} s) made of "
                                f"whole {BATCH_STEPS * self.plant_dt_s:g} s batches")
        self.vehicle_names: tuple[str, ...] = tuple(vehicle_name(e.id) for e in mission.vehicles)
        self.obstacle_names: tuple[str, ...] = tuple(o.name for o in mission.obstacles)
        self.pairs = PairSet.for_mission(mission)
        self.physics = VehiclePhysics([e.vehicle for e in mission.vehicles], self.vehicle_names,
                                      ground_states(starts, yaws, cfg.floor_z_m), plant_dt_s=self.plant_dt_s,
                                      floor_z_m=cfg.floor_z_m)
        self._moving = [k for k, o in enumerate(mission.obstacles) if o.motion.kind != "static"]
        self._obstacles_m = np.array([o.position_at(0.0) for o in mission.obstacles], dtype=float).reshape(-1, 3)
        self.safety = SafetyMonitor.from_pairs(self.pairs)
        self.epoch_us = unix_time_us()
        self._epoch0_us: int | None = None
        self.selector = selectors.DefaultSelector()
        self.vehicles: list[EmulatedVehicle] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._closed = False
        self._truth_every = max(1, round(1.0 / (cfg.truth_rate_hz * self.plant_dt_s)))
        self.stats: dict[str, Any] = {"steps": 0, "slipped_s": 0.0, "slips": 0, "wall_s": 0.0, "world_s": 0.0,
                                      "achieved_rate_hz": 0.0, "real_time_factor": 0.0, "max_lag_s": 0.0,
                                      "catch_up_batches": 0, "cpu_s": 0.0, "cpu_share": 0.0}
        ids = [e.id for e in mission.vehicles]
        check_faults(cfg.faults, vehicle_ids=ids, layer="emulator")
        try:
            for k, entry in enumerate(mission.vehicles):
                self.vehicles.append(self._make_vehicle(k, entry))
        except (MavlinkError, ParameterError) as exc:
            self._close_sockets()
            raise EmulatorError(str(exc)) from None
        self._faults = [VehicleFaults(self.vehicles[k], specs, lambda vid: self.physics.states[ids.index(vid)],
                                      self._stamp_unix_s)
                        for k, specs in sorted(faults_by_vehicle(cfg.faults, ids).items())]
        self._next_catch_up_report = -math.inf  # wall clock (perf_counter), s
        self.cpu_by_part = CpuByPart(LOOP_PARTS)
        #: ``stall`` faults not fired yet (world time, wall seconds), soonest first.
        self._stalls = sorted((float(f.at_s), float(f.for_s), str(f)) for f in cfg.faults if f.kind == "stall")
        self._stall_events: list[dict[str, Any]] = []
        for faults in self._faults:
            if faults.vehicle.mocap is not None:
                faults.vehicle.mocap.frame_filter = faults.mocap_frame
        self.truth = self._open_truth()
        self.ready = threading.Event()

    # ------------------------------------------------------------------ construction
    def _make_vehicle(self, k: int, entry: VehicleEntry) -> EmulatedVehicle:
        cfg = self.config
        vehicle = entry.vehicle
        hover = min(0.8, max(0.1, hover_collective(vehicle.mass_kg, vehicle.motor_thrust_max_n)))
        params = ParameterStore(default_param_specs(system_id=k + 1, thrust_model_factor=vehicle.thrust_model_factor,
                                                    hover_thrust=hover, require_vision=cfg.require_vision,
                                                    legacy_actuator=cfg.legacy_actuator))
        for name, value in cfg.param_overrides.items():
            params.set(name, value)
        state = self.physics.states[k]
        autopilot = Autopilot(vehicle, params, home_enu_m=state[0:3].copy(), home_yaw_rad=entry.yaw_rad,
                              plant_dt_s=self.plant_dt_s)
        autopilot.state = state.copy()
        name = self.vehicle_names[k]

        def tlog(kind: str) -> TlogWriter | None:
            return TlogWriter(self.run_dir / f"vehicle{k}_{kind}.tlog") if cfg.tlogs else None

        def local(base: int) -> int:
            return base + k if base else 0

        api_rates = dict(API_LINK_RATES_HZ)
        if cfg.lockstep:
            api_rates["TIMESYNC"] = 0.0  # the tick requests are the link's time-sync requests
        api = Link("api", UdpEndpoint(cfg.host, local(cfg.api_local_base_port)),
                   (cfg.host, cfg.api_remote_base_port + k), api_rates, tlog("api"))
        gcs = Link("gcs", UdpEndpoint(cfg.host, local(cfg.gcs_local_base_port)), (cfg.host, cfg.gcs_remote_port),
                   dict(GCS_LINK_RATES_HZ), tlog("gcs"))
        rng = np.random.default_rng([cfg.seed, k])
        mocap = None
        if cfg.mocap_base_port and cfg.mocap.rate_hz > 0:
            mocap = MocapPublisher(cfg.mocap, UdpEndpoint(cfg.host, 0), (cfg.host, cfg.mocap_base_port + k),
                                   epoch_us=self.epoch_us, rng=np.random.default_rng([cfg.seed, k, 1]),
                                   tlog=tlog("mocap"))
        vehicle_obj = EmulatedVehicle(k, name, autopilot, params, [api, gcs], mocap=mocap, origin=cfg.origin,
                                      imu_noise=cfg.imu_noise, rng=rng)
        vehicle_obj.state = state.copy()
        for link in (api, gcs):
            self.selector.register(link.endpoint.sock, selectors.EVENT_READ, (vehicle_obj, link))
        if mocap is not None:
            self.selector.register(mocap.endpoint.sock, selectors.EVENT_READ, None)
        log.info("%s: MAVLink system %d, API link %s:%d -> %s:%d, GCS link %s:%d -> %s:%d", name,
                 vehicle_obj.system_id, *api.endpoint.address, *api.remote, *gcs.endpoint.address, *gcs.remote)
        return vehicle_obj

    def ports(self) -> list[dict[str, Any]]:
        """Per vehicle: system id and the local and remote addresses of its links and mocap stream."""
        out = []
        for v in self.vehicles:
            entry: dict[str, Any] = {"vehicle": v.name, "system_id": v.system_id}
            for link in v.links:
                entry[f"{link.name}_local"] = list(link.endpoint.address)
                entry[f"{link.name}_remote"] = list(link.remote)
            if v.mocap is not None:
                entry["mocap_destination"] = list(v.mocap.destination)
            out.append(entry)
        return out

    # ------------------------------------------------------------------ loop
    def run(self, duration_s: float | None = None) -> dict[str, Any]:
        """Run in the calling thread until :meth:`stop`, Ctrl-C or ``duration_s`` world seconds; then close.

        Returns
        -------
        dict
            The contents of ``summary.json``.
        """
        try:
            self._loop(duration_s)
        finally:
            summary = self.close()
        return summary

    def start(self, duration_s: float | None = None) -> None:
        """Run the loop in a background thread (returns once the loop has started)."""
        self._thread = threading.Thread(target=self._loop, args=(duration_s,), name="flightstack-emulator",
                                        daemon=True)
        self._thread.start()
        self.ready.wait(5.0)

    def stop(self) -> dict[str, Any]:
        """Stop the loop, join its thread and close (write the run folder); returns the summary."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(10.0)
        return self.close()

    def _anchor_sensor_clocks(self, unix0_us: int, t0_s: float, given_up_s: float) -> None:
        """Set the clock of the mocap frames and of the autopilots' telemetry time stamps.

        Both read ``unix0_us + given_up_s + (world time - t0_s)``: the wall clock when the simulation keeps up,
        slightly behind it while it catches up, and moved on by every slip (``given_up_s``, the wall time given
        up so far), so that the mocap capture times stay comparable with the onboard processes' clocks, never run
        ahead of them, and stay consistent with the IMU time stamps.
        """
        self.epoch_us = unix0_us + round((given_up_s - t0_s) * 1e6)
        if self._epoch0_us is None:
            self._epoch0_us = self.epoch_us
        for v in self.vehicles:
            v.slipped_s = (self.epoch_us - self._epoch0_us) * 1e-6
            if v.mocap is not None:
                v.mocap.epoch_us = self.epoch_us

    def _stamp_unix_s(self, t_world_s: float) -> float:
        """World time ``t_world_s`` on the stamp clock (what the telemetry of that instant says), Unix s."""
        return self.epoch_us * 1e-6 + t_world_s

    @property
    def time_s(self) -> float:
        """World time, s (counted in whole plant steps)."""
        return self.physics.step_count * self.plant_dt_s

    def _loop(self, duration_s: float | None) -> None:
        self._cpu0_s = time.process_time()
        wall0 = time.perf_counter()
        self._unix0_us = LOCKSTEP_EPOCH_US if self.config.lockstep else unix_time_us()
        t0 = self.time_s
        self._anchor_sensor_clocks(self._unix0_us, t0, 0.0)
        self._record_truth_now()
        self._tick_vehicles()
        self.ready.set()
        try:
            if self.config.lockstep:
                self._run_lockstep(duration_s, t0)
            else:
                self._run_batches(duration_s, wall0, t0)
        finally:
            self._finish_stats(wall0, t0)

    def _run_lockstep(self, duration_s: float | None, t0: float) -> None:
        """One control period at a time, each once the live companions have answered its tick request."""
        waited_for: set[int] = set(range(len(self.vehicles)))  # until each has answered once (or the start limit)
        self._answers_when_left: dict[int, int] = {}  # companions left behind: their answer count then
        started = time.perf_counter()
        last_heard = [started] * len(self.vehicles)
        while not self._stop.is_set():
            if duration_s is not None and self.time_s - t0 >= duration_s - 1e-9:
                break
            stamp_ns = (self.epoch_us + round(self.time_s * 1e6)) * 1000
            self._await_ticks(stamp_ns, waited_for, last_heard)
            for _ in range(self._period_batches):
                self._batch()
                self._poll(0.0)

    def _await_ticks(self, stamp_ns: int, waited_for: set[int], last_heard: list[float]) -> None:
        """Send the tick request stamped ``stamp_ns`` and wait for the answers of the companions in ``waited_for``
        (updated: a dead one leaves it, one that answers again comes back)."""
        for v in self.vehicles:
            v.request_tick(stamp_ns)
        sent = time.perf_counter()
        while not self._stop.is_set():
            now = time.perf_counter()
            for k, v in enumerate(self.vehicles):
                if v.tick_replied_ns == stamp_ns:
                    last_heard[k] = now
                if k not in waited_for and v.tick_answers > self._answers_when_left.get(k, v.tick_answers):
                    waited_for.add(k)  # it answers again (some tick since it was left behind): waited for again
                    del self._answers_when_left[k]
                    last_heard[k] = now
                    log.warning("lockstep: %s answers ticks again: the world waits for it", v.name)
                elif k in waited_for and v.tick_replied_ns != stamp_ns \
                        and now - last_heard[k] > self._tick_timeout_s(k):
                    waited_for.discard(k)
                    self._answers_when_left[k] = v.tick_answers
                    self.stats["lockstep_dead"] = self.stats.get("lockstep_dead", 0) + 1
                    log.warning("lockstep: %s has not answered for %.1f s: the world goes on without it", v.name,
                                now - last_heard[k])
            if all(self.vehicles[k].tick_replied_ns == stamp_ns for k in waited_for):
                return
            if now - sent > _TICK_RESEND_S:
                sent = now
                for k in waited_for:
                    if self.vehicles[k].tick_replied_ns != stamp_ns:
                        self.vehicles[k].request_tick(stamp_ns)
            self._poll(0.01)

    def _tick_timeout_s(self, k: int) -> float:
        """How long vehicle ``k``'s companion may stay silent: the start limit until it first answered."""
        cfg = self.config
        if self.vehicles[k].tick_replied_ns is None:
            return cfg.lockstep_start_timeout_s
        return cfg.lockstep_timeout_s

    def _run_batches(self, duration_s: float | None, wall0: float, t0: float) -> None:
        cfg = self.config
        dt = self.plant_dt_s
        batch_s = BATCH_STEPS * dt
        max_batches = max(1, int(cfg.max_catch_up_s / batch_s))
        offset = 0.0  # wall seconds given up after falling behind
        next_report = wall0 + _REPORT_EVERY_S
        steps_at_report, world_at_report, wall_at_report = 0, t0, wall0
        while not self._stop.is_set():
            if duration_s is not None and self.time_s - t0 >= duration_s - 1e-9:
                break
            now = time.perf_counter()
            target = t0 + (now - wall0 - offset) * cfg.speedup
            due = math.floor((target - self.time_s) / batch_s + 1e-9)
            if due > max_batches:
                skipped = due - max_batches
                offset += skipped * batch_s / cfg.speedup
                self._anchor_sensor_clocks(self._unix0_us, t0, offset)
                self.stats["slips"] += 1
                self.stats["slipped_s"] += skipped * batch_s
                log.warning("the world fell %.3f s behind the wall clock: %.3f s given up (the stamps move on "
                            "with it)", (due * batch_s), skipped * batch_s)
                due = max_batches
            self.stats["max_lag_s"] = max(self.stats["max_lag_s"], max(0, due - 1) * batch_s)
            if due > 0:
                self._poll(0.0)  # what arrived since the last batch acts from this one on
                # Well behind: one longer batch, less work per simulated second. It starts on its own grid, so its
                # end (where the frames are taken) stays on the grid of the 100 Hz and 50 Hz streams.
                if due >= _CATCH_UP_BATCHES and self.physics.step_count % CATCH_UP_STEPS == 0:
                    self._batch(CATCH_UP_STEPS)
                    self._count_catch_up(now)
                else:
                    self._batch()
                if due > 1:  # behind: the next batch at once, the lag measured anew (a batch may have stalled)
                    continue
            now = time.perf_counter()
            wait = (self.time_s + batch_s - t0) / cfg.speedup + wall0 + offset - now
            if wait > 0:  # datagrams wait in their sockets until the batch is due (one wake-up per batch)
                time.sleep(wait)
            if now >= next_report:
                rate = (self.stats["steps"] - steps_at_report) / (now - wall_at_report)
                rtf = (self.time_s - world_at_report) / (now - wall_at_report)
                log.info("physics %.0f Hz (target %.0f Hz), real-time factor %.3f (speedup %g), slips %d",
                         rate, cfg.speedup / dt, rtf, cfg.speedup, self.stats["slips"])
                steps_at_report, world_at_report, wall_at_report = self.stats["steps"], self.time_s, now
                next_report = now + _REPORT_EVERY_S

    def _count_catch_up(self, now: float) -> None:
        """Count one catch-up batch; say so in the log at most every few seconds."""
        self.stats["catch_up_batches"] += 1
        if now >= self._next_catch_up_report:
            self._next_catch_up_report = now + _REPORT_EVERY_S
            log.warning("the world is %d or more batches behind the wall clock: catching up in %d-step batches "
                        "(%d so far; the frames are late, their stamps stay true)", _CATCH_UP_BATCHES,
                        CATCH_UP_STEPS, self.stats["catch_up_batches"])

    def _finish_stats(self, wall0: float, t0: float) -> None:
        wall = time.perf_counter() - wall0
        self.stats["wall_s"] = wall
        self.stats["world_s"] = self.time_s - t0
        self.stats["achieved_rate_hz"] = self.stats["steps"] / wall if wall > 0 else 0.0
        self.stats["real_time_factor"] = self.stats["world_s"] / wall if wall > 0 else 0.0
        self.stats["cpu_s"] = time.process_time() - self._cpu0_s
        self.stats["cpu_share"] = self.stats["cpu_s"] / wall if wall > 0 else 0.0
        self.stats["cpu_share_by_part"] = {part: seconds / wall if wall > 0 else 0.0
                                           for part, seconds in self.cpu_by_part.seconds.items()}
        log.info("emulator stopped: %d steps in %.2f s wall, physics %.0f Hz, real-time factor %.3f, slipped %.3f s, "
                 "CPU %.3f of a core", self.stats["steps"], wall, self.stats["achieved_rate_hz"],
                 self.stats["real_time_factor"], self.stats["slipped_s"], self.stats["cpu_share"])

    def _batch(self, steps: int = BATCH_STEPS) -> None:
        """One batch of ``steps`` plant steps: flight logic, physics, safety, ground truth, then the telemetry due."""
        t = self.time_s
        physics = self.physics
        cpu = self.cpu_by_part
        if self._stalls and t >= self._stalls[0][0]:
            _, wall_s, spec = self._stalls.pop(0)
            log.warning("fault injection: the emulator loop stalls for %.3f s at world time %.3f s", wall_s, t)
            self._stall_events.append({"fault": spec, "event": "fired", "t_world_s": t,
                                       "t_unix_s": self._stamp_unix_s(t), "stall_s": wall_s})
            time.sleep(wall_s)
        cpu.start()
        for faults in self._faults:
            faults.update(t)
        autopilots = [v.autopilot for v in self.vehicles]
        for i, ap in enumerate(autopilots):
            ap.update(t, physics.states[i], bool(physics.on_ground[i]))
        cpu.mark("autopilots")
        trajectory = physics.advance(autopilots, t, steps)
        cpu.mark("physics")
        self.stats["steps"] += steps
        step_numbers = physics.step_count - steps + 1 + np.arange(steps)
        times = step_numbers * self.plant_dt_s
        obstacles = self._obstacle_positions(times)
        distances = self.pairs.distances(trajectory[:, :, 0:3], obstacles)
        self.safety.update_series(times, distances)
        for k in np.flatnonzero(step_numbers % self._truth_every == 0):
            self._record_truth(float(times[k]), trajectory[k], obstacles[k] if obstacles.ndim == 3 else obstacles,
                               distances[k])
        cpu.mark("safety")
        self._tick_vehicles()
        cpu.mark("telemetry")

    def _obstacle_positions(self, times_s: Array) -> Array:
        """Obstacle positions (ENU, m): shape (m, 3) if none moves, else (K, m, 3) at ``times_s`` (K,)."""
        if not self._moving:
            return self._obstacles_m
        out = np.repeat(self._obstacles_m[None, :, :], len(times_s), axis=0)
        for k in self._moving:
            out[:, k] = [self.mission.obstacles[k].position_at(float(t)) for t in times_s]
        return out

    def _tick_vehicles(self) -> None:
        t = self.time_s
        physics = self.physics
        for i, v in enumerate(self.vehicles):
            v.tick(t, physics.states[i], physics.dv_enu_m_s[i])

    def _poll(self, timeout_s: float) -> None:
        try:
            events = self.selector.select(timeout_s)
        except (OSError, ValueError):  # closed during shutdown
            return
        self.cpu_by_part.start()
        t = self.time_s
        for key, _ in events:
            owner = key.data
            if owner is None:  # a mocap socket: nothing is expected on it, drain and drop
                sock = key.fileobj
                try:
                    while sock.recv(65535):  # type: ignore[union-attr]
                        pass
                except OSError:
                    pass
                continue
            vehicle, link = owner
            for data, addr in link.endpoint.receive():
                vehicle.handle_datagram(link, data, addr, t)
        self.cpu_by_part.mark("receive")

    # ------------------------------------------------------------------ ground truth
    def _record_truth_now(self) -> None:
        """A ground-truth row of the world as it is now (the loop's first and last)."""
        t = self.time_s
        physics = self.physics
        obstacles = self._obstacle_positions(np.array([t])).reshape(-1, 3)
        self._record_truth(t, np.hstack([physics.states, physics.thrusts_n]), obstacles,
                           self.pairs.distances(physics.states[:, 0:3], obstacles))

    def _record_truth(self, t_s: float, bodies: Array, obstacles_m: Array, distances_m: Array) -> None:
        """One row of the ground truth at world time ``t_s``: ``bodies`` (n, 17) are the rigid-body states and motor
        thrusts, ``obstacles_m`` (m, 3) the obstacle positions, ``distances_m`` (P,) the pair distances."""
        flags = np.array([[v.autopilot.armed, v.autopilot.mode[0], v.autopilot.mode[1], v.autopilot.landed]
                          for v in self.vehicles], dtype=float)
        self.truth.record(t_s, bodies, flags, obstacles_m, distances_m, self.epoch_us + round(t_s * 1e6))

    def _close_sockets(self) -> None:
        for v in self.vehicles:
            v.close()
        self.selector.close()

    def close(self) -> dict[str, Any]:
        """Close every socket and log, finish ``ground_truth.csv`` and ``distances.csv``, write ``summary.json``."""
        if self._closed:
            return self._summary
        self._closed = True
        self._record_truth_now()
        self._close_sockets()
        self.truth.flush()
        self.truth.close()
        self._summary = self.summary()
        with (self.run_dir / "summary.json").open("w") as stream:
            json.dump(self._summary, stream, indent=2, allow_nan=False, default=_json_default)
            stream.write("\n")
        return self._summary

    def _open_truth(self) -> GroundTruthLog:
        """Open ``ground_truth.csv`` and ``distances.csv``; their rows are written every ``_TRUTH_FLUSH_S`` of world
        time (a killed emulator loses at most that much)."""
        rows = 1
        while rows * self._truth_every * self.plant_dt_s < _TRUTH_FLUSH_S:
            rows += 1
        try:
            return GroundTruthLog(self.run_dir, self.vehicle_names, self.obstacle_names, self.pairs.names,
                                  rows_per_block=rows)
        except OSError as exc:
            self._close_sockets()
            raise EmulatorError(f"cannot write the ground truth in {self.run_dir}: {exc.strerror or exc}") from None

    def summary(self) -> dict[str, Any]:
        """Ground-truth safety results, loop statistics and per-vehicle counters (JSON-ready)."""
        safety = self.safety
        margin = safety.min_margin_m
        out: dict[str, Any] = {
            "mission": self.mission.name,
            "vehicles": len(self.vehicles),
            "world_time_s": self.time_s,
            "violations": safety.violations,
            "collisions": safety.collisions,
            "min_margin_m": margin if math.isfinite(margin) else None,
            "pairs": safety.pair_summary(),
            "events": [e.as_dict() for e in safety.events[:100]],
            "hard_landings": [asdict(i) for i in self.physics.impacts],
            "loop": dict(self.stats),
            "mocap_epoch_us": self.epoch_us,
            "ports": self.ports(),
            "vehicle_counters": {v.name: {**dict(v.counters), "tx_api": v.links[0].sent, "tx_gcs": v.links[1].sent,
                                          "vision_fused": v.autopilot.vision.fused,
                                          "vision_rejected": dict(v.autopilot.vision.rejected)}
                                 for v in self.vehicles},
            "config": {"speedup": self.config.speedup, "lockstep": self.config.lockstep,
                       "require_vision": self.config.require_vision,
                       "legacy_actuator": self.config.legacy_actuator, "seed": self.config.seed,
                       "mocap": asdict(self.config.mocap)},
        }
        if self._faults or self._stall_events:
            out["faults"] = [{"vehicle": f.vehicle.name, **event} for f in self._faults for event in f.events]
            out["faults"] += self._stall_events
        return out


def _json_default(value: Any) -> Any:
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.floating,)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)
